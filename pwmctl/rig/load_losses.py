"""The load line's losses in the compiled plant (issue 19): line friction and accumulator ports.

:func:`pwmctl.rig.kernel.full_step` calls :func:`lossy_load_step` in place of its lossless load stage when the
plant has losses; the physics and its checks against exact solutions are in :mod:`pwmctl.rig.line`.
"""

from __future__ import annotations

import math

from numba import njit

from pwmctl.rig.nodes import (
    ACC_N,
    ACC_P0,
    ACC_V0,
    C_END,
    C_LINE,
    C_PORT_A,
    C_PORT_B,
    CHECK_G,
    END_P0,
    END_V0,
    HAS_END,
    INERTANCE,
    INV_C,
    LEAK,
    LINE_R,
    LINE_RE_PER_FLOW,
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
    S_VA,
    S_VB,
    S_VGA,
    S_VGB,
    S_Y1,
    S_Y2,
    S_Y3,
    UNSTEADY,
    Y_A1,
    Y_A2,
    Y_A3,
    Y_M1,
    Y_M2,
    Y_M3,
    gas_node,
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


@njit(cache=True)
def lossy_load_stage(pb, vab, qb, vbb, yb, vgab, qpab, vgbb, qpbb, hg, area, mode, g, k, ptol, qtol, x, ys,
                     work):  # pragma: no cover - compiled
    """Stage of the pump and a load line with losses (issue 19): Newton on the chain of load-side unknowns.

    Unknowns, in chain order: the pressure behind accumulator A's port P_gA, its port flow Q_pA, the check
    valve's node pressure P_A, the line flow Q, and with an end node its pressure P_B, port flow Q_pB and the
    pressure behind it P_gB. Each residual couples only its neighbours (the Jacobian is tridiagonal, its
    symmetric part positive definite: compliances and inertances on the diagonal, losses added to it, the
    connections skew), so elimination without pivoting is stable. The friction states y_i enter linearly and
    are eliminated: y_i = (yb_i + m_i (Q - qb)) / (1 + hg a_i). ``g`` holds the guesses (P_gA, Q_pA, P_A, Q,
    P_B, Q_pB, P_gB). P is eliminated through the closed-form pump stage, as in :func:`load_stage`. The
    solution goes to ``x`` (7) and the friction states to ``ys`` (3); ``work`` (4 x 7) is scratch, so that a
    step allocates nothing.

    Returns (ok, y, f, df, qv, qc, load flow, load pressure).
    """
    qp, leak, kv, gc, inv_c = k[PUMP_FLOW], k[LEAK], k[ORIFICE_GAIN], k[CHECK_G], k[INV_C]
    inertance = k[INERTANCE]
    kn = k[NEEDLE_GAIN]
    kn2 = kn * kn
    end = k[HAS_END] != 0.0
    n = 7 if end else 4
    x[:] = g
    for i in (0, 2, 4, 6):
        x[i] = max(x[i], 1.0)
    # The unsteady friction drop as a function of Q: y0 + sy (Q - qb).
    half_r = 0.5 * k[LINE_R] * k[UNSTEADY]
    d1 = 1.0 / (1.0 + hg * k[Y_A1])
    d2 = 1.0 / (1.0 + hg * k[Y_A2])
    d3 = 1.0 / (1.0 + hg * k[Y_A3])
    y0 = half_r * (yb[0] * d1 + yb[1] * d2 + yb[2] * d3)
    sy = half_r * (k[Y_M1] * d1 + k[Y_M2] * d2 + k[Y_M3] * d3)
    diag, low, up, res = work[0], work[1], work[2], work[3]
    ok = True
    converged = False
    closed = mode == 0.0
    y, f, df, qv, qc, dydc = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, x[2], inv_c)
    if y < 0.0:
        ok = False
    for _ in range(60):
        if not ok:
            break
        pga, qpa, pa, q = x[0], x[1], x[2], x[3]
        if not closed:
            y, f, df, qv, qc, dydc = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, pa, inv_c)
            if y < 0.0:
                ok = False
                break
        dqc_dpa = mode * gc * (dydc * hg * mode * gc * inv_c - 1.0)
        vg, cg = gas_node(pga, k[ACC_V0], k[ACC_P0], k[ACC_N], k[C_PORT_A])
        res[0] = vg - vgab - hg * qpa
        diag[0] = cg
        up[0] = -hg
        kt = k[PORT_KT_A]
        res[1] = k[PORT_I_A] * (qpa - qpab) - hg * (pa - pga - k[PORT_R_A] * qpa - kt * qpa * abs(qpa))
        low[1] = hg
        diag[1] = k[PORT_I_A] + hg * (k[PORT_R_A] + 2.0 * kt * abs(qpa))
        up[1] = -hg
        res[2] = k[C_LINE] * pa - (vab - vgab) - hg * (qc - q - qpa)
        low[2] = hg
        diag[2] = k[C_LINE] - hg * dqc_dpa
        up[2] = hg
        drop, ddrop = line_drop(q, k)
        unsteady = y0 + sy * (q - qb)
        low[3] = -hg
        if end:
            pe = x[4]
            res[3] = inertance * (q - qb) - hg * (pa - pe - drop - unsteady)
            diag[3] = inertance + hg * (ddrop + sy)
            up[3] = hg
            qpb, pgb = x[5], x[6]
            root = math.sqrt(max(pe, 0.0))
            res[4] = k[C_END] * pe - (vbb - vgbb) - hg * (q - kn * root - qpb)
            low[4] = -hg
            diag[4] = k[C_END] + hg * 0.5 * kn / max(root, 1e-3)
            up[4] = hg
            kt = k[PORT_KT_B]
            res[5] = k[PORT_I_B] * (qpb - qpbb) - hg * (pe - pgb - k[PORT_R_B] * qpb - kt * qpb * abs(qpb))
            low[5] = -hg
            diag[5] = k[PORT_I_B] + hg * (k[PORT_R_B] + 2.0 * kt * abs(qpb))
            up[5] = hg
            vgb, cgb = gas_node(pgb, k[END_V0], k[END_P0], k[ACC_N], k[C_PORT_B])
            res[6] = vgb - vgbb - hg * qpb
            low[6] = -hg
            diag[6] = cgb
        else:
            res[3] = inertance * (q - qb) - hg * (pa - q * abs(q) / kn2 - drop - unsteady)
            diag[3] = inertance + hg * (2.0 * abs(q) / kn2 + ddrop + sy)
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
            if i % 2 == 0:  # a pressure: kept positive, its step bounded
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
        y, f, df, qv, qc, _ = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, x[2], inv_c)
        if y < 0.0:
            ok = False
    ys[0] = (yb[0] + k[Y_M1] * (x[3] - qb)) * d1
    ys[1] = (yb[1] + k[Y_M2] * (x[3] - qb)) * d2
    ys[2] = (yb[2] + k[Y_M3] * (x[3] - qb)) * d3
    if end:
        load_flow = kn * math.sqrt(max(x[4], 0.0))
        load_p = x[4]
    else:
        load_flow = x[3]
        load_p = x[3] * abs(x[3]) / kn2
    return ok, y, f, df, qv, qc, load_flow, load_p


@njit(cache=True)
def lossy_load_step(p, st, h, a1, a2, mode, k, rtol, atol, aux):  # pragma: no cover - compiled
    """Both SDIRK stages of the pump and a load line with losses; the new loss states go to ``aux``.

    Returns what :func:`full_step`'s load branch forms: (ok, y1, f1, y2, f2, df2, qv1, qv2, qc1, qc2, pa1, pa2,
    ql1, ql2, pl1, pl2, V_A, Q, V_B, error ratio of the load side).
    """
    gh = GAMMA * h
    b1 = 1.0 - GAMMA
    va, q, vb = st[S_VA], st[S_Q], st[S_VB]
    pa0 = st[S_PA]
    ptol = 1e-3 * (atol + rtol * pa0)
    qtol = 1e-3 * rtol * (abs(q) + k[PUMP_FLOW])
    # aux carries the scratch after the returned states: guess, x1, x2 (7 each), yb, ys1, ys2, yb2 (3 each), and
    # the stages' 4 x 7 work rows
    guess, x1, x2 = aux[9:16], aux[16:23], aux[23:30]
    yb, ys1, ys2, yb2 = aux[30:33], aux[33:36], aux[36:39], aux[39:42]
    work = aux[42:70].reshape((4, 7))
    guess[0], guess[1], guess[2], guess[3] = st[S_PGA], st[S_QPA], pa0, q
    guess[4], guess[5], guess[6] = st[S_PB], st[S_QPB], st[S_PGB]
    yb[0], yb[1], yb[2] = st[S_Y1], st[S_Y2], st[S_Y3]
    vga, qpa, vgb, qpb = st[S_VGA], st[S_QPA], st[S_VGB], st[S_QPB]
    ok, y1, f1, _, qv1, qc1, ql1, pl1 = lossy_load_stage(
        p, va, q, vb, yb, vga, qpa, vgb, qpb, gh, a1, mode, guess, k, ptol, qtol, x1, ys1, work)
    if not ok:
        return False, y1, f1, 0.0, 0.0, 0.0, qv1, 0.0, qc1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, va, q, vb, 0.0
    # stage rates: dV_A = qc - Q, dQ from the stage, dV_B = Q - load flow, dV_g = Q_p, dQ_p, dy
    dva1 = qc1 - x1[3]
    dq1 = (x1[3] - q) / gh
    dvb1 = x1[3] - ql1 if k[HAS_END] != 0.0 else 0.0
    dvga1 = x1[1]
    dvgb1 = x1[5] if k[HAS_END] != 0.0 else 0.0
    dqpa1 = (x1[1] - qpa) / gh
    dqpb1 = (x1[5] - qpb) / gh
    for i in range(3):
        yb2[i] = yb[i] + b1 * h * ((ys1[i] - yb[i]) / gh)
    ok, y2, f2, df2, qv2, qc2, ql2, pl2 = lossy_load_stage(
        p + b1 * h * f1, va + b1 * h * dva1, q + b1 * h * dq1, vb + b1 * h * dvb1, yb2, vga + b1 * h * dvga1,
        qpa + b1 * h * dqpa1, vgb + b1 * h * dvgb1, qpb + b1 * h * dqpb1, gh, a2, mode, x1, k, ptol, qtol, x2, ys2,
        work)
    if not ok:
        return False, y1, f1, y2, f2, df2, qv1, qv2, qc1, qc2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, va, q, vb, 0.0
    dva2 = qc2 - x2[3]
    dq2 = (x2[3] - (q + b1 * h * dq1)) / gh
    dvb2 = x2[3] - ql2 if k[HAS_END] != 0.0 else 0.0
    dvga2 = x2[1]
    dvgb2 = x2[5] if k[HAS_END] != 0.0 else 0.0
    va_new = va + h * (b1 * dva1 + GAMMA * dva2)
    q_new = q + h * (b1 * dq1 + GAMMA * dq2)
    vb_new = vb + h * (b1 * dvb1 + GAMMA * dvb2) if k[HAS_END] != 0.0 else vb
    vga_new = vga + h * (b1 * dvga1 + GAMMA * dvga2)
    vgb_new = vgb + h * (b1 * dvgb1 + GAMMA * dvgb2)
    flow_scale = rtol * (abs(q_new) + k[PUMP_FLOW])
    ratio = max(abs(h * b1 * (dva1 - dva2)) / (node_compliance(x2[2], k) * (atol + rtol * x2[2])),
                abs(h * b1 * (dq1 - dq2)) / flow_scale,
                abs(h * b1 * (dvga1 - dvga2)) / (gas_node(x2[0], k[ACC_V0], k[ACC_P0], k[ACC_N], k[C_PORT_A])[1]
                                                 * (atol + rtol * x2[0])))
    if k[PORT_I_A] > 0.0:
        ratio = max(ratio, abs(h * b1 * (dqpa1 - (x2[1] - (qpa + b1 * h * dqpa1)) / gh)) / flow_scale)
    if k[UNSTEADY] != 0.0:
        for i in range(3):
            dy1 = (ys1[i] - yb[i]) / gh
            dy2 = (ys2[i] - yb2[i]) / gh
            ratio = max(ratio, abs(h * b1 * (dy1 - dy2)) / (rtol * (abs(ys2[i]) + k[Y_M1 + i] * k[PUMP_FLOW])))
    if k[HAS_END] != 0.0:
        c_gas_b = gas_node(x2[6], k[END_V0], k[END_P0], k[ACC_N], k[C_PORT_B])[1]
        ratio = max(ratio, abs(h * b1 * (dvb1 - dvb2)) / ((k[C_END] + c_gas_b) * (atol + rtol * x2[4])),
                    abs(h * b1 * (dvgb1 - dvgb2)) / (c_gas_b * (atol + rtol * x2[6])))
        if k[PORT_I_B] > 0.0:
            ratio = max(ratio, abs(h * b1 * (dqpb1 - (x2[5] - (qpb + b1 * h * dqpb1)) / gh)) / flow_scale)
    aux[0], aux[1], aux[2] = ys2[0], ys2[1], ys2[2]
    aux[3], aux[4], aux[5] = vga_new, x2[0], x2[1]
    aux[6], aux[7], aux[8] = vgb_new, x2[6], x2[5]
    return (True, y1, f1, y2, f2, df2, qv1, qv2, qc1, qc2, x1[2], x2[2], ql1, ql2, pl1, pl2, va_new, q_new, vb_new,
            ratio)
