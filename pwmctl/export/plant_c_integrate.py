"""The C99 text of :func:`pwmctl.rig.kernel.integrate_full`: the step loop, its events and the cycle bookkeeping.

Its helpers are :data:`pwmctl.export.plant_c_kernel.KERNEL_C`'s; the expressions keep the kernel's order of
operations, as there.
"""

from __future__ import annotations

#: The integrator (pwmctl.rig.kernel.integrate_full) and the cycle bookkeeping; needs ``pwmctl_plant_state``.
INTEGRATE_C = r"""
/* One row of the kernel's statistics: the part of a cycle inside one call. */
typedef struct {
    double duration, valve, check, load, leak, pump, int_p, int_pload, int_x, steps, rejected, events;
    double load_energy, pump_energy, q_max, q_min; /* F_LOAD_ENERGY, F_PUMP_ENERGY, F_Q_MAX, F_Q_MIN */
} fragment;

/* A fragment before its first step, as the kernel's row starts (its extremes at -+1e300). */
static void fragment_start(fragment *f)
{
    memset(f, 0, sizeof *f);
    f->q_max = -1e300;
    f->q_min = 1e300;
}

/* Log the open cycle (its means) and close it. */
static void close_cycle(pwmctl_plant_state *w)
{
    pwmctl_plant_cycle c;
    if (!w->cycle_open) {
        return;
    }
    w->cycle_open = 0;
    if (!(w->cycle_duration > 0.0)) {
        return;
    }
    c.index = w->cycle_index;
    c.duration = w->cycle_duration;
    c.mean_load_flow = w->cycle_load_volume / w->cycle_duration;
    c.mean_load_pressure = w->cycle_int_load_pressure / w->cycle_duration;
    c.mean_pump_pressure = w->cycle_int_pump_pressure / w->cycle_duration;
    c.mean_sleeve_position = w->cycle_int_sleeve_position / w->cycle_duration;
    c.load_volume = w->cycle_load_volume;
    c.load_energy = w->cycle_load_energy;
    c.pump_energy = w->cycle_pump_energy;
    c.q_max = w->cycle_q_max;
    c.q_min = w->cycle_q_min;
    w->last_cycle = c;
    w->cycles_completed += 1.0;
    if (w->cycle_log != NULL && w->cycle_log_count < w->cycle_log_capacity) {
        w->cycle_log[w->cycle_log_count] = c;
        w->cycle_log_count++;
    }
}

/* A row of cycle `cyc` begins: a different cycle index closes the open one (rows of one cycle from several
   calls add up, as pwmctl.rig.plant.FullTrajectory.cycles merges them). */
static void open_cycle(pwmctl_plant_state *w, double cyc)
{
    if (w->cycle_open && w->cycle_index != cyc) {
        close_cycle(w);
    }
    if (!w->cycle_open) {
        w->cycle_open = 1;
        w->cycle_index = cyc;
        w->cycle_duration = 0.0;
        w->cycle_load_volume = 0.0;
        w->cycle_int_load_pressure = 0.0;
        w->cycle_int_pump_pressure = 0.0;
        w->cycle_int_sleeve_position = 0.0;
        w->cycle_load_energy = 0.0;
        w->cycle_pump_energy = 0.0;
        w->cycle_q_max = -1e300;
        w->cycle_q_min = 1e300;
    }
}

/* A fragment into its cycle (the rows of one cycle add up in order, their extremes by max and min, as
   FullTrajectory.cycles merges them), the totals and the call: its sums as numpy sums the call's table. */
static void add_fragment(pwmctl_plant_state *w, const fragment *fs, fragment *call, pairwise *sums)
{
    const double row[PW_COLS] = {fs->duration, fs->load, fs->int_pload, fs->int_p, fs->int_x};
    pw_add(sums, row);
    w->cycle_load_energy += fs->load_energy;
    w->cycle_pump_energy += fs->pump_energy;
    w->cycle_q_max = max2(w->cycle_q_max, fs->q_max);
    w->cycle_q_min = min2(w->cycle_q_min, fs->q_min);
    w->cycle_duration += fs->duration;
    w->cycle_load_volume += fs->load;
    w->cycle_int_load_pressure += fs->int_pload;
    w->cycle_int_pump_pressure += fs->int_p;
    w->cycle_int_sleeve_position += fs->int_x;
    w->pumped_volume += fs->pump;
    w->leaked_volume += fs->leak;
    w->valve_volume += fs->valve;
    w->check_volume += fs->check;
    w->delivered_volume += fs->load;
    call->steps += fs->steps;
    call->rejected += fs->rejected;
    call->events += fs->events;
}

/* The kernel's record at t0: load flow, load pressure and check-valve outlet pressure of the state. */
static void state_outputs(const double *K, pwmctl_plant_state *w, const double *st)
{
    const double pa = st[S_PA];
    if (K[HAS_LOAD] == 0.0) {
        w->load_flow = st[S_MODE] * K[CHECK_G] * (st[S_P] - pa);
        w->load_pressure = pa;
    } else if (K[HAS_END] != 0.0) {
        w->load_flow = K[NEEDLE_GAIN] * sqrt(max2(st[S_PB], 0.0));
        w->load_pressure = st[S_PB];
    } else {
        w->load_flow = st[S_Q];
        w->load_pressure = st[S_Q] * fabs(st[S_Q]) / (K[NEEDLE_GAIN] * K[NEEDLE_GAIN]);
    }
    w->check_outlet_pressure = pa;
}

/* pwmctl.rig.kernel.integrate_full from st at t0 to t_end with the sleeve command xc held: the breakpoint-aware
   two-stage SDIRK, its step control, and the events (moving porting kinks, check-valve switching). */
static int integrate(const double *K, pwmctl_plant_state *w, double *st, double t0, double t_end, double xc,
                     fragment *call, pairwise *sums)
{
    const double rtol = w->rtol, atol = w->atol;
    const double fixed = w->fixed_step; /* 0: adaptive */
    const double v_shaft = K[TRAVEL] * K[VALVE_SPEED] * K[CYCLES_PER_REV] / TWO_PI; /* porting travel speed */
    const double cycle_angle = TWO_PI / K[CYCLES_PER_REV];
    const double d = K[DIAMOND] * SQRT2;
    const double period = cycle_angle / K[VALVE_SPEED];
    const double phase0 = st[S_ANGLE] / cycle_angle;
    const double c0 = floor(phase0 * (1.0 + 1e-15));
    const double t_cycle0 = t0 - (phase0 - c0) * period; /* time at which cycle c0 began */
    const double n_rows = ceil((t_end - t_cycle0) / period * (1.0 - 1e-14)) + 1.0;
    const double h_min = 1.0e-15 * period;
    const double b1 = 1.0 - GAMMA, b2 = GAMMA;
    const int ideal_sleeve = K[HAS_SLEEVE] == 0.0;
    double h_prop = fixed > 0.0 ? fixed : 1.0e-4 * period;
    double first_step[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0}; /* per segment: its first step a cycle earlier */
    double bps[6];
    double row;
    long n_call = 0;
    long long total = 0;
    st[S_PA] = K[HAS_LOAD] == 0.0 ? K[LOAD_P]
               : gas_node_pressure(st[S_VA], K[ACC_V0], K[ACC_P0], K[ACC_N], K[C_LINE], max2(st[S_PA], K[ACC_P0]));
    if (K[HAS_END] != 0.0) {
        st[S_PB] = gas_node_pressure(st[S_VB], K[END_V0], K[END_P0], K[ACC_N], K[C_END], max2(st[S_PB], K[END_P0]));
    }
    if (st[S_MODE] < 0.0) { /* the check valve's mode from the pressures */
        st[S_MODE] = st[S_P] > st[S_PA] ? 1.0 : 0.0;
    }
    state_outputs(K, w, st);
    sensor_start(&w->flow_sensor, t0, w->load_flow); /* the first call's start: the kernel's first record */
    sensor_start(&w->pressure_sensor, t0, st[S_P]);
    for (row = 0.0; row < n_rows && t_cycle0 + row * period < t_end; row += 1.0) {
        n_call++; /* the call's rows, known before the first for the pairwise sums */
    }
    pw_start(sums, n_call);
    for (row = 0.0; row < n_rows; row += 1.0) {
        const double cyc = c0 + row;
        const double t_cyc = t_cycle0 + row * period;
        fragment fs;
        double cand[5];
        int nc, nb = 0, i, j;
        if (t_cyc >= t_end) {
            break;
        }
        fragment_start(&fs);
        open_cycle(w, cyc);
        /* Breakpoints in porting travel: fixed ones, and with an ideal sleeve the two that move with x. */
        if (ideal_sleeve) {
            cand[0] = 0.0;
            cand[1] = d;
            cand[2] = 2.0 * st[S_X] - d;
            cand[3] = 2.0 * st[S_X];
            cand[4] = K[TRAVEL];
            nc = 5;
        } else {
            cand[0] = 0.0;
            cand[1] = d;
            cand[2] = K[TRAVEL];
            nc = 3;
        }
        sort_small(cand, nc);
        for (i = 0; i < nc; i++) {
            const double cval = cand[i];
            if (0.0 <= cval && cval <= K[TRAVEL] && (nb == 0 || cval > bps[nb - 1])) {
                bps[nb] = cval;
                nb++;
            }
        }
        for (j = 0; j < nb - 1; j++) {
            const double ta = max2(t_cyc + bps[j] / v_shaft, t0);
            const double tb = min2(t_cyc + bps[j + 1] / v_shaft, t_end);
            double s_a, t;
            int first_in_segment = 1;
            if (tb <= ta) {
                continue;
            }
            s_a = (ta - t_cyc) * v_shaft;
            t = ta;
            if (fixed > 0.0) {
                h_prop = fixed;
            } else if (first_step[j] > 0.0) {
                h_prop = first_step[j];
            }
            while (t < tb) {
                const double remaining = tb - t;
                int clipped = h_prop >= remaining;
                double h = clipped ? remaining : h_prop;
                double fac, h_next, pa_end, mode;
                int event = 0, crossed;
                step_out n = full_step(K, t, st, h, s_a, ta, v_shaft, xc, rtol, atol);
                /* With fixed steps only a failed step (its stages not converged) is retried, shorter. */
                if (fixed > 0.0 ? !isfinite(n.ratio) : !(n.ratio <= 1.0)) {
                    fac = step_factor(n.ratio);
                    h_prop = h * fac;
                    fs.rejected += 1.0;
                    if (h_prop < h_min) {
                        return PWMCTL_PLANT_STEP_TOO_SMALL;
                    }
                    continue;
                }
                fac = step_factor(n.ratio);
                h_next = fixed > 0.0 ? fixed : h * fac;
                if (clipped && h_next < h_prop) {
                    h_next = h_prop;
                }
                if (!ideal_sleeve) {
                    /* A porting kink that moves with the sleeve inside this step: end the step on it. */
                    double g0a, g0b, g1a, g1b;
                    int which;
                    kink(s_a + (t - ta) * v_shaft, st[S_X], d, &g0a, &g0b);
                    kink(s_a + (t + h - ta) * v_shaft, n.x, d, &g1a, &g1b);
                    which = g0a * g1a < 0.0 ? 0 : (g0b * g1b < 0.0 ? 1 : -1);
                    if (which >= 0) {
                        double lo = 0.0, hi = h;
                        double glo = which == 0 ? g0a : g0b;
                        double ghi = which == 0 ? g1a : g1b;
                        int it;
                        for (it = 0; it < 100; it++) {
                            double hm = ghi == glo ? 0.5 * (lo + hi) : hi - ghi * (hi - lo) / (ghi - glo);
                            double xm, ga, gb, gm;
                            if (!(lo < hm && hm < hi)) {
                                hm = 0.5 * (lo + hi);
                            }
                            xm = sleeve_step(K, st[S_X], st[S_V], hm, xc).x_new;
                            kink(s_a + (t + hm - ta) * v_shaft, xm, d, &ga, &gb);
                            gm = which == 0 ? ga : gb;
                            if ((gm > 0.0) == (ghi > 0.0) && gm != 0.0) {
                                hi = hm;
                                ghi = gm;
                            } else {
                                lo = hm;
                                glo = gm;
                            }
                            if (hi - lo <= 1e-13 * period) {
                                break;
                            }
                        }
                        h = hi;
                        clipped = 0;
                        n = full_step(K, t, st, h, s_a, ta, v_shaft, xc, rtol, atol);
                        if (!isfinite(n.ratio)) {
                            h_prop = 0.5 * h;
                            continue;
                        }
                        event = 1;
                    }
                }
                pa_end = n.stage[G_PA2];
                mode = st[S_MODE];
                crossed = (mode == 0.0 && n.p > pa_end) || (mode == 1.0 && n.p < pa_end);
                if (!crossed && ((mode == 0.0 && n.stage[G_Y1] > n.stage[G_PA1])
                                 || (mode == 1.0 && n.stage[G_Y1] < n.stage[G_PA1]))) {
                    h_prop = 0.5 * h; /* a check-valve excursion inside the step: shorten it */
                    fs.rejected += 1.0;
                    if (h_prop < h_min) {
                        return PWMCTL_PLANT_STEP_TOO_SMALL;
                    }
                    continue;
                }
                if (crossed) {
                    /* Illinois regula falsi on the step map for the check valve's switching time. */
                    double lo = 0.0, hi = h;
                    double glo = st[S_P] - (K[HAS_LOAD] == 0.0 ? K[LOAD_P] : st[S_PA]);
                    double ghi = n.p - pa_end;
                    const double tol = 1.0e-3 * (atol + rtol * max2(pa_end, 1e5));
                    int side = 0, it;
                    for (it = 0; it < 100; it++) {
                        double hm = ghi == glo ? 0.5 * (lo + hi) : hi - ghi * (hi - lo) / (ghi - glo);
                        step_out m;
                        double gm;
                        if (!(lo < hm && hm < hi)) {
                            hm = 0.5 * (lo + hi);
                        }
                        m = full_step(K, t, st, hm, s_a, ta, v_shaft, xc, rtol, atol);
                        gm = isfinite(m.ratio) ? m.p - m.stage[G_PA2] : glo;
                        if ((gm > 0.0) == (ghi > 0.0) && gm != 0.0) {
                            hi = hm;
                            ghi = gm;
                            if (side == 1) {
                                glo *= 0.5;
                            }
                            side = 1;
                        } else {
                            lo = hm;
                            glo = gm;
                            if (side == -1) {
                                ghi *= 0.5;
                            }
                            side = -1;
                        }
                        if (fabs(ghi) <= tol || hi - lo <= 1e-15 * period) {
                            break;
                        }
                    }
                    h = hi;
                    clipped = 0;
                    n = full_step(K, t, st, h, s_a, ta, v_shaft, xc, rtol, atol);
                    event = 1;
                }
                /* Accept: the volumes with the stage weights, so that they balance to round-off. */
                if (first_in_segment) {
                    first_step[j] = h;
                    first_in_segment = 0;
                }
                {
                    const double y1 = n.stage[G_Y1], y2 = n.stage[G_Y2];
                    fs.duration += h;
                    fs.valve += h * (b1 * n.stage[G_QV1] + b2 * n.stage[G_QV2]);
                    fs.check += h * (b1 * n.stage[G_QC1] + b2 * n.stage[G_QC2]);
                    fs.load += h * (b1 * n.stage[G_QL1] + b2 * n.stage[G_QL2]);
                    fs.leak += h * K[LEAK] * (b1 * y1 + b2 * y2);
                    fs.pump += h * K[PUMP_FLOW];
                    fs.int_p += h * (b1 * y1 + b2 * y2);
                    fs.int_pload += h * (b1 * n.stage[G_PL1] + b2 * n.stage[G_PL2]);
                    fs.int_x += h * 0.5 * (st[S_X] + n.x);
                    fs.load_energy += h * (b1 * n.stage[G_PL1] * n.stage[G_QL1]
                                           + b2 * n.stage[G_PL2] * n.stage[G_QL2]);
                    fs.pump_energy += h * K[PUMP_FLOW] * (b1 * y1 + b2 * y2);
                    fs.q_max = max2(fs.q_max, n.stage[G_QL1]);
                    fs.q_min = min2(fs.q_min, n.stage[G_QL1]);
                    fs.q_max = max2(fs.q_max, n.stage[G_QL2]);
                    fs.q_min = min2(fs.q_min, n.stage[G_QL2]);
                }
                fs.steps += 1.0;
                if (event) {
                    fs.events += 1.0;
                }
                t = clipped ? tb : t + h;
                st[S_P] = n.p;
                st[S_VA] = n.va;
                st[S_Q] = n.q;
                st[S_VB] = n.vb;
                st[S_X] = n.x;
                st[S_V] = n.v;
                if (K[HAS_LOAD] != 0.0) {
                    /* stiffly accurate: stage 2's pressures are the new state's */
                    st[S_PA] = n.stage[G_PA2];
                    if (K[HAS_END] != 0.0) {
                        st[S_PB] = n.stage[G_PL2];
                    }
                    if (K[UNSTEADY] != 0.0) {
                        st[S_Y1] = n.y[0];
                        st[S_Y2] = n.y[1];
                        st[S_Y3] = n.y[2];
                    }
                }
                if (crossed) {
                    st[S_MODE] = 1.0 - st[S_MODE];
                }
                h_prop = h_next;
                w->load_flow = n.stage[G_QL2];
                w->load_pressure = n.stage[G_PL2];
                w->check_outlet_pressure = n.stage[G_PA2];
                sensor_point(&w->flow_sensor, t, n.stage[G_QL2]); /* the kernel's record: R_Q, R_P at t */
                sensor_point(&w->pressure_sensor, t, st[S_P]);
                total++;
                if (total > w->max_steps) {
                    return PWMCTL_PLANT_TOO_MANY_STEPS;
                }
            }
        }
        add_fragment(w, &fs, call, sums);
    }
    sensor_end(&w->flow_sensor);
    sensor_end(&w->pressure_sensor);
    st[S_ANGLE] = st[S_ANGLE] + K[VALVE_SPEED] * (t_end - t0);
    return PWMCTL_PLANT_OK;
}
"""
