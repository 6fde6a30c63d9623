"""The load line's losses in the compiled plant (issue 19): line friction and accumulator ports.

:func:`pwmctl.rig.kernel.full_step` calls :func:`lossy_load_step` in place of its lossless load stage when the
plant has losses; the physics and its checks against exact solutions are in :mod:`pwmctl.rig.line`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pwmctl.rig.nodes import (
    ACC_N,
    ACC_P0,
    ACC_V0,
    C_END,
    C_LINE,
    C_NODE_A,
    C_PORT_A,
    C_PORT_B,
    CHECK_G,
    END_P0,
    END_V0,
    HAS_END,
    HAS_PORTS,
    INERTANCE,
    INV_C,
    LEAK,
    LINE_R,
    LINE_RE_PER_FLOW,
    MAX_SEGMENTS,
    N_CHAIN,
    N_LOSS_STATES,
    N_SEGMENTS,
    NEEDLE_GAIN,
    ORIFICE_GAIN,
    PORT_I_A,
    PORT_I_B,
    PORT_KT_A,
    PORT_KT_B,
    PORT_R_A,
    PORT_R_B,
    PUMP_FLOW,
    S_PA,
    S_PB,
    S_PGA,
    S_PGB,
    S_Q,
    S_QPA,
    S_QPB,
    S_QSEG,
    S_VA,
    S_VB,
    S_VGA,
    S_VGB,
    S_VSEG,
    S_Y1,
    S_YSEG,
    UNSTEADY,
    Y_A1,
    Y_A2,
    Y_A3,
    Y_M1,
    Y_M2,
    Y_M3,
    gas_node,
    gas_node_pressure,
    node_compliance,
)
from pwmctl.valve.integrator import GAMMA, pump_stage

# Blasius's Darcy factor 0.3164 Re^-0.25 over the laminar 64/Re, without the Re^0.75; the blend's ends.
BLASIUS_OVER_LAMINAR = 0.3164 / 64.0
RE_LAMINAR = 2300.0
RE_TURBULENT = 4000.0


@njit(cache=True, inline="always")
def line_drop(q, k):  # pragma: no cover - compiled
    """Steady friction drop over the line and its derivative in Q: R Q phi(Re), phi = f/f_laminar.

    Laminar (Hagen-Poiseuille, phi = 1) up to Re 2300, Blasius from Re 4000, and between them the Darcy factor
    blended with a smoothstep weight in Re (continuous, with a continuous derivative).
    """
    r = k[LINE_R]
    re = abs(q) * k[LINE_RE_PER_FLOW]
    if re <= RE_LAMINAR:
        return r * q, r
    blasius = BLASIUS_OVER_LAMINAR * re**0.75
    if re >= RE_TURBULENT:
        return r * q * blasius, r * 1.75 * blasius  # d(q phi)/dq = phi + Re dphi/dRe
    u = (re - RE_LAMINAR) / (RE_TURBULENT - RE_LAMINAR)
    w = u * u * (3.0 - 2.0 * u)
    dw = 6.0 * u * (1.0 - u) / (RE_TURBULENT - RE_LAMINAR)
    phi = 1.0 - w + w * blasius
    dphi = dw * (blasius - 1.0) + w * 0.75 * blasius / re
    return r * q * phi, r * (phi + re * dphi)


# Kinds of the chain's unknowns: pressures (gas behind port A, the check valve's node, an inner node, the end
# node, gas behind port B) and flows (port A, from its gas to the node; a segment; port B, from the node to its gas).
GAS_A, NODE_A, INNER, NODE_B, GAS_B, PORT_A, SEGMENT, PORT_B = range(8)


@njit(cache=True)
def chain_layout(k, kinds, seg):  # pragma: no cover - compiled
    """Fill the chain's kinds (and each segment flow's segment index) in chain order; return its length."""
    nseg = int(k[N_SEGMENTS])
    ports = k[HAS_PORTS] != 0.0
    n = 0
    if ports:
        kinds[0], kinds[1] = GAS_A, PORT_A
        n = 2
    kinds[n] = NODE_A
    n += 1
    for j in range(nseg):
        kinds[n] = SEGMENT
        seg[n] = j
        n += 1
        if j < nseg - 1:
            kinds[n] = INNER
            seg[n] = j
            n += 1
    if k[HAS_END] != 0.0:
        kinds[n] = NODE_B
        n += 1
        if ports:
            kinds[n], kinds[n + 1] = PORT_B, GAS_B
            n += 2
    return n


@njit(cache=True, inline="always")
def chain_node(kind, p, k):  # pragma: no cover - compiled
    """Return the oil and compliance of a pressure unknown of the chain."""
    nseg = k[N_SEGMENTS]
    ports = k[HAS_PORTS] != 0.0
    half = 0.0 if nseg == 1.0 else k[C_LINE] / (2.0 * nseg)  # pi segments: half a segment's oil at each end
    if kind == GAS_A:
        return gas_node(p, k[ACC_V0], k[ACC_P0], k[ACC_N], k[C_PORT_A])
    if kind == NODE_A:
        return gas_node(p, 0.0 if ports else k[ACC_V0], k[ACC_P0], k[ACC_N],
                        k[C_LINE] if nseg == 1.0 else k[C_NODE_A] + half)
    if kind == INNER:
        return k[C_LINE] / nseg * p, k[C_LINE] / nseg
    if kind == NODE_B:
        return gas_node(p, 0.0 if ports else k[END_V0], k[END_P0], k[ACC_N], k[C_END] + half)
    return gas_node(p, k[END_V0], k[END_P0], k[ACC_N], k[C_PORT_B])


@njit(cache=True)
def chain_stage(pb, hg, area, mode, b, g, kinds, seg, fy0, fsy, n, x, work, k, ptol, qtol
                ):  # pragma: no cover - compiled
    """Stage of the pump and a load line with losses or segments (issue 19): Newton on the load-side chain.

    Unknowns, in chain order, alternate pressure and flow: [P_gA, Q_pA,] P_A, Q_1, P_1, ..., Q_N, [P_B,
    [Q_pB, P_gB]] (the ports' gas and flow with accumulator ports; the end node with an end accumulator). A node's
    residual is its oil's stage equation, vol(P) - b - hg (Q_in - Q_out + external), the check valve's flow at
    P_A and the needle's at P_B external; a flow's, I (Q - b) - hg (P_left - P_right - loss(Q)), a segment's loss
    its friction (the frequency-dependent part fy0 + fsy (Q - b), the states eliminated) and without an end node
    the needle's drop. Each residual couples only its neighbours: the Jacobian is tridiagonal, its symmetric
    part positive definite (compliances and inertances on the diagonal, losses added to it, the connections
    skew), so elimination without pivoting is stable. ``b``: the bases (a node's own oil, a flow's value);
    ``g``: the guesses; the solution goes to ``x``. P is eliminated through the closed-form pump stage.

    Returns (ok, y, f, df, qv, qc, load flow, load pressure).
    """
    qp, leak, kv, gc, inv_c = k[PUMP_FLOW], k[LEAK], k[ORIFICE_GAIN], k[CHECK_G], k[INV_C]
    nseg = k[N_SEGMENTS]
    inertance = k[INERTANCE] / nseg
    kn = k[NEEDLE_GAIN]
    kn2 = kn * kn
    diag, low, up, res = work[0], work[1], work[2], work[3]
    i_a = 0
    for i in range(n):
        x[i] = g[i]
        if kinds[i] < PORT_A:
            x[i] = max(x[i], 1.0)
        if kinds[i] == NODE_A:
            i_a = i
    ok = True
    converged = False
    closed = mode == 0.0
    y, f, df, qv, qc, dydc = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, x[i_a], inv_c)
    if y < 0.0:
        ok = False
    for _ in range(60):
        if not ok:
            break
        if not closed:
            y, f, df, qv, qc, dydc = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, x[i_a], inv_c)
            if y < 0.0:
                ok = False
                break
        dqc_dpa = mode * gc * (dydc * hg * mode * gc * inv_c - 1.0)
        for i in range(n):
            kind = kinds[i]
            low[i] = 0.0
            up[i] = 0.0
            if kind < PORT_A:  # a node
                vol, comp = chain_node(kind, x[i], k)
                net = 0.0
                if i > 0:
                    net += x[i - 1]
                    low[i] = -hg
                if i < n - 1:
                    net -= x[i + 1]
                    up[i] = hg
                if kind == NODE_A:
                    net += qc
                    comp -= hg * dqc_dpa
                elif kind == NODE_B:
                    root = math.sqrt(max(x[i], 0.0))
                    net -= kn * root
                    comp += hg * 0.5 * kn / max(root, 1e-3)
                res[i] = vol - b[i] - hg * net
                diag[i] = comp
            else:  # a flow, with a pressure on its left and, but for the needle at the line's end, on its right
                q = x[i]
                low[i] = -hg
                p_right = 0.0
                if i < n - 1:
                    p_right = x[i + 1]
                    up[i] = hg
                if kind == SEGMENT:
                    j = int(seg[i])
                    inert = inertance
                    drop, ddrop = line_drop(q, k)
                    loss = drop / nseg + fy0[j] + fsy[j] * (q - b[i])
                    dloss = ddrop / nseg + fsy[j]
                    if i == n - 1:
                        loss += q * abs(q) / kn2
                        dloss += 2.0 * abs(q) / kn2
                elif kind == PORT_A:
                    inert = k[PORT_I_A]
                    loss = k[PORT_R_A] * q + k[PORT_KT_A] * q * abs(q)
                    dloss = k[PORT_R_A] + 2.0 * k[PORT_KT_A] * abs(q)
                else:
                    inert = k[PORT_I_B]
                    loss = k[PORT_R_B] * q + k[PORT_KT_B] * q * abs(q)
                    dloss = k[PORT_R_B] + 2.0 * k[PORT_KT_B] * abs(q)
                res[i] = inert * (q - b[i]) - hg * (x[i - 1] - p_right - loss)
                diag[i] = inert + hg * dloss
        # Thomas elimination of J delta = -res (res becomes delta).
        res[0] = -res[0]
        for i in range(1, n):
            w = low[i] / diag[i - 1]
            diag[i] = diag[i] - w * up[i - 1]
            res[i] = -res[i] - w * res[i - 1]
        res[n - 1] = res[n - 1] / diag[n - 1]
        for i in range(n - 2, -1, -1):
            res[i] = (res[i] - up[i] * res[i + 1]) / diag[i]
        done = True
        for i in range(n):
            new = x[i] + res[i]
            if kinds[i] < PORT_A:  # a pressure: kept positive
                if new <= 0.0:
                    new = 0.5 * x[i]
                if abs(new - x[i]) > ptol:
                    done = False
            elif abs(res[i]) > qtol:
                done = False
            x[i] = new
        if done:
            converged = True
            break
    if not converged:
        ok = False
    if not closed:
        y, f, df, qv, qc, _ = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, x[i_a], inv_c)
        if y < 0.0:
            ok = False
    if k[HAS_END] != 0.0:
        i_b = i_a + 2 * int(nseg)
        return ok, y, f, df, qv, qc, kn * math.sqrt(max(x[i_b], 0.0)), x[i_b]
    q = x[n - 1]
    return ok, y, f, df, qv, qc, q, q * abs(q) / kn2


@njit(cache=True)
def chain_start(st, k):  # pragma: no cover - compiled
    """Set the chain's pressures in ``st`` from its oil: each node's own, the sides' totals less their shares."""
    nseg = int(k[N_SEGMENTS])
    ports = k[HAS_PORTS] != 0.0
    half = 0.0 if nseg == 1 else k[C_LINE] / (2.0 * nseg)
    c_a = k[C_LINE] if nseg == 1 else k[C_NODE_A] + half
    if ports:
        st[S_PGA] = gas_node_pressure(st[S_VGA], k[ACC_V0], k[ACC_P0], k[ACC_N], k[C_PORT_A],
                                      max(st[S_PGA], k[ACC_P0]))
        st[S_PA] = (st[S_VA] - st[S_VGA]) / c_a
    else:
        st[S_PA] = gas_node_pressure(st[S_VA], k[ACC_V0], k[ACC_P0], k[ACC_N], c_a, max(st[S_PA], k[ACC_P0]))
    if k[HAS_END] != 0.0:
        own = st[S_VB]
        for j in range(nseg - 1):
            own -= st[S_VSEG + j]
        if ports:
            st[S_PGB] = gas_node_pressure(st[S_VGB], k[END_V0], k[END_P0], k[ACC_N], k[C_PORT_B],
                                          max(st[S_PGB], k[END_P0]))
            st[S_PB] = (own - st[S_VGB]) / (k[C_END] + half)
        else:
            st[S_PB] = gas_node_pressure(own, k[END_V0], k[END_P0], k[ACC_N], k[C_END] + half,
                                         max(st[S_PB], k[END_P0]))


@njit(cache=True)
def chain_rates(x, b, kinds, n, hg, qc, load_flow, rates):  # pragma: no cover - compiled
    """Each unknown's rate at a solved stage: a node's net inflow, a flow's (Q - b)/hg."""
    for i in range(n):
        if kinds[i] < PORT_A:
            net = 0.0
            if i > 0:
                net += x[i - 1]
            if i < n - 1:
                net -= x[i + 1]
            if kinds[i] == NODE_A:
                net += qc
            elif kinds[i] == NODE_B:
                net -= load_flow
            rates[i] = net
        else:
            rates[i] = (x[i] - b[i]) / hg


@njit(cache=True)
def lossy_load_step(p, st, h, a1, a2, mode, k, rtol, atol, aux):  # pragma: no cover - compiled
    """Both SDIRK stages of the pump and a load-side chain (:func:`chain_stage`); the new loss states go to ``aux``.

    The sides' totals keep the lossless model's rates (V_A: check valve flow - segment 1's; V_B: segment 1's - the
    load's), so every volume balance reads as before. Returns what :func:`full_step`'s load branch forms: (ok,
    y1, f1, y2, f2, df2, qv1, qv2, qc1, qc2, pa1, pa2, ql1, ql2, pl1, pl2, V_A, Q, V_B, error ratio).
    """
    gh = GAMMA * h
    b1 = 1.0 - GAMMA
    nseg = int(k[N_SEGMENTS])
    ports = k[HAS_PORTS] != 0.0
    unsteady = k[UNSTEADY] != 0.0
    va, q, vb = st[S_VA], st[S_Q], st[S_VB]
    pa0 = st[S_PA]
    ptol = 1e-3 * (atol + rtol * pa0)
    qtol = 1e-3 * rtol * (abs(q) + k[PUMP_FLOW])
    m = N_CHAIN
    o = N_LOSS_STATES
    kinds, seg = aux[o:o + m], aux[o + m:o + 2 * m]
    bas, guess, x1, x2 = aux[o + 2 * m:o + 3 * m], aux[o + 3 * m:o + 4 * m], aux[o + 4 * m:o + 5 * m], aux[
        o + 5 * m:o + 6 * m]
    bas2, r1, r2 = aux[o + 6 * m:o + 7 * m], aux[o + 7 * m:o + 8 * m], aux[o + 8 * m:o + 9 * m]
    work = aux[o + 9 * m:o + 13 * m].reshape((4, m))
    s = o + 13 * m
    ms = 3 * MAX_SEGMENTS
    yb, ys1, yb2, ys2 = aux[s:s + ms], aux[s + ms:s + 2 * ms], aux[s + 2 * ms:s + 3 * ms], aux[s + 3 * ms:s + 4 * ms]
    fy0, fsy = aux[s + 4 * ms:s + 4 * ms + MAX_SEGMENTS], aux[s + 4 * ms + MAX_SEGMENTS:s + 4 * ms + 2 * MAX_SEGMENTS]
    n = chain_layout(k, kinds, seg)
    # The state in chain order: bases (a node's own oil, a flow) and guesses.
    inner_oil = 0.0
    for j in range(nseg - 1):
        inner_oil += st[S_VSEG + j]
    c_inner = k[C_LINE] / nseg
    for i in range(n):
        kind = kinds[i]
        if kind == GAS_A:
            bas[i], guess[i] = st[S_VGA], st[S_PGA]
        elif kind == PORT_A:
            bas[i] = guess[i] = -st[S_QPA]  # the chain's flows run from the pump's side to the needle's
        elif kind == NODE_A:
            bas[i], guess[i] = va - (st[S_VGA] if ports else 0.0), pa0
        elif kind == SEGMENT:
            j = int(seg[i])
            bas[i] = guess[i] = q if j == 0 else st[S_QSEG + j - 1]
        elif kind == INNER:
            j = int(seg[i])
            bas[i] = st[S_VSEG + j]
            guess[i] = bas[i] / c_inner
        elif kind == NODE_B:
            bas[i], guess[i] = vb - inner_oil - (st[S_VGB] if ports else 0.0), st[S_PB]
        elif kind == PORT_B:
            bas[i] = guess[i] = st[S_QPB]
        else:
            bas[i], guess[i] = st[S_VGB], st[S_PGB]
    for j in range(nseg):
        for i in range(3):
            yb[3 * j + i] = st[S_Y1 + i] if j == 0 else st[S_YSEG + 3 * (j - 1) + i]
    # Stage 1.
    if unsteady:
        for j in range(nseg):
            y0, sy = unsteady_drop(yb[3 * j], yb[3 * j + 1], yb[3 * j + 2], gh, k)
            fy0[j], fsy[j] = y0 / nseg, sy / nseg
    else:
        fy0[:] = 0.0
        fsy[:] = 0.0
    ok, y1, f1, _, qv1, qc1, ql1, pl1 = chain_stage(p, gh, a1, mode, bas, guess, kinds, seg, fy0, fsy, n, x1,
                                                    work, k, ptol, qtol)
    if not ok:
        return False, y1, f1, 0.0, 0.0, 0.0, qv1, 0.0, qc1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, va, q, vb, 0.0
    chain_rates(x1, bas, kinds, n, gh, qc1, ql1, r1)
    i_a = 2 if ports else 0
    i_q1 = i_a + 1
    dva1 = qc1 - x1[i_q1]
    dvb1 = x1[i_q1] - ql1
    for i in range(n):
        bas2[i] = bas[i] + b1 * h * r1[i]
    if unsteady:
        for j in range(nseg):
            dq = x1[i_q1 + 2 * j] - bas[i_q1 + 2 * j]
            for i in range(3):
                y = (yb[3 * j + i] + k[Y_M1 + i] * dq) / (1.0 + gh * k[Y_A1 + i])
                ys1[3 * j + i] = y
                yb2[3 * j + i] = yb[3 * j + i] + b1 * h * ((y - yb[3 * j + i]) / gh)
            y0, sy = unsteady_drop(yb2[3 * j], yb2[3 * j + 1], yb2[3 * j + 2], gh, k)
            fy0[j], fsy[j] = y0 / nseg, sy / nseg
    # Stage 2.
    ok, y2, f2, df2, qv2, qc2, ql2, pl2 = chain_stage(p + b1 * h * f1, gh, a2, mode, bas2, x1, kinds, seg, fy0,
                                                      fsy, n, x2, work, k, ptol, qtol)
    if not ok:
        return False, y1, f1, y2, f2, df2, qv1, qv2, qc1, qc2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, va, q, vb, 0.0
    chain_rates(x2, bas2, kinds, n, gh, qc2, ql2, r2)
    dva2 = qc2 - x2[i_q1]
    dvb2 = x2[i_q1] - ql2
    va_new = va + h * (b1 * dva1 + GAMMA * dva2)
    vb_new = vb + h * (b1 * dvb1 + GAMMA * dvb2) if k[HAS_END] != 0.0 else vb
    q_new = q + h * (b1 * r1[i_q1] + GAMMA * r2[i_q1])
    flow_scale = rtol * (abs(q_new) + k[PUMP_FLOW])
    pa2 = x2[i_a]
    ratio = max(abs(h * b1 * (dva1 - dva2)) / (node_compliance(pa2, k) * (atol + rtol * pa2)),
                abs(h * b1 * (r1[i_q1] - r2[i_q1])) / flow_scale)
    # The new loss states (aux[:N_LOSS_STATES] is st[S_Y1:]), and their errors.
    for i in range(N_LOSS_STATES):
        aux[i] = st[S_Y1 + i]
    for i in range(n):
        kind = kinds[i]
        new = bas[i] + h * (b1 * r1[i] + GAMMA * r2[i])
        e = abs(h * b1 * (r1[i] - r2[i]))
        if kind < PORT_A:  # every node's own oil against its own compliance
            ratio = max(ratio, e / (chain_node(kind, x2[i], k)[1] * (atol + rtol * x2[i])))
        if kind == GAS_A:
            aux[S_VGA - S_Y1], aux[S_PGA - S_Y1] = new, x2[i]
        elif kind == PORT_A:
            aux[S_QPA - S_Y1] = -x2[i]
            if k[PORT_I_A] > 0.0:
                ratio = max(ratio, e / flow_scale)
        elif kind == SEGMENT:
            j = int(seg[i])
            if j > 0:
                aux[S_QSEG + j - 1 - S_Y1] = new
                ratio = max(ratio, e / flow_scale)
        elif kind == INNER:
            aux[S_VSEG + int(seg[i]) - S_Y1] = new
        elif kind == NODE_B:
            c_side = chain_node(kind, x2[i], k)[1] + (chain_node(GAS_B, x2[i], k)[1] if ports else 0.0)
            ratio = max(ratio, abs(h * b1 * (dvb1 - dvb2)) / (c_side * (atol + rtol * x2[i])))
        elif kind == PORT_B:
            aux[S_QPB - S_Y1] = x2[i]
            if k[PORT_I_B] > 0.0:
                ratio = max(ratio, e / flow_scale)
        elif kind == GAS_B:
            aux[S_VGB - S_Y1], aux[S_PGB - S_Y1] = new, x2[i]
    if unsteady:
        for j in range(nseg):
            dq = x2[i_q1 + 2 * j] - bas2[i_q1 + 2 * j]
            for i in range(3):
                y = (yb2[3 * j + i] + k[Y_M1 + i] * dq) / (1.0 + gh * k[Y_A1 + i])
                ys2[3 * j + i] = y
                err = h * b1 * ((ys1[3 * j + i] - yb[3 * j + i]) / gh - (y - yb2[3 * j + i]) / gh)
                ratio = max(ratio, abs(err) / (rtol * (abs(y) + k[Y_M1 + i] * k[PUMP_FLOW])))
                aux[(i if j == 0 else S_YSEG - S_Y1 + 3 * (j - 1) + i)] = y
    return (True, y1, f1, y2, f2, df2, qv1, qv2, qc1, qc2, x1[i_a], pa2, ql1, ql2, pl1, pl2, va_new, q_new,
            vb_new, ratio)


@njit(cache=True, inline="always")
def unsteady_drop(y1b, y2b, y3b, hg, k):  # pragma: no cover - compiled
    """Return the frequency-dependent drop of a stage as (fy0, fsy): fy0 + fsy (Q - qb), the states eliminated.

    Each state's stage equation y_i = yb_i + hg (-a_i y_i + m_i Q'), with hg Q' = Q - qb, gives
    y_i = (yb_i + m_i (Q - qb)) / (1 + hg a_i); the drop is (R_lam/2) sum y_i.
    """
    half_r = 0.5 * k[LINE_R]
    d1 = 1.0 / (1.0 + hg * k[Y_A1])
    d2 = 1.0 / (1.0 + hg * k[Y_A2])
    d3 = 1.0 / (1.0 + hg * k[Y_A3])
    return (half_r * (y1b * d1 + y2b * d2 + y3b * d3),
            half_r * (k[Y_M1] * d1 + k[Y_M2] * d2 + k[Y_M3] * d3))


@njit(cache=True)
def friction_states(aux, y1b, y2b, y3b, dq, hg, b1h, k):  # pragma: no cover - compiled
    """Stage 1's friction states from its flow step dq = Q1 - qb: their rates, and stage 2's bases in aux[9:12]."""
    rates = np.empty(3)
    for i, yb in enumerate((y1b, y2b, y3b)):
        y = (yb + k[Y_M1 + i] * dq) / (1.0 + hg * k[Y_A1 + i])
        rates[i] = (y - yb) / hg
        aux[9 + i] = yb + b1h * rates[i]
    return rates[0], rates[1], rates[2]


@njit(cache=True)
def friction_error(aux, rates1, dq, hg, b1h, rtol, k):  # pragma: no cover - compiled
    """Stage 2's friction states (the step's new ones, into aux[:3]) and their error ratio against stage 1's."""
    ratio = 0.0
    for i in range(3):
        yb = aux[9 + i]
        y = (yb + k[Y_M1 + i] * dq) / (1.0 + hg * k[Y_A1 + i])
        aux[i] = y
        err = b1h * (rates1[i] - (y - yb) / hg)
        ratio = max(ratio, abs(err) / (rtol * (abs(y) + k[Y_M1 + i] * k[PUMP_FLOW])))
    return ratio

