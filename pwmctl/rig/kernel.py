"""The full plant: Eq. 3.22 with sleeve dynamics, an accumulator-smoothed needle-valve load and a pump drive.

State: pump pressure P; stored oil volume V_A of the load node (accumulator + line compliance), from which the
load pressure P_A follows; line flow Q through the line's inertance and the needle valve (the load flow);
sleeve position x and velocity v; valve shaft angle. The check valve is a mode, as in the thesis model.

Method. The same two-stage L-stable SDIRK as :mod:`pwmctl.valve.integrator`, partitioned by structure:

- the sleeve does not depend on the hydraulics, so each stage solves the sleeve first (one scalar Newton on
  the stage velocity: the sleeve equations are piecewise linear);
- the pump pressure stage is the closed-form quadratic of :func:`pwmctl.valve.integrator.pump_stage`, given the
  load-node pressure; with a constant load pressure (the thesis) nothing else is solved;
- with the load line, a 2x2 Newton solves the stage for (P_A, Q) with P eliminated through the quadratic.

Volumes are states or integrals formed with the stage weights, so
int Qpump dt = int Qleak dt + int Qvalve dt + C*dP + dV_A + int Q dt holds to round-off, the accumulator included.
The porting breakpoints s = 0, d and S are fixed in shaft angle; s = 2x - d and s = 2x move with the sleeve
and are located as events (with an ideal sleeve they are fixed, and the run reduces to the thesis integrator).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pwmctl.rig.load_losses import (  # noqa: F401 - re-exported
    BLASIUS_OVER_LAMINAR,
    RE_LAMINAR,
    RE_TURBULENT,
    chain_layout,
    chain_node,
    chain_rates,
    chain_stage,
    chain_start,
    friction_error,
    friction_states,
    line_drop,
    lossy_load_step,
    unsteady_drop,
)
from pwmctl.rig.nodes import (  # noqa: F401 - re-exported: kernel.S_VA and the rest are the plant's index API
    ACC_N,
    ACC_P0,
    ACC_V0,
    C_END,
    C_LINE,
    C_NODE_A,
    C_PORT_A,
    C_PORT_B,
    C_STOP,
    CHAIN,
    CHECK_G,
    CYCLES_PER_REV,
    DAMPING,
    DIAMOND,
    END_P0,
    END_V0,
    F_CHECK_ENERGY,
    F_CHECK_VOLUME,
    F_CYCLE,
    F_DURATION,
    F_EVENTS,
    F_INT_P,
    F_INT_PA,
    F_INT_PLOAD,
    F_INT_X,
    F_LEAK_VOLUME,
    F_LOAD_ENERGY,
    F_LOAD_VOLUME,
    F_P_END,
    F_P_MAX,
    F_P_MIN,
    F_P_START,
    F_PA_MAX,
    F_PA_MIN,
    F_PUMP_ENERGY,
    F_PUMP_VOLUME,
    F_Q_MAX,
    F_Q_MIN,
    F_REJECTED,
    F_STEPS,
    F_VA_END,
    F_VA_START,
    F_VALVE_ENERGY,
    F_VALVE_VOLUME,
    F_VB_END,
    F_VB_START,
    FORCE_MAX,
    HAS_END,
    HAS_LOAD,
    HAS_LOSSES,
    HAS_PORTS,
    HAS_SLEEVE,
    INERTANCE,
    INV_C,
    K_STOP,
    KD,
    KP,
    LEAK,
    LINE_R,
    LINE_RE_PER_FLOW,
    LOAD_P,
    MASS,
    MAX_SEGMENTS,
    N_AUX,
    N_C_CONST,
    N_C_STATE,
    N_CHAIN,
    N_CONST,
    N_FULL_STATS,
    N_LOSS_STATES,
    N_LOSSLESS_CONST,
    N_LOSSLESS_STATE,
    N_REC,
    N_SEGMENTS,
    N_STATE,
    NEEDLE_GAIN,
    ORIFICE_GAIN,
    PORT_I_A,
    PORT_I_B,
    PORT_KT_A,
    PORT_KT_B,
    PORT_R_A,
    PORT_R_B,
    PUMP_FLOW,
    R_AREA,
    R_P,
    R_PA,
    R_PLOAD,
    R_Q,
    R_QC,
    R_QV,
    R_T,
    R_X,
    S_ANGLE,
    S_MODE,
    S_P,
    S_PA,
    S_PB,
    S_PGA,
    S_PGB,
    S_Q,
    S_QPA,
    S_QPB,
    S_QSEG,
    S_V,
    S_VA,
    S_VB,
    S_VGA,
    S_VGB,
    S_VSEG,
    S_X,
    S_Y1,
    S_Y2,
    S_Y3,
    S_YSEG,
    TRAVEL,
    UNSTEADY,
    VALVE_SPEED,
    X_MAX,
    Y_A1,
    Y_A2,
    Y_A3,
    Y_M1,
    Y_M2,
    Y_M3,
    end_volume_compliance,
    gas_node,
    gas_node_pressure,
    node_compliance,
    node_pressure,
    node_volume,
    node_volume_compliance,
)
from pwmctl.valve.integrator import (
    GAMMA,
    OK,
    RECORD_FULL,
    STEP_TOO_SMALL,
    TOO_MANY_STEPS,
    pump_stage,
    sort_small,
    step_factor,
)
from pwmctl.valve.porting import SQRT2, porting_area_scalar


@njit(cache=True, inline="always")
def sleeve_accel(x, v, xc, k):  # pragma: no cover - compiled
    """Sleeve acceleration and its derivatives in x and v."""
    force = k[KP] * (xc - x) - k[KD] * v
    dfx = -k[KP]
    dfv = -k[KD]
    if force > k[FORCE_MAX]:
        force = k[FORCE_MAX]
        dfx = 0.0
        dfv = 0.0
    elif force < -k[FORCE_MAX]:
        force = -k[FORCE_MAX]
        dfx = 0.0
        dfv = 0.0
    force -= k[DAMPING] * v
    dfv -= k[DAMPING]
    if x < 0.0:
        force += -k[K_STOP] * x - k[C_STOP] * v
        dfx -= k[K_STOP]
        dfv -= k[C_STOP]
    elif x > k[X_MAX]:
        force += -k[K_STOP] * (x - k[X_MAX]) - k[C_STOP] * v
        dfx -= k[K_STOP]
        dfv -= k[C_STOP]
    m = k[MASS]
    return force / m, dfx / m, dfv / m


@njit(cache=True)
def sleeve_stage(xb, vb, hg, xc, k):  # pragma: no cover - compiled
    """Solve X = xb + hg*V, V = vb + hg*a(X, V) (a scalar Newton in V: the equations are piecewise linear)."""
    v = vb
    for _ in range(60):
        x = xb + hg * v
        acc, dax, dav = sleeve_accel(x, v, xc, k)
        g = v - vb - hg * acc
        dg = 1.0 - hg * (dax * hg + dav)
        v_new = v - g / dg
        if abs(v_new - v) <= 1e-13 * (abs(v_new) + 1e-6):
            v = v_new
            break
        v = v_new
    x = xb + hg * v
    acc, _, _ = sleeve_accel(x, v, xc, k)
    return x, v, acc


@njit(cache=True)
def sleeve_step(x0, v0, h, xc, k):  # pragma: no cover - compiled
    """One SDIRK step of the sleeve alone; returns stage positions, the new state and the error estimate."""
    gh = GAMMA * h
    if k[HAS_SLEEVE] == 0.0:
        return x0, x0, x0, 0.0, 0.0, 0.0, 0.0
    x1, v1, a1 = sleeve_stage(x0, v0, gh, xc, k)
    xb2 = x0 + (1.0 - GAMMA) * h * v1
    vb2 = v0 + (1.0 - GAMMA) * h * a1
    x2, v2, a2 = sleeve_stage(xb2, vb2, gh, xc, k)
    x_new = x0 + h * ((1.0 - GAMMA) * v1 + GAMMA * v2)
    v_new = v0 + h * ((1.0 - GAMMA) * a1 + GAMMA * a2)
    ex = h * (1.0 - GAMMA) * (v1 - v2)
    ev = h * (1.0 - GAMMA) * (a1 - a2)
    return x1, x2, x_new, v_new, ex, ev, v2


@njit(cache=True, inline="always")
def load_stage(pb, vab, qb, vbb, hg, area, mode, pa_guess, q_guess, pe_guess, k, ptol, qtol, fy0, fsy
               ):  # pragma: no cover - compiled
    """Stage of the pump and the load line: Newton on the load-side unknowns, P from the closed-form pump stage.

    Unknowns: the check valve's node pressure P_A and the line flow Q, and with an end node its pressure P_B.
    The residuals are the stage equations of the node volumes and of the line's momentum
    I dQ/dt = P_A - (P_B, or the needle's drop Q|Q|/kn^2 without an end node); their Jacobian is tridiagonal.
    With line friction (and no accumulator port) the momentum also loses the steady drop
    (:func:`pwmctl.rig.load_losses.line_drop`) and the frequency-dependent one, fy0 + fsy (Q - qb) with the
    friction states eliminated; without friction those terms are not formed, so the lossless line's arithmetic
    is the one it always was.
    Converged to |dP| <= ptol and |dQ| <= qtol; the new state is formed from the stage rates, so this only sets
    how close the stage is to the method's exact stage, not the volume balance.

    Returns (ok, y, f, df, qv, qc, pa, dV_A/dt, q, dQ/dt, p_end, dV_B/dt, load flow).
    """
    qp, leak, kv, gc, inv_c = k[PUMP_FLOW], k[LEAK], k[ORIFICE_GAIN], k[CHECK_G], k[INV_C]
    inv_i = 1.0 / k[INERTANCE]
    kn = k[NEEDLE_GAIN]
    kn2 = kn * kn
    end = k[HAS_END] != 0.0
    friction = k[LINE_R] != 0.0
    pa = max(pa_guess, 1.0)
    q = q_guess
    pe = max(pe_guess, 1.0)
    ok = True
    converged = False
    closed = mode == 0.0
    if closed:  # with the check valve closed the pump stage does not depend on the load side: solve it once
        y, f, df, qv, qc, dydc = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, pa, inv_c)
        if y < 0.0:
            ok = False
    for _ in range(60):
        if not ok:
            break
        if not closed:
            y, f, df, qv, qc, dydc = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, pa, inv_c)
            if y < 0.0:
                ok = False
                break
        dqc_dpa = mode * gc * (dydc * hg * mode * gc * inv_c - 1.0)
        vol, comp = node_volume_compliance(pa, k)
        r1 = vol - vab - hg * (qc - q)
        a1 = comp - hg * dqc_dpa
        b1 = hg
        if end:
            root = math.sqrt(max(pe, 0.0))
            vol_e, comp_e = end_volume_compliance(pe, k)
            if friction:
                drop, ddrop = line_drop(q, k)
                r2 = q - qb - hg * (pa - pe - drop - (fy0 + fsy * (q - qb))) * inv_i
                a2 = 1.0 + hg * (ddrop + fsy) * inv_i
            else:
                r2 = q - qb - hg * (pa - pe) * inv_i
                a2 = 1.0
            c2 = -hg * inv_i
            b2 = hg * inv_i
            r3 = vol_e - vbb - hg * (q - kn * root)
            c3 = -hg
            a3 = comp_e + hg * 0.5 * kn / max(root, 1e-3)
            # Thomas elimination of J*delta = -r.
            w = c2 / a1
            a2p = a2 - w * b1
            r2p = -r2 + w * r1
            w3 = c3 / a2p
            a3p = a3 - w3 * b2
            r3p = -r3 - w3 * r2p
            d_pe = r3p / a3p
            d_q = (r2p - b2 * d_pe) / a2p
            d_pa = (-r1 - b1 * d_q) / a1
        else:
            if friction:
                drop, ddrop = line_drop(q, k)
                r2 = q - qb - hg * (pa - q * abs(q) / kn2 - drop - (fy0 + fsy * (q - qb))) * inv_i
                j22 = 1.0 + hg * (2.0 * abs(q) / kn2 + ddrop + fsy) * inv_i
            else:
                r2 = q - qb - hg * (pa - q * abs(q) / kn2) * inv_i
                j22 = 1.0 + hg * 2.0 * abs(q) / kn2 * inv_i
            j21 = -hg * inv_i
            det = a1 * j22 - b1 * j21
            d_pa = -(r1 * j22 - b1 * r2) / det
            d_q = -(a1 * r2 - j21 * r1) / det
            d_pe = 0.0
        pa_new = pa + d_pa
        if pa_new <= 0.0:
            pa_new = 0.5 * pa
        pe_new = pe + d_pe
        if pe_new <= 0.0:
            pe_new = 0.5 * pe
        q += d_q
        done = abs(pa_new - pa) <= ptol and abs(d_q) <= qtol and abs(pe_new - pe) <= ptol
        pa = pa_new
        pe = pe_new
        if done:
            converged = True
            break
    if not converged:
        ok = False  # the stage was not solved: the caller rejects the step and shortens it
    if not closed:
        y, f, df, qv, qc, _ = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, pa, inv_c)
        if y < 0.0:
            ok = False
    dva = qc - q
    if end:
        load_flow = kn * math.sqrt(max(pe, 0.0))
        dq_dt = (pa - pe) * inv_i
        dvb = q - load_flow
    else:
        load_flow = q
        pe = q * abs(q) / kn2  # the needle valve's inlet pressure: its drop to tank
        dq_dt = (pa - q * abs(q) / kn2) * inv_i
        dvb = 0.0
    if friction:
        dq_dt -= (line_drop(q, k)[0] + fy0 + fsy * (q - qb)) * inv_i
    return ok, y, f, df, qv, qc, pa, dva, q, dq_dt, pe, dvb, load_flow


@njit(cache=True)
def full_step(t, st, h, s_origin, t_origin, v_shaft, xc, k, rtol, atol, aux):  # pragma: no cover - compiled
    """One step of the full plant from state ``st`` at time t (with losses, the new loss states go to ``aux``).

    Returns (P, V_A, Q, V_B, x, v, error ratio, stage values (y1, y2, qv1, qv2, qc1, qc2, ql1, ql2, pa1, pa2,
    area at the end, pl1, pl2)), where ql is the load flow and pl the load pressure.
    """
    gh = GAMMA * h
    b1 = 1.0 - GAMMA
    p, va, q, vb, x, v, mode = st[S_P], st[S_VA], st[S_Q], st[S_VB], st[S_X], st[S_V], st[S_MODE]
    x1, x2, x_new, v_new, ex, ev, _ = sleeve_step(x, v, h, xc, k)
    if k[HAS_SLEEVE] == 0.0:
        x_new = x
        v_new = 0.0
    xcap = 0.5 * k[TRAVEL]
    a1 = porting_area_scalar(s_origin + (t + gh - t_origin) * v_shaft, min(max(x1, 0.0), xcap), k[DIAMOND])
    a2 = porting_area_scalar(s_origin + (t + h - t_origin) * v_shaft, min(max(x2, 0.0), xcap), k[DIAMOND])
    bad = (p, va, q, vb, x, v, math.inf, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    vb_new = vb
    if k[HAS_LOAD] == 0.0:
        pl = k[LOAD_P]
        y1, f1, _, qv1, qc1, _ = pump_stage(p, gh, a1, mode, k[PUMP_FLOW], k[LEAK], k[ORIFICE_GAIN], k[CHECK_G],
                                            pl, k[INV_C])
        if y1 < 0.0:
            return bad
        y2, f2, df2, qv2, qc2, _ = pump_stage(p + b1 * h * f1, gh, a2, mode, k[PUMP_FLOW], k[LEAK],
                                              k[ORIFICE_GAIN], k[CHECK_G], pl, k[INV_C])
        if y2 < 0.0:
            return bad
        pa1 = pl
        pa2 = pl
        pl1 = pl
        pl2 = pl
        ql1 = qc1
        ql2 = qc2
        va_new = va
        q_new = qc2
        ratio_load = 0.0
    elif k[CHAIN] != 0.0:
        (ok, y1, f1, y2, f2, df2, qv1, qv2, qc1, qc2, pa1, pa2, ql1, ql2, pl1, pl2, va_new, q_new, vb_new,
         ratio_load) = lossy_load_step(p, st, h, a1, a2, mode, k, rtol, atol, aux)
        if not ok:
            return bad
    else:
        pa0 = st[S_PA]
        ptol = 1e-3 * (atol + rtol * pa0)
        qtol = 1e-3 * rtol * (abs(q) + k[PUMP_FLOW])
        unsteady = k[UNSTEADY] != 0.0
        fy0, fsy = unsteady_drop(st[S_Y1], st[S_Y2], st[S_Y3], gh, k) if unsteady else (0.0, 0.0)
        r_y = (0.0, 0.0, 0.0)
        ok, y1, f1, _, qv1, qc1, pa1, dva1, q1, dq1, pl1, dvb1, ql1 = load_stage(
            p, va, q, vb, gh, a1, mode, pa0, q, st[S_PB], k, ptol, qtol, fy0, fsy)
        if not ok:
            return bad
        if unsteady:  # stage 1's friction states, and stage 2's bases
            r_y = friction_states(aux, st[S_Y1], st[S_Y2], st[S_Y3], q1 - q, gh, b1 * h, k)
            fy0, fsy = unsteady_drop(aux[9], aux[10], aux[11], gh, k)
        ok, y2, f2, df2, qv2, qc2, pa2, dva2, q2, dq2, pl2, dvb2, ql2 = load_stage(
            p + b1 * h * f1, va + b1 * h * dva1, q + b1 * h * dq1, vb + b1 * h * dvb1, gh, a2, mode, pa1, q1, pl1,
            k, ptol, qtol, fy0, fsy)
        if not ok:
            return bad
        va_new = va + h * (b1 * dva1 + GAMMA * dva2)
        q_new = q + h * (b1 * dq1 + GAMMA * dq2)
        e_va = h * b1 * (dva1 - dva2)
        e_q = h * b1 * (dq1 - dq2)
        ratio_load = max(abs(e_va) / (node_compliance(pa2, k) * (atol + rtol * pa2)),
                         abs(e_q) / (rtol * (abs(q_new) + k[PUMP_FLOW])))
        if unsteady:  # stage 2's friction states are the new ones (aux[:3]); their error against stage 1's rates
            ratio_load = max(ratio_load, friction_error(aux, r_y, q2 - (q + b1 * h * dq1), gh, b1 * h, rtol, k))
        if k[HAS_END] != 0.0:
            vb_new = vb + h * (b1 * dvb1 + GAMMA * dvb2)
            e_vb = h * b1 * (dvb1 - dvb2)
            ratio_load = max(ratio_load, abs(e_vb) / (end_volume_compliance(pl2, k)[1] * (atol + rtol * pl2)))
    p_new = p + h * (b1 * f1 + GAMMA * f2)
    err = h * b1 * (f1 - f2)
    flow_scale = rtol * k[PUMP_FLOW] * k[INV_C] / max(-df2, 1.0e-300)
    ratio = abs(err) / min(atol + rtol * max(abs(p), abs(p_new)), flow_scale)
    if ratio_load > ratio:
        ratio = ratio_load
    if k[HAS_SLEEVE] != 0.0:
        xs = rtol * k[X_MAX]
        r_sleeve = max(abs(ex) / xs, abs(ev) / (xs * math.sqrt(k[KP] / k[MASS]) + 1e-300))
        if r_sleeve > ratio:
            ratio = r_sleeve
    stage = (y1, y2, qv1, qv2, qc1, qc2, ql1, ql2, pa1, pa2, a2, pl1, pl2)
    return p_new, va_new, q_new, vb_new, x_new, v_new, ratio, stage


@njit(cache=True, inline="always")
def _kink(s, x, d):  # pragma: no cover - compiled
    """Return the two porting kinks that move with the sleeve: s - (2x - d) and s - 2x."""
    return s - (2.0 * x - d), s - 2.0 * x


@njit(cache=True)
def integrate_full(state0, t0, t_end, xc, k, rtol, atol, capacity, max_steps):  # pragma: no cover - compiled
    """Integrate the full plant from ``state0`` at t0 to t_end with the sleeve command xc held.

    Returns
    -------
    tuple
        (status, state at the end, stats[n_rows, N_FULL_STATS], records[n, N_REC], n_records).
        Stats rows are cycle fragments; column F_CYCLE holds the cycle index (shaft angle / cycle angle).

    """
    st = state0.copy()
    v_shaft = k[TRAVEL] * k[VALVE_SPEED] * k[CYCLES_PER_REV] / (2.0 * math.pi)  # porting travel speed [m/s]
    cycle_angle = 2.0 * math.pi / k[CYCLES_PER_REV]
    d = k[DIAMOND] * SQRT2
    period = cycle_angle / k[VALVE_SPEED]
    phase0 = st[S_ANGLE] / cycle_angle
    c0 = int(math.floor(phase0 * (1.0 + 1e-15)))
    t_cycle0 = t0 - (phase0 - c0) * period  # time at which cycle c0 began
    n_rows = int(math.ceil((t_end - t_cycle0) / period * (1.0 - 1e-14))) + 1
    stats = np.zeros((n_rows, N_FULL_STATS))
    record = capacity > 0
    rec = np.empty((capacity if record else 1, N_REC))
    n_rec = 0
    h_prop = 1.0e-4 * period
    h_min = 1.0e-15 * period
    b1 = 1.0 - GAMMA
    b2 = GAMMA
    total = 0
    ideal_sleeve = k[HAS_SLEEVE] == 0.0
    lossy = k[HAS_LOAD] != 0.0 and k[CHAIN] != 0.0  # ports or segments: the load side is a chain
    unsteady = k[HAS_LOAD] != 0.0 and k[UNSTEADY] != 0.0
    aux = np.zeros(N_AUX)
    if lossy:  # the chain's pressures from its oil
        chain_start(st, k)
    else:
        st[S_PA] = k[LOAD_P] if k[HAS_LOAD] == 0.0 else node_pressure(st[S_VA], k, max(st[S_PA], k[ACC_P0]))
        if k[HAS_END] != 0.0:
            st[S_PB] = gas_node_pressure(st[S_VB], k[END_V0], k[END_P0], k[ACC_N], k[C_END],
                                         max(st[S_PB], k[END_P0]))
    if st[S_MODE] < 0.0:  # choose the check valve's mode from the pressures
        pa = st[S_PA]
        st[S_MODE] = 1.0 if st[S_P] > pa else 0.0
    if record:
        pa = st[S_PA]
        rec[0, R_T] = t0
        rec[0, R_P] = st[S_P]
        rec[0, R_AREA] = porting_area_scalar((phase0 - c0) * k[TRAVEL], st[S_X], k[DIAMOND])
        rec[0, R_QV] = k[ORIFICE_GAIN] * rec[0, R_AREA] * math.sqrt(max(st[S_P], 0.0))
        rec[0, R_QC] = st[S_MODE] * k[CHECK_G] * (st[S_P] - pa)
        if k[HAS_LOAD] == 0.0:
            rec[0, R_Q] = rec[0, R_QC]
            rec[0, R_PLOAD] = pa
        elif k[HAS_END] != 0.0:
            rec[0, R_Q] = k[NEEDLE_GAIN] * math.sqrt(max(st[S_PB], 0.0))
            rec[0, R_PLOAD] = st[S_PB]
        else:
            rec[0, R_Q] = st[S_Q]
            rec[0, R_PLOAD] = st[S_Q] * abs(st[S_Q]) / (k[NEEDLE_GAIN] * k[NEEDLE_GAIN])
        rec[0, R_PA] = pa
        rec[0, R_X] = st[S_X]
        n_rec = 1
    row = 0
    bps = np.empty(6)
    first_step = np.zeros(6)  # per segment: the first step accepted there a cycle earlier
    for cyc in range(c0, c0 + n_rows):
        t_cyc = t_cycle0 + (cyc - c0) * period
        if t_cyc >= t_end:
            break
        fs = stats[row]
        fs[F_CYCLE] = cyc
        fs[F_P_START] = st[S_P]
        fs[F_VA_START] = st[S_VA]
        fs[F_VB_START] = st[S_VB]
        fs[F_P_MAX] = -1e300
        fs[F_P_MIN] = 1e300
        fs[F_PA_MAX] = -1e300
        fs[F_PA_MIN] = 1e300
        fs[F_Q_MAX] = -1e300
        fs[F_Q_MIN] = 1e300
        # Breakpoints in porting travel: fixed ones, and with an ideal sleeve the two that move with x.
        nb = 0
        cand = np.array([0.0, d, 2.0 * st[S_X] - d, 2.0 * st[S_X], k[TRAVEL]]) if ideal_sleeve else np.array(
            [0.0, d, k[TRAVEL]])
        sort_small(cand)
        for cval in cand:
            if 0.0 <= cval <= k[TRAVEL] and (nb == 0 or cval > bps[nb - 1]):
                bps[nb] = cval
                nb += 1
        for j in range(nb - 1):
            ta = max(t_cyc + bps[j] / v_shaft, t0)
            tb = min(t_cyc + bps[j + 1] / v_shaft, t_end)
            if tb <= ta:
                continue
            s_a = (ta - t_cyc) * v_shaft
            t = ta
            if first_step[j] > 0.0:
                h_prop = first_step[j]
            first_in_segment = True
            while t < tb:
                remaining = tb - t
                clipped = h_prop >= remaining
                h = remaining if clipped else h_prop
                n_p, n_va, n_q, n_vb, n_x, n_v, ratio, stage = full_step(t, st, h, s_a, ta, v_shaft, xc, k, rtol, atol,
                                                                         aux)
                if not (ratio <= 1.0):
                    fac = step_factor(ratio)
                    h_prop = h * fac
                    fs[F_REJECTED] += 1
                    if h_prop < h_min:
                        return STEP_TOO_SMALL, st, stats[: row + 1], rec, n_rec
                    continue
                fac = step_factor(ratio)
                h_next = h * fac
                if clipped and h_next < h_prop:
                    h_next = h_prop
                event = False
                if not ideal_sleeve:
                    # A porting kink that moves with the sleeve inside this step: end the step on it.
                    g0a, g0b = _kink(s_a + (t - ta) * v_shaft, st[S_X], d)
                    g1a, g1b = _kink(s_a + (t + h - ta) * v_shaft, n_x, d)
                    which = 0 if g0a * g1a < 0.0 else (1 if g0b * g1b < 0.0 else -1)
                    if which >= 0:
                        lo, hi = 0.0, h
                        glo = g0a if which == 0 else g0b
                        ghi = g1a if which == 0 else g1b
                        for _ in range(100):
                            hm = 0.5 * (lo + hi) if ghi == glo else hi - ghi * (hi - lo) / (ghi - glo)
                            if not (lo < hm < hi):
                                hm = 0.5 * (lo + hi)
                            xm = sleeve_step(st[S_X], st[S_V], hm, xc, k)[2]
                            ga, gb = _kink(s_a + (t + hm - ta) * v_shaft, xm, d)
                            gm = ga if which == 0 else gb
                            if (gm > 0.0) == (ghi > 0.0) and gm != 0.0:
                                hi, ghi = hm, gm
                            else:
                                lo, glo = hm, gm
                            if hi - lo <= 1e-13 * period:
                                break
                        h = hi
                        clipped = False
                        n_p, n_va, n_q, n_vb, n_x, n_v, ratio, stage = full_step(
                            t, st, h, s_a, ta, v_shaft, xc, k, rtol, atol, aux)
                        if not math.isfinite(ratio):
                            h_prop = 0.5 * h
                            continue
                        event = True
                pa_end = stage[9]
                mode = st[S_MODE]
                crossed = (mode == 0.0 and n_p > pa_end) or (mode == 1.0 and n_p < pa_end)
                if not crossed and ((mode == 0.0 and stage[0] > stage[8]) or (mode == 1.0 and stage[0] < stage[8])):
                    h_prop = 0.5 * h  # a check-valve excursion inside the step: shorten it
                    fs[F_REJECTED] += 1
                    if h_prop < h_min:
                        return STEP_TOO_SMALL, st, stats[: row + 1], rec, n_rec
                    continue
                if crossed:
                    lo, hi = 0.0, h
                    glo = st[S_P] - (k[LOAD_P] if k[HAS_LOAD] == 0.0 else st[S_PA])
                    ghi = n_p - pa_end
                    side = 0
                    tol = 1.0e-3 * (atol + rtol * max(pa_end, 1e5))
                    for _ in range(100):
                        hm = 0.5 * (lo + hi) if ghi == glo else hi - ghi * (hi - lo) / (ghi - glo)
                        if not (lo < hm < hi):
                            hm = 0.5 * (lo + hi)
                        m_p, _, _, _, _, _, r_m, stage_m = full_step(t, st, hm, s_a, ta, v_shaft, xc, k, rtol,
                                                                     atol, aux)
                        gm = m_p - stage_m[9] if math.isfinite(r_m) else glo
                        if (gm > 0.0) == (ghi > 0.0) and gm != 0.0:
                            hi, ghi = hm, gm
                            if side == 1:
                                glo *= 0.5
                            side = 1
                        else:
                            lo, glo = hm, gm
                            if side == -1:
                                ghi *= 0.5
                            side = -1
                        if abs(ghi) <= tol or hi - lo <= 1e-15 * period:
                            break
                    h = hi
                    clipped = False
                    n_p, n_va, n_q, n_vb, n_x, n_v, ratio, stage = full_step(
                        t, st, h, s_a, ta, v_shaft, xc, k, rtol, atol, aux)
                    event = True
                # Accept.
                if first_in_segment:
                    first_step[j] = h
                    first_in_segment = False
                y1, y2, qv1, qv2, qc1, qc2, q1, q2, pa1, pa2, _, pl1, pl2 = stage
                fs[F_DURATION] += h
                fs[F_VALVE_VOLUME] += h * (b1 * qv1 + b2 * qv2)
                fs[F_CHECK_VOLUME] += h * (b1 * qc1 + b2 * qc2)
                fs[F_LOAD_VOLUME] += h * (b1 * q1 + b2 * q2)
                fs[F_LEAK_VOLUME] += h * k[LEAK] * (b1 * y1 + b2 * y2)
                fs[F_PUMP_VOLUME] += h * k[PUMP_FLOW]
                fs[F_INT_P] += h * (b1 * y1 + b2 * y2)
                fs[F_VALVE_ENERGY] += h * (b1 * y1 * qv1 + b2 * y2 * qv2)
                fs[F_CHECK_ENERGY] += h * (b1 * (y1 - pa1) * qc1 + b2 * (y2 - pa2) * qc2)
                fs[F_LOAD_ENERGY] += h * (b1 * pl1 * q1 + b2 * pl2 * q2)  # the power taken by the load
                fs[F_INT_PLOAD] += h * (b1 * pl1 + b2 * pl2)
                fs[F_PUMP_ENERGY] += h * k[PUMP_FLOW] * (b1 * y1 + b2 * y2)
                fs[F_INT_PA] += h * (b1 * pa1 + b2 * pa2)
                fs[F_INT_X] += h * 0.5 * (st[S_X] + n_x)
                for yv in (y1, y2, n_p):
                    fs[F_P_MAX] = max(fs[F_P_MAX], yv)
                    fs[F_P_MIN] = min(fs[F_P_MIN], yv)
                for pv in (pa1, pa2):
                    fs[F_PA_MAX] = max(fs[F_PA_MAX], pv)
                    fs[F_PA_MIN] = min(fs[F_PA_MIN], pv)
                for qv in (q1, q2):
                    fs[F_Q_MAX] = max(fs[F_Q_MAX], qv)
                    fs[F_Q_MIN] = min(fs[F_Q_MIN], qv)
                fs[F_STEPS] += 1
                if event:
                    fs[F_EVENTS] += 1
                t = tb if clipped else t + h
                st[S_P] = n_p
                st[S_VA] = n_va
                st[S_Q] = n_q
                st[S_VB] = n_vb
                st[S_X] = n_x
                st[S_V] = n_v
                if k[HAS_LOAD] != 0.0:
                    # The method is stiffly accurate: stage 2 solved V_A(pa2) = n_va to the Newton tolerance,
                    # so pa2 is the load pressure of the new state (no inversion needed).
                    st[S_PA] = pa2
                    if k[HAS_END] != 0.0:
                        st[S_PB] = pl2
                    if lossy:
                        st[S_Y1:S_Y1 + N_LOSS_STATES] = aux[:N_LOSS_STATES]
                    elif unsteady:
                        st[S_Y1:S_Y1 + 3] = aux[:3]
                if crossed:
                    st[S_MODE] = 1.0 - st[S_MODE]
                h_prop = h_next
                if record:
                    if n_rec == rec.shape[0]:
                        return RECORD_FULL, st, stats[: row + 1], rec, n_rec
                    rec[n_rec, R_T] = t
                    rec[n_rec, R_P] = st[S_P]
                    rec[n_rec, R_AREA] = stage[10]
                    rec[n_rec, R_QV] = qv2
                    rec[n_rec, R_QC] = st[S_MODE] * k[CHECK_G] * (st[S_P] - pa2) + 0.0
                    rec[n_rec, R_Q] = q2
                    rec[n_rec, R_PA] = pa2
                    rec[n_rec, R_X] = st[S_X]
                    rec[n_rec, R_PLOAD] = pl2
                    n_rec += 1
                total += 1
                if total > max_steps:
                    return TOO_MANY_STEPS, st, stats[: row + 1], rec, n_rec
        fs[F_P_END] = st[S_P]
        fs[F_VA_END] = st[S_VA]
        fs[F_VB_END] = st[S_VB]
        row += 1
    st[S_ANGLE] = st[S_ANGLE] + k[VALVE_SPEED] * (t_end - t0)
    return OK, st, stats[:row], rec, n_rec


@njit(cache=True)
def run_cycles(state0, commands, k, rtol, atol, max_steps):  # pragma: no cover - compiled
    """Hold ``commands[i]`` (a sleeve position command [m]) over PWM cycle i, and return per-cycle means.

    The state must sit at the start of a cycle (its shaft angle a multiple of the cycle angle). The means are
    cycle-synchronous averages, so the switching ripple drops out of them exactly.

    Returns
    -------
    tuple
        (status, state at the end, means[n, 4]): mean load flow, mean load pressure, mean pump pressure and
        mean sleeve position over each cycle.

    """
    period = 2.0 * math.pi / (k[CYCLES_PER_REV] * k[VALVE_SPEED])
    st = state0.copy()
    n = commands.shape[0]
    means = np.zeros((n, 4))
    for i in range(n):
        status, st, stats, _, _ = integrate_full(st, i * period, (i + 1) * period, commands[i], k, rtol, atol, 0,
                                                 max_steps)
        if status != OK:
            return status, st, means[:i]
        duration = stats[:, F_DURATION].sum()
        means[i, 0] = stats[:, F_LOAD_VOLUME].sum() / duration
        means[i, 1] = stats[:, F_INT_PLOAD].sum() / duration
        means[i, 2] = stats[:, F_INT_P].sum() / duration
        means[i, 3] = stats[:, F_INT_X].sum() / duration
    return OK, st, means


def kernels_compiled(full_plant: bool = True) -> bool:
    """Whether the compiled kernels a run needs are in numba's cache (False: the next call compiles them).

    Numba compiles on first use and keeps the machine code in its cache; a fresh install has none, and compiling
    the valve's and the rig's integrators takes about half a minute once (the valve's alone, about a third of
    that). This only reads the cache's index.
    """
    from pwmctl.valve import integrator

    try:
        kernels = (integrator.periodic_cycle, integrator.integrate) + ((integrate_full,) if full_plant else ())
        return all(len(f._cache._cache_file._load_index()) > 0 for f in kernels)
    except Exception:  # numba's cache layout is not a public interface: when in doubt, say nothing
        return True
