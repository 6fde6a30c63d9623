"""Right-hand side of the switched model: Eq. 3.22.

The state is the pump pressure Pp = Vc/C (the volumetric compression Vc of §3.1 divided by the compliance).
The check valve is a mode: closed (``check_open = 0``, infinite resistance) or open (``check_open = 1``,
resistance Rc0). Within one mode and one porting segment the right-hand side is smooth; the integrator
switches the mode where Pp crosses PL.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
def pump_pressure_rate(
    pump_pressure: float,
    area: float,
    check_open: float,
    pump_flow: float,
    orifice_gain: float,
    check_conductance: float,
    load_pressure: float,
    inv_compliance: float,
) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """Eq. 3.22 divided by C: dPp/dt, its derivative in Pp, the valve flow and the load flow.

    Parameters
    ----------
    pump_pressure
        Pp [Pa]. The orifice sees max(Pp, 0): the pump pressure never drives flow below zero.
    area
        Porting area A [m^2].
    check_open
        1.0 when the check valve is open, else 0.0.
    pump_flow
        Qp [m^3/s].
    orifice_gain
        Cd*sqrt(2/rho), so that Qvalve = orifice_gain * A * sqrt(Pp).
    check_conductance
        1/Rc0 [m^3/(s Pa)].
    load_pressure
        PL [Pa].
    inv_compliance
        1/C [Pa/m^3].

    Returns
    -------
    tuple
        (dPp/dt [Pa/s], d(dPp/dt)/dPp [1/s], Qvalve [m^3/s], QL [m^3/s]).

    """
    p = pump_pressure if pump_pressure > 0.0 else 0.0
    root = math.sqrt(p)
    valve_flow = orifice_gain * area * root
    load_flow = check_open * check_conductance * (pump_pressure - load_pressure)
    rate = (pump_flow - valve_flow - load_flow) * inv_compliance
    if root > 0.0:
        dvalve = 0.5 * orifice_gain * area / root
    else:
        dvalve = 1.0e30 if area > 0.0 else 0.0
    drate = -(dvalve + check_open * check_conductance) * inv_compliance
    return rate, drate, valve_flow, load_flow
