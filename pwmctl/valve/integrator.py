"""Compiled integrator for the switched model (Eq. 3.22): breakpoint- and event-aware, L-stable, conservative.

Method. Alexander's two-stage, second-order, L-stable and stiffly accurate SDIRK (gamma = 1 - 1/sqrt(2)), with
an embedded first-order estimate h*(1-gamma)*(f1 - f2) for step-size control. Each implicit stage of Eq. 3.22
is a quadratic in sqrt(Pp) and is solved in closed form (see :func:`pump_stage`). The model is stiff (the
pump-volume time constant is about a microsecond with the bleed port open, in a 16.7 ms cycle) and
one-dimensional, so an implicit stage is cheap and an L-stable method may take long steps wherever the
pressure is in quasi-equilibrium.

Non-smooth points. The porting area is a polynomial in time between breakpoints known in closed form
(:func:`pwmctl.valve.porting.porting_breakpoints`); the integrator never steps across one. The check valve is a mode;
where a step's end crosses PL, the crossing time is found by Illinois regula falsi on the step map itself, so
the step that ends on the event is an ordinary step of the method.

Conservation. The new pressure is formed as P + h*sum(b_i f_i) from the stage rates, and the flow integrals are
accumulated with the same weights, so C*dP = Qp*dt - int Qvalve dt - int QL dt holds to round-off.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from pwmctl.valve.porting import SQRT2, porting_area_scalar
from pwmctl.valve.pressure_rate import pump_pressure_rate

GAMMA = 1.0 - 1.0 / math.sqrt(2.0)

# Columns of the per-cycle statistics array.
DURATION = 0
INT_VALVE_FLOW = 1  # m^3
INT_LOAD_FLOW = 2  # m^3
INT_PUMP_PRESSURE = 3  # Pa s
INT_VALVE_POWER = 4  # J, int Pp*Qvalve dt
INT_CHECK_POWER = 5  # J, int (Pp - PL)*QL dt
P_START = 6
P_END = 7
P_MAX = 8
P_MIN = 9
LOAD_FLOW_MAX = 10
LOAD_FLOW_MIN = 11
STEPS = 12
REJECTED = 13
EVENTS = 14
N_STATS = 15

# Status codes.
OK = 0
STEP_TOO_SMALL = 1
TOO_MANY_STEPS = 2
NOT_CONVERGED = 3
RECORD_FULL = 4  # the sample buffers are full: run again with a larger capacity


@njit(cache=True, inline="always")
def step_factor(ratio):  # pragma: no cover - compiled
    """Step-size change from an error ratio: at least 0.2x after a rejection, at most 4x after an acceptance."""
    if not math.isfinite(ratio):
        return 0.2
    if ratio < 1e-8:
        return 4.0
    return min(4.0, max(0.2, 0.9 / math.sqrt(ratio)))


@njit(cache=True, inline="always")
def pump_stage(base, hg, area, mode, qp, leak, kv, gc, pl, inv_c):  # pragma: no cover - compiled
    """Solve one implicit stage Y = base + hg*f(Y) of Eq. 3.22 exactly; return Y, f, df/dP, Qvalve, QL, u.

    f = (Qp - leak*Y - Cd*A*sqrt(2*Y/rho) - m*(Y - PL)/Rc0)/C, with the check valve open (m = 1) or closed
    (m = 0) and an optional laminar pump leakage (0 in the thesis). With u = sqrt(Y) the stage equation is a
    quadratic, a*u^2 + b*u - c = 0: a = 1 + hg*(m/Rc0 + leak)/C, b = hg*Cd*A*sqrt(2/rho)/C,
    c = base + hg*(Qp + m*PL/Rc0)/C. Its root u >= 0 is unique when c > 0, so no Newton iteration is needed
    and Y = u^2 >= 0: the pump pressure cannot go below zero. When c <= 0 no non-negative stage exists (the
    step is too long) and Y = -1 tells the caller so. The last value, 2*u/(2*a*u + b), is dY/dc.
    """
    a = 1.0 + hg * (mode * gc + leak) * inv_c
    b = hg * kv * area * inv_c
    c = base + hg * (qp + mode * gc * pl) * inv_c
    if not (c > 0.0):
        return -1.0, 0.0, 0.0, 0.0, 0.0, 0.0
    u = 2.0 * c / (b + math.sqrt(b * b + 4.0 * a * c))  # the stable form of the positive root
    y = u * u
    valve_flow = kv * area * u
    load_flow = mode * gc * (y - pl)
    rate = (qp - leak * y - valve_flow - load_flow) * inv_c
    drate = -(0.5 * kv * area / u + mode * gc + leak) * inv_c
    return y, rate, drate, valve_flow, load_flow, 2.0 * u / (2.0 * a * u + b)


@njit(cache=True, inline="always")
def _step(t, p, h, mode, s_origin, t_origin, v, x, w, qp, kv, gc, pl, inv_c, rtol, atol):  # pragma: no cover
    """One SDIRK step from (t, p) of size h; travel s = s_origin + (t - t_origin)*v.

    Returns the new pressure, the error ratio (> 1: reject; inf: no valid stage), the stage pressures, and the
    stage valve and load flows.
    """
    gh = GAMMA * h
    a1 = porting_area_scalar(s_origin + (t + gh - t_origin) * v, x, w)
    y1, f1, _, qv1, ql1, _ = pump_stage(p, gh, a1, mode, qp, 0.0, kv, gc, pl, inv_c)
    a2 = porting_area_scalar(s_origin + (t + h - t_origin) * v, x, w)
    if y1 < 0.0:
        return p, math.inf, y1, y1, 0.0, 0.0, 0.0, 0.0, a2
    base2 = p + (1.0 - GAMMA) * h * f1
    y2, f2, df2, qv2, ql2, _ = pump_stage(base2, gh, a2, mode, qp, 0.0, kv, gc, pl, inv_c)
    if y2 < 0.0:
        return p, math.inf, y1, y2, 0.0, 0.0, 0.0, 0.0, a2
    p_new = p + h * ((1.0 - GAMMA) * f1 + GAMMA * f2)
    err = h * (1.0 - GAMMA) * (f1 - f2)
    # The flows are what the cycle statistics integrate: a pressure error e moves them by (total
    # conductance)*e = C*|df/dP|*e. Bound that by rtol*Qp as well as e by atol + rtol*P.
    flow_scale = rtol * qp * inv_c / max(-df2, 1.0e-300)
    err_ratio = abs(err) / min(atol + rtol * max(abs(p), abs(p_new)), flow_scale)
    return p_new, err_ratio, y1, y2, qv1, qv2, ql1, ql2, a2


@njit(cache=True)
def sort_small(values):  # pragma: no cover - compiled
    """Sort a handful of values in place (insertion sort).

    The breakpoints of a cycle are five numbers at most; numba's general ``ndarray.sort`` costs seconds of
    compilation on first use (its quicksort), this costs nothing.
    """
    for i in range(1, values.shape[0]):
        v = values[i]
        j = i - 1
        while j >= 0 and values[j] > v:
            values[j + 1] = values[j]
            j -= 1
        values[j + 1] = v


@njit(cache=True)
def _breakpoints(x, w, travel):  # pragma: no cover - compiled
    d = w * SQRT2
    cand = np.array([0.0, d, 2.0 * x - d, 2.0 * x, travel])
    sort_small(cand)
    out = np.empty(5)
    n = 0
    for c in cand:
        if c < 0.0 or c > travel:
            continue
        if n > 0 and c <= out[n - 1]:
            continue
        out[n] = c
        n += 1
    return out[:n]


@njit(cache=True)
def integrate(
    p0, t0, t_end, period, travel, x, w, qp, kv, gc, pl, compliance, rtol, atol, capacity, max_steps
):  # pragma: no cover - compiled
    """Integrate Eq. 3.22 from (t0, p0) to t_end with the sleeve still at x.

    Cycles start at t = k*period, where the window begins to open (s = 0). Step ends are recorded into buffers
    of ``capacity`` samples (0: record nothing); when they fill, the run stops with RECORD_FULL. (Growing the
    buffers inside the loop would cost the whole loop about half its speed.)

    Returns
    -------
    tuple
        (status, p_end, check_open_end, stats[n_cycles, N_STATS], t, p, area, valve_flow, load_flow, n_rec).
        Row i of ``stats`` covers the part of cycle floor(t0/period) + i inside [t0, t_end].

    """
    v = travel / period
    inv_c = 1.0 / compliance
    bps = _breakpoints(x, w, travel)
    k0 = int(math.floor(t0 / period * (1.0 + 1e-14)))
    k1 = int(math.ceil(t_end / period * (1.0 - 1e-14)))
    if k1 <= k0:
        k1 = k0 + 1
    stats = np.zeros((k1 - k0, N_STATS))
    record = capacity > 0
    cap = capacity if record else 1
    rt = np.empty(cap)
    rp = np.empty(cap)
    ra = np.empty(cap)
    rqv = np.empty(cap)
    rql = np.empty(cap)
    n_rec = 0

    p = p0
    a0 = porting_area_scalar((t0 - k0 * period) * v, x, w)
    if p > pl:
        mode = 1.0
    elif p < pl:
        mode = 0.0
    else:  # on the switching surface: open if the pressure is about to rise
        f0, _, _, _ = pump_pressure_rate(p, a0, 0.0, qp, kv, gc, pl, inv_c)
        mode = 1.0 if f0 > 0.0 else 0.0
    if record:
        _, _, qv0, ql0 = pump_pressure_rate(p, a0, mode, qp, kv, gc, pl, inv_c)
        rt[0] = t0
        rp[0] = p
        ra[0] = a0
        rqv[0] = qv0
        rql[0] = ql0
        n_rec = 1
    h_prop = 1.0e-4 * period
    h_min = 1.0e-15 * period
    total_steps = 0
    b1 = 1.0 - GAMMA
    b2 = GAMMA
    # Every cycle has the same segments: start each one with the first step accepted there a cycle earlier,
    # rather than with the (often far too long) step left over from the previous segment.
    first_step = np.zeros(bps.shape[0])

    for k in range(k0, k1):
        st = stats[k - k0]
        t_cyc = k * period
        st[P_START] = p
        st[P_MAX] = p
        st[P_MIN] = p
        st[LOAD_FLOW_MAX] = -1.0e300
        st[LOAD_FLOW_MIN] = 1.0e300
        for j in range(bps.shape[0] - 1):
            ta = t_cyc + bps[j] / v
            tb = t_cyc + bps[j + 1] / v
            if ta < t0:
                ta = t0
            if tb > t_end:
                tb = t_end
            if tb <= ta:
                continue
            s_a = (ta - t_cyc) * v
            t = ta
            if first_step[j] > 0.0:
                h_prop = first_step[j]
            first_in_segment = True
            while t < tb:
                remaining = tb - t
                clipped = h_prop >= remaining
                h = remaining if clipped else h_prop
                p_new, ratio, y1, y2, qv1, qv2, ql1, ql2, a_end = _step(
                    t, p, h, mode, s_a, ta, v, x, w, qp, kv, gc, pl, inv_c, rtol, atol
                )
                if not (ratio <= 1.0) or not math.isfinite(p_new):
                    fac = step_factor(ratio)
                    h_prop = h * fac
                    st[REJECTED] += 1
                    if h_prop < h_min:
                        return (STEP_TOO_SMALL, p, mode, stats, rt, rp, ra, rqv, rql, n_rec)
                    continue
                fac = step_factor(ratio)
                h_next = h * fac
                if clipped and h_next < h_prop:
                    h_next = h_prop
                crossed = (mode == 0.0 and p_new > pl) or (mode == 1.0 and p_new < pl)
                if not crossed and ((mode == 0.0 and y1 > pl) or (mode == 1.0 and y1 < pl)):
                    # The stage crossed PL but the step's end came back: an excursion the event test would
                    # miss. Shorten the step until the crossing shows at its end or disappears.
                    h_prop = 0.5 * h
                    st[REJECTED] += 1
                    if h_prop < h_min:
                        return (STEP_TOO_SMALL, p, mode, stats, rt, rp, ra, rqv, rql, n_rec)
                    continue
                if crossed:
                    # Illinois regula falsi on g(h) = P(t + h) - PL over (0, h].
                    lo = 0.0
                    glo = p - pl
                    hi = h
                    ghi = p_new - pl
                    side = 0
                    for _ in range(100):
                        if ghi == glo:
                            hm = 0.5 * (lo + hi)
                        else:
                            hm = hi - ghi * (hi - lo) / (ghi - glo)
                        if not (lo < hm < hi):
                            hm = 0.5 * (lo + hi)
                        pm = _step(t, p, hm, mode, s_a, ta, v, x, w, qp, kv, gc, pl, inv_c, rtol, atol)[0]
                        gm = pm - pl
                        if (gm > 0.0) == (ghi > 0.0) and gm != 0.0:
                            hi = hm
                            ghi = gm
                            if side == 1:
                                glo *= 0.5
                            side = 1
                        else:
                            lo = hm
                            glo = gm
                            if side == -1:
                                ghi *= 0.5
                            side = -1
                        if abs(ghi) <= 1.0e-3 * (atol + rtol * pl) or hi - lo <= 1.0e-15 * period:
                            break
                    h = hi
                    clipped = False
                    p_new, ratio, y1, y2, qv1, qv2, ql1, ql2, a_end = _step(
                        t, p, h, mode, s_a, ta, v, x, w, qp, kv, gc, pl, inv_c, rtol, atol
                    )
                    st[EVENTS] += 1
                # Accept the step.
                if first_in_segment:
                    first_step[j] = h
                    first_in_segment = False
                st[DURATION] += h
                st[INT_VALVE_FLOW] += h * (b1 * qv1 + b2 * qv2)
                st[INT_LOAD_FLOW] += h * (b1 * ql1 + b2 * ql2)
                st[INT_PUMP_PRESSURE] += h * (b1 * y1 + b2 * y2)
                st[INT_VALVE_POWER] += h * (b1 * y1 * qv1 + b2 * y2 * qv2)
                st[INT_CHECK_POWER] += h * (b1 * (y1 - pl) * ql1 + b2 * (y2 - pl) * ql2)
                for q in (ql1, ql2):
                    if q > st[LOAD_FLOW_MAX]:
                        st[LOAD_FLOW_MAX] = q
                    if q < st[LOAD_FLOW_MIN]:
                        st[LOAD_FLOW_MIN] = q
                for y in (y1, y2, p_new):
                    if y > st[P_MAX]:
                        st[P_MAX] = y
                    if y < st[P_MIN]:
                        st[P_MIN] = y
                st[STEPS] += 1
                t = tb if clipped else t + h
                p = p_new
                if crossed:
                    mode = 1.0 - mode
                h_prop = h_next
                if record:
                    if n_rec == cap:
                        return (RECORD_FULL, p, mode, stats, rt, rp, ra, rqv, rql, n_rec)
                    rt[n_rec] = t
                    rp[n_rec] = p
                    ra[n_rec] = a_end
                    rqv[n_rec] = qv2
                    rql[n_rec] = mode * gc * (p - pl)
                    n_rec += 1
                total_steps += 1
                if total_steps > max_steps:
                    return (TOO_MANY_STEPS, p, mode, stats, rt, rp, ra, rqv, rql, n_rec)
        st[P_END] = p
    return (OK, p, mode, stats, rt, rp, ra, rqv, rql, n_rec)


@njit(cache=True)
def periodic_cycle(
    period, travel, x, w, qp, kv, gc, pl, compliance, rtol, atol, ptol, max_iter
):  # pragma: no cover - compiled
    """Periodic steady state by shooting on the one-cycle map P(0) -> P(T), with secant updates.

    The cycle starts where the window begins to open. Iterates until |P(T) - P(0)| <= ptol (absolute, Pa).

    Returns
    -------
    tuple
        (status, iterations, residual [Pa], stats row of the periodic cycle).

    """
    pa = pl + qp / gc  # the check valve's equilibrium at the end of the closed phase
    out = integrate(pa, 0.0, period, period, travel, x, w, qp, kv, gc, pl, compliance, rtol, atol, 0, 10**7)
    if out[0] != OK:
        return out[0], 1, math.inf, out[3][0]
    ga = out[1] - pa
    row = out[3][0].copy()
    if abs(ga) <= ptol:
        return OK, 1, ga, row
    pb = pa + ga
    for it in range(2, max_iter + 1):
        out = integrate(pb, 0.0, period, period, travel, x, w, qp, kv, gc, pl, compliance, rtol, atol, 0, 10**7)
        if out[0] != OK:
            return out[0], it, math.inf, out[3][0]
        gb = out[1] - pb
        row = out[3][0].copy()
        if abs(gb) <= ptol:
            return OK, it, gb, row
        if gb != ga:
            pc = pb - gb * (pb - pa) / (gb - ga)
        else:
            pc = pb + gb
        if not (pc >= 0.0) or not math.isfinite(pc):
            pc = pb + gb
        pa, ga = pb, gb
        pb = pc
    return NOT_CONVERGED, max_iter, gb, row


@njit(cache=True, parallel=True)
def periodic_cycle_batch(
    period, travel, x, w, qp, kv, gc, pl, compliance, rtol, atol, ptol, max_iter
):  # pragma: no cover - compiled
    """:func:`periodic_cycle` over arrays of operating points, in parallel over the local cores."""
    n = x.shape[0]
    status = np.zeros(n, dtype=np.int64)
    iterations = np.zeros(n, dtype=np.int64)
    residual = np.zeros(n)
    rows = np.zeros((n, N_STATS))
    for i in prange(n):
        s, it, r, row = periodic_cycle(
            period[i], travel[i], x[i], w[i], qp[i], kv[i], gc[i], pl[i], compliance[i], rtol, atol, ptol[i],
            max_iter,
        )
        status[i] = s
        iterations[i] = it
        residual[i] = r
        rows[i, :] = row
    return status, iterations, residual, rows
