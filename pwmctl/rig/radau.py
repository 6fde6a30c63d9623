"""A second, independent implementation of the full plant on scipy's ``solve_ivp`` (Radau), for checking the kernel.

Its formulation is its own (node pressures as states, the sleeve, line and needle equations written out again from
their definitions); it shares only the porting geometry with :mod:`pwmctl.rig.kernel`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from pwmctl.params import ValveParams
from pwmctl.rig import kernel
from pwmctl.rig.plant import initial_state, plant_constants
from pwmctl.valve.porting import porting_area


@dataclass(frozen=True)
class ReferenceRun:
    """Integrals over a run of the full plant from the reference integrator (SI)."""

    duration: float
    load_volume: float
    check_volume: float
    valve_volume: float
    pressure_integral: float
    load_pressure_integral: float
    final_state: np.ndarray  # P, PA, Q, x, v


def reference_full_run(params: ValveParams, duration: float, *, sleeve_command: float | None = None,
                       rtol: float = 1e-10) -> ReferenceRun:
    """Integrate the full plant with Radau, in a formulation of its own, for checking the compiled kernel.

    The node pressures themselves are the states here (C_node(P_A) dP_A/dt = Qcheck - Q, and likewise at the
    needle valve's end) rather than the nodes' stored volumes; the sleeve, line and needle equations are
    written out again from their definitions. The
    run is split at cycle boundaries and the fixed porting breakpoint s = d; the check valve and the two
    porting kinks that move with the sleeve are terminal events.

    Parameters
    ----------
    params
        A plant with a sleeve and a load line (and optionally a pump drive); shaft speeds held.
    duration
        Simulated time [s] from the kernel's initial state (:func:`pwmctl.rig.plant.initial_state`).
    sleeve_command
        Held sleeve position command [m]; default the operating point's.
    rtol
        Relative tolerance handed to ``solve_ivp``.

    """
    k = plant_constants(params)

    s_ = params.sleeve
    load = params.load
    g, c = params.geometry, params.circuit
    travel = g.porting_travel_per_cycle
    x_max = travel / 2
    d = g.diamond_side * math.sqrt(2)
    omega = k[kernel.VALVE_SPEED]
    period = 2 * math.pi / (omega * g.cycles_per_revolution)
    v_travel = travel / period
    xc = params.sleeve_position if sleeve_command is None else sleeve_command
    xc = min(max(xc, 0.0), x_max)
    wn = 2 * math.pi * s_.servo_frequency
    kp, kd = s_.mass * wn**2, 2 * s_.servo_damping * wn * s_.mass - s_.viscous_damping
    qp, leak = k[kernel.PUMP_FLOW], k[kernel.LEAK]
    kv = c.discharge_coefficient * math.sqrt(2 / c.oil_density)
    gc, cap = 1 / c.check_valve_resistance, c.compliance
    inertance = load.line_inertance(c.oil_density)
    kn = load.needle_discharge_coefficient * load.needle_valve_area * math.sqrt(2 / c.oil_density)
    c_line = load.line_volume / c.bulk_modulus

    def gas_c(p: float, fixed: float, v0: float, p0: float) -> float:
        out = fixed
        if p > p0 and v0 > 0:
            n = load.polytropic_exponent
            # V_gas = V0*(p0/p)^(1/n); dV_oil/dp = -dV_gas/dp = V_gas/(n*p)
            out += v0 * (p0 / p) ** (1 / n) / (n * p)
        return out

    def node_c(pa: float) -> float:
        return gas_c(pa, c_line, load.accumulator_volume, load.precharge_pressure)

    end = load.end_accumulator_volume > 0
    c_end = load.end_volume / c.bulk_modulus

    def end_c(pb: float) -> float:
        return gas_c(pb, c_end, load.end_accumulator_volume, load.end_precharge_pressure)

    def accel(x: float, v: float) -> float:
        f = min(max(kp * (xc - x) - kd * v, -s_.force_limit), s_.force_limit) - s_.viscous_damping * v
        if x < 0:
            f -= s_.stop_stiffness * x + s_.stop_damping * v
        elif x > x_max:
            f -= s_.stop_stiffness * (x - x_max) + s_.stop_damping * v
        return f / s_.mass

    def rhs(t: float, y: np.ndarray, open_: float, t_cycle: float) -> list[float]:
        p, pa, q, x, v, pb = y[0], y[1], y[2], y[3], y[4], y[10]
        s = (t - t_cycle) * v_travel
        area = float(porting_area(s, min(max(x, 0.0), x_max), g.diamond_side))
        qv = kv * area * math.sqrt(max(p, 0.0))
        qc = open_ * gc * (p - pa)
        dp = (qp - leak * p - qv - qc) / cap
        dpa = (qc - q) / node_c(pa)
        if end:
            q_load = kn * math.sqrt(max(pb, 0.0))
            dq = (pa - pb) / inertance
            dpb = (q - q_load) / end_c(pb)
        else:
            q_load = q
            dq = (pa - q * abs(q) / kn**2) / inertance
            dpb = 0.0
        return [dp, dpa, dq, v, accel(x, v), q_load, qc, qv, p, pa, dpb]

    def check(t, y, open_, t_cycle):
        return y[0] - y[1]

    def kink_near(t, y, open_, t_cycle):
        return (t - t_cycle) * v_travel - (2 * y[3] - d)

    def kink_far(t, y, open_, t_cycle):
        return (t - t_cycle) * v_travel - 2 * y[3]

    for ev in (check, kink_near, kink_far):
        ev.terminal = True
    st = initial_state(params)
    pa0 = params.operating.load_pressure
    y = np.array([st[kernel.S_P], pa0, st[kernel.S_Q], st[kernel.S_X], 0.0, 0, 0, 0, 0, 0, pa0], dtype=float)
    open_ = 1.0 if y[0] > y[1] else 0.0
    atol = np.array([1e-3, 1e-3, 1e-14, 1e-12, 1e-12, 1e-16, 1e-16, 1e-16, 1e-9, 1e-9, 1e-3])
    t = 0.0
    n_cycles = math.ceil(duration / period - 1e-9)
    for cyc in range(n_cycles):
        t_cycle = cyc * period
        for ta, tb in ((t_cycle, t_cycle + d / v_travel), (t_cycle + d / v_travel, t_cycle + period)):
            tb = min(tb, duration)
            t = max(t, ta)
            while t < tb * (1 - 1e-15):
                check.direction = -1.0 if open_ else 1.0
                sol = solve_ivp(rhs, (t, tb), y, method="Radau", rtol=rtol, atol=atol, args=(open_, t_cycle),
                                events=(check, kink_near, kink_far))
                if not sol.success:
                    raise RuntimeError(f"reference integration failed: {sol.message}")
                hit = [(te[0], i) for i, te in enumerate(sol.t_events) if te.size]
                if sol.status == 1 and hit:
                    t_ev, which = min(hit)
                    y = sol.y_events[which][0].copy()
                    t = float(t_ev)
                    if which == 0:
                        open_ = 1.0 - open_
                    # A kink only restarts the integration, so the step does not straddle it.
                    # Nudge past the event so that it is not found again at the restart.
                    if t >= tb:
                        break
                    nudged = solve_ivp(rhs, (t, min(t + 1e-12 * period, tb)), y, method="Radau", rtol=rtol,
                                       atol=atol, args=(open_, t_cycle))
                    y = nudged.y[:, -1].copy()
                    t = float(nudged.t[-1])
                else:
                    y = sol.y[:, -1].copy()
                    t = tb
        if t >= duration * (1 - 1e-15):
            break
    return ReferenceRun(duration=duration, load_volume=y[5], check_volume=y[6], valve_volume=y[7],
                        pressure_integral=y[8], load_pressure_integral=y[9], final_state=y[:5].copy())
