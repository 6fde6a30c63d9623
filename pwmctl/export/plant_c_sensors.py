"""The C99 text of what the plant keeps besides the kernel: numpy's sums of a call's rows, and the sensors' filters.

* :data:`PAIRWISE_C`: a call's sums (duration, load volume, the integrals) added as ``numpy.add.reduce`` adds a
  float64 column of the kernel's table (``table[:, F].sum()``, as :func:`pwmctl.closedloop.loop.run_loop` sums a
  call): 0 + the pairwise sum of the n rows, which is sequential below 8 rows, 8 interleaved partial sums up to 128
  and split in halves (rounded to a multiple of 8) above. The row count of a call is known before its first row,
  so the sum is streamed, with a stack of the pending left halves.
* :data:`SENSOR_C`: :class:`pwmctl.rig.sensors.SensorStream`'s noise-free part (``Measurement.filtered``): the
  low-pass and optional high-pass solved in closed form on each linear segment between the kernel's record points
  (the call's start, then every accepted step's end), sampled at k/sample_rate with the same expressions
  (``_propagate``, ``_phi``, ``_run``, ``_first_index``), in the same order of operations.
* :data:`NOISE_C`: the transducer's reading, ``clip(quantize(filtered + noise_std * z))`` as
  :func:`pwmctl.rig.sensors.readout` makes it, with z a standard normal of the sensor's own generator:
  xoshiro256** 1.0 (Blackman and Vigna), its four words seeded from a 64-bit seed by splitmix64, uniforms from
  its top 53 bits, normals by the polar (Marsaglia) Box-Muller method, the pair's second value discarded. Every
  sample a sensor takes draws exactly one standard normal (with noise_std 0 too), so a sensor's sequence depends
  only on its seed and its sample count: not on the other sensor, nor on its own noise level. The sequence is not
  numpy's (``default_rng(seed).standard_normal``); it is the same on every IEEE-754 target up to the libm's
  ``log`` (``sqrt`` is correctly rounded everywhere).
"""

from __future__ import annotations

#: The streamed pairwise sum of a call's rows (needs nothing but C99).
PAIRWISE_C = r"""
#define PW_COLS 5 /* duration, load volume, int load pressure, int pump pressure, int sleeve position */
#define PW_DEPTH 64
typedef struct {
    long leaf_n, leaf_i;          /* rows of the current leaf (at most 128), and of it seen */
    double r[8][PW_COLS], acc[PW_COLS];
    int depth;                    /* internal nodes on the path to the current leaf */
    long node_start[PW_DEPTH], node_n[PW_DEPTH];
    int went_right[PW_DEPTH];
    double pending[PW_DEPTH][PW_COLS]; /* a left half's sum, waiting for its right half */
    double total[PW_COLS];
} pairwise;

static long pw_half(long n)
{
    long n2 = n / 2;
    return n2 - n2 % 8;
}

/* Go down from the node (start, n) to its first leaf. */
static void pw_descend(pairwise *a, long start, long n)
{
    int c;
    while (n > 128) {
        a->node_start[a->depth] = start;
        a->node_n[a->depth] = n;
        a->went_right[a->depth] = 0;
        a->depth++;
        n = pw_half(n);
    }
    a->leaf_n = n;
    a->leaf_i = 0;
    for (c = 0; c < PW_COLS; c++) {
        a->acc[c] = 0.0;
    }
}

static void pw_start(pairwise *a, long n)
{
    int c;
    a->depth = 0;
    for (c = 0; c < PW_COLS; c++) {
        a->total[c] = 0.0;
    }
    pw_descend(a, 0, n);
}

static void pw_combine(const pairwise *a, double *v)
{
    int c;
    for (c = 0; c < PW_COLS; c++) {
        v[c] = ((a->r[0][c] + a->r[1][c]) + (a->r[2][c] + a->r[3][c]))
               + ((a->r[4][c] + a->r[5][c]) + (a->r[6][c] + a->r[7][c]));
    }
}

/* The next row's values. */
static void pw_add(pairwise *a, const double *x)
{
    const long n = a->leaf_n, i = a->leaf_i, blocks = n - n % 8;
    double v[PW_COLS];
    int c;
    if (n < 8) {
        for (c = 0; c < PW_COLS; c++) {
            a->acc[c] += x[c];
        }
    } else if (i < 8) {
        for (c = 0; c < PW_COLS; c++) {
            a->r[i][c] = x[c];
        }
    } else if (i < blocks) {
        for (c = 0; c < PW_COLS; c++) {
            a->r[i % 8][c] += x[c];
        }
    } else {
        if (i == blocks) {
            pw_combine(a, a->acc);
        }
        for (c = 0; c < PW_COLS; c++) {
            a->acc[c] += x[c];
        }
    }
    a->leaf_i = i + 1;
    if (a->leaf_i < n) {
        return;
    }
    /* The leaf is complete: its sum, then up the path while it completes right halves. */
    if (n >= 8 && n % 8 == 0) {
        pw_combine(a, v);
    } else {
        for (c = 0; c < PW_COLS; c++) {
            v[c] = a->acc[c];
        }
    }
    while (a->depth > 0) {
        const int d = a->depth - 1;
        if (!a->went_right[d]) {
            const long half = pw_half(a->node_n[d]);
            for (c = 0; c < PW_COLS; c++) {
                a->pending[d][c] = v[c];
            }
            a->went_right[d] = 1;
            pw_descend(a, a->node_start[d] + half, a->node_n[d] - half);
            return;
        }
        for (c = 0; c < PW_COLS; c++) {
            v[c] = a->pending[d][c] + v[c];
        }
        a->depth = d;
    }
    for (c = 0; c < PW_COLS; c++) {
        a->total[c] = 0.0 + v[c];
    }
}
"""

#: The transducers' noise generator and reading (needs ``pwmctl_plant_sensor``, <stdint.h>, <math.h>).
NOISE_C = r"""
/* xoshiro256** 1.0 (D. Blackman, S. Vigna, "Scrambled linear pseudorandom number generators", 2018; the
   reference code at prng.di.unimi.it, public domain), in portable C99 on uint64_t: a sensor's noise. */
static uint64_t rng_rotl(uint64_t x, int k)
{
    return (x << k) | (x >> (64 - k));
}

static uint64_t rng_next(uint64_t *s)
{
    const uint64_t result = rng_rotl(s[1] * UINT64_C(5), 7) * UINT64_C(9);
    const uint64_t t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rng_rotl(s[3], 45);
    return result;
}

/* splitmix64 (Vigna's reference): the generator's four words from a seed, as its authors recommend. Four
   consecutive outputs are distinct (a bijection of distinct counters), so never all zero. */
static uint64_t rng_splitmix64(uint64_t *x)
{
    uint64_t z = (*x += UINT64_C(0x9E3779B97F4A7C15));
    z = (z ^ (z >> 30)) * UINT64_C(0xBF58476D1CE4E5B9);
    z = (z ^ (z >> 27)) * UINT64_C(0x94D049BB133111EB);
    return z ^ (z >> 31);
}

static void rng_seed(uint64_t *s, uint64_t seed)
{
    uint64_t x = seed;
    int i;
    for (i = 0; i < 4; i++) {
        s[i] = rng_splitmix64(&x);
    }
}

/* A uniform double in [0, 1): the top 53 bits times 2^-53 (exact). */
static double rng_uniform(uint64_t *s)
{
    return (double)(rng_next(s) >> 11) * (1.0 / 9007199254740992.0);
}

/* A standard normal by the polar method (Marsaglia and Bray, 1964): u, v uniform on (-1, 1) until 0 < r < 1,
   then u sqrt(-2 ln r / r); the pair's second normal, v sqrt(...), is not kept (one draw per sample, no cache). */
static double rng_normal(uint64_t *s)
{
    double u, v, r;
    do {
        u = 2.0 * rng_uniform(s) - 1.0;
        v = 2.0 * rng_uniform(s) - 1.0;
        r = u * u + v * v;
    } while (r >= 1.0 || r == 0.0);
    return u * sqrt(-2.0 * log(r) / r);
}

/* pwmctl.rig.sensors.readout of one sample: filtered + noise_std z, to the nearest multiple of the quantization
   (rint: ties to even in the default rounding mode, as numpy.round), clipped to [range_min, range_max]. */
static double sensor_reading(const pwmctl_plant_sensor *f, double filtered, double z)
{
    double v = filtered + f->noise_std * z;
    if (f->quantization > 0.0) {
        v = f->quantization * rint(v / f->quantization);
    }
    return v < f->range_min ? f->range_min : v > f->range_max ? f->range_max : v;
}

/* Whether a reading's settings are usable: noise and quantization finite and >= 0, a finite range, min < max. */
static int reading_settings_ok(double noise_std, double quantization, double range_min, double range_max)
{
    return isfinite(noise_std) && noise_std >= 0.0 && isfinite(quantization) && quantization >= 0.0
           && isfinite(range_min) && isfinite(range_max) && range_min < range_max;
}
"""

#: The sensors' filters; needs ``pwmctl_plant_sensor``, TWO_PI and :data:`NOISE_C`.
SENSOR_C = r"""
/* pwmctl.rig.sensors._phi: (1 - e^-x)/x for x >= 0, phi(0) = 1. */
static double sensor_phi(double x)
{
    if (x == 0.0) {
        return 1.0;
    }
    return -expm1(-x) / x;
}

static double sensor_tau_l(const pwmctl_plant_sensor *f)
{
    return 1.0 / (TWO_PI * f->bandwidth); /* SensorParams.time_constant */
}

/* pwmctl.rig.sensors._propagate: the state (y, w) after tau on the segment u = u0 + s*tau, from (y0, w0). */
static void sensor_propagate(const pwmctl_plant_sensor *f, double y0, double w0, double u0, double s, double tau,
                             double *y, double *w)
{
    const double tau_l = sensor_tau_l(f), tau_h = f->highpass_time_constant;
    const double a = 1.0 / tau_l;
    const double ea = exp(-a * tau);
    double b, eb, d, e_ab, c;
    *y = u0 + s * tau + (y0 - u0) * ea + s * tau_l * expm1(-a * tau);
    if (tau_h <= 0.0) {
        *w = 0.0;
        return;
    }
    b = 1.0 / tau_h;
    eb = exp(-b * tau);
    d = (a - b) * tau;
    e_ab = d >= 0.0 ? eb * sensor_phi(d) : ea * sensor_phi(-d);
    c = y0 - u0 + s * tau_l;
    *w = w0 * eb - s * tau_h * expm1(-b * tau) - c * a * tau * e_ab;
}

static void sensor_take(pwmctl_plant_sensor *f, double t, double y, double w)
{
    f->samples += 1.0;
    f->sample_time = t;
    f->filtered = f->highpass_time_constant > 0.0 ? w : y;
    f->reading = sensor_reading(f, f->filtered, rng_normal(f->rng)); /* one standard normal a sample, always */
    f->next_index += 1.0;
}

/* The signal starts at (t0, u0), the filter at rest there (SensorStream without initial_value, initial_highpass
   0, t_start t0): the first sample is the first k/sample_rate >= t0 (pwmctl.rig.sensors._first_index). */
static void sensor_start(pwmctl_plant_sensor *f, double t0, double u0)
{
    double k;
    if (f->bandwidth == 0.0 || f->started) {
        return;
    }
    k = ceil(t0 * f->sample_rate);
    while (k / f->sample_rate < t0) {
        k += 1.0;
    }
    while ((k - 1.0) / f->sample_rate >= t0) {
        k -= 1.0;
    }
    f->started = 1;
    f->next_index = k;
    f->t_last = t0;
    f->signal_last = u0;
    f->lowpass = u0;
    f->highpass = 0.0;
}

/* The signal's next point (t1, u1), linear from the last: the samples before t1 (from the segment's start; one on
   its start takes the state there), then the state at t1 (pwmctl.rig.sensors._run). */
static void sensor_point(pwmctl_plant_sensor *f, double t1, double u1)
{
    double t0, u0, s, ts;
    if (!f->started) {
        return;
    }
    t0 = f->t_last;
    u0 = f->signal_last;
    s = (u1 - u0) / (t1 - t0);
    while ((ts = f->next_index / f->sample_rate) < t1) {
        const double tau = ts - t0;
        double y = f->lowpass, w = f->highpass;
        if (tau > 0.0) {
            sensor_propagate(f, f->lowpass, f->highpass, u0, s, tau, &y, &w);
        }
        sensor_take(f, ts, y, w);
    }
    sensor_propagate(f, f->lowpass, f->highpass, u0, s, t1 - t0, &f->lowpass, &f->highpass);
    f->t_last = t1;
    f->signal_last = u1;
}

/* The end of a call (a chunk's end): the samples on its last point. */
static void sensor_end(pwmctl_plant_sensor *f)
{
    if (!f->started) {
        return;
    }
    while (f->next_index / f->sample_rate <= f->t_last) {
        sensor_take(f, f->next_index / f->sample_rate, f->lowpass, f->highpass);
    }
}

/* Whether the settings are usable: off (bandwidth 0), or a finite positive bandwidth with a finite, positive
   low-pass time constant, a finite positive sample rate and a finite high-pass time constant >= 0. */
static int sensor_settings_ok(double bandwidth, double highpass_time_constant, double sample_rate)
{
    double tau_l;
    if (!isfinite(bandwidth) || !isfinite(highpass_time_constant) || !isfinite(sample_rate)) {
        return 0;
    }
    if (bandwidth == 0.0) {
        return highpass_time_constant >= 0.0 && sample_rate >= 0.0;
    }
    tau_l = 1.0 / (TWO_PI * bandwidth);
    return bandwidth > 0.0 && isfinite(tau_l) && tau_l > 0.0 && highpass_time_constant >= 0.0
           && sample_rate > 0.0;
}

/* Whether f is a sensor init, set_sensor, set_sensor_reading and advance make (a generator of four zero words
   never leaves zero: refused). */
static int sensor_ok(const pwmctl_plant_sensor *f)
{
    const double v[] = {f->t_last, f->signal_last, f->lowpass, f->highpass, f->next_index, f->samples,
                        f->sample_time, f->filtered, f->reading};
    size_t i;
    if (!sensor_settings_ok(f->bandwidth, f->highpass_time_constant, f->sample_rate)
        || !reading_settings_ok(f->noise_std, f->quantization, f->range_min, f->range_max)
        || (f->rng[0] == 0 && f->rng[1] == 0 && f->rng[2] == 0 && f->rng[3] == 0)
        || (f->started != 0 && f->started != 1) || (f->started && f->bandwidth == 0.0)) {
        return 0;
    }
    for (i = 0; i < sizeof v / sizeof v[0]; i++) {
        if (!isfinite(v[i])) {
            return 0;
        }
    }
    return f->samples >= 0.0 && f->next_index >= 0.0 && f->next_index == floor(f->next_index);
}
"""
