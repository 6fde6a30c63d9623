"""C99 export of the gain-scheduled PI/PID (:mod:`controllers.scheduled`): the observer, the schedule, the map.

The Python step is written out in its own order: the load-pressure observer (forward Euler on the accumulator's
mass balance over the static map's bilinear table and the load node's compliance), the gains interpolated in the
estimated pressure, the derivative's rescaling, the feedforward (the map's inverse along the sleeve position at
the pressure the needle's conductance gives for the reference), the reference path, then the PID's sample
(:func:`pwmctl.export.c.pid_update_c`, the code the plain PI/PID is written with). The table and the schedule are
``static const`` arrays of exact literals. Only the compliance's ``pow`` comes from libm, so C and Python agree
to its last bit (the tests hold them to 1e-9).
"""

from __future__ import annotations

import numpy as np

from controllers.base import HELD
from controllers.scheduled import ScheduledPIDController
from pwmctl.params import LPM

from .c import PID_STRUCT_C, _array, _hex, _Part, pid_steady_c, pid_update_c, pid_valid_c


def _map_code(block: ScheduledPIDController, p: str) -> str:
    """Return the static map's table, its lookups and inverse, and the load node's compliance, as C functions."""
    m = block.static_map
    nx, npr = m.positions.size, m.pressures.size
    terms = []
    for volume, precharge in ((m.accumulator_volume, m.precharge_pressure),
                              (m.end_volume, m.end_precharge_pressure)):
        if volume > 0:
            terms.append(f'''    if (pressure > {_hex(precharge)}) {{
        c += {_hex(volume)} / ({_hex(m.polytropic_exponent)} * pressure)
             * pow({_hex(precharge)} / pressure, {_hex(1.0 / m.polytropic_exponent)});
    }}
''')
    return (_array(f"{p}_positions", m.positions) + _array(f"{p}_pressures", m.pressures)
            + f"/* Mean delivered flow [m^3/s], {nx} positions x {npr} pressures, row-major. */\n"
            + _array(f"{p}_flow", m.flow) + f'''
/* The grid cell of value (the axis's ends held) and the weight of the cell's upper node. */
static int {p}_cell(const double *axis, int n, double value, double *weight)
{{
    const double v = value < axis[0] ? axis[0] : (value > axis[n - 1] ? axis[n - 1] : value);
    int i = 0;
    while (i < n - 2 && v > axis[i + 1]) {{
        i++;
    }}
    *weight = (v - axis[i]) / (axis[i + 1] - axis[i]);
    return i;
}}

static double {p}_column(int i, int j, double w)
{{
    return (1.0 - w) * {p}_flow[i * {npr} + j] + w * {p}_flow[i * {npr} + j + 1];
}}

/* Mean delivered flow [m^3/s] at a sleeve position [m] and load pressure [Pa]: bilinear, ends held. */
static double {p}_flow_at(double position, double pressure)
{{
    double u, w;
    const int i = {p}_cell({p}_positions, {nx}, position, &u);
    const int j = {p}_cell({p}_pressures, {npr}, pressure, &w);
    return (1.0 - u) * {p}_column(i, j, w) + u * {p}_column(i + 1, j, w);
}}

static double {p}_clip_pressure(double pressure)
{{
    const double low = {_hex(m.pressure_low)}, high = {_hex(m.pressure_high)};
    const double v = pressure < low ? low : pressure;
    return v > high ? high : v;
}}

/* dV/dP of the load node [m^3/Pa]: the oil, plus the gas of each accumulator above its precharge. */
static double {p}_compliance(double pressure)
{{
    double c = {_hex(m.fixed_compliance)};
{"".join(terms)}    return c;
}}
'''.replace("\n\n\n", "\n\n"))


def _inverse_code(block: ScheduledPIDController, p: str) -> str:
    """Return the C of the static map's inverse along the sleeve position (the feedforward's)."""
    nx, npr = block.static_map.positions.size, block.static_map.pressures.size
    return f'''
/* The sleeve position [m] that delivers flow at pressure: the first crossing from the low end, else an end. */
static double {p}_position_for(double flow, double pressure)
{{
    double w, q_prev, q;
    const int j = {p}_cell({p}_pressures, {npr}, pressure, &w);
    int i;
    q_prev = {p}_column(0, j, w);
    if (flow >= q_prev) {{
        return {p}_positions[0];
    }}
    for (i = 1; i < {nx}; i++) {{
        q = {p}_column(i, j, w);
        if (q <= flow) {{
            return {p}_positions[i - 1]
                   + (q_prev - flow) / (q_prev - q) * ({p}_positions[i] - {p}_positions[i - 1]);
        }}
        q_prev = q;
    }}
    return {p}_positions[{nx - 1}];
}}
'''


def _schedule_code(block: ScheduledPIDController, p: str) -> str:
    """Return the C of the gains at a load pressure: linear between knots, held beyond the ends."""
    knots = block.schedule_pressure
    n = knots.size
    arrays = ((_array(f"{p}_knots", knots) if n > 1 else "") + _array(f"{p}_kp", block.schedule_kp)
              + _array(f"{p}_ki", block.schedule_ki) + _array(f"{p}_kd", block.schedule_kd))
    if n == 1:
        body = f"    (void)pressure;\n    *kp = {p}_kp[0];\n    *ki = {p}_ki[0];\n    *kd = {p}_kd[0];\n"
    else:
        body = f'''    int j = 0;
    double w;
    if (pressure <= {p}_knots[0]) {{
        *kp = {p}_kp[0];
        *ki = {p}_ki[0];
        *kd = {p}_kd[0];
        return;
    }}
    if (pressure >= {p}_knots[{n - 1}]) {{
        *kp = {p}_kp[{n - 1}];
        *ki = {p}_ki[{n - 1}];
        *kd = {p}_kd[{n - 1}];
        return;
    }}
    while (pressure > {p}_knots[j + 1]) {{
        j++;
    }}
    w = (pressure - {p}_knots[j]) / ({p}_knots[j + 1] - {p}_knots[j]);
    *kp = (1.0 - w) * {p}_kp[j] + w * {p}_kp[j + 1];
    *ki = (1.0 - w) * {p}_ki[j] + w * {p}_ki[j + 1];
    *kd = (1.0 - w) * {p}_kd[j] + w * {p}_kd[j + 1];
'''
    return arrays + f'''
static void {p}_gains(double pressure, double *kp, double *ki, double *kd)
{{
{body}}}
'''


def scheduled_part(block: ScheduledPIDController, p: str) -> _Part:
    """Return the C of a gain-scheduled PI/PID at its current state."""
    st = block.state
    ts = _hex(block.sample_time)
    derivative = bool(np.any(block.schedule_kd != 0.0))
    feedforward = ""
    if block.feedforward:
        feedforward = _inverse_code(block, p) + f'''
/* The static map's inverse at the reference r and the load's pressure there, P (r/Q)^2 (Q: the flow read). */
static double {p}_feedforward(double r, double flow, double pressure)
{{
    double target = pressure;
    if (flow > {_hex(1e-3 * LPM)}) {{
        const double ratio = r / flow;
        target = pressure * ratio * ratio;
    }}
    return {p}_position_for(r, {p}_clip_pressure(target));
}}
'''
    pole = _hex(block._reference_pole)
    path = f"    s->reference_model = {pole} * s->reference_model + (1.0 - {pole}) * r;\n"
    if block.feedforward:
        unmeasured = (path.replace("    s->", "        s->", 1)
                      + pid_steady_c(block, f"kp * {_hex(block.setpoint_weight - 1.0)}",
                                     f"{p}_feedforward(r, 0.0, s->pressure_estimate)"))
        law = path + f"    bias = {p}_feedforward(r, flow, s->pressure_estimate);\n"
        bias, reference = "bias", "s->reference_model"
    else:
        unmeasured = pid_steady_c(block, f"kp * {_hex(block.setpoint_weight - 1.0)}", "0.0")
        law, bias, reference = "", "0.0", "r"
    update = pid_update_c(block, kp="kp", ki_ts=f"ki * {ts}", kd="kd" if derivative else None,
                          tf="filter_time", bias=bias, integral_reference=reference)
    code = (f"/* {block.kind.upper()}: {block.schedule_pressure.size} knots, feedforward "
            f"{'on' if block.feedforward else 'off'}, b = {block.setpoint_weight!r}, c = "
            f"{block.derivative_weight!r}, stroke [{block.stroke_min!r}, {block.stroke_max!r}] m, rate "
            f"{block.rate_limit!r} m/s, tracking time {block.tracking_time!r} s. */\n"
            + _map_code(block, p) + "\n" + _schedule_code(block, p) + feedforward + f'''
static void {p}_init({p}_state *s)
{{
    s->integral = {_hex(st[0])};
    s->derivative = {_hex(st[1])};
    s->derivative_input = {_hex(st[2])};
    s->command = {_hex(st[3])};
    s->pressure_estimate = {_hex(st[4])};
    s->kd_last = {_hex(st[5])};
    s->reference_model = {_hex(st[6])};
}}

static int {p}_step({p}_state *s, double r, double flow, double pressure, double *out)
{{
    double p, ed, v, cmd, clipped, integral, kp, ki, kd, filter_time, load_pressure, bias = 0.0;
    int status = PWMCTL_STATUS_OK;
    (void)pressure; /* the observer's, not the transducer's */
    (void)bias;
    if (!isfinite(r)) {{
        *out = s->command;
        return {HELD};
    }}
    if (!isfinite(flow)) {{ /* a missing flow sample: the steady output, the observer's pressure held */
        {p}_gains(s->pressure_estimate, &kp, &ki, &kd);
        s->kd_last = kd;
{unmeasured}    }}
    /* the observer: C(P) dP/dt = q(x, P) - Q, forward Euler */
    load_pressure = s->pressure_estimate;
    load_pressure = load_pressure + {ts} * (({p}_flow_at(s->command, load_pressure) - flow)
                                          / {p}_compliance(load_pressure));
    if (isfinite(load_pressure)) {{ /* a huge finite flow sample overflows the rate: keep the last estimate */
        s->pressure_estimate = {p}_clip_pressure(load_pressure);
    }}
    {p}_gains(s->pressure_estimate, &kp, &ki, &kd);
    if (s->kd_last != 0.0) {{ /* the derivative's state is kd times a filtered difference: rescale it */
        s->derivative *= kd / s->kd_last;
    }}
    s->kd_last = kd;
    filter_time = kd != 0.0 ? (kd / kp) / {_hex(block.derivative_filter)} : 0.0;
    (void)filter_time;
{law}''' + update + "}\n")
    m = block.static_map
    valid = f'''/* What {p}_step keeps: finite values, the command within the stroke, the integral (and the derivative)
   within their clamps, the pressure estimate within the observer's range. */
static int {p}_valid(const {p}_state *s)
{{
    return {pid_valid_c(block)}
           && s->pressure_estimate >= {_hex(m.pressure_low)} && s->pressure_estimate <= {_hex(m.pressure_high)}
           && isfinite(s->kd_last) && isfinite(s->reference_model);
}}
'''
    struct = PID_STRUCT_C + '''    double pressure_estimate; /* [Pa], the observer's load pressure */
    double kd_last;           /* [m s/(m^3/s)], the derivative gain of the last sample */
    double reference_model;   /* [m^3/s], the reference path the integral acts on */
'''
    return _Part(p, struct, code, valid=valid)
