"""Indices of the full plant's constants, state, statistics and records, and the gas law of its load nodes.

:mod:`pwmctl.rig.kernel` re-exports every name here (``kernel.S_VA`` is the plant's index API).
"""

from __future__ import annotations

from numba import njit

# Indices of the constants vector.
TRAVEL, DIAMOND, CYCLES_PER_REV, ORIFICE_GAIN, INV_C, CHECK_G, LOAD_P, PUMP_FLOW, LEAK, VALVE_SPEED = range(10)
HAS_SLEEVE, MASS, DAMPING, KP, KD, FORCE_MAX, K_STOP, C_STOP, X_MAX = range(10, 19)
HAS_LOAD, ACC_V0, ACC_P0, ACC_N, C_LINE, INERTANCE, NEEDLE_GAIN = range(19, 26)
HAS_END, END_V0, END_P0, C_END = range(26, 30)  # the optional accumulator node at the needle valve's end
# The load line's losses (issue 19; all 0 for the lossless line, which then runs the code it always ran):
# the line's steady friction (laminar resistance, Reynolds number per unit flow), Trikha's frequency-dependent
# friction (weights m_i and rates n_i nu/r^2 of the three exponentials), and each accumulator's port
# (laminar resistance, turbulent coefficient dp = K_T Q|Q|, inertance, and the port's oil compliance, which the
# gas node keeps below its precharge).
(HAS_LOSSES, LINE_R, LINE_RE_PER_FLOW, UNSTEADY, Y_M1, Y_M2, Y_M3, Y_A1, Y_A2, Y_A3,
 PORT_R_A, PORT_KT_A, PORT_I_A, C_PORT_A, PORT_R_B, PORT_KT_B, PORT_I_B, C_PORT_B, HAS_PORTS, N_SEGMENTS,
 CHAIN, C_NODE_A) = range(30, 52)
# N_SEGMENTS: the line's lumped segments (1: today's lumping, the line's oil at the check valve's node; more: pi
# segments, half a segment's oil at each end); CHAIN: the load side is solved as a chain (ports, or segments);
# C_NODE_A: with segments, the compliance of the check valve's node beside its half segment (its outlet's oil).
N_CONST = 52
MAX_SEGMENTS = 8
N_LOSSLESS_CONST = 30  # the constants of the lossless plant
N_C_CONST = Y_A3 + 1  # the ones the exported C reads: the lossless plant's and the line's friction

# State vector.
# S_PA and S_PB: the node pressures belonging to the stored volumes S_VA and S_VB. With the losses on, S_VA and
# S_VB are the oil stored on each side of the line, the accumulator's share included (their rates are the
# lossless model's: check valve flow - line flow, line flow - load flow), S_VGA and S_VGB the accumulators'
# shares, S_PGA and S_PGB the pressures behind the ports, S_QPA and S_QPB the port flows into the accumulators,
# and S_Y1..S_Y3 the frequency-dependent friction's states (flows [m^3/s]: y_i' = -a_i y_i + m_i Q').
S_P, S_VA, S_Q, S_X, S_V, S_ANGLE, S_MODE, S_PA, S_VB, S_PB = range(10)
S_Y1, S_Y2, S_Y3, S_VGA, S_PGA, S_QPA, S_VGB, S_PGB, S_QPB = range(10, 19)
# With segments: the flows of segments 2.., the oil of the inner nodes 1.. (S_VB holds all of the line's side
# downstream of segment 1: inner nodes, the end node and its accumulator), and segments 2..'s friction states.
S_QSEG = 19
S_VSEG = S_QSEG + MAX_SEGMENTS - 1
S_YSEG = S_VSEG + MAX_SEGMENTS - 1
N_STATE = S_YSEG + 3 * (MAX_SEGMENTS - 1)
N_LOSSLESS_STATE = 10  # the lossless plant's states (the rest stay 0)
N_C_STATE = S_Y3 + 1  # the ones the exported C keeps: the lossless plant's and the friction's
N_LOSS_STATES = N_STATE - S_Y1  # S_Y1 .. the end, the ones full_step returns in its ``aux`` argument (first)
N_CHAIN = 2 * MAX_SEGMENTS + 5  # the chain's unknowns at most
N_AUX = N_LOSS_STATES + 12 + 13 * N_CHAIN + 17 * MAX_SEGMENTS  # the loss states, then the chain's scratch

# Per-cycle statistics.
(F_DURATION, F_VALVE_VOLUME, F_CHECK_VOLUME, F_LOAD_VOLUME, F_LEAK_VOLUME, F_PUMP_VOLUME, F_INT_P, F_VALVE_ENERGY,
 F_CHECK_ENERGY, F_LOAD_ENERGY, F_PUMP_ENERGY, F_INT_PA, F_INT_X, F_P_START, F_P_END, F_VA_START, F_VA_END,
 F_P_MAX, F_P_MIN, F_PA_MAX, F_PA_MIN, F_Q_MAX, F_Q_MIN, F_STEPS, F_REJECTED, F_EVENTS, F_CYCLE,
 F_INT_PLOAD, F_VB_START, F_VB_END) = range(30)
N_FULL_STATS = 30
# F_LOAD_VOLUME, F_Q_MAX/MIN, F_LOAD_ENERGY and F_INT_PLOAD are taken at the load itself: the needle valve (its
# flow and inlet pressure), or with a constant load pressure the check valve's flow at PL. F_INT_PA is the
# pressure just downstream of the check valve.

# Recorded columns.
R_T, R_P, R_AREA, R_QV, R_QC, R_Q, R_PA, R_X, R_PLOAD = range(9)  # R_Q: load flow; R_PLOAD: load pressure
N_REC = 9


@njit(cache=True, inline="always")
def node_volume(pa, k):  # pragma: no cover - compiled
    """Oil stored at the load node: line compliance plus the accumulator above its precharge (p*V^n = const)."""
    v = k[C_LINE] * pa
    if pa > k[ACC_P0] and k[ACC_V0] > 0.0:
        v += k[ACC_V0] * (1.0 - (k[ACC_P0] / pa) ** (1.0 / k[ACC_N]))
    return v


@njit(cache=True, inline="always")
def gas_node(p, v0, p0, n, c_fixed):  # pragma: no cover - compiled
    """Return the stored oil and compliance of a node: fixed compliance plus an accumulator (p*V^n = const)."""
    v = c_fixed * p
    c = c_fixed
    if p > p0 and v0 > 0.0:
        ratio = (p0 / p) ** (1.0 / n)
        v += v0 * (1.0 - ratio)
        c += v0 / (n * p) * ratio
    return v, c


@njit(cache=True, inline="always")
def node_volume_compliance(pa, k):  # pragma: no cover - compiled
    """Both :func:`node_volume` and :func:`node_compliance` of the check valve's node, with one power."""
    return gas_node(pa, k[ACC_V0], k[ACC_P0], k[ACC_N], k[C_LINE])


@njit(cache=True, inline="always")
def end_volume_compliance(pb, k):  # pragma: no cover - compiled
    """Return the stored oil and compliance of the node at the needle valve's end of the line."""
    return gas_node(pb, k[END_V0], k[END_P0], k[ACC_N], k[C_END])


@njit(cache=True, inline="always")
def node_compliance(pa, k):  # pragma: no cover - compiled
    """dV/dP of the load node [m^3/Pa]."""
    c = k[C_LINE]
    if pa > k[ACC_P0] and k[ACC_V0] > 0.0:
        c += k[ACC_V0] / (k[ACC_N] * pa) * (k[ACC_P0] / pa) ** (1.0 / k[ACC_N])
    return c


@njit(cache=True)
def node_pressure(volume, k, guess):  # pragma: no cover - compiled
    """Invert :func:`node_volume` (monotone) by safeguarded Newton."""
    return gas_node_pressure(volume, k[ACC_V0], k[ACC_P0], k[ACC_N], k[C_LINE], guess)


@njit(cache=True)
def gas_node_pressure(volume, v0, p0, n, c_fixed, guess):  # pragma: no cover - compiled
    """Invert :func:`gas_node` (monotone in p) by safeguarded Newton."""
    if volume <= c_fixed * p0 or v0 <= 0.0:
        return volume / c_fixed
    lo = p0
    hi = max(guess, lo) * 1.01 + 1.0
    while gas_node(hi, v0, p0, n, c_fixed)[0] < volume:
        hi *= 2.0
    p = min(max(guess, lo), hi)
    for _ in range(100):
        vol, comp = gas_node(p, v0, p0, n, c_fixed)
        r = vol - volume
        if r > 0.0:
            hi = p
        else:
            lo = p
        p_new = p - r / comp
        if not (lo < p_new < hi):
            p_new = 0.5 * (lo + hi)
        if abs(p_new - p) <= 1e-14 * p:
            return p_new
        p = p_new
    return p
