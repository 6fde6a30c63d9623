"""Portable C99 of the full switched plant (:mod:`pwmctl.rig.kernel`), for a hardware-in-the-loop rig.

:func:`plant_c_sources` writes ``pwmctl_plant.h`` and ``pwmctl_plant.c``: the constants of
:func:`pwmctl.rig.plant.plant_constants` as exact literals, a state struct holding the kernel's state vector
field by field, and::

    int pwmctl_plant_init(pwmctl_plant_state *s, const double *initial_state);
    int pwmctl_plant_get_state(const pwmctl_plant_state *s, double *state_vector);
    int pwmctl_plant_advance(pwmctl_plant_state *s, const pwmctl_plant_inputs *in, double t_end,
                             pwmctl_plant_outputs *out);

``advance`` is :func:`pwmctl.rig.kernel.integrate_full` from the state's time to ``t_end`` with the sleeve command
held, written out function for function (:mod:`pwmctl.export.plant_c_kernel`): the same breakpoint-aware
two-stage SDIRK (each pump-pressure stage of Eq. 3.22 the closed-form quadratic, the porting area that of
Eqs. 3.12-3.21, the sleeve and the load line's stages by Newton), step control and event location, in the same
order of operations. It is driven as :func:`pwmctl.rig.replay.replay_commands` drives the kernel: one call per
held command, a fresh step-size history per call, its tolerances by default. (The same rounding needs IEEE-754
doubles without excess precision, FLT_EVAL_METHOD 0: any x86-64 or ARM64 compiler; on 32-bit x86, -msse2
-mfpmath=sse.) The Python side computes a start (:func:`periodic_start`, the replay's; or
:func:`pwmctl.rig.plant.initial_state`) and passes it to ``init``.

Unlike the kernel, a call that fails leaves the state as it was (the kernel returns the state it reached), and a
bad argument (a NULL pointer, a non-finite or past ``t_end``, a command that is not finite or off the stroke, which
the replay refuses too, a state struct that is not one ``init`` and ``advance`` make) is refused with
``PWMCTL_PLANT_BAD_INPUT``. Besides the sleeve command a call holds what a replay's command row may hold: the
valve and pump shaft speeds and the needle valve's opening (0: the preset's), which set the call's constants as
:func:`pwmctl.rig.plant.plant_constants` does.

Two sensors (``pwmctl_plant_set_sensor``, ``pwmctl_plant_set_sensor_reading``; :mod:`pwmctl.export.plant_c_sensors`)
sample the load flow and the pump pressure: each advance outputs the latest sample's noise-free ``*_filtered``
value (:class:`pwmctl.rig.sensors.SensorStream`'s, bit for bit) and its ``*_reading``, clip(quantize(filtered +
noise_std z)), z from the sensor's own xoshiro256** generator (seeded by splitmix64; one standard normal per
sample), which is part of the state. The readings' noise is not numpy's sequence: a master that must match
``pwmctl run`` draws its own on the filtered values (:mod:`pwmctl.export.cosim`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from pwmctl.params import ValveParams, iter_parameters
from pwmctl.rig import kernel
from pwmctl.rig.plant import periodic_full, plant_constants
from pwmctl.valve import integrator
from pwmctl.valve.porting import SQRT2

from .plant_c_integrate import INTEGRATE_C
from .plant_c_kernel import KERNEL_C
from .plant_c_sensors import NOISE_C, PAIRWISE_C, SENSOR_C

#: The replay's tolerances and step budget (:func:`pwmctl.rig.replay.replay_commands`; its atol is fixed at 1 Pa).
DEFAULT_RTOL = 1e-2
DEFAULT_ATOL = 1.0
DEFAULT_MAX_STEPS = 10**8
#: Flags beyond the controller export's strict set: ISO C only, and no FMA contraction (numba's njit here does
#: not use fastmath, so it rounds every product and sum).
PLANT_FLAGS = ("-pedantic", "-ffp-contract=off")
#: The kernel's status codes, and the export's own.
STATUS = {"OK": integrator.OK, "STEP_TOO_SMALL": integrator.STEP_TOO_SMALL,
          "TOO_MANY_STEPS": integrator.TOO_MANY_STEPS, "NOT_CONVERGED": integrator.NOT_CONVERGED,
          "BAD_INPUT": 5, "NOT_FINITE": 6}
BAD_INPUT = STATUS["BAD_INPUT"]

#: The state vector's fields: (name, kernel index, unit, meaning).
STATE_FIELDS = (
    ("p", kernel.S_P, "Pa", "pump pressure P (Eq. 3.22)"),
    ("va", kernel.S_VA, "m^3", "oil stored at the check valve's node: line compliance and accumulator"),
    ("q", kernel.S_Q, "m^3/s", "flow in the load line (through its inertance)"),
    ("x", kernel.S_X, "m", "sleeve position"),
    ("v", kernel.S_V, "m/s", "sleeve velocity"),
    ("angle", kernel.S_ANGLE, "rad", "valve shaft angle (sets the phase of the porting cycle)"),
    ("mode", kernel.S_MODE, "-", "check valve: 1 open, 0 closed, -1 chosen from the pressures"),
    ("pa", kernel.S_PA, "Pa", "pressure of the check valve's node, belonging to va"),
    ("vb", kernel.S_VB, "m^3", "oil stored at the needle valve's end node (0 without one)"),
    ("pb", kernel.S_PB, "Pa", "pressure of the end node, belonging to vb"),
    ("y1", kernel.S_Y1, "m^3/s", "the line's frequency-dependent friction, Trikha's first state (0 without)"),
    ("y2", kernel.S_Y2, "m^3/s", "its second state"),
    ("y3", kernel.S_Y3, "m^3/s", "its third state"),
)
#: The outputs of a call, all doubles: (name, unit, meaning).
OUTPUT_FIELDS = (
    ("load_flow", "m^3/s", "flow through the needle valve at t_end (the check valve's, without a load line)"),
    ("load_pressure", "Pa", "load pressure at t_end (the needle valve's inlet)"),
    ("pump_pressure", "Pa", "pump pressure at t_end"),
    ("check_outlet_pressure", "Pa", "pressure just downstream of the check valve at t_end"),
    ("sleeve_position", "m", "sleeve position at t_end"),
    ("duration", "s", "integrated time of this call"),
    ("load_volume", "m^3", "int load flow dt over this call"),
    ("int_load_pressure", "Pa s", "int load pressure dt over this call"),
    ("int_pump_pressure", "Pa s", "int pump pressure dt over this call"),
    ("int_sleeve_position", "m s", "int sleeve position dt over this call"),
    ("pumped_volume", "m^3", "pumped since init"),
    ("leaked_volume", "m^3", "leaked by the pump since init"),
    ("valve_volume", "m^3", "bled through the valve's ports since init"),
    ("delivered_volume", "m^3", "delivered to the load since init"),
    ("stored_volume", "m^3", "C*dP + dV_A + dV_B since init: pumped = leaked + valve + delivered + stored"),
    ("cycles_completed", "-", "PWM cycles completed since init"),
    ("last_cycle_index", "-", "index of the last completed cycle (-1: none yet)"),
    ("last_cycle_mean_load_flow", "m^3/s", "mean load flow over the last completed cycle"),
    ("steps", "-", "steps accepted in this call"),
    ("rejected", "-", "steps rejected in this call"),
    ("events", "-", "steps ended on an event (a porting kink, the check valve) in this call"),
    # The last completed cycle (as pwmctl_plant_cycle; 0 before one is) and the open one, its running sums.
    ("last_cycle_duration", "s", "integrated time of the last completed cycle"),
    ("last_cycle_load_volume", "m^3", "int load flow dt over the last completed cycle"),
    ("last_cycle_load_energy", "J", "int load pressure * load flow dt over the last completed cycle"),
    ("last_cycle_pump_energy", "J", "int pump flow * pump pressure dt over the last completed cycle"),
    ("last_cycle_load_flow_max", "m^3/s", "largest load flow at a stage of the last completed cycle"),
    ("last_cycle_load_flow_min", "m^3/s", "smallest load flow at a stage of the last completed cycle"),
    ("open_cycle_index", "-", "index of the cycle in progress (-1: none)"),
    ("open_cycle_duration", "s", "integrated time of the cycle in progress, so far"),
    ("open_cycle_load_volume", "m^3", "int load flow dt over the cycle in progress, so far"),
    ("open_cycle_load_energy", "J", "int load pressure * load flow dt over the cycle in progress, so far"),
    ("open_cycle_pump_energy", "J", "int pump flow * pump pressure dt over the cycle in progress, so far"),
    ("open_cycle_load_flow_max", "m^3/s", "largest load flow at a stage of the cycle in progress (-1e300: none)"),
    ("open_cycle_load_flow_min", "m^3/s", "smallest load flow at a stage of the cycle in progress (1e300: none)"),
    # The sensors' noise-free filtered samples (pwmctl.rig.sensors.SensorStream's Measurement.filtered).
    ("flow_sensor_samples", "-", "samples the flow sensor has taken since init (0: off or none yet)"),
    ("flow_sensor_sample_time", "s", "time k/sample_rate of the flow sensor's latest sample (0: none)"),
    ("flow_sensor_filtered", "m^3/s", "the flow sensor's latest sample, filtered, before noise (0: none)"),
    ("pressure_sensor_samples", "-", "samples the pump-pressure sensor has taken since init (0: off or none yet)"),
    ("pressure_sensor_sample_time", "s", "time k/sample_rate of the pressure sensor's latest sample (0: none)"),
    ("pressure_sensor_filtered", "Pa", "the pressure sensor's latest sample, filtered, before noise (0: none)"),
    # The transducers' readings: clip(quantize(filtered + noise_std z)), z from the sensor's own generator.
    ("flow_sensor_reading", "m^3/s", "the flow sensor's latest sample as the transducer reads it: noise, "
     "quantization, range (0: none)"),
    ("pressure_sensor_reading", "Pa", "the pressure sensor's latest sample as the transducer reads it (0: none)"),
)
CYCLE_FIELDS = (
    ("index", "-", "cycle index: shaft angle over the cycle angle, floored"),
    ("duration", "s", "integrated time (a whole cycle but for the first one after init)"),
    ("mean_load_flow", "m^3/s", "mean load flow"),
    ("mean_load_pressure", "Pa", "mean load pressure"),
    ("mean_pump_pressure", "Pa", "mean pump pressure"),
    ("mean_sleeve_position", "m", "mean sleeve position"),
    ("load_volume", "m^3", "int load flow dt (F_LOAD_VOLUME)"),
    ("load_energy", "J", "int load pressure * load flow dt (F_LOAD_ENERGY)"),
    ("pump_energy", "J", "int pump flow * pump pressure dt (F_PUMP_ENERGY)"),
    ("q_max", "m^3/s", "largest load flow at a stage (F_Q_MAX)"),
    ("q_min", "m^3/s", "smallest load flow at a stage (F_Q_MIN)"),
)
#: A sensor's settings and state (``pwmctl_plant_sensor``): (C type, name, unit, meaning).
SENSOR_FIELDS = (
    ("double", "bandwidth", "Hz", "low-pass bandwidth f, tau = 1/(2 pi f); 0: the sensor is off"),
    ("double", "highpass_time_constant", "s", "high-pass time constant tau_h; 0: none"),
    ("double", "sample_rate", "Hz", "samples at k/sample_rate"),
    ("int", "started", "-", "1 once the first advance has started the filter (settings fixed from then on)"),
    ("double", "t_last", "s", "the signal's last point (a record point of the kernel)"),
    ("double", "signal_last", "SI", "the signal there"),
    ("double", "lowpass", "SI", "low-pass state y at t_last"),
    ("double", "highpass", "SI", "high-pass state w at t_last"),
    ("double", "next_index", "-", "k of the next sample"),
    ("double", "samples", "-", "samples taken since init"),
    ("double", "sample_time", "s", "time of the latest sample (0: none)"),
    ("double", "filtered", "SI", "the latest sample's filtered value (w with a high-pass, else y; 0: none)"),
    ("double", "noise_std", "SI", "standard deviation of the reading's white noise (0: none)"),
    ("double", "quantization", "SI", "the reading's quantization step (0: none)"),
    ("double", "range_min", "SI", "lower end of the reading's range (saturation)"),
    ("double", "range_max", "SI", "upper end of the reading's range (saturation)"),
    ("uint64_t", "seed", "-", "the seed the generator was started from"),
    ("uint64_t", "rng[4]", "-", "xoshiro256** state (never all zero): one standard normal drawn per sample"),
    ("double", "reading", "SI", "the latest sample's reading: clip(quantize(filtered + noise_std z)) (0: none)"),
)
#: Which sensor ``pwmctl_plant_set_sensor`` sets.
SENSORS = {"flow": 0, "pressure": 1}
# Indices of the constants vector and of the state vector, as the kernel defines them.
_CONST_NAMES = ("TRAVEL", "DIAMOND", "CYCLES_PER_REV", "ORIFICE_GAIN", "INV_C", "CHECK_G", "LOAD_P", "PUMP_FLOW",
                "LEAK", "VALVE_SPEED", "HAS_SLEEVE", "MASS", "DAMPING", "KP", "KD", "FORCE_MAX", "K_STOP", "C_STOP",
                "X_MAX", "HAS_LOAD", "ACC_V0", "ACC_P0", "ACC_N", "C_LINE", "INERTANCE", "NEEDLE_GAIN", "HAS_END",
                "END_V0", "END_P0", "C_END", "HAS_LOSSES", "LINE_R", "LINE_RE_PER_FLOW", "UNSTEADY", "Y_M1", "Y_M2",
                "Y_M3", "Y_A1", "Y_A2", "Y_A3")
_STATE_NAMES = ("S_P", "S_VA", "S_Q", "S_X", "S_V", "S_ANGLE", "S_MODE", "S_PA", "S_VB", "S_PB", "S_Y1", "S_Y2",
                "S_Y3")


class PlantExportError(ValueError):
    """The plant cannot be written as C; the message says why."""


def _lit(x: float) -> str:
    """Return ``x`` as a C double literal that reads back exactly (%.17g)."""
    x = float(x)
    if not math.isfinite(x):
        raise PlantExportError(f"constant {x!r} is not finite")
    text = f"{x:.17g}"
    return text if any(c in text for c in ".en") else text + ".0"


def _array(name: str, values: Sequence[float]) -> str:
    body = ",\n    ".join(", ".join(_lit(v) for v in values[i:i + 4]) for i in range(0, len(values), 4))
    return f"static const double {name}[{len(values)}] = {{\n    {body}\n}};\n"


def _members(fields: Sequence[tuple[str, str, str]], indent: str = "    ") -> str:
    return "".join(f"{indent}double {name}; /* [{unit}] {doc} */\n" for name, unit, doc in fields)


def _header(params_comment: str, has_periodic: bool) -> str:
    state = "".join(f"    double {name}; /* [{unit}] {doc} */\n" for name, _, unit, doc in STATE_FIELDS)
    codes = "".join(f"#define PWMCTL_PLANT_{name} {code}\n" for name, code in STATUS.items())
    sensor = "".join(f"    {ctype} {name}; /* [{unit}] {doc} */\n" for ctype, name, unit, doc in SENSOR_FIELDS)
    which = "".join(f"#define PWMCTL_PLANT_{name.upper()}_SENSOR {code}\n" for name, code in SENSORS.items())
    periodic = ("/* The start the generator was given (the Python side's periodic state), as init takes it. */\n"
                "int pwmctl_plant_init_periodic(pwmctl_plant_state *s);\n") if has_periodic else ""
    return f"""/* pwmctl_plant.h: the full switched plant of pwmctl (pwmctl.rig.kernel), generated by
   pwmctl.export.plant_c. SI units throughout.
{params_comment}*/
#ifndef PWMCTL_PLANT_H
#define PWMCTL_PLANT_H

#include <stdint.h>

#define PWMCTL_PLANT_N_STATE {kernel.N_C_STATE}
#define PWMCTL_PLANT_N_OUT {len(OUTPUT_FIELDS)}
#define PWMCTL_PLANT_N_CYCLE {len(CYCLE_FIELDS)}
/* Status codes: the kernel's (pwmctl.valve.integrator), and BAD_INPUT (an argument refused) and NOT_FINITE (the
   integration left the finite numbers). On any status but OK the state is left as it was. */
{codes}
/* What a call holds, as a replay's command row: the sleeve position command within [0, the stroke], and the
   speeds and needle valve, 0 for the preset's. A value outside what the replay allows is refused: a speed or an
   area outside its parameter's range, a pump speed without a pump drive, a valve speed on a valve that turns
   with the pump (give the pump speed), a needle without a load line. */
typedef struct {{
    double sleeve_command; /* [m] */
    double valve_speed; /* [rad/s] valve shaft speed; 0: the preset's */
    double pump_speed; /* [rad/s] pump shaft speed (a plant with a pump drive); 0: the preset's */
    double needle_valve_area; /* [m^2] needle valve opening (a plant with a load line); 0: the preset's */
}} pwmctl_plant_inputs;

typedef struct {{
{_members(OUTPUT_FIELDS)}}} pwmctl_plant_outputs;

/* A completed PWM cycle (cycle-synchronous means: the switching ripple drops out), and its sums. */
typedef struct {{
{_members(CYCLE_FIELDS)}}} pwmctl_plant_cycle;

/* A sensor (pwmctl.rig.sensors.SensorStream): its input (load flow, pump pressure) at the kernel's record
   points, linear in between, through the low-pass and the optional high-pass, sampled at k/sample_rate from the
   first advance's start (filtered: bit-identical to SensorStream's noise-free samples); then the transducer's
   reading, clip(quantize(filtered + noise_std z)), z a standard normal of the sensor's own xoshiro256**
   generator (seeded by splitmix64), exactly one drawn per sample taken. Not numpy's sequence: a master that
   must match pwmctl run draws its own noise on filtered. Set by pwmctl_plant_set_sensor and
   pwmctl_plant_set_sensor_reading before the first advance; init leaves it off, with noise 0, no quantization,
   the range [-DBL_MAX, DBL_MAX] (reading == filtered) and seeds 0 (flow) and 1 (pressure). */
typedef struct {{
{sensor}}} pwmctl_plant_sensor;
{which}
typedef struct {{
    double t; /* [s] time of the state */
    /* The kernel's state vector, in its order (pwmctl.rig.kernel.S_*). */
{state}    /* Solver settings (init sets the replay's; change them between calls). */
    double rtol; /* relative tolerance */
    double atol; /* absolute pressure tolerance [Pa] */
    long long max_steps; /* most accepted steps in one call (more: TOO_MANY_STEPS) */
    /* [s] 0: adaptive steps, the kernel's. > 0: steps of this length without error control, ended early only
       at the porting breakpoints and at the events (the sleeve's kinks, the check valve's switching), so that
       a cycle takes a bounded number of steps (a real-time target's frame); rtol still sets the events'
       tolerances. Accuracy against the adaptive steps: benchmarks/bench_plant_c.py. */
    double fixed_step;
    /* Volumes since init [m^3], and the start of the stored ones. */
    double pumped_volume, leaked_volume, valve_volume, check_volume, delivered_volume;
    double p0, va0, vb0;
    /* The last outputs at the state's time. */
    double load_flow, load_pressure, check_outlet_pressure;
    /* The cycle in progress (its sums), and the last one completed. A cycle is completed, and logged, when the
       integration enters the next one: in the call that crosses its end (or, when a call ends exactly on it, at
       the start of the next call). */
    int cycle_open;
    double cycle_index, cycle_duration, cycle_load_volume, cycle_int_load_pressure, cycle_int_pump_pressure;
    double cycle_int_sleeve_position, cycle_load_energy, cycle_pump_energy, cycle_q_max, cycle_q_min;
    double cycles_completed;
    pwmctl_plant_cycle last_cycle;
    /* Optional log of completed cycles (init: none): the caller's buffer of cycle_log_capacity entries; the
       count stops growing when it is full. */
    pwmctl_plant_cycle *cycle_log;
    long cycle_log_capacity;
    long cycle_log_count;
    /* The sensors on the load flow and on the pump pressure. */
    pwmctl_plant_sensor flow_sensor, pressure_sensor;
}} pwmctl_plant_state;

/* Set s from the kernel's state vector (PWMCTL_PLANT_N_STATE doubles, as pwmctl.rig.plant.initial_state or
   periodic_full(..., with_state=True)["state"] give it) at t = 0, with the replay's tolerances. */
int pwmctl_plant_init(pwmctl_plant_state *s, const double *initial_state);
{periodic}/* Copy the kernel's state vector out of s. */
int pwmctl_plant_get_state(const pwmctl_plant_state *s, double *state_vector);
/* Integrate from s->t to t_end with in held (pwmctl.rig.kernel.integrate_full); out is written on OK. */
int pwmctl_plant_advance(pwmctl_plant_state *s, const pwmctl_plant_inputs *in, double t_end,
                         pwmctl_plant_outputs *out);
/* Set a sensor (PWMCTL_PLANT_FLOW_SENSOR, PWMCTL_PLANT_PRESSURE_SENSOR) before the first advance: bandwidth [Hz]
   (0: off), high-pass time constant [s] (0: none), sample rate [Hz]. BAD_INPUT (s unchanged): a value not finite
   or negative, a bandwidth or rate of 0 on a sensor that is on, a sensor already started. */
int pwmctl_plant_set_sensor(pwmctl_plant_state *s, int which, double bandwidth, double highpass_time_constant,
                            double sample_rate);
/* Set a sensor's reading before the first advance (set_sensor keeps it): noise_std (0: none) and quantization
   (0: none) in the sensor's SI unit, the range [range_min, range_max], and the seed of its generator (restarted
   from it by splitmix64; the noise sequence is this generator's, not numpy's). BAD_INPUT (s unchanged): a noise
   or quantization not finite or negative, a range not finite or with range_min >= range_max, a sensor already
   started. */
int pwmctl_plant_set_sensor_reading(pwmctl_plant_state *s, int which, double noise_std, double quantization,
                                    double range_min, double range_max, uint64_t seed);

#endif
"""


_API_C = r"""
static void to_vector(const pwmctl_plant_state *s, double *st)
{
@TO@}

static void from_vector(pwmctl_plant_state *s, const double *st)
{
@FROM@}

static int vector_ok(const double *st)
{
    int i;
    for (i = 0; i < N_STATE; i++) {
        if (!isfinite(st[i])) {
            return 0;
        }
    }
    return st[S_MODE] == -1.0 || st[S_MODE] == 0.0 || st[S_MODE] == 1.0;
}

/* Whether s is a state init and advance make (its numbers finite, its settings usable). */
static int state_ok(const pwmctl_plant_state *s)
{
    double st[N_STATE];
    to_vector(s, st);
    return vector_ok(st) && isfinite(s->t) && isfinite(s->rtol) && s->rtol > 0.0 && isfinite(s->atol)
           && s->atol > 0.0 && s->max_steps >= 0 && isfinite(s->fixed_step) && s->fixed_step >= 0.0
           && s->cycle_log_capacity >= 0 && s->cycle_log_count >= 0
           && s->cycle_log_count <= s->cycle_log_capacity && sensor_ok(&s->flow_sensor)
           && sensor_ok(&s->pressure_sensor);
}

/* The constants of a call (pwmctl.rig.plant.plant_constants at the inputs' speeds and needle, as the replay's
   rows set them); 0 where the inputs are refused. */
static int regime(const pwmctl_plant_inputs *in, double *k)
{
    const double vs = in->valve_speed, ps = in->pump_speed, na = in->needle_valve_area;
    int i;
    if (!isfinite(vs) || !isfinite(ps) || !isfinite(na)) {
        return 0;
    }
    if (vs != 0.0 && (VALVE_ON_PUMP_SHAFT || vs < SPEED_RANGE[0] || vs > SPEED_RANGE[1])) {
        return 0;
    }
    if (ps != 0.0 && (!HAS_DRIVE || ps < PUMP_SPEED_RANGE[0] || ps > PUMP_SPEED_RANGE[1])) {
        return 0;
    }
    if (na != 0.0 && (K_PRESET[HAS_LOAD] == 0.0 || na < NEEDLE_RANGE[0] || na > NEEDLE_RANGE[1])) {
        return 0;
    }
    for (i = 0; i < N_CONST; i++) {
        k[i] = K_PRESET[i];
    }
    if (vs != 0.0) {
        k[VALVE_SPEED] = vs;
    }
    if (ps != 0.0) {
        k[PUMP_FLOW] = DISPLACEMENT * ps;
        if (VALVE_ON_PUMP_SHAFT) {
            k[VALVE_SPEED] = ps;
        }
    }
    if (na != 0.0) {
        k[NEEDLE_GAIN] = NEEDLE_CD * na * SQRT_2_OVER_RHO;
    }
    return 1;
}

/* The kernel's start of a call: the node pressures from the stored volumes, the check valve's mode. */
static void normalize(const double *K, double *st)
{
    st[S_PA] = K[HAS_LOAD] == 0.0 ? K[LOAD_P]
               : gas_node_pressure(st[S_VA], K[ACC_V0], K[ACC_P0], K[ACC_N], K[C_LINE], max2(st[S_PA], K[ACC_P0]));
    if (K[HAS_END] != 0.0) {
        st[S_PB] = gas_node_pressure(st[S_VB], K[END_V0], K[END_P0], K[ACC_N], K[C_END], max2(st[S_PB], K[END_P0]));
    }
    if (st[S_MODE] < 0.0) {
        st[S_MODE] = st[S_P] > st[S_PA] ? 1.0 : 0.0;
    }
}

/* A sensor's reading as init leaves it: no noise, no quantization, [-DBL_MAX, DBL_MAX], the seed's generator. */
static void reading_defaults(pwmctl_plant_sensor *f, uint64_t seed)
{
    f->noise_std = 0.0;
    f->quantization = 0.0;
    f->range_min = -DBL_MAX;
    f->range_max = DBL_MAX;
    f->seed = seed;
    rng_seed(f->rng, seed);
}

int pwmctl_plant_init(pwmctl_plant_state *s, const double *initial_state)
{
    pwmctl_plant_state w;
    double st[N_STATE];
    if (s == NULL || initial_state == NULL || !vector_ok(initial_state)) {
        return PWMCTL_PLANT_BAD_INPUT;
    }
    memset(&w, 0, sizeof w);
    from_vector(&w, initial_state);
    w.t = 0.0;
    w.rtol = @RTOL@;
    w.atol = @ATOL@;
    w.max_steps = @MAX_STEPS@;
    w.p0 = w.p;
    w.va0 = w.va;
    w.vb0 = w.vb;
    w.last_cycle.index = -1.0;
    w.cycle_log = NULL;
    w.cycle_log_capacity = 0;
    w.cycle_log_count = 0;
    reading_defaults(&w.flow_sensor, 0);
    reading_defaults(&w.pressure_sensor, 1);
    to_vector(&w, st);
    normalize(K_PRESET, st);
    state_outputs(K_PRESET, &w, st);
    if (!isfinite(w.load_flow) || !isfinite(w.load_pressure) || !isfinite(w.check_outlet_pressure)) {
        return PWMCTL_PLANT_BAD_INPUT;
    }
    *s = w;
    return PWMCTL_PLANT_OK;
}

int pwmctl_plant_get_state(const pwmctl_plant_state *s, double *state_vector)
{
    if (s == NULL || state_vector == NULL) {
        return PWMCTL_PLANT_BAD_INPUT;
    }
    to_vector(s, state_vector);
    return PWMCTL_PLANT_OK;
}

int pwmctl_plant_advance(pwmctl_plant_state *s, const pwmctl_plant_inputs *in, double t_end,
                         pwmctl_plant_outputs *out)
{
    pwmctl_plant_state w;
    double st[N_STATE], xc, k[N_CONST];
    fragment call;
    pairwise sums;
    int status;
    if (s == NULL || in == NULL || out == NULL || !state_ok(s)) {
        return PWMCTL_PLANT_BAD_INPUT;
    }
    xc = in->sleeve_command;
    if (!isfinite(xc) || xc < 0.0 || xc > K_PRESET[X_MAX] || !isfinite(t_end) || !(t_end >= s->t)
        || !regime(in, k)) {
        return PWMCTL_PLANT_BAD_INPUT;
    }
    w = *s;
    memset(&call, 0, sizeof call);
    to_vector(&w, st);
    if (k[HAS_SLEEVE] == 0.0) {
        st[S_X] = xc; /* an ideal sleeve follows its command at once (pwmctl.rig.plant.run_full) */
    }
    status = integrate(k, &w, st, w.t, t_end, xc, &call, &sums);
    if (status != PWMCTL_PLANT_OK) {
        return status;
    }
    if (!vector_ok(st) || !isfinite(w.load_flow) || !isfinite(w.load_pressure)) {
        return PWMCTL_PLANT_NOT_FINITE;
    }
    from_vector(&w, st);
    w.t = t_end;
    out->load_flow = w.load_flow;
    out->load_pressure = w.load_pressure;
    out->pump_pressure = w.p;
    out->check_outlet_pressure = w.check_outlet_pressure;
    out->sleeve_position = w.x;
    out->duration = sums.total[0]; /* as numpy sums the call's table: table[:, F].sum() */
    out->load_volume = sums.total[1];
    out->int_load_pressure = sums.total[2];
    out->int_pump_pressure = sums.total[3];
    out->int_sleeve_position = sums.total[4];
    out->pumped_volume = w.pumped_volume;
    out->leaked_volume = w.leaked_volume;
    out->valve_volume = w.valve_volume;
    out->delivered_volume = w.delivered_volume;
    out->stored_volume = COMPLIANCE * (w.p - w.p0) + (w.va - w.va0) + (w.vb - w.vb0);
    out->cycles_completed = w.cycles_completed;
    out->last_cycle_index = w.last_cycle.index;
    out->last_cycle_mean_load_flow = w.last_cycle.mean_load_flow;
    out->steps = call.steps;
    out->rejected = call.rejected;
    out->events = call.events;
    out->last_cycle_duration = w.last_cycle.duration;
    out->last_cycle_load_volume = w.last_cycle.load_volume;
    out->last_cycle_load_energy = w.last_cycle.load_energy;
    out->last_cycle_pump_energy = w.last_cycle.pump_energy;
    out->last_cycle_load_flow_max = w.last_cycle.q_max;
    out->last_cycle_load_flow_min = w.last_cycle.q_min;
    out->open_cycle_index = w.cycle_open ? w.cycle_index : -1.0;
    out->open_cycle_duration = w.cycle_open ? w.cycle_duration : 0.0;
    out->open_cycle_load_volume = w.cycle_open ? w.cycle_load_volume : 0.0;
    out->open_cycle_load_energy = w.cycle_open ? w.cycle_load_energy : 0.0;
    out->open_cycle_pump_energy = w.cycle_open ? w.cycle_pump_energy : 0.0;
    out->open_cycle_load_flow_max = w.cycle_open ? w.cycle_q_max : -1e300;
    out->open_cycle_load_flow_min = w.cycle_open ? w.cycle_q_min : 1e300;
    out->flow_sensor_samples = w.flow_sensor.samples;
    out->flow_sensor_sample_time = w.flow_sensor.sample_time;
    out->flow_sensor_filtered = w.flow_sensor.filtered;
    out->pressure_sensor_samples = w.pressure_sensor.samples;
    out->pressure_sensor_sample_time = w.pressure_sensor.sample_time;
    out->pressure_sensor_filtered = w.pressure_sensor.filtered;
    out->flow_sensor_reading = w.flow_sensor.reading;
    out->pressure_sensor_reading = w.pressure_sensor.reading;
    *s = w;
    return PWMCTL_PLANT_OK;
}

int pwmctl_plant_set_sensor(pwmctl_plant_state *s, int which, double bandwidth, double highpass_time_constant,
                            double sample_rate)
{
    pwmctl_plant_sensor *f, keep;
    if (s == NULL || (which != PWMCTL_PLANT_FLOW_SENSOR && which != PWMCTL_PLANT_PRESSURE_SENSOR)) {
        return PWMCTL_PLANT_BAD_INPUT;
    }
    f = which == PWMCTL_PLANT_FLOW_SENSOR ? &s->flow_sensor : &s->pressure_sensor;
    if (f->started || !sensor_settings_ok(bandwidth, highpass_time_constant, sample_rate)) {
        return PWMCTL_PLANT_BAD_INPUT;
    }
    keep = *f;
    memset(f, 0, sizeof *f);
    f->bandwidth = bandwidth;
    f->highpass_time_constant = highpass_time_constant;
    f->sample_rate = sample_rate;
    f->noise_std = keep.noise_std; /* the reading's settings and generator are set_sensor_reading's */
    f->quantization = keep.quantization;
    f->range_min = keep.range_min;
    f->range_max = keep.range_max;
    f->seed = keep.seed;
    memcpy(f->rng, keep.rng, sizeof f->rng);
    return PWMCTL_PLANT_OK;
}

int pwmctl_plant_set_sensor_reading(pwmctl_plant_state *s, int which, double noise_std, double quantization,
                                    double range_min, double range_max, uint64_t seed)
{
    pwmctl_plant_sensor *f;
    if (s == NULL || (which != PWMCTL_PLANT_FLOW_SENSOR && which != PWMCTL_PLANT_PRESSURE_SENSOR)) {
        return PWMCTL_PLANT_BAD_INPUT;
    }
    f = which == PWMCTL_PLANT_FLOW_SENSOR ? &s->flow_sensor : &s->pressure_sensor;
    if (f->started || !reading_settings_ok(noise_std, quantization, range_min, range_max)) {
        return PWMCTL_PLANT_BAD_INPUT;
    }
    f->noise_std = noise_std;
    f->quantization = quantization;
    f->range_min = range_min;
    f->range_max = range_max;
    f->seed = seed;
    rng_seed(f->rng, seed);
    f->reading = 0.0;
    return PWMCTL_PLANT_OK;
}
"""


def periodic_start(params: ValveParams, sleeve_command: float | None = None, *, valve_speed: float | None = None,
                   pump_speed: float | None = None, needle_valve_area: float | None = None) -> np.ndarray:
    """Return the start :func:`pwmctl.rig.replay.replay_commands` takes: the periodic state at the first row's values.

    The state vector (shaft angle 0, t = 0) of :func:`pwmctl.rig.plant.periodic_full` with the sleeve command
    [m], the speeds [rad/s] and the needle valve's opening [m^2] held (None: the preset's), for
    ``pwmctl_plant_init`` or ``periodic_state``.
    """
    p = params
    if needle_valve_area is not None:
        p = dataclasses.replace(p, load=dataclasses.replace(p.load, needle_valve_area=needle_valve_area))
    if sleeve_command is not None:
        p = p.with_operating(sleeve_factor=2.0 * sleeve_command / p.geometry.diamond_diagonal)
    if valve_speed is not None:
        p = p.with_operating(shaft_speed=valve_speed)
    if pump_speed is not None:
        p = dataclasses.replace(p, drive=dataclasses.replace(p.drive, pump_speed=pump_speed))
    return np.asarray(periodic_full(p, with_state=True)["state"], dtype=float)


def _regime_constants(params: ValveParams) -> str:
    """C constants of what a call may change: the speeds' and the needle's ranges, the pump's displacement."""
    from pwmctl.rig.replay import _field_range  # the ranges a replay's rows are held to

    drive, load = params.drive, params.load
    lines = [
        f"#define HAS_DRIVE {int(drive is not None)}\n",
        f"#define VALVE_ON_PUMP_SHAFT {int(bool(drive is not None and drive.valve_on_pump_shaft))}\n",
        _array("SPEED_RANGE", _field_range(params.operating, "shaft_speed")),
        _array("PUMP_SPEED_RANGE", _field_range(drive, "pump_speed") if drive else (0.0, 0.0)),
        _array("NEEDLE_RANGE", _field_range(load, "needle_valve_area") if load else (0.0, 0.0)),
        f"static const double DISPLACEMENT = {_lit(drive.displacement if drive else 0.0)};\n",
        f"static const double NEEDLE_CD = {_lit(load.needle_discharge_coefficient if load else 0.0)};\n",
        f"static const double SQRT_2_OVER_RHO = {_lit(math.sqrt(2.0 / params.circuit.oil_density))};\n",
    ]
    return "".join(lines)


def _params_comment(params: ValveParams) -> str:
    lines = [f"   {name} = {value:.10g} {unit}" for name, value, unit, _ in iter_parameters(params)]
    return "   Plant parameters (display units):\n" + "\n".join(lines) + "\n"


def plant_c_sources(params: ValveParams, *, periodic_state: Sequence[float] | None = None) -> dict[str, str]:
    """Return ``pwmctl_plant.h`` and ``pwmctl_plant.c`` of the full plant ``params`` (see the module docstring).

    Parameters
    ----------
    params
        The plant: the thesis's (no sleeve, constant load pressure: Eq. 3.22 alone) or an extended one (sleeve,
        load line with or without an end accumulator, pump drive), as :func:`pwmctl.rig.plant.plant_constants`
        takes it at the preset's speeds.
    periodic_state
        A state vector to compile in as ``pwmctl_plant_init_periodic`` (e.g. the periodic state of
        :func:`pwmctl.rig.plant.periodic_full`); None: none.

    """
    for name, index in zip(_CONST_NAMES, range(kernel.N_C_CONST), strict=True):
        if getattr(kernel, name) != index:  # the generated indices are the kernel's
            raise PlantExportError(f"kernel constant {name} moved to {getattr(kernel, name)}")
    k = plant_constants(params)
    if not np.all(np.isfinite(k)):
        raise PlantExportError("the plant's constants are not all finite")
    if k[kernel.HAS_LOAD] and not (k[kernel.INERTANCE] > 0 and k[kernel.NEEDLE_GAIN] > 0 and k[kernel.C_LINE] > 0):
        raise PlantExportError("a load line needs a positive inertance, needle valve and line compliance")
    if k[kernel.HAS_END] and not k[kernel.C_END] > 0:
        raise PlantExportError("an end accumulator needs a positive end volume (its fixed compliance)")
    if k[kernel.HAS_LOAD] and k[kernel.CHAIN]:
        raise PlantExportError(f"load.accumulator_ports = {params.load.accumulator_ports}, load.line_segments = "
                               f"{params.load.line_segments}: the exported C has the one-segment line (with its "
                               "friction) only so far; set 0 ports and 1 segment to export (issue 19)")
    k = k[:kernel.N_C_CONST]
    if k[kernel.HAS_SLEEVE] and not (k[kernel.MASS] > 0 and k[kernel.KP] > 0):
        raise PlantExportError("a sleeve needs a positive mass and servo stiffness")
    defines = "".join(f"#define {n} {getattr(kernel, n)}\n" for n in (*_CONST_NAMES, *_STATE_NAMES))
    to = "".join(f"    st[{kernel.__dict__[n]}] = s->{f};\n" for n, (f, *_) in zip(_STATE_NAMES, STATE_FIELDS,
                                                                                    strict=True))
    frm = "".join(f"    s->{f} = st[{kernel.__dict__[n]}];\n" for n, (f, *_) in zip(_STATE_NAMES, STATE_FIELDS,
                                                                                     strict=True))
    api = (_API_C.replace("@TO@", to).replace("@FROM@", frm).replace("@RTOL@", _lit(DEFAULT_RTOL))
           .replace("@ATOL@", _lit(DEFAULT_ATOL)).replace("@MAX_STEPS@", f"{DEFAULT_MAX_STEPS}LL"))
    periodic = ""
    if periodic_state is not None:
        vec = np.asarray(periodic_state, dtype=float).reshape(-1)
        if vec.size != kernel.N_STATE or not np.all(np.isfinite(vec)):
            raise PlantExportError(f"periodic_state must be {kernel.N_STATE} finite numbers")
        vec = vec[:kernel.N_C_STATE]  # the states the C has (the rest are 0 for a plant it takes)
        periodic = (_array("PERIODIC_STATE", list(vec)) + "\nint pwmctl_plant_init_periodic(pwmctl_plant_state *s)\n"
                    "{\n    return pwmctl_plant_init(s, PERIODIC_STATE);\n}\n")
    comment = _params_comment(params)
    source = f"""/* pwmctl_plant.c: the full switched plant (pwmctl.rig.kernel.integrate_full) in C99, generated by
   pwmctl.export.plant_c. Build with -ffp-contract=off to keep the kernel's rounding.
{comment}*/
#include <float.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>
#include "pwmctl_plant.h"

/* Indices of the constants and state vectors (pwmctl.rig.kernel). */
{defines}#define N_STATE {kernel.N_C_STATE}
#define N_CONST {kernel.N_C_CONST}

/* pwmctl.rig.plant.plant_constants of the plant above, and what a call's inputs change in it. */
{_array("K_PRESET", list(k))}{_regime_constants(params)}
static const double COMPLIANCE = {_lit(params.circuit.compliance)}; /* C [m^3/Pa] */
static const double GAMMA = {_lit(integrator.GAMMA)}; /* SDIRK: 1 - 1/sqrt(2) */
static const double SQRT2 = {_lit(SQRT2)};
static const double RE_LAMINAR = {_lit(kernel.RE_LAMINAR)};
static const double RE_TURBULENT = {_lit(kernel.RE_TURBULENT)};
static const double BLASIUS_OVER_LAMINAR = {_lit(kernel.BLASIUS_OVER_LAMINAR)};
static const double TWO_PI = {_lit(2.0 * math.pi)};
{KERNEL_C}{PAIRWISE_C}{NOISE_C}{SENSOR_C}{INTEGRATE_C}{api}{periodic}"""
    return {"pwmctl_plant.h": _header(comment, periodic_state is not None), "pwmctl_plant.c": source}


def plant_interface(params: ValveParams, periodic_state: Sequence[float]) -> dict[str, object]:
    """Return what ``plant.json`` holds, for a rig's integrator.

    The C interface's fields with their units, the status codes, the solver's defaults, the start compiled in and
    the plant's parameters (display units).
    """
    return {
        "files": ["pwmctl_plant.h", "pwmctl_plant.c"],
        "build": "cc -std=c99 -O2 -ffp-contract=off -c pwmctl_plant.c (-ffp-contract=off keeps the Python "
                 "kernel's rounding; IEEE-754 doubles without excess precision)",
        "state": [{"name": n, "unit": u, "doc": d} for n, _, u, d in STATE_FIELDS],
        "inputs": [{"name": "sleeve_command", "unit": "m", "doc": "sleeve position command, within [0, stroke]"},
                   {"name": "valve_speed", "unit": "rad/s", "doc": "valve shaft speed; 0: the preset's"},
                   {"name": "pump_speed", "unit": "rad/s", "doc": "pump shaft speed; 0: the preset's"},
                   {"name": "needle_valve_area", "unit": "m^2", "doc": "needle valve opening; 0: the preset's"}],
        "outputs": [{"name": n, "unit": u, "doc": d} for n, u, d in OUTPUT_FIELDS],
        "cycle": [{"name": n, "unit": u, "doc": d} for n, u, d in CYCLE_FIELDS],
        "status": dict(STATUS),
        "defaults": {"rtol": DEFAULT_RTOL, "atol_pa": DEFAULT_ATOL, "max_steps": DEFAULT_MAX_STEPS},
        "stroke_m": params.full_stroke, "cycle_period_s": params.cycle_period,
        "periodic_state": [float(v) for v in np.asarray(periodic_state, dtype=float).reshape(-1)],
        "parameters": {name: {"value": value, "unit": unit} for name, value, unit, _ in iter_parameters(params)},
    }
