"""A second, independent implementation of Eq. 3.22 on scipy's ``solve_ivp`` (Radau), for checks and benchmarks.

It shares only the porting geometry with the compiled integrator. The run is split at the porting breakpoints
and at the check valve's switching, located by ``solve_ivp``'s event finder. The flow and power integrals are
extra states of the ODE, so that conservation is checked on a different footing from the compiled code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from pwmctl.params import ValveParams
from pwmctl.valve.porting import porting_area, porting_breakpoints


@dataclass(frozen=True)
class ReferenceCycle:
    """Integrals over one cycle from the reference integrator (SI)."""

    duration: float
    valve_volume: float
    load_volume: float
    pressure_integral: float
    valve_energy: float
    check_energy: float
    pressure_start: float
    pressure_end: float
    rhs_evaluations: int

    def load_flow_ratio(self, pump_flow: float) -> float:
        """QL/QP over the cycle."""
        return self.load_volume / (pump_flow * self.duration)


def reference_cycle(
    params: ValveParams,
    pressure_start: float,
    *,
    rtol: float = 1e-11,
    atol: float = 1e-9,
    split_at_breakpoints: bool = True,
    max_step: float = math.inf,
) -> ReferenceCycle:
    """Integrate one cycle (window opening at t = 0) of Eq. 3.22 with Radau from ``pressure_start`` [Pa].

    Parameters
    ----------
    params
        The model parameters; the sleeve is still.
    pressure_start
        Pump pressure at the start of the cycle [Pa].
    rtol, atol
        Tolerances handed to ``solve_ivp`` (atol applies to the pressure in Pa; the integrals get scaled ones).
    split_at_breakpoints
        Restart the integration at each porting breakpoint (True), or integrate the cycle in one piece and rely
        on ``max_step`` and the error control (False).
    max_step
        Largest step [s].

    """
    g, c, o = params.geometry, params.circuit, params.operating
    period = params.cycle_period
    travel = g.porting_travel_per_cycle
    x = params.sleeve_position
    v = travel / period
    kv = c.discharge_coefficient * math.sqrt(2.0 / c.oil_density)
    gc = 1.0 / c.check_valve_resistance
    pl, qp, cap = o.load_pressure, c.pump_flow, c.compliance
    w = g.diamond_side

    def flows(t: float, p: float, check_open: float) -> tuple[float, float]:
        area = float(porting_area(t * v, x, w))
        qv = kv * area * math.sqrt(max(p, 0.0))
        return qv, check_open * gc * (p - pl)

    def rhs(t: float, y: np.ndarray, check_open: float) -> list[float]:
        p = y[0]
        qv, ql = flows(t, p, check_open)
        return [(qp - qv - ql) / cap, qv, ql, p, p * qv, (p - pl) * ql]

    def jac(t: float, y: np.ndarray, check_open: float) -> np.ndarray:
        p = max(y[0], 1e-300)
        area = float(porting_area(t * v, x, w))
        dqv = 0.5 * kv * area / math.sqrt(p)
        dql = check_open * gc
        qv, ql = flows(t, y[0], check_open)
        out = np.zeros((6, 6))
        out[0, 0] = -(dqv + dql) / cap
        out[1, 0] = dqv
        out[2, 0] = dql
        out[3, 0] = 1.0
        out[4, 0] = qv + y[0] * dqv
        out[5, 0] = ql + (y[0] - pl) * dql
        return out

    def crossing(t: float, y: np.ndarray, check_open: float) -> float:
        return y[0] - pl

    crossing.terminal = True
    if split_at_breakpoints:
        edges = porting_breakpoints(x, w, travel) / v
    else:
        edges = np.array([0.0, period])
    scale_flow = qp * period
    atols = np.array([atol, atol * scale_flow / max(pl, 1e5), atol * scale_flow / max(pl, 1e5), atol * period,
                      atol * scale_flow, atol * scale_flow])
    y = np.array([pressure_start, 0, 0, 0, 0, 0], dtype=float)
    check_open = 1.0 if pressure_start > pl else 0.0
    nfev = 0
    for ta, tb in zip(edges[:-1], edges[1:]):
        t = ta
        while t < tb:
            crossing.direction = -1.0 if check_open else 1.0
            sol = solve_ivp(rhs, (t, tb), y, method="Radau", rtol=rtol, atol=atols, jac=jac, events=crossing,
                            args=(check_open,), max_step=max_step)
            if not sol.success:
                raise RuntimeError(f"reference integration failed: {sol.message}")
            nfev += sol.nfev
            if sol.status == 1 and sol.t_events[0].size:
                t = float(sol.t_events[0][0])
                y = sol.y_events[0][0].copy()
                check_open = 1.0 - check_open
                if t >= tb:
                    break
            else:
                t = tb
                y = sol.y[:, -1].copy()
    return ReferenceCycle(
        duration=period,
        valve_volume=y[1],
        load_volume=y[2],
        pressure_integral=y[3],
        valve_energy=y[4],
        check_energy=y[5],
        pressure_start=pressure_start,
        pressure_end=y[0],
        rhs_evaluations=nfev,
    )


def reference_periodic_cycle(params: ValveParams, *, rtol: float = 1e-11, tol: float = 1e-6,
                             max_cycles: int = 20, **kwargs: object) -> ReferenceCycle:
    """Periodic steady state of the reference: repeat cycles until the start pressure changes by <= tol [Pa]."""
    p = params.operating.load_pressure + params.circuit.pump_flow * params.circuit.check_valve_resistance
    for _ in range(max_cycles):
        cyc = reference_cycle(params, p, rtol=rtol, **kwargs)
        if abs(cyc.pressure_end - p) <= tol:
            return cyc
        p = cyc.pressure_end
    raise RuntimeError(f"reference cycle did not become periodic within {max_cycles} cycles")
