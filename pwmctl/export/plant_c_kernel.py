"""The C99 text of the full plant's integrator: :mod:`pwmctl.rig.kernel` written out, function for function.

:mod:`pwmctl.export.plant_c` puts the constants, the index macros and the API around it. Every expression keeps
the Python's order of operations (C and Python share the precedence and the left-to-right grouping of ``+ - * /``;
``**`` is libm's ``pow``, ``math.sqrt`` is ``sqrt``, and ``max(a, b)``/``min(a, b)`` are written as numba
evaluates them), so with ``-ffp-contract=off`` the C takes the kernel's steps to the last bit wherever libm's
``pow`` agrees with the one numba calls (the same glibc on one machine).
"""

from __future__ import annotations

#: The static functions of ``pwmctl_plant.c``: need the index macros, ``GAMMA``, ``SQRT2`` and ``TWO_PI``; the
#: constants vector ``K`` is an argument (the call's: the preset's with the inputs' speeds and needle).
KERNEL_C = r"""
static double max2(double a, double b)
{
    return b > a ? b : a; /* Python's max(a, b): the first unless the second is larger */
}

static double min2(double a, double b)
{
    return b < a ? b : a;
}

/* Step-size change from an error ratio (pwmctl.valve.integrator.step_factor). */
static double step_factor(double ratio)
{
    if (!isfinite(ratio)) {
        return 0.2;
    }
    if (ratio < 1e-8) {
        return 4.0;
    }
    return min2(4.0, max2(0.2, 0.9 / sqrt(ratio)));
}

typedef struct {
    double y, f, df, qv, qc, dydc;
} pump_out;

/* One implicit stage Y = base + hg*f(Y) of Eq. 3.22, exactly: a quadratic in u = sqrt(Y)
   (pwmctl.valve.integrator.pump_stage). y = -1 when no non-negative stage exists. */
static pump_out pump_stage(double base, double hg, double area, double mode, double qp, double leak, double kv,
                           double gc, double pl, double inv_c)
{
    pump_out o = {-1.0, 0.0, 0.0, 0.0, 0.0, 0.0};
    const double a = 1.0 + hg * (mode * gc + leak) * inv_c;
    const double b = hg * kv * area * inv_c;
    const double c = base + hg * (qp + mode * gc * pl) * inv_c;
    double u;
    if (!(c > 0.0)) {
        return o;
    }
    u = 2.0 * c / (b + sqrt(b * b + 4.0 * a * c));
    o.y = u * u;
    o.qv = kv * area * u;
    o.qc = mode * gc * (o.y - pl);
    o.f = (qp - leak * o.y - o.qv - o.qc) * inv_c;
    o.df = -(0.5 * kv * area / u + mode * gc + leak) * inv_c;
    o.dydc = 2.0 * u / (2.0 * a * u + b);
    return o;
}

/* Porting area A(s, x) of the two diamond holes, Eqs. 3.12-3.21 in compact form (pwmctl.valve.porting). */
static double porting_area(double s, double x, double w)
{
    double a = s / SQRT2, b;
    if (a < 0.0) {
        a = 0.0;
    } else if (a > w) {
        a = w;
    }
    b = (2.0 * x - s) / SQRT2;
    if (b < 0.0) {
        b = 0.0;
    } else if (b > w) {
        b = w;
    }
    return 2.0 * a * b;
}

/* Stored oil and compliance of a node: fixed compliance plus an accumulator (p*V^n = const). */
static void gas_node(double p, double v0, double p0, double n, double c_fixed, double *vol, double *comp)
{
    double v = c_fixed * p, c = c_fixed;
    if (p > p0 && v0 > 0.0) {
        const double ratio = pow(p0 / p, 1.0 / n);
        v += v0 * (1.0 - ratio);
        c += v0 / (n * p) * ratio;
    }
    *vol = v;
    *comp = c;
}

/* Invert gas_node (monotone in p) by safeguarded Newton. The bracket's doubling stops at infinity (the Python
   loops there only for a node without fixed compliance, which no plant has). */
static double gas_node_pressure(double volume, double v0, double p0, double n, double c_fixed, double guess)
{
    double lo, hi, p, vol, comp;
    int i;
    if (volume <= c_fixed * p0 || v0 <= 0.0) {
        return volume / c_fixed;
    }
    lo = p0;
    hi = max2(guess, lo) * 1.01 + 1.0;
    for (;;) {
        gas_node(hi, v0, p0, n, c_fixed, &vol, &comp);
        if (!(vol < volume) || !isfinite(hi)) {
            break;
        }
        hi *= 2.0;
    }
    p = min2(max2(guess, lo), hi);
    for (i = 0; i < 100; i++) {
        double r, p_new;
        gas_node(p, v0, p0, n, c_fixed, &vol, &comp);
        r = vol - volume;
        if (r > 0.0) {
            hi = p;
        } else {
            lo = p;
        }
        p_new = p - r / comp;
        if (!(lo < p_new && p_new < hi)) {
            p_new = 0.5 * (lo + hi);
        }
        if (fabs(p_new - p) <= 1e-14 * p) {
            return p_new;
        }
        p = p_new;
    }
    return p;
}

/* Sleeve acceleration and its derivatives in x and v: servo force with its limit, damping, end stops. */
static void sleeve_accel(const double *K, double x, double v, double xc, double *acc, double *dax,
                         double *dav)
{
    double force = K[KP] * (xc - x) - K[KD] * v;
    double dfx = -K[KP], dfv = -K[KD];
    const double m = K[MASS];
    if (force > K[FORCE_MAX]) {
        force = K[FORCE_MAX];
        dfx = 0.0;
        dfv = 0.0;
    } else if (force < -K[FORCE_MAX]) {
        force = -K[FORCE_MAX];
        dfx = 0.0;
        dfv = 0.0;
    }
    force -= K[DAMPING] * v;
    dfv -= K[DAMPING];
    if (x < 0.0) {
        force += -K[K_STOP] * x - K[C_STOP] * v;
        dfx -= K[K_STOP];
        dfv -= K[C_STOP];
    } else if (x > K[X_MAX]) {
        force += -K[K_STOP] * (x - K[X_MAX]) - K[C_STOP] * v;
        dfx -= K[K_STOP];
        dfv -= K[C_STOP];
    }
    *acc = force / m;
    *dax = dfx / m;
    *dav = dfv / m;
}

/* Solve X = xb + hg*V, V = vb + hg*a(X, V): a scalar Newton in V (the equations are piecewise linear). */
static void sleeve_stage(const double *K, double xb, double vb, double hg, double xc, double *x_out,
                         double *v_out, double *a_out)
{
    double v = vb, x, acc, dax, dav;
    int i;
    for (i = 0; i < 60; i++) {
        double g, dg, v_new;
        x = xb + hg * v;
        sleeve_accel(K, x, v, xc, &acc, &dax, &dav);
        g = v - vb - hg * acc;
        dg = 1.0 - hg * (dax * hg + dav);
        v_new = v - g / dg;
        if (fabs(v_new - v) <= 1e-13 * (fabs(v_new) + 1e-6)) {
            v = v_new;
            break;
        }
        v = v_new;
    }
    x = xb + hg * v;
    sleeve_accel(K, x, v, xc, &acc, &dax, &dav);
    *x_out = x;
    *v_out = v;
    *a_out = acc;
}

typedef struct {
    double x1, x2, x_new, v_new, ex, ev, v2;
} sleeve_out;

/* One SDIRK step of the sleeve alone: stage positions, the new state and the error estimate. */
static sleeve_out sleeve_step(const double *K, double x0, double v0, double h, double xc)
{
    const double gh = GAMMA * h;
    sleeve_out o;
    double v1, a1, xb2, vb2, v2, a2;
    if (K[HAS_SLEEVE] == 0.0) {
        o.x1 = x0;
        o.x2 = x0;
        o.x_new = x0;
        o.v_new = 0.0;
        o.ex = 0.0;
        o.ev = 0.0;
        o.v2 = 0.0;
        return o;
    }
    sleeve_stage(K, x0, v0, gh, xc, &o.x1, &v1, &a1);
    xb2 = x0 + (1.0 - GAMMA) * h * v1;
    vb2 = v0 + (1.0 - GAMMA) * h * a1;
    sleeve_stage(K, xb2, vb2, gh, xc, &o.x2, &v2, &a2);
    o.x_new = x0 + h * ((1.0 - GAMMA) * v1 + GAMMA * v2);
    o.v_new = v0 + h * ((1.0 - GAMMA) * a1 + GAMMA * a2);
    o.ex = h * (1.0 - GAMMA) * (v1 - v2);
    o.ev = h * (1.0 - GAMMA) * (a1 - a2);
    o.v2 = v2;
    return o;
}

/* Steady friction drop over the line and its slope in Q (pwmctl.rig.load_losses.line_drop): laminar up to
   Re 2300, Blasius from Re 4000, the Darcy factor blended between them. */
static void line_drop(const double *K, double q, double *drop, double *slope)
{
    const double r = K[LINE_R];
    const double re = fabs(q) * K[LINE_RE_PER_FLOW];
    double blasius, u, w, dw, phi, dphi;
    if (re <= RE_LAMINAR) {
        *drop = r * q;
        *slope = r;
        return;
    }
    blasius = BLASIUS_OVER_LAMINAR * pow(re, 0.75);
    if (re >= RE_TURBULENT) {
        *drop = r * q * blasius;
        *slope = r * 1.75 * blasius;
        return;
    }
    u = (re - RE_LAMINAR) / (RE_TURBULENT - RE_LAMINAR);
    w = u * u * (3.0 - 2.0 * u);
    dw = 6.0 * u * (1.0 - u) / (RE_TURBULENT - RE_LAMINAR);
    phi = 1.0 - w + w * blasius;
    dphi = dw * (blasius - 1.0) + w * 0.75 * blasius / re;
    *drop = r * q * phi;
    *slope = r * (phi + re * dphi);
}

/* The frequency-dependent drop of a stage as y0 + sy (Q - qb), Trikha's states eliminated
   (pwmctl.rig.load_losses.unsteady_drop). */
static void unsteady_drop(const double *K, double y1b, double y2b, double y3b, double hg, double *y0, double *sy)
{
    const double half_r = 0.5 * K[LINE_R];
    const double d1 = 1.0 / (1.0 + hg * K[Y_A1]);
    const double d2 = 1.0 / (1.0 + hg * K[Y_A2]);
    const double d3 = 1.0 / (1.0 + hg * K[Y_A3]);
    *y0 = half_r * (y1b * d1 + y2b * d2 + y3b * d3);
    *sy = half_r * (K[Y_M1] * d1 + K[Y_M2] * d2 + K[Y_M3] * d3);
}

/* Stage 1's friction states from its flow step dq: their rates, and stage 2's bases
   (pwmctl.rig.load_losses.friction_states). */
static void friction_states(const double *K, const double *yb, double dq, double hg, double b1h, double *rates,
                            double *yb2)
{
    int i;
    for (i = 0; i < 3; i++) {
        const double y = (yb[i] + K[Y_M1 + i] * dq) / (1.0 + hg * K[Y_A1 + i]);
        rates[i] = (y - yb[i]) / hg;
        yb2[i] = yb[i] + b1h * rates[i];
    }
}

/* Stage 2's friction states (the step's new ones) and their error ratio (pwmctl.rig.load_losses.friction_error). */
static double friction_error(const double *K, const double *yb2, const double *rates1, double dq, double hg,
                             double b1h, double rtol, double *y_new)
{
    double ratio = 0.0;
    int i;
    for (i = 0; i < 3; i++) {
        const double y = (yb2[i] + K[Y_M1 + i] * dq) / (1.0 + hg * K[Y_A1 + i]);
        const double err = b1h * (rates1[i] - (y - yb2[i]) / hg);
        y_new[i] = y;
        ratio = max2(ratio, fabs(err) / (rtol * (fabs(y) + K[Y_M1 + i] * K[PUMP_FLOW])));
    }
    return ratio;
}

typedef struct {
    int ok;
    double y, f, df, qv, qc, pa, dva, q, dq_dt, pe, dvb, load_flow;
} load_out;

/* A stage of the pump and the load line: Newton on P_A, Q (and P_B with an end node), with P from the
   closed-form pump stage; the Jacobian is tridiagonal (pwmctl.rig.kernel.load_stage). With line friction the
   momentum loses the steady drop and the frequency-dependent one, fy0 + fsy (Q - qb). */
static load_out load_stage(const double *K, double pb, double vab, double qb, double vbb, double hg, double area,
                           double mode, double pa_guess, double q_guess, double pe_guess, double ptol,
                           double qtol, double fy0, double fsy)
{
    const double qp = K[PUMP_FLOW], leak = K[LEAK], kv = K[ORIFICE_GAIN], gc = K[CHECK_G], inv_c = K[INV_C];
    const double inv_i = 1.0 / K[INERTANCE];
    const double kn = K[NEEDLE_GAIN];
    const double kn2 = kn * kn;
    const int end = K[HAS_END] != 0.0;
    const int friction = K[LINE_R] != 0.0;
    const int closed = mode == 0.0;
    double pa = max2(pa_guess, 1.0), q = q_guess, pe = max2(pe_guess, 1.0), drop, ddrop;
    int ok = 1, converged = 0, i;
    pump_out ps = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
    load_out o;
    if (closed) { /* the pump stage does not depend on the load side: solve it once */
        ps = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, pa, inv_c);
        if (ps.y < 0.0) {
            ok = 0;
        }
    }
    for (i = 0; i < 60; i++) {
        double dqc_dpa, vol, comp, r1, a1, b1, r2, d_pa, d_q, d_pe, pa_new, pe_new;
        int done;
        if (!ok) {
            break;
        }
        if (!closed) {
            ps = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, pa, inv_c);
            if (ps.y < 0.0) {
                ok = 0;
                break;
            }
        }
        dqc_dpa = mode * gc * (ps.dydc * hg * mode * gc * inv_c - 1.0);
        gas_node(pa, K[ACC_V0], K[ACC_P0], K[ACC_N], K[C_LINE], &vol, &comp);
        r1 = vol - vab - hg * (ps.qc - q);
        a1 = comp - hg * dqc_dpa;
        b1 = hg;
        if (end) {
            const double root = sqrt(max2(pe, 0.0));
            double vol_e, comp_e, c2, a2, b2, r3, c3, a3, w, a2p, r2p, w3, a3p, r3p;
            gas_node(pe, K[END_V0], K[END_P0], K[ACC_N], K[C_END], &vol_e, &comp_e);
            if (friction) {
                line_drop(K, q, &drop, &ddrop);
                r2 = q - qb - hg * (pa - pe - drop - (fy0 + fsy * (q - qb))) * inv_i;
                a2 = 1.0 + hg * (ddrop + fsy) * inv_i;
            } else {
                r2 = q - qb - hg * (pa - pe) * inv_i;
                a2 = 1.0;
            }
            c2 = -hg * inv_i;
            b2 = hg * inv_i;
            r3 = vol_e - vbb - hg * (q - kn * root);
            c3 = -hg;
            a3 = comp_e + hg * 0.5 * kn / max2(root, 1e-3);
            /* Thomas elimination of J*delta = -r */
            w = c2 / a1;
            a2p = a2 - w * b1;
            r2p = -r2 + w * r1;
            w3 = c3 / a2p;
            a3p = a3 - w3 * b2;
            r3p = -r3 - w3 * r2p;
            d_pe = r3p / a3p;
            d_q = (r2p - b2 * d_pe) / a2p;
            d_pa = (-r1 - b1 * d_q) / a1;
        } else {
            double j21, j22, det;
            if (friction) {
                line_drop(K, q, &drop, &ddrop);
                r2 = q - qb - hg * (pa - q * fabs(q) / kn2 - drop - (fy0 + fsy * (q - qb))) * inv_i;
                j22 = 1.0 + hg * (2.0 * fabs(q) / kn2 + ddrop + fsy) * inv_i;
            } else {
                r2 = q - qb - hg * (pa - q * fabs(q) / kn2) * inv_i;
                j22 = 1.0 + hg * 2.0 * fabs(q) / kn2 * inv_i;
            }
            j21 = -hg * inv_i;
            det = a1 * j22 - b1 * j21;
            d_pa = -(r1 * j22 - b1 * r2) / det;
            d_q = -(a1 * r2 - j21 * r1) / det;
            d_pe = 0.0;
        }
        pa_new = pa + d_pa;
        if (pa_new <= 0.0) {
            pa_new = 0.5 * pa;
        }
        pe_new = pe + d_pe;
        if (pe_new <= 0.0) {
            pe_new = 0.5 * pe;
        }
        q += d_q;
        done = fabs(pa_new - pa) <= ptol && fabs(d_q) <= qtol && fabs(pe_new - pe) <= ptol;
        pa = pa_new;
        pe = pe_new;
        if (done) {
            converged = 1;
            break;
        }
    }
    if (!converged) {
        ok = 0; /* the caller rejects the step and shortens it */
    }
    if (!closed) {
        ps = pump_stage(pb, hg, area, mode, qp, leak, kv, gc, pa, inv_c);
        if (ps.y < 0.0) {
            ok = 0;
        }
    }
    o.ok = ok;
    o.y = ps.y;
    o.f = ps.f;
    o.df = ps.df;
    o.qv = ps.qv;
    o.qc = ps.qc;
    o.pa = pa;
    o.dva = ps.qc - q;
    o.q = q;
    if (end) {
        o.load_flow = kn * sqrt(max2(pe, 0.0));
        o.dq_dt = (pa - pe) * inv_i;
        o.dvb = q - o.load_flow;
        o.pe = pe;
    } else {
        o.load_flow = q;
        o.pe = q * fabs(q) / kn2; /* the needle valve's inlet pressure: its drop to tank */
        o.dq_dt = (pa - q * fabs(q) / kn2) * inv_i;
        o.dvb = 0.0;
    }
    if (friction) {
        line_drop(K, q, &drop, &ddrop);
        o.dq_dt -= (drop + fy0 + fsy * (q - qb)) * inv_i;
    }
    return o;
}

/* The stage values a step hands back, as pwmctl.rig.kernel.full_step's tuple. */
enum { G_Y1, G_Y2, G_QV1, G_QV2, G_QC1, G_QC2, G_QL1, G_QL2, G_PA1, G_PA2, G_AREA, G_PL1, G_PL2, N_STAGE };

typedef struct {
    double p, va, q, vb, x, v, ratio;
    double stage[N_STAGE];
    double y[3]; /* the friction states after the step (with the frequency-dependent friction) */
} step_out;

/* One step of the full plant from st at time t (pwmctl.rig.kernel.full_step); ratio = inf: no valid stage. */
static step_out full_step(const double *K, double t, const double *st, double h, double s_origin,
                          double t_origin, double v_shaft, double xc, double rtol, double atol)
{
    const double gh = GAMMA * h, b1 = 1.0 - GAMMA;
    const double p = st[S_P], va = st[S_VA], q = st[S_Q], vb = st[S_VB], x = st[S_X], v = st[S_V];
    const double mode = st[S_MODE];
    const double xcap = 0.5 * K[TRAVEL];
    sleeve_out sl = sleeve_step(K, x, v, h, xc);
    double a1, a2, f1, f2, df2, y1, y2, qv1, qv2, qc1, qc2, ql1, ql2, pa1, pa2, pl1, pl2, ratio_load, err;
    double flow_scale, ratio;
    step_out o;
    int i;
    o.p = p;
    o.va = va;
    o.q = q;
    o.vb = vb;
    o.x = x;
    o.v = v;
    o.ratio = INFINITY;
    for (i = 0; i < N_STAGE; i++) {
        o.stage[i] = 0.0;
    }
    for (i = 0; i < 3; i++) {
        o.y[i] = st[S_Y1 + i];
    }
    if (K[HAS_SLEEVE] == 0.0) {
        sl.x_new = x;
        sl.v_new = 0.0;
    }
    a1 = porting_area(s_origin + (t + gh - t_origin) * v_shaft, min2(max2(sl.x1, 0.0), xcap), K[DIAMOND]);
    a2 = porting_area(s_origin + (t + h - t_origin) * v_shaft, min2(max2(sl.x2, 0.0), xcap), K[DIAMOND]);
    if (K[HAS_LOAD] == 0.0) {
        const double pl = K[LOAD_P];
        pump_out s1, s2;
        s1 = pump_stage(p, gh, a1, mode, K[PUMP_FLOW], K[LEAK], K[ORIFICE_GAIN], K[CHECK_G], pl, K[INV_C]);
        if (s1.y < 0.0) {
            return o;
        }
        s2 = pump_stage(p + b1 * h * s1.f, gh, a2, mode, K[PUMP_FLOW], K[LEAK], K[ORIFICE_GAIN], K[CHECK_G], pl,
                        K[INV_C]);
        if (s2.y < 0.0) {
            return o;
        }
        y1 = s1.y;
        f1 = s1.f;
        qv1 = s1.qv;
        qc1 = s1.qc;
        y2 = s2.y;
        f2 = s2.f;
        df2 = s2.df;
        qv2 = s2.qv;
        qc2 = s2.qc;
        pa1 = pl;
        pa2 = pl;
        pl1 = pl;
        pl2 = pl;
        ql1 = qc1;
        ql2 = qc2;
        o.va = va;
        o.q = qc2;
        ratio_load = 0.0;
    } else {
        const double pa0 = st[S_PA];
        const double ptol = 1e-3 * (atol + rtol * pa0);
        const double qtol = 1e-3 * rtol * (fabs(q) + K[PUMP_FLOW]);
        const int unsteady = K[UNSTEADY] != 0.0;
        double vol, comp, e_va, e_q, fy0 = 0.0, fsy = 0.0, rates[3] = {0.0, 0.0, 0.0}, yb2[3] = {0.0, 0.0, 0.0};
        load_out l1, l2;
        if (unsteady) {
            unsteady_drop(K, st[S_Y1], st[S_Y2], st[S_Y3], gh, &fy0, &fsy);
        }
        l1 = load_stage(K, p, va, q, vb, gh, a1, mode, pa0, q, st[S_PB], ptol, qtol, fy0, fsy);
        if (!l1.ok) {
            return o;
        }
        if (unsteady) { /* stage 1's friction states, and stage 2's bases */
            friction_states(K, st + S_Y1, l1.q - q, gh, b1 * h, rates, yb2);
            unsteady_drop(K, yb2[0], yb2[1], yb2[2], gh, &fy0, &fsy);
        }
        l2 = load_stage(K, p + b1 * h * l1.f, va + b1 * h * l1.dva, q + b1 * h * l1.dq_dt, vb + b1 * h * l1.dvb,
                        gh, a2, mode, l1.pa, l1.q, l1.pe, ptol, qtol, fy0, fsy);
        if (!l2.ok) {
            return o;
        }
        y1 = l1.y;
        f1 = l1.f;
        qv1 = l1.qv;
        qc1 = l1.qc;
        pa1 = l1.pa;
        pl1 = l1.pe;
        ql1 = l1.load_flow;
        y2 = l2.y;
        f2 = l2.f;
        df2 = l2.df;
        qv2 = l2.qv;
        qc2 = l2.qc;
        pa2 = l2.pa;
        pl2 = l2.pe;
        ql2 = l2.load_flow;
        o.va = va + h * (b1 * l1.dva + GAMMA * l2.dva);
        o.q = q + h * (b1 * l1.dq_dt + GAMMA * l2.dq_dt);
        e_va = h * b1 * (l1.dva - l2.dva);
        e_q = h * b1 * (l1.dq_dt - l2.dq_dt);
        gas_node(pa2, K[ACC_V0], K[ACC_P0], K[ACC_N], K[C_LINE], &vol, &comp);
        ratio_load = max2(fabs(e_va) / (comp * (atol + rtol * pa2)), fabs(e_q) / (rtol * (fabs(o.q) + K[PUMP_FLOW])));
        if (unsteady) { /* stage 2's friction states are the new ones; their error against stage 1's rates */
            ratio_load = max2(ratio_load, friction_error(K, yb2, rates, l2.q - (q + b1 * h * l1.dq_dt), gh, b1 * h,
                                                         rtol, o.y));
        }
        if (K[HAS_END] != 0.0) {
            double e_vb;
            o.vb = vb + h * (b1 * l1.dvb + GAMMA * l2.dvb);
            e_vb = h * b1 * (l1.dvb - l2.dvb);
            gas_node(pl2, K[END_V0], K[END_P0], K[ACC_N], K[C_END], &vol, &comp);
            ratio_load = max2(ratio_load, fabs(e_vb) / (comp * (atol + rtol * pl2)));
        }
    }
    o.p = p + h * (b1 * f1 + GAMMA * f2);
    err = h * b1 * (f1 - f2);
    flow_scale = rtol * K[PUMP_FLOW] * K[INV_C] / max2(-df2, 1.0e-300);
    ratio = fabs(err) / min2(atol + rtol * max2(fabs(p), fabs(o.p)), flow_scale);
    if (ratio_load > ratio) {
        ratio = ratio_load;
    }
    if (K[HAS_SLEEVE] != 0.0) {
        const double xs = rtol * K[X_MAX];
        const double r_sleeve = max2(fabs(sl.ex) / xs, fabs(sl.ev) / (xs * sqrt(K[KP] / K[MASS]) + 1e-300));
        if (r_sleeve > ratio) {
            ratio = r_sleeve;
        }
    }
    o.x = sl.x_new;
    o.v = sl.v_new;
    o.ratio = ratio;
    o.stage[G_Y1] = y1;
    o.stage[G_Y2] = y2;
    o.stage[G_QV1] = qv1;
    o.stage[G_QV2] = qv2;
    o.stage[G_QC1] = qc1;
    o.stage[G_QC2] = qc2;
    o.stage[G_QL1] = ql1;
    o.stage[G_QL2] = ql2;
    o.stage[G_PA1] = pa1;
    o.stage[G_PA2] = pa2;
    o.stage[G_AREA] = a2;
    o.stage[G_PL1] = pl1;
    o.stage[G_PL2] = pl2;
    return o;
}

/* The two porting kinks that move with the sleeve: s - (2x - d) and s - 2x. */
static void kink(double s, double x, double d, double *ga, double *gb)
{
    *ga = s - (2.0 * x - d);
    *gb = s - 2.0 * x;
}

static void sort_small(double *values, int n)
{
    int i, j;
    for (i = 1; i < n; i++) {
        const double v = values[i];
        j = i - 1;
        while (j >= 0 && values[j] > v) {
            values[j + 1] = values[j];
            j--;
        }
        values[j + 1] = v;
    }
}
"""

