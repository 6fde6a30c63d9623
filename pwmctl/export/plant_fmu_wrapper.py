"""The C text of ``pwmctl_plant_fmu.c``: FMI 2.0 co-simulation functions around ``pwmctl_plant_advance``.

:func:`pwmctl.export.plant_fmu.build_plant_fmu` fills in ``@GUID@``, ``@SLEEVE_START@`` (the preset's sleeve
position, a hex float), ``@STROKE@``, ``@STATUS_CASES@`` (the names of :data:`pwmctl.export.plant_c.STATUS`) and
``@MAX_STATUS@`` (its largest code), and from the tables of :mod:`pwmctl.export.plant_fmu` the cases of the
outputs from 14 on (``@REAL_OUTPUT_CASES@``, ``@INTEGER_OUTPUT_CASES@``), of the sensor parameters
(``@SENSOR_SLOTS@``, ``@SENSOR_NAMES@``, ``@SENSOR_STARTS@``, ``@SENSOR_SIGNED@``: the range ends, which may be
negative) with their value references, the readings' (``@VR_FIRST_READING_OUTPUT@``) and ``sensor_seed``'s
(``@VR_SENSOR_SEED@``, its start ``@SEED_START@``). The wrapper follows
the controller FMU's (:mod:`pwmctl.export.fmu`): the same
modes, argument checks, logger messages and state functions.
"""

from __future__ import annotations

PLANT_WRAPPER = r'''/* pwmctl_plant_fmu.c: FMI 2.0 co-simulation interface of the pwmctl full plant (generated). C99.

   Value references: Real inputs 0-3 (sleeve_command, valve_speed, pump_speed, needle_valve_area), Real outputs
   4-8 (load_flow, load_pressure, pump_pressure, sleeve_position, last_cycle_mean_load_flow), Integer output 9
   (status), Real parameters 10-11 (rtol, atol) and 13 (fixed_step), Integer parameter 12 (max_steps); then
   Real outputs from VR_FIRST_REAL_OUTPUT (the last step's sums, the last and the open cycle, the sensors' latest
   samples), Integer outputs from VR_FIRST_INTEGER_OUTPUT (cycle and sample counts, cycle indices) and the
   sensors' Real parameters from VR_FIRST_SENSOR (filters, then readings), the readings (Real outputs from
   VR_FIRST_READING_OUTPUT) and the Integer parameter sensor_seed (VR_SENSOR_SEED; see modelDescription.xml).
   fmi2DoStep(c, h): one pwmctl_plant_advance from the plant's time to c + h, with the inputs held as set.
   Build as a shared library against the FMI 2.0 headers, with the plant's own symbols hidden:
   gcc -std=c99 -Wall -Wextra -Werror -O2 -fPIC -shared -fvisibility=hidden -pedantic -ffp-contract=off
       -I<fmi2 headers> -o <modelIdentifier>.so pwmctl_plant_fmu.c pwmctl_plant.c -lm */
#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"
#include "pwmctl_plant.h"

#define FMU_GUID "@GUID@"
#define N_IN 4
#define VR_FIRST_OUT 4
#define VR_LAST_OUT 8
#define VR_STATUS 9
#define VR_RTOL 10
#define VR_ATOL 11
#define VR_MAX_STEPS 12
#define VR_FIXED_STEP 13
#define VR_FIRST_REAL_OUTPUT @VR_FIRST_REAL_OUTPUT@
#define VR_FIRST_INTEGER_OUTPUT @VR_FIRST_INTEGER_OUTPUT@
#define VR_FIRST_SENSOR @VR_FIRST_SENSOR@
#define N_SENSOR_PARAMETERS @N_SENSOR_PARAMETERS@
#define VR_LAST_SENSOR (VR_FIRST_SENSOR + N_SENSOR_PARAMETERS - 1)
#define VR_FIRST_READING_OUTPUT @VR_FIRST_READING_OUTPUT@
#define VR_LAST_READING_OUTPUT (VR_FIRST_READING_OUTPUT + @N_READING_OUTPUTS@ - 1)
#define VR_SENSOR_SEED @VR_SENSOR_SEED@
#define SEED_START @SEED_START@
#define STATE_HEADER (sizeof FMU_GUID - 1) /* a serialized state starts with the GUID */

static const double SLEEVE_START = @SLEEVE_START@; /* [m] the preset's sleeve position, the periodic start's */
static const double STROKE = @STROKE@; /* [m] */
static const char *const INPUT_NAMES[N_IN] = {"sleeve_command", "valve_speed", "pump_speed", "needle_valve_area"};
static const char *const SENSOR_NAMES[N_SENSOR_PARAMETERS] = {@SENSOR_NAMES@};
/* The sensor parameters' start values: flow bandwidth, high-pass, rate, then the pressure sensor's. */
static const double SENSOR_STARTS[N_SENSOR_PARAMETERS] = {@SENSOR_STARTS@};
/* Which of them may be negative (the range ends: finite); the others must be finite and >= 0. Their order: flow
   bandwidth, high-pass, rate, the pressure sensor's, then flow noise, quantization, range min, max, and the
   pressure sensor's (see SENSOR_NAMES). */
static const int SENSOR_SIGNED[N_SENSOR_PARAMETERS] = {@SENSOR_SIGNED@};

enum { MODE_INSTANTIATED = 1, MODE_INITIALIZATION = 2, MODE_STEP = 4, MODE_TERMINATED = 8 };
#define MODE_ANY (MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP | MODE_TERMINATED)
#define MODE_BEFORE_STEP (MODE_INSTANTIATED | MODE_INITIALIZATION)

/* Everything that evolves: what fmi2GetFMUstate copies. Plain data: the plant's cycle_log stays NULL. */
typedef struct {
    pwmctl_plant_state plant; /* its time is the FMU's time less t_start */
    pwmctl_plant_inputs in;
    pwmctl_plant_outputs out; /* the last advance that returned OK (before any: 0, the indices -1) */
    double t_start;   /* [s] */
    double time;      /* [s], the last communication point reached */
    double stop_time; /* [s], if stop_defined */
    long long calls;  /* advances that returned OK */
    int status;       /* what the last pwmctl_plant_advance returned (0 before any) */
    fmi2Integer sensor_seed; /* the flow sensor's generator from it, the pressure sensor's from it + 1 */
    int stop_defined;
    int mode;
} fmu_dynamic;

typedef struct {
    fmu_dynamic d;
    fmi2CallbackFunctions cb;
    char *name;
    int log_events;
} fmu_instance;

#if defined(__GNUC__)
#define PRINTF_LIKE(f, a) __attribute__((format(printf, f, a)))
#else
#define PRINTF_LIKE(f, a)
#endif

static void fmu_log(const fmu_instance *m, fmi2Status status, const char *category, const char *fmt, ...)
    PRINTF_LIKE(4, 5);
static fmi2Status fail(const fmu_instance *m, const char *fmt, ...) PRINTF_LIKE(2, 3);

static void fmu_log(const fmu_instance *m, fmi2Status status, const char *category, const char *fmt, ...)
{
    char text[800], safe[1600];
    size_t i, j = 0;
    va_list ap;
    if (m == NULL || m->cb.logger == NULL) {
        return;
    }
    va_start(ap, fmt);
    vsnprintf(text, sizeof text, fmt, ap);
    va_end(ap);
    for (i = 0; text[i] != '\0' && j + 2 < sizeof safe; i++) { /* the logger takes a format: keep '%' literal */
        if (text[i] == '%') {
            safe[j++] = '%';
        }
        safe[j++] = text[i];
    }
    safe[j] = '\0';
    m->cb.logger(m->cb.componentEnvironment, m->name, status, category, safe);
}

static fmi2Status fail(const fmu_instance *m, const char *fmt, ...)
{
    char text[800];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(text, sizeof text, fmt, ap);
    va_end(ap);
    fmu_log(m, fmi2Error, "logStatusError", "%s", text);
    return fmi2Error;
}

static const char *status_name(int status)
{
    switch (status) {
@STATUS_CASES@    default: return "an unknown status";
    }
}

static const char *mode_name(int mode)
{
    switch (mode) {
    case MODE_INSTANTIATED: return "the instantiated state";
    case MODE_INITIALIZATION: return "initialization mode";
    case MODE_STEP: return "step mode";
    default: return "the terminated state";
    }
}

/* The instance, or NULL (with an error logged) if c is NULL or the call is not allowed in its mode. */
static fmu_instance *instance(fmi2Component c, const char *function, int modes)
{
    fmu_instance *m = (fmu_instance *)c;
    if (m == NULL) {
        return NULL;
    }
    if (!(m->d.mode & modes)) {
        fail(m, "%s: not allowed in %s", function, mode_name(m->d.mode));
        return NULL;
    }
    return m;
}

/* The sensors' generators from sensor_seed (sign-extended to 64 bits; the pressure sensor's from it + 1) and
   their readings' settings as held in the plant's sensors: what fmi2ExitInitializationMode makes final. */
static int set_readings(pwmctl_plant_state *s, fmi2Integer seed)
{
    const uint64_t base = (uint64_t)(long long)seed;
    const pwmctl_plant_sensor flow = s->flow_sensor, pressure = s->pressure_sensor;
    if (pwmctl_plant_set_sensor_reading(s, PWMCTL_PLANT_FLOW_SENSOR, flow.noise_std, flow.quantization,
                                        flow.range_min, flow.range_max, base) != PWMCTL_PLANT_OK
        || pwmctl_plant_set_sensor_reading(s, PWMCTL_PLANT_PRESSURE_SENSOR, pressure.noise_std,
                                           pressure.quantization, pressure.range_min, pressure.range_max,
                                           base + 1u) != PWMCTL_PLANT_OK) {
        s->flow_sensor = flow;
        s->pressure_sensor = pressure;
        return 0;
    }
    return 1;
}

/* Back to the periodic start, the inputs' and parameters' start values and the instantiated state. */
static int restart(fmu_instance *m)
{
    memset(&m->d, 0, sizeof m->d);
    if (pwmctl_plant_init_periodic(&m->d.plant) != PWMCTL_PLANT_OK) {
        return 0;
    }
    m->d.in.sleeve_command = SLEEVE_START;
    m->d.in.valve_speed = 0.0;
    m->d.in.pump_speed = 0.0;
    m->d.in.needle_valve_area = 0.0;
    m->d.out.last_cycle_index = -1.0;
    m->d.out.open_cycle_index = -1.0;
    if (pwmctl_plant_set_sensor(&m->d.plant, PWMCTL_PLANT_FLOW_SENSOR, SENSOR_STARTS[0], SENSOR_STARTS[1],
                                SENSOR_STARTS[2]) != PWMCTL_PLANT_OK
        || pwmctl_plant_set_sensor(&m->d.plant, PWMCTL_PLANT_PRESSURE_SENSOR, SENSOR_STARTS[3], SENSOR_STARTS[4],
                                   SENSOR_STARTS[5]) != PWMCTL_PLANT_OK) {
        return 0;
    }
    m->d.plant.flow_sensor.noise_std = SENSOR_STARTS[6];
    m->d.plant.flow_sensor.quantization = SENSOR_STARTS[7];
    m->d.plant.flow_sensor.range_min = SENSOR_STARTS[8];
    m->d.plant.flow_sensor.range_max = SENSOR_STARTS[9];
    m->d.plant.pressure_sensor.noise_std = SENSOR_STARTS[10];
    m->d.plant.pressure_sensor.quantization = SENSOR_STARTS[11];
    m->d.plant.pressure_sensor.range_min = SENSOR_STARTS[12];
    m->d.plant.pressure_sensor.range_max = SENSOR_STARTS[13];
    m->d.sensor_seed = SEED_START;
    if (!set_readings(&m->d.plant, m->d.sensor_seed)) {
        return 0;
    }
    m->d.mode = MODE_INSTANTIATED;
    return 1;
}

/* Where a sensor parameter is held: the plant's sensor settings (set again by fmi2ExitInitializationMode). */
static double *sensor_slot(pwmctl_plant_state *s, fmi2ValueReference vr)
{
    switch (vr) {
@SENSOR_SLOTS@    default: return &s->pressure_sensor.sample_rate;
    }
}

static fmi2Integer to_integer(double v)
{
    return v >= 2147483647.0 ? 2147483647 : v <= -2147483647.0 ? -2147483647 : (fmi2Integer)v;
}

static fmi2Integer integer_output(const pwmctl_plant_outputs *o, fmi2ValueReference vr)
{
    switch (vr) {
@INTEGER_OUTPUT_CASES@    default: return 0;
    }
}

/* The slack on communication points: a thousandth of the step plus a few ulps of the times. */
static double slack(const fmu_instance *m, double t, double h)
{
    return 1e-3 * h + 64.0 * DBL_EPSILON * (fabs(m->d.t_start) + fabs(t));
}

static double *input_slot(pwmctl_plant_inputs *in, fmi2ValueReference vr)
{
    switch (vr) {
    case 0: return &in->sleeve_command;
    case 1: return &in->valve_speed;
    case 2: return &in->pump_speed;
    default: return &in->needle_valve_area;
    }
}

/* Whether vr is a Real variable's value reference. */
static int is_real(fmi2ValueReference vr)
{
    return vr <= VR_LAST_OUT || vr == VR_RTOL || vr == VR_ATOL || vr == VR_FIXED_STEP
           || (vr >= VR_FIRST_REAL_OUTPUT && vr < VR_FIRST_INTEGER_OUTPUT)
           || (vr >= VR_FIRST_SENSOR && vr <= VR_LAST_SENSOR)
           || (vr >= VR_FIRST_READING_OUTPUT && vr <= VR_LAST_READING_OUTPUT);
}

static int is_real_output(fmi2ValueReference vr)
{
    return (vr >= VR_FIRST_OUT && vr <= VR_LAST_OUT) || (vr >= VR_FIRST_REAL_OUTPUT && vr < VR_FIRST_INTEGER_OUTPUT)
           || (vr >= VR_FIRST_READING_OUTPUT && vr <= VR_LAST_READING_OUTPUT);
}

static int is_sensor(fmi2ValueReference vr)
{
    return vr >= VR_FIRST_SENSOR && vr <= VR_LAST_SENSOR;
}

static const char *parameter_name(fmi2ValueReference vr)
{
    return is_sensor(vr) ? SENSOR_NAMES[vr - VR_FIRST_SENSOR]
           : vr == VR_RTOL ? "rtol" : vr == VR_ATOL ? "atol" : "fixed_step";
}

static int all_finite(const double *x, size_t n)
{
    size_t i;
    for (i = 0; i < n; i++) {
        if (!isfinite(x[i])) {
            return 0;
        }
    }
    return 1;
}

/* Why s is not a plant state this FMU can be in, or NULL (pwmctl_plant_advance checks its own part again). */
static const char *invalid_plant(const pwmctl_plant_state *s)
{
    const double vector[] = {s->t, s->p, s->va, s->q, s->x, s->v, s->angle, s->mode, s->pa, s->vb, s->pb};
    const double sums[] = {s->pumped_volume, s->leaked_volume, s->valve_volume, s->check_volume,
                           s->delivered_volume, s->p0, s->va0, s->vb0, s->load_flow, s->load_pressure,
                           s->check_outlet_pressure, s->cycle_index, s->cycle_duration, s->cycle_load_volume,
                           s->cycle_int_load_pressure, s->cycle_int_pump_pressure, s->cycle_int_sleeve_position,
                           s->cycles_completed, s->last_cycle.index, s->last_cycle.duration,
                           s->last_cycle.mean_load_flow, s->last_cycle.mean_load_pressure,
                           s->last_cycle.mean_pump_pressure, s->last_cycle.mean_sleeve_position};
    if (!all_finite(vector, sizeof vector / sizeof vector[0]) || (s->mode != -1.0 && s->mode != 0.0
                                                                   && s->mode != 1.0)) {
        return "a number of the plant's state vector is not finite, or its check valve mode is not -1, 0 or 1";
    }
    if (!all_finite(sums, sizeof sums / sizeof sums[0]) || (s->cycle_open != 0 && s->cycle_open != 1)) {
        return "a volume, output or cycle sum of the plant is not finite";
    }
    if (!(isfinite(s->rtol) && s->rtol > 0.0 && isfinite(s->atol) && s->atol > 0.0 && s->max_steps >= 1
          && isfinite(s->fixed_step) && s->fixed_step >= 0.0)) {
        return "its rtol, atol, fixed_step or max_steps is not one this FMU takes";
    }
    if (s->cycle_log != NULL || s->cycle_log_capacity != 0 || s->cycle_log_count != 0) {
        return "it has a cycle log (this FMU keeps none)";
    }
    {
        const pwmctl_plant_sensor *f[2] = {&s->flow_sensor, &s->pressure_sensor};
        int i;
        for (i = 0; i < 2; i++) {
            const double v[] = {f[i]->bandwidth, f[i]->highpass_time_constant, f[i]->sample_rate, f[i]->t_last,
                                f[i]->signal_last, f[i]->lowpass, f[i]->highpass, f[i]->next_index, f[i]->samples,
                                f[i]->sample_time, f[i]->filtered, f[i]->noise_std, f[i]->quantization,
                                f[i]->range_min, f[i]->range_max, f[i]->reading};
            if (!all_finite(v, sizeof v / sizeof v[0]) || f[i]->bandwidth < 0.0 || f[i]->highpass_time_constant < 0.0
                || f[i]->sample_rate < 0.0 || (f[i]->started != 0 && f[i]->started != 1)) {
                return "a sensor's settings or filter state are not finite, or negative";
            }
            if (f[i]->noise_std < 0.0 || f[i]->quantization < 0.0 || !(f[i]->range_min < f[i]->range_max)
                || (f[i]->rng[0] == 0 && f[i]->rng[1] == 0 && f[i]->rng[2] == 0 && f[i]->rng[3] == 0)) {
                return "a sensor's reading settings are not usable, or its generator's state is all zero";
            }
        }
    }
    return NULL;
}

/* Why d is not a state this FMU can be in, or NULL: what fmi2SetFMUstate and fmi2DeSerializeFMUstate check
   before they take a state from outside. */
static const char *invalid_state(const fmu_dynamic *d)
{
    if (d->mode != MODE_INSTANTIATED && d->mode != MODE_INITIALIZATION && d->mode != MODE_STEP
        && d->mode != MODE_TERMINATED) {
        return "its mode is none of this FMU's";
    }
    if (!isfinite(d->t_start) || !isfinite(d->time) || d->time < d->t_start) {
        return "its times are not finite, or its time is before its start time";
    }
    if ((d->stop_defined != 0 && d->stop_defined != 1) || (d->stop_defined && !isfinite(d->stop_time))) {
        return "its stop time is not a finite time";
    }
    if (d->plant.t != d->time - d->t_start) {
        return "the plant's time is not the FMU's time less its start time";
    }
    if (d->calls < 0 || d->status < 0 || d->status > @MAX_STATUS@) {
        return "its call count or status is not one an advance leaves";
    }
    if (!all_finite((const double *)&d->out, PWMCTL_PLANT_N_OUT)) {
        return "an output of its last step is not finite";
    }
    return invalid_plant(&d->plant);
}

@COMMON_FUNCTIONS@

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    fmu_instance probe, *m;
    size_t length;
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL) {
        return NULL;
    }
    memset(&probe, 0, sizeof probe); /* to log before the instance exists */
    probe.cb = *functions;
    probe.name = (char *)(instanceName != NULL ? instanceName : "");
    if (functions->allocateMemory == NULL || functions->freeMemory == NULL) {
        fail(&probe, "fmi2Instantiate: the callbacks allocateMemory and freeMemory are required");
        return NULL;
    }
    if (instanceName == NULL || instanceName[0] == '\0') {
        fail(&probe, "fmi2Instantiate: instanceName is NULL or empty");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        fail(&probe, "fmi2Instantiate: this FMU is for co-simulation only (fmuType = %d)", (int)fmuType);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, FMU_GUID) != 0) {
        fail(&probe, "fmi2Instantiate: GUID %s does not match this FMU's %s", fmuGUID ? fmuGUID : "(NULL)",
             FMU_GUID);
        return NULL;
    }
    m = (fmu_instance *)functions->allocateMemory(1, sizeof *m);
    length = strlen(instanceName) + 1;
    if (m == NULL || (m->name = (char *)functions->allocateMemory(length, 1)) == NULL) {
        if (m != NULL) {
            functions->freeMemory(m);
        }
        fail(&probe, "fmi2Instantiate: out of memory");
        return NULL;
    }
    memcpy(m->name, instanceName, length);
    m->cb = *functions;
    m->log_events = loggingOn ? 1 : 0;
    if (!restart(m)) {
        fail(m, "fmi2Instantiate: pwmctl_plant_init_periodic refused the compiled-in start");
        functions->freeMemory(m->name);
        functions->freeMemory(m);
        return NULL;
    }
    return m;
}

void fmi2FreeInstance(fmi2Component c)
{
    fmu_instance *m = (fmu_instance *)c;
    fmi2CallbackFreeMemory release;
    if (m == NULL) {
        return;
    }
    release = m->cb.freeMemory;
    release(m->name);
    release(m);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    fmu_instance *m = instance(c, "fmi2SetupExperiment", MODE_INSTANTIATED);
    (void)toleranceDefined; /* the solver's tolerances are the parameters rtol and atol */
    (void)tolerance;
    if (m == NULL) {
        return fmi2Error;
    }
    if (!isfinite(startTime) || (stopTimeDefined && !(stopTime >= startTime))) {
        return fail(m, "fmi2SetupExperiment: startTime = %g, stopTime = %g: need a finite start before the stop",
                    startTime, stopTime);
    }
    m->d.t_start = startTime;
    m->d.time = startTime;
    m->d.stop_defined = stopTimeDefined ? 1 : 0;
    m->d.stop_time = stopTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    fmu_instance *m = instance(c, "fmi2EnterInitializationMode", MODE_INSTANTIATED);
    if (m == NULL) {
        return fmi2Error;
    }
    m->d.mode = MODE_INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    fmu_instance *m = instance(c, "fmi2ExitInitializationMode", MODE_INITIALIZATION);
    pwmctl_plant_state *s;
    pwmctl_plant_sensor flow, pressure;
    if (m == NULL) {
        return fmi2Error;
    }
    s = &m->d.plant;
    flow = s->flow_sensor;
    pressure = s->pressure_sensor;
    if (pwmctl_plant_set_sensor(s, PWMCTL_PLANT_FLOW_SENSOR, flow.bandwidth, flow.highpass_time_constant,
                                flow.sample_rate) != PWMCTL_PLANT_OK
        || pwmctl_plant_set_sensor(s, PWMCTL_PLANT_PRESSURE_SENSOR, pressure.bandwidth,
                                   pressure.highpass_time_constant, pressure.sample_rate) != PWMCTL_PLANT_OK) {
        s->flow_sensor = flow;
        s->pressure_sensor = pressure;
        return fail(m, "fmi2ExitInitializationMode: the sensor parameters are refused (flow: bandwidth %g Hz, "
                    "high-pass %g s, rate %g Hz; pressure: %g Hz, %g s, %g Hz): a sensor that is on (bandwidth > 0) "
                    "needs a sample rate > 0, and the low-pass time constant 1/(2 pi bandwidth) must be > 0",
                    flow.bandwidth, flow.highpass_time_constant, flow.sample_rate, pressure.bandwidth,
                    pressure.highpass_time_constant, pressure.sample_rate);
    }
    if (!set_readings(s, m->d.sensor_seed)) {
        s->flow_sensor = flow;
        s->pressure_sensor = pressure;
        return fail(m, "fmi2ExitInitializationMode: the sensor parameters are refused (flow: range [%g, %g] m3/s; "
                    "pressure: range [%g, %g] Pa): a range needs range_min < range_max", flow.range_min,
                    flow.range_max, pressure.range_min, pressure.range_max);
    }
    m->d.time = m->d.t_start;
    m->d.mode = MODE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    fmu_instance *m = instance(c, "fmi2Terminate", MODE_INITIALIZATION | MODE_STEP);
    if (m == NULL) {
        return fmi2Error;
    }
    m->d.mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c)
{
    fmu_instance *m = instance(c, "fmi2Reset", MODE_ANY);
    fmu_dynamic before;
    if (m == NULL) {
        return fmi2Error;
    }
    before = m->d;
    if (!restart(m)) {
        m->d = before;
        return fail(m, "fmi2Reset: pwmctl_plant_init_periodic refused the compiled-in start");
    }
    return fmi2OK;
}

/* --- values ----------------------------------------------------------------------------------------------- */

static fmi2Status check_arrays(const fmu_instance *m, const char *function, const fmi2ValueReference vr[],
                               size_t nvr, const void *value)
{
    if (nvr > 0 && (vr == NULL || value == NULL)) {
        return fail(m, "%s: vr or value is NULL with nvr = %lu", function, (unsigned long)nvr);
    }
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    fmu_instance *m = instance(c, "fmi2GetReal", MODE_ANY);
    const pwmctl_plant_state *s;
    const pwmctl_plant_outputs *o;
    size_t i;
    if (m == NULL || check_arrays(m, "fmi2GetReal", vr, nvr, value) != fmi2OK) {
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        if (!is_real(vr[i])) {
            return fail(m, "fmi2GetReal: no Real variable has value reference %u (0 to %d, %d, %d, %d, %d to %d, "
                        "%d to %d and %d to %d)", (unsigned)vr[i], VR_LAST_OUT, VR_RTOL, VR_ATOL, VR_FIXED_STEP,
                        VR_FIRST_REAL_OUTPUT, VR_FIRST_INTEGER_OUTPUT - 1, VR_FIRST_SENSOR, VR_LAST_SENSOR,
                        VR_FIRST_READING_OUTPUT, VR_LAST_READING_OUTPUT);
        }
    }
    s = &m->d.plant;
    o = &m->d.out;
    for (i = 0; i < nvr; i++) {
        if (is_sensor(vr[i])) {
            value[i] = *sensor_slot(&m->d.plant, vr[i]);
            continue;
        }
        switch (vr[i]) {
        case 4: value[i] = s->load_flow; break;
        case 5: value[i] = s->load_pressure; break;
        case 6: value[i] = s->p; break;
        case 7: value[i] = s->x; break;
        case 8: value[i] = s->last_cycle.mean_load_flow; break;
        case VR_RTOL: value[i] = s->rtol; break;
        case VR_ATOL: value[i] = s->atol; break;
        case VR_FIXED_STEP: value[i] = s->fixed_step; break;
@REAL_OUTPUT_CASES@        default: value[i] = *input_slot(&m->d.in, vr[i]); break;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    fmu_instance *m = instance(c, "fmi2GetInteger", MODE_ANY);
    size_t i;
    if (m == NULL || check_arrays(m, "fmi2GetInteger", vr, nvr, value) != fmi2OK) {
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        if (vr[i] != VR_STATUS && vr[i] != VR_MAX_STEPS && vr[i] != VR_SENSOR_SEED
            && !(vr[i] >= VR_FIRST_INTEGER_OUTPUT && vr[i] < VR_FIRST_SENSOR)) {
            return fail(m, "fmi2GetInteger: no Integer variable has value reference %u (status is %d, max_steps "
                        "%d, sensor_seed %d, outputs %d to %d)", (unsigned)vr[i], VR_STATUS, VR_MAX_STEPS,
                        VR_SENSOR_SEED, VR_FIRST_INTEGER_OUTPUT, VR_FIRST_SENSOR - 1);
        }
    }
    for (i = 0; i < nvr; i++) {
        value[i] = vr[i] == VR_STATUS ? m->d.status : vr[i] == VR_MAX_STEPS ? (fmi2Integer)m->d.plant.max_steps
                   : vr[i] == VR_SENSOR_SEED ? m->d.sensor_seed : integer_output(&m->d.out, vr[i]);
    }
    return fmi2OK;
}

static fmi2Status none_of_type(fmi2Component c, const char *function, const fmi2ValueReference vr[], size_t nvr,
                               const void *value)
{
    fmu_instance *m = instance(c, function, MODE_ANY);
    if (m == NULL || check_arrays(m, function, vr, nvr, value) != fmi2OK) {
        return fmi2Error;
    }
    if (nvr > 0) {
        return fail(m, "%s: this FMU has no variable of that type (value reference %u)", function, (unsigned)vr[0]);
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    return none_of_type(c, "fmi2GetBoolean", vr, nvr, value);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    return none_of_type(c, "fmi2GetString", vr, nvr, value);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    fmu_instance *m = instance(c, "fmi2SetReal", MODE_ANY & ~MODE_TERMINATED);
    size_t i;
    if (m == NULL || check_arrays(m, "fmi2SetReal", vr, nvr, value) != fmi2OK) {
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) { /* all checked before any is set */
        if (is_real_output(vr[i])) {
            return fail(m, "fmi2SetReal: value reference %u is an output; only the inputs 0 to %d and the "
                        "parameters %d, %d, %d and %d to %d can be set", (unsigned)vr[i], N_IN - 1, VR_RTOL, VR_ATOL,
                        VR_FIXED_STEP, VR_FIRST_SENSOR, VR_LAST_SENSOR);
        }
        if (!is_real(vr[i])) {
            return fail(m, "fmi2SetReal: no Real variable has value reference %u (inputs are 0 to %d)",
                        (unsigned)vr[i], N_IN - 1);
        }
        if (vr[i] >= VR_RTOL && !(m->d.mode & MODE_BEFORE_STEP)) {
            return fail(m, "fmi2SetReal: %s (value reference %u) is a fixed parameter: set it before "
                        "fmi2ExitInitializationMode", parameter_name(vr[i]), (unsigned)vr[i]);
        }
        if (is_sensor(vr[i]) && !(isfinite(value[i]) && (SENSOR_SIGNED[vr[i] - VR_FIRST_SENSOR] || value[i] >= 0.0))) {
            return fail(m, "fmi2SetReal: %s = %g: must be finite%s", parameter_name(vr[i]), value[i],
                        SENSOR_SIGNED[vr[i] - VR_FIRST_SENSOR] ? "" : " and >= 0");
        }
        if (is_sensor(vr[i])) {
            continue;
        }
        if (vr[i] == VR_FIXED_STEP ? !(isfinite(value[i]) && value[i] >= 0.0)
                                   : vr[i] >= VR_RTOL && !(isfinite(value[i]) && value[i] > 0.0)) {
            return fail(m, "fmi2SetReal: %s = %g: must be finite and %s", parameter_name(vr[i]), value[i],
                        vr[i] == VR_FIXED_STEP ? ">= 0 (0: adaptive steps)" : "> 0");
        }
    }
    for (i = 0; i < nvr; i++) {
        if (vr[i] == VR_RTOL) {
            m->d.plant.rtol = value[i];
        } else if (vr[i] == VR_ATOL) {
            m->d.plant.atol = value[i];
        } else if (vr[i] == VR_FIXED_STEP) {
            m->d.plant.fixed_step = value[i];
        } else if (is_sensor(vr[i])) {
            *sensor_slot(&m->d.plant, vr[i]) = value[i]; /* checked with the others at fmi2ExitInitializationMode */
        } else {
            *input_slot(&m->d.in, vr[i]) = value[i]; /* any number: fmi2DoStep refuses the bad ones */
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    fmu_instance *m = instance(c, "fmi2SetInteger", MODE_ANY & ~MODE_TERMINATED);
    size_t i;
    if (m == NULL || check_arrays(m, "fmi2SetInteger", vr, nvr, value) != fmi2OK) {
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        if (vr[i] == VR_STATUS || (vr[i] >= VR_FIRST_INTEGER_OUTPUT && vr[i] < VR_FIRST_SENSOR)) {
            return fail(m, "fmi2SetInteger: value reference %u (%s) is an output", (unsigned)vr[i],
                        vr[i] == VR_STATUS ? "status" : "a count or a cycle index");
        }
        if (vr[i] != VR_MAX_STEPS && vr[i] != VR_SENSOR_SEED) {
            return fail(m, "fmi2SetInteger: no Integer variable has value reference %u (max_steps is %d, "
                        "sensor_seed %d)", (unsigned)vr[i], VR_MAX_STEPS, VR_SENSOR_SEED);
        }
        if (!(m->d.mode & MODE_BEFORE_STEP)) {
            return fail(m, "fmi2SetInteger: %s is a fixed parameter: set it before fmi2ExitInitializationMode",
                        vr[i] == VR_MAX_STEPS ? "max_steps" : "sensor_seed");
        }
        if (vr[i] == VR_MAX_STEPS && value[i] < 1) {
            return fail(m, "fmi2SetInteger: max_steps = %d: must be >= 1", (int)value[i]);
        }
    }
    for (i = 0; i < nvr; i++) {
        if (vr[i] == VR_MAX_STEPS) {
            m->d.plant.max_steps = value[i];
        } else {
            m->d.sensor_seed = value[i]; /* any Integer: the generators are seeded from it at initialization's end */
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    return none_of_type(c, "fmi2SetBoolean", vr, nvr, value);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    return none_of_type(c, "fmi2SetString", vr, nvr, value);
}

@STATE_FUNCTIONS@

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    fmu_instance *m = instance(c, "fmi2DoStep", MODE_STEP);
    pwmctl_plant_outputs out;
    double end, tol;
    int status;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (m == NULL) {
        return fmi2Error;
    }
    end = currentCommunicationPoint + communicationStepSize;
    if (!isfinite(currentCommunicationPoint) || !isfinite(communicationStepSize) || !(communicationStepSize > 0.0)
        || !isfinite(end)) {
        return fail(m, "fmi2DoStep: currentCommunicationPoint = %g, communicationStepSize = %g: need finite "
                    "values and a step > 0", currentCommunicationPoint, communicationStepSize);
    }
    tol = slack(m, end, communicationStepSize);
    if (fabs(currentCommunicationPoint - m->d.time) > tol) {
        return fail(m, "fmi2DoStep: currentCommunicationPoint = %.17g s does not continue from the last "
                    "communication point, %.17g s", currentCommunicationPoint, m->d.time);
    }
    if (m->d.stop_defined && end > m->d.stop_time + tol) {
        return fail(m, "fmi2DoStep: the step to %.17g s passes the stop time, %.17g s", end, m->d.stop_time);
    }
    status = pwmctl_plant_advance(&m->d.plant, &m->d.in, end - m->d.t_start, &out);
    m->d.status = status;
    if (status == PWMCTL_PLANT_TOO_MANY_STEPS) { /* the plant is left at c: fmi2LastSuccessfulTime */
        fmu_log(m, fmi2Discard, "logStatusDiscard", "fmi2DoStep from %.17g s to %.17g s: pwmctl_plant_advance "
                "returned %s (%d): more than max_steps = %lld steps; the plant is left at %.17g s "
                "(fmi2LastSuccessfulTime)", m->d.time, end, status_name(status), status,
                m->d.plant.max_steps, m->d.time);
        return fmi2Discard;
    }
    if (status != PWMCTL_PLANT_OK) {
        const char *what = status == PWMCTL_PLANT_BAD_INPUT
            ? "an input is not finite, the sleeve command is off the stroke, or a speed or the needle valve is "
              "outside its range (0: the preset's)" : "the integration failed on these inputs";
        return fail(m, "fmi2DoStep from %.17g s to %.17g s: pwmctl_plant_advance returned %s (%d) with %s = %.17g "
                    "m (stroke [0, %.17g] m), %s = %.17g rad/s, %s = %.17g rad/s, %s = %.17g m2: %s; the plant is "
                    "left at %.17g s", m->d.time, end, status_name(status), status, INPUT_NAMES[0],
                    m->d.in.sleeve_command, STROKE, INPUT_NAMES[1], m->d.in.valve_speed, INPUT_NAMES[2],
                    m->d.in.pump_speed, INPUT_NAMES[3], m->d.in.needle_valve_area, what, m->d.time);
    }
    m->d.calls += 1;
    m->d.out = out;
    m->d.time = end;
    if (m->log_events) {
        fmu_log(m, fmi2OK, "logEvents", "advance %lld to t = %.17g s: load flow %.17g m3/s, %.0f steps, %.0f "
                "rejected, %.0f events", m->d.calls, end, out.load_flow, out.steps, out.rejected, out.events);
    }
    return fmi2OK;
}

@STATUS_FUNCTIONS@
'''
