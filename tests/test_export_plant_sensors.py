"""The plant C's per-advance sums, full cycle statistics and sensor filters against the closed loop's own.

A co-simulation master steps the plant at the loop's boundaries (pwmctl.closedloop.loop.run_loop) and must
reproduce it: the interval means (sums / duration), the cycle table's rows merged per cycle, and the sensors'
noise-free samples. Here run_loop runs a scripted command history with noise-free sensors (noise 0, no
quantization, a range that never clips), so what it reads is ``Measurement.filtered`` itself, and the C is driven
by the harness with one advance per interval; everything is compared bit for bit.
"""

import math
import shutil

import numpy as np
import pytest

from pwmctl.closedloop import metrics
from pwmctl.closedloop.loop import run_loop
from pwmctl.export.plant_c import CYCLE_FIELDS, DEFAULT_MAX_STEPS, periodic_start, plant_c_sources
from pwmctl.export.plant_fmu import SENSOR_PARAMETERS, build_plant_fmu, sensor_starts
from pwmctl.export.plant_harness import PlantHarnessError, build_plant_harness, merged_cycles
from pwmctl.params import MM, preset
from pwmctl.rig import kernel
from pwmctl.rig.plant import plant_constants
from pwmctl.rig.sensors import FlowSensorParams, PressureSensorParams, SensorStream

RIG = preset("omara-rig")
# 100 Hz: asynchronous to the 60 Hz PWM; the pressure sensor with a high-pass that acts within the run.
FLOW = FlowSensorParams(noise_std=0.0, quantization=0.0, sample_rate=100.0, range_min=-0.1, range_max=0.1)
PRESSURE = PressureSensorParams(noise_std=0.0, quantization=0.0, sample_rate=100.0, highpass_time_constant=0.05,
                                range_min=-5e8, range_max=5e8)
LEVELS = (9.0 * MM, 11.0 * MM, 13.4 * MM, 15.0 * MM)


def settings(flow, pressure):
    return (flow.bandwidth, flow.highpass_time_constant, flow.sample_rate, pressure.bandwidth,
            pressure.highpass_time_constant, pressure.sample_rate)


@pytest.fixture(scope="session", autouse=True)
def need_gcc():
    if shutil.which("gcc") is None:
        pytest.fail("gcc is needed for the plant export tests")


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    return build_plant_harness(plant_c_sources(RIG), tmp_path_factory.mktemp("sensors"))


class Scripted:
    """A controller that issues a fixed command sequence (sample_time, step, info, status: what run_loop uses)."""

    def __init__(self, sample_time, commands):
        self.sample_time = sample_time
        self.commands = list(commands)
        self.i = 0
        self.info = {}
        self.status = 0

    def step(self, reference, y):
        c = self.commands[min(self.i, len(self.commands) - 1)]
        self.i += 1
        return c


def loop_and_c(harness, cycles_per_sample, n, seed=3):
    """run_loop with noise-free sensors over a scripted history, and the C with one advance per interval."""
    rng = np.random.default_rng(seed)
    commands = rng.choice(LEVELS, n)
    ts = cycles_per_sample * RIG.cycle_period
    start = periodic_start(RIG, LEVELS[1])
    res = run_loop(RIG, Scripted(ts, commands), lambda t: 0.0, n * ts, state=start, command=LEVELS[1],
                   flow_sensor=FLOW, pressure_sensor=PRESSURE)
    s = res.samples
    rows = np.column_stack([s["t"][1:], s["command"][:-1], np.full(n, float(DEFAULT_MAX_STEPS))])
    c = harness.run(start, rows, sensors=settings(FLOW, PRESSURE))
    assert np.all(c.status == 0)
    return res, c


@pytest.mark.parametrize("cycles_per_sample", [1.5, 9.7])
def test_interval_means_cycles_and_sensor_samples_are_the_loops_bit_for_bit(harness, cycles_per_sample):
    """1.5 cycles a sample (cycles in two advances, samples on the boundaries every other interval: 100 Hz and
    40 Hz meet), and 9.7 (10-11 rows an advance: numpy's pairwise sum, not a sequential one)."""
    n = 40 if cycles_per_sample < 2 else 8
    res, c = loop_and_c(harness, cycles_per_sample, n)
    s, o = res.samples, c.outputs
    # The interval means: the advance's sums over its duration, as the loop divides them.
    for name, total in (("flow_true", "load_volume"), ("pump_pressure", "int_pump_pressure"),
                        ("load_pressure", "int_load_pressure"), ("sleeve_position", "int_sleeve_position")):
        assert np.array_equal(s[name][1:], o[total] / o["duration"]), name
    # The sensors: the latest noise-free sample of each interval, NaN where none fell in it.
    for name, prefix in (("flow_measured", "flow_sensor"), ("pressure_measured", "pressure_sensor")):
        count = np.diff(np.r_[0.0, o[f"{prefix}_samples"]])
        assert np.all(count[1:] >= 1) or cycles_per_sample < 2
        expected = np.where(count > 0, o[f"{prefix}_filtered"], math.nan)
        assert np.array_equal(s[name][1:], expected, equal_nan=True), name
    # Total samples: k/100 for k = 0 .. floor(100 t_end).
    assert o["flow_sensor_samples"][-1] == math.floor(100.0 * s["t"][-1] + 1e-9) + 1
    assert o["pressure_sensor_samples"][-1] == o["flow_sensor_samples"][-1]
    # The cycles: the loop's table merged per cycle is the C's log, the open one its running sums.
    table = res.cycle_table
    merged = merged_cycles([table], keep_last=True)
    assert np.array_equal(c.cycles, merged[:-1])
    last = merged[-1]
    fields = [name for name, _, _ in CYCLE_FIELDS]
    assert o["open_cycle_index"][-1] == last[0]
    for name, field in (("duration", "duration"), ("load_volume", "load_volume"), ("load_energy", "load_energy"),
                        ("pump_energy", "pump_energy"), ("load_flow_max", "q_max"), ("load_flow_min", "q_min")):
        assert o[f"open_cycle_{name}"][-1] == last[fields.index(field)], name
        assert o[f"last_cycle_{name}"][-1] == c.cycles[-1, fields.index(field)], name
    assert o["cycles_completed"][-1] == len(c.cycles) and o["last_cycle_index"][-1] == c.cycles[-1, 0]
    # The ripple metric from the C's cycles (completed and open), as metrics.cycle_ripple takes the table.
    ripple = metrics.cycle_ripple(table)
    rows = np.vstack([c.cycles, [last]])
    assert np.array_equal(ripple, (rows[:, fields.index("q_max")] - rows[:, fields.index("q_min")])[1:-1])
    assert np.ptp(s["pressure_measured"][1:][np.isfinite(s["pressure_measured"][1:])]) > 0.0


def test_a_long_advance_sums_its_rows_as_numpy_does(harness):
    """One advance of 200 cycles (pairwise sums split in halves above 128 rows) and a few short ones."""
    start = periodic_start(RIG, LEVELS[2])
    period = RIG.cycle_period
    ends = np.array([200.3, 203.6, 204.1, 204.2, 215.0]) * period
    rows = np.column_stack([ends, np.full(ends.size, LEVELS[2]), np.full(ends.size, float(DEFAULT_MAX_STEPS))])
    c = harness.run(start, rows)
    consts = plant_constants(RIG)
    st, t0 = start.copy(), 0.0
    for i, t_end in enumerate(ends):
        status, st, table, _, _ = kernel.integrate_full(st, t0, t_end, LEVELS[2], consts, 1e-2, 1.0, 0, 10**8)
        assert status == 0
        for name, col in (("duration", kernel.F_DURATION), ("load_volume", kernel.F_LOAD_VOLUME),
                          ("int_pump_pressure", kernel.F_INT_P), ("int_load_pressure", kernel.F_INT_PLOAD),
                          ("int_sleeve_position", kernel.F_INT_X)):
            assert c.outputs[name][i] == table[:, col].sum(), (i, name)
        t0 = t_end
    assert c.outputs["flow_sensor_samples"][-1] == 0  # both sensors off by default


def test_the_sensor_samples_are_sensor_streams_one_by_one(harness):
    """Advances shorter than the sample period (at most one sample each): every sample of the C's filters is
    SensorStream's, fed the kernel's record point by point, with the preset's sensors but at 100 Hz."""
    flow = FlowSensorParams(sample_rate=100.0)
    pressure = PressureSensorParams(sample_rate=100.0, highpass_time_constant=0.02, bandwidth=300.0)
    start = periodic_start(RIG, LEVELS[0])
    rng = np.random.default_rng(11)
    ends = np.cumsum(rng.uniform(0.2e-2, 0.9e-2, 60))
    xc = rng.choice(LEVELS, ends.size)
    rows = np.column_stack([ends, xc, np.full(ends.size, float(DEFAULT_MAX_STEPS))])
    c = harness.run(start, rows, sensors=settings(flow, pressure))
    consts = plant_constants(RIG)
    streams = [SensorStream(flow, 0, t_start=0.0), SensorStream(pressure, 1, t_start=0.0)]
    st, t0 = start.copy(), 0.0
    seen = [[], []]
    for i, t_end in enumerate(ends):
        status, st, _, rec, n = kernel.integrate_full(st, t0, t_end, xc[i], consts, 1e-2, 1.0, 10**5, 10**8)
        assert status == 0
        for j, (stream, col) in enumerate(zip(streams, (kernel.R_Q, kernel.R_P), strict=True)):
            if i == 0:
                m = stream.advance(rec[:n, kernel.R_T], rec[:n, col])
            else:
                m = stream.advance(np.r_[stream.t_last, rec[1:n, kernel.R_T]],
                                   np.r_[stream.signal_last, rec[1:n, col]])
            seen[j].extend(zip(m.t, m.filtered, strict=True))
            prefix = ("flow_sensor", "pressure_sensor")[j]
            assert c.outputs[f"{prefix}_samples"][i] == len(seen[j])
            if len(m):
                assert c.outputs[f"{prefix}_sample_time"][i] == m.t[-1]
                assert c.outputs[f"{prefix}_filtered"][i] == m.filtered[-1], (i, j)
        t0 = t_end
    assert len(seen[0]) == math.floor(100.0 * ends[-1]) + 1


@pytest.mark.parametrize("bad", [(math.nan, 0.0, 60.0), (-1.0, 0.0, 60.0), (math.inf, 0.0, 60.0),
                                 (8.0, -1.0, 60.0), (8.0, math.inf, 60.0), (8.0, 0.0, 0.0), (8.0, 0.0, -60.0),
                                 (8.0, 0.0, math.nan), (1e308, 0.0, 60.0)])
def test_hostile_sensor_settings_are_refused(harness, bad):
    rows = np.array([[0.01, LEVELS[0], 1e8]])
    with pytest.raises(PlantHarnessError, match="set_sensor refuses"):
        harness.run(periodic_start(RIG, LEVELS[0]), rows, sensors=(*bad, 0.0, 0.0, 0.0))
    with pytest.raises(PlantHarnessError, match="set_sensor refuses"):
        harness.run(periodic_start(RIG, LEVELS[0]), rows, sensors=(0.0, 0.0, 0.0, *bad))


@pytest.fixture(scope="module")
def sensor_fmu(tmp_path_factory):
    return build_plant_fmu(RIG, tmp_path_factory.mktemp("fmu") / "plant.fmu", flow_sensor=FLOW,
                           pressure_sensor=PRESSURE, periodic_state=periodic_start(RIG, LEVELS[1]))


def open_fmu(path, tmp_path):
    from test_export_fmu import Calls, open_slave

    calls = Calls()
    slave, md = open_slave(path, tmp_path, calls)
    return slave, {v.name: v.valueReference for v in md.modelVariables}, calls


def test_the_fmu_stepped_at_the_loops_boundaries_is_the_loop(harness, sensor_fmu, tmp_path):
    """FMPy's FMU2Slave, one doStep per sample interval (t_k, t_k+1], the command set before it: the interval
    means from the step's sums, the sensors' samples and the cycle statistics are run_loop's, bit for bit."""
    res, c = loop_and_c(harness, 1.5, 30)
    s = res.samples
    slave, vr, _ = open_fmu(sensor_fmu, tmp_path)
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    reals = ["advance_duration", "advance_load_volume", "advance_int_pump_pressure", "advance_int_load_pressure",
             "advance_int_sleeve_position", "flow_sensor_filtered", "flow_sensor_sample_time",
             "pressure_sensor_filtered", "open_cycle_load_flow_max", "last_cycle_load_energy"]
    ints = ["flow_sensor_samples", "pressure_sensor_samples", "cycles_completed", "open_cycle_index"]
    got = {name: [] for name in reals + ints}
    t = 0.0
    for i in range(len(s["t"]) - 1):
        slave.setReal([vr["sleeve_command"]], [float(s["command"][i])])
        h = s["t"][i + 1] - t
        assert t + h == s["t"][i + 1]  # the loop's boundary exactly (Sterbenz: t_k+1 <= 2 t_k after the first)
        slave.doStep(t, h)
        t += h
        for name, value in zip(reals, slave.getReal([vr[n] for n in reals]), strict=True):
            got[name].append(value)
        for name, value in zip(ints, slave.getInteger([vr[n] for n in ints]), strict=True):
            got[name].append(value)
    got = {name: np.array(v) for name, v in got.items()}
    dur = got["advance_duration"]
    assert np.array_equal(s["flow_true"][1:], got["advance_load_volume"] / dur)
    assert np.array_equal(s["pump_pressure"][1:], got["advance_int_pump_pressure"] / dur)
    assert np.array_equal(s["load_pressure"][1:], got["advance_int_load_pressure"] / dur)
    assert np.array_equal(s["sleeve_position"][1:], got["advance_int_sleeve_position"] / dur)
    for name, prefix in (("flow_measured", "flow_sensor"), ("pressure_measured", "pressure_sensor")):
        count = np.diff(np.r_[0, got[f"{prefix}_samples"]])
        assert np.array_equal(s[name][1:], np.where(count > 0, got[f"{prefix}_filtered"], math.nan),
                              equal_nan=True)
    for name in reals + ints:  # the FMU is the plant C (the harness) call for call
        assert np.array_equal(got[name], c.outputs[name.removeprefix("advance_")]), name
    slave.terminate()
    slave.freeInstance()


@pytest.mark.parametrize("name", ["flow_sensor_bandwidth", "flow_sensor_highpass_time_constant",
                                  "flow_sensor_sample_rate", "pressure_sensor_bandwidth",
                                  "pressure_sensor_highpass_time_constant", "pressure_sensor_sample_rate"])
def test_hostile_sensor_parameters_are_refused_by_the_fmu(sensor_fmu, tmp_path, name):
    from fmpy.fmi1 import FMICallException

    slave, vr, calls = open_fmu(sensor_fmu, tmp_path)
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    for bad in (math.nan, -1.0, math.inf, -math.inf):
        with pytest.raises(FMICallException):
            slave.setReal([vr[name]], [bad])
        assert name in calls.messages[-1][2]
    starts = dict(zip((n for n, *_ in SENSOR_PARAMETERS), sensor_starts(FLOW, PRESSURE), strict=True))
    assert slave.getReal([vr[name]]) == [starts[name]]  # unchanged
    if name.endswith("sample_rate"):  # a sensor that is on with a rate of 0: refused when initialization ends
        slave.setReal([vr[name]], [0.0])
        with pytest.raises(FMICallException):
            slave.exitInitializationMode()
        assert "sensor parameters are refused" in calls.messages[-1][2]
        slave.setReal([vr[name]], [100.0])
    elif name.endswith("bandwidth"):  # 0: the sensor is off
        slave.setReal([vr[name]], [0.0])
    slave.exitInitializationMode()
    slave.setReal([vr["sleeve_command"]], [LEVELS[1]])
    slave.doStep(0.0, 0.05)
    samples = slave.getInteger([vr[f"{name.split('_')[0]}_sensor_samples"]])[0]
    assert samples == (0 if name.endswith("bandwidth") else 6)  # 100 Hz: k = 0 .. 5
    with pytest.raises(FMICallException):  # a fixed parameter: not in step mode
        slave.setReal([vr[name]], [10.0])
    slave.freeInstance()


def test_cli_export_plant_takes_the_sensor_settings(tmp_path):
    import json

    import fmpy

    from pwmctl.cli import main

    main(["export-plant", "--target", "fmu", "--preset", "omara-rig", "--set", "sensors.flow.sample_rate_hz=100",
          "--set", "sensors.pressure.highpass_time_constant=0.05", "--out", str(tmp_path / "fmu")])
    md = fmpy.read_model_description(str(tmp_path / "fmu" / "pwmctl_plant.fmu"))
    starts = {v.name: float(v.start) for v in md.modelVariables if v.name.endswith(("_rate", "_constant"))}
    assert starts["flow_sensor_sample_rate"] == 100.0 and starts["pressure_sensor_highpass_time_constant"] == 0.05
    main(["export-plant", "--target", "c", "--preset", "omara-rig", "--set", "sensors.flow.bandwidth_hz=4",
          "--out", str(tmp_path / "c")])
    sensors = json.loads((tmp_path / "c" / "plant.json").read_text())["sensors"]
    assert sensors["flow"]["bandwidth_hz"] == 4.0 and sensors["pressure"]["sample_rate_hz"] == 60.0


# --- the transducers' readings: noise, quantization and range in the plant C ----------------------------------

M64 = 2**64 - 1
WIDE = (-1.7976931348623157e308, 1.7976931348623157e308)
RATE = 20000.0  # samples a second: one advance per sample


class Xoshiro:
    """The plant C's generator written again from its spec: xoshiro256** seeded by splitmix64, polar normals."""

    def __init__(self, seed):
        x, self.s = seed % 2**64, []
        for _ in range(4):
            x = (x + 0x9E3779B97F4A7C15) & M64
            z = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & M64
            z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
            self.s.append(z ^ (z >> 31))

    @staticmethod
    def rotl(x, k):
        return ((x << k) | (x >> (64 - k))) & M64

    def next(self):
        s = self.s
        result = (self.rotl((s[1] * 5) & M64, 7) * 9) & M64
        t = (s[1] << 17) & M64
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = self.rotl(s[3], 45)
        return result

    def normal(self):
        while True:
            u = 2.0 * ((self.next() >> 11) * (1.0 / 9007199254740992.0)) - 1.0
            v = 2.0 * ((self.next() >> 11) * (1.0 / 9007199254740992.0)) - 1.0
            r = u * u + v * v
            if 0.0 < r < 1.0:
                return u * math.sqrt(-2.0 * math.log(r) / r)


def test_the_generators_twin_is_splitmix64_and_xoshiro256starstar():
    assert Xoshiro(0).s[0] == 0xE220A8397B1DCDAF  # splitmix64's first output from 0 (Vigna's reference)
    g = Xoshiro(0)
    g.s = [1, 2, 3, 4]
    assert [g.next() for _ in range(3)] == [11520, 0, 1509978240]  # from (1, 2, 3, 4): rand_xoshiro's vector


def reading_run(harness, n, flow_reading=(0.0, 0.0, *WIDE, 0), pressure_reading=(0.0, 0.0, *WIDE, 1),
                pressure_on=True, rate=RATE):
    """n advances to (k + 0.5)/rate, k = 0 .. n-1: one sample each; both sensors at ``rate``."""
    start = periodic_start(RIG, LEVELS[1])
    ends = (np.arange(n) + 0.5) / rate
    rng = np.random.default_rng(5)
    xc = np.repeat(rng.choice(LEVELS, n // 200 + 1), 200)[:n]
    rows = np.column_stack([ends, xc, np.full(n, float(DEFAULT_MAX_STEPS))])
    sensors = (8.0, 0.0, rate, 5000.0 if pressure_on else 0.0, 0.05, rate)
    c = harness.run(start, rows, sensors=sensors, readings=(*flow_reading, *pressure_reading))
    assert np.all(c.status == 0)
    assert np.array_equal(c.outputs["flow_sensor_samples"], np.arange(1, n + 1))
    return c.outputs


def test_a_reading_without_noise_quantization_or_range_is_the_filtered_value(harness):
    o = reading_run(harness, 400)
    for p in ("flow", "pressure"):
        assert np.array_equal(o[f"{p}_sensor_reading"], o[f"{p}_sensor_filtered"])
    o = reading_run(harness, 400, (0.0, 0.0, -1.0, 1.0, 7), (0.0, 0.0, -1e9, 1e9, 99))
    for p in ("flow", "pressure"):
        assert np.array_equal(o[f"{p}_sensor_reading"], o[f"{p}_sensor_filtered"])


def test_quantization_and_range_are_numpys_on_the_cs_own_filtered_value(harness):
    """Noise-free: numpy's quantize and clip of the C's filtered samples; with noise: of the filtered value plus
    noise_std times the generator's normals (the twin's), bit for bit."""
    o = reading_run(harness, 400)
    flow, pressure = o["flow_sensor_filtered"], o["pressure_sensor_filtered"]
    q_flow, q_p = np.ptp(flow) / 37.0, np.ptp(pressure) / 23.0
    lo, hi = np.quantile(flow, 0.2), np.quantile(flow, 0.7)  # a range that clips at both ends
    plo, phi = np.quantile(pressure, 0.1), np.quantile(pressure, 0.95)
    got = reading_run(harness, 400, (0.0, q_flow, lo, hi, 0), (0.0, q_p, plo, phi, 1))
    assert np.array_equal(got["flow_sensor_filtered"], flow)
    expected = np.clip(q_flow * np.round(flow / q_flow), lo, hi)
    assert np.array_equal(got["flow_sensor_reading"], expected)
    assert np.any(expected == lo) and np.any(expected == hi) and np.unique(expected).size > 5
    assert np.array_equal(got["pressure_sensor_reading"], np.clip(q_p * np.round(pressure / q_p), plo, phi))
    # A range wholly above the flow and wholly below the pressure: the readings are its ends.
    ends = reading_run(harness, 400, (0.0, 0.0, flow.max() + 1e-6, 1.0, 0),
                       (0.0, 0.0, -1e9, pressure.min() - 1.0, 1))
    assert np.all(ends["flow_sensor_reading"] == flow.max() + 1e-6)
    assert np.all(ends["pressure_sensor_reading"] == pressure.min() - 1.0)
    # With noise: the twin's normals, one per sample, in the sample order.
    noise = 0.3 * q_flow
    got = reading_run(harness, 400, (noise, q_flow, lo, hi, 12345), (2e4, q_p, plo, phi, 2**64 - 1))
    z = np.array([g.normal() for g in [Xoshiro(12345)] for _ in range(400)])
    assert np.array_equal(got["flow_sensor_reading"], np.clip(q_flow * np.round((flow + noise * z) / q_flow), lo, hi))
    zp = np.array([g.normal() for g in [Xoshiro(2**64 - 1)] for _ in range(400)])
    assert np.array_equal(got["pressure_sensor_reading"],
                          np.clip(q_p * np.round((pressure + 2e4 * zp) / q_p), plo, phi))


def test_the_noise_is_white_standard_normal(harness):
    """24000 samples at 20 kHz: the mean, the std, the lag-1 autocorrelation and the mass beyond 2 sigma of
    (reading - filtered) / noise_std, for both sensors."""
    n = 24000
    o = reading_run(harness, n, (1e-5, 0.0, *WIDE, 2024), (1e4, 0.0, *WIDE, 2025))
    for p, noise in (("flow", 1e-5), ("pressure", 1e4)):
        z = (o[f"{p}_sensor_reading"] - o[f"{p}_sensor_filtered"]) / noise
        assert abs(z.mean()) < 4 / math.sqrt(n), p
        assert abs(z.std() - 1.0) < 0.03, p
        c = z - z.mean()
        assert abs(np.dot(c[1:], c[:-1]) / np.dot(c, c)) < 4 / math.sqrt(n), p
        beyond = np.mean(np.abs(z) > 2.0)
        assert abs(beyond - 0.0455) < 4 * math.sqrt(0.0455 * 0.9545 / n), (p, beyond)


def test_the_seed_sets_the_readings_and_each_sensor_has_its_own_generator(harness):
    flow = (1e-5, 0.0, *WIDE, 77)
    a = reading_run(harness, 300, flow, (1e4, 0.0, *WIDE, 78))
    b = reading_run(harness, 300, flow, (1e4, 0.0, *WIDE, 78))
    assert np.array_equal(a["flow_sensor_reading"], b["flow_sensor_reading"])
    assert np.array_equal(a["pressure_sensor_reading"], b["pressure_sensor_reading"])
    other = reading_run(harness, 300, (1e-5, 0.0, *WIDE, 76), (1e4, 0.0, *WIDE, 79))
    assert np.all(other["flow_sensor_reading"] != a["flow_sensor_reading"])
    assert np.all(other["pressure_sensor_reading"] != a["pressure_sensor_reading"])
    off = reading_run(harness, 300, flow, pressure_on=False)  # the pressure sensor off: the flow's noise the same
    assert np.array_equal(off["flow_sensor_reading"], a["flow_sensor_reading"])
    assert np.all(off["pressure_sensor_samples"] == 0) and np.all(off["pressure_sensor_reading"] == 0.0)
    quiet = reading_run(harness, 300, (2e-5, 0.0, *WIDE, 77), (0.0, 0.0, *WIDE, 78))  # one normal a sample
    assert np.allclose((quiet["flow_sensor_reading"] - quiet["flow_sensor_filtered"]) / 2,
                       a["flow_sensor_reading"] - a["flow_sensor_filtered"], rtol=1e-6, atol=1e-15)


@pytest.mark.parametrize("bad", [(math.nan, 0.0, -1.0, 1.0), (-1e-9, 0.0, -1.0, 1.0), (math.inf, 0.0, -1.0, 1.0),
                                 (0.0, math.nan, -1.0, 1.0), (0.0, -1.0, -1.0, 1.0), (0.0, math.inf, -1.0, 1.0),
                                 (0.0, 0.0, 1.0, 1.0), (0.0, 0.0, 2.0, 1.0), (0.0, 0.0, math.nan, 1.0),
                                 (0.0, 0.0, -1.0, math.inf)])
def test_hostile_reading_settings_are_refused(harness, bad):
    rows = np.array([[0.01, LEVELS[0], 1e8]])
    for readings in ((*bad, 0, 0.0, 0.0, *WIDE, 1), (0.0, 0.0, *WIDE, 0, *bad, 1)):
        with pytest.raises(PlantHarnessError, match="set_sensor_reading refuses"):
            harness.run(periodic_start(RIG, LEVELS[0]), rows, readings=readings)


NOISY = {"flow_sensor_noise_std": 1e-5, "flow_sensor_quantization": 1e-6, "pressure_sensor_noise_std": 2e4,
         "pressure_sensor_quantization": 1e3}


def start_noisy(path, tmp_path, seed=None):
    slave, vr, calls = open_fmu(path, tmp_path)
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.setReal([vr[n] for n in NOISY], list(NOISY.values()))
    if seed is not None:
        slave.setInteger([vr["sensor_seed"]], [seed])
    slave.exitInitializationMode()
    slave.setReal([vr["sleeve_command"]], [LEVELS[1]])
    return slave, vr, calls


def step_readings(slave, vr, t, n, h=0.004):
    names = ["flow_sensor_reading", "pressure_sensor_reading", "flow_sensor_filtered", "pressure_sensor_filtered"]
    out = []
    for _ in range(n):
        slave.doStep(t, h)
        t += h
        out.append(slave.getReal([vr[name] for name in names]))
    return np.array(out), t


def test_the_fmus_readings_follow_its_seed_and_repeat_after_a_restored_state(sensor_fmu, tmp_path):
    """100 Hz sensors, a step of 4 ms (a sample in most steps): the readings are noisy, quantized and the seed's;
    a state got and set again, or serialized and deserialized, gives the same readings after it."""
    slave, vr, _ = start_noisy(sensor_fmu, tmp_path)
    first, t = step_readings(slave, vr, 0.0, 20)
    assert np.any(first[:, 0] != first[:, 2]) and np.any(first[:, 1] != first[:, 3])
    q = first[:, 0] / 1e-6
    assert np.array_equal(q, np.round(q))
    state = slave.getFMUstate()
    blob = slave.serializeFMUstate(state)
    after, _ = step_readings(slave, vr, t, 30)
    slave.setFMUstate(state)
    again, _ = step_readings(slave, vr, t, 30)
    assert np.array_equal(again, after)
    slave.setFMUstate(slave.deSerializeFMUstate(blob))
    again, _ = step_readings(slave, vr, t, 30)
    assert np.array_equal(again, after)
    slave.freeFMUstate(state)
    slave.freeInstance()
    # The same seed: the same readings; another: others (the filtered values the same).
    for seed, equal in ((0, True), (9, False)):
        other, vr2, _ = start_noisy(sensor_fmu, tmp_path / f"s{seed}", seed=seed)
        got, _ = step_readings(other, vr2, 0.0, 20)
        assert np.array_equal(got[:, 2:], first[:, 2:])
        assert np.array_equal(got[:, :2], first[:, :2]) == equal
        other.freeInstance()


@pytest.mark.parametrize("name", ["flow_sensor_noise_std", "flow_sensor_quantization", "flow_sensor_range_min",
                                  "pressure_sensor_range_max", "pressure_sensor_noise_std"])
def test_hostile_reading_parameters_are_refused_by_the_fmu(sensor_fmu, tmp_path, name):
    from fmpy.fmi1 import FMICallException

    slave, vr, calls = open_fmu(sensor_fmu, tmp_path)
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    before = slave.getReal([vr[name]])
    bad = (math.nan, math.inf, -math.inf) + ((-1.0,) if not name.endswith(("_min", "_max")) else ())
    for value in bad:
        with pytest.raises(FMICallException):
            slave.setReal([vr[name]], [value])
        assert name in calls.messages[-1][2]
    assert slave.getReal([vr[name]]) == before
    if name.endswith(("_min", "_max")):  # an empty range: refused when initialization ends
        prefix = name.rsplit("_", 2)[0]
        lo, hi = slave.getReal([vr[f"{prefix}_range_min"], vr[f"{prefix}_range_max"]])
        slave.setReal([vr[name]], [hi if name.endswith("_min") else lo])
        with pytest.raises(FMICallException):
            slave.exitInitializationMode()
        assert "range_min < range_max" in calls.messages[-1][2]
        slave.setReal([vr[name]], [before[0]])
    slave.setInteger([vr["sensor_seed"]], [-5])  # any Integer is a seed
    slave.exitInitializationMode()
    with pytest.raises(FMICallException):  # fixed parameters: not in step mode
        slave.setReal([vr[name]], [1.0])
    with pytest.raises(FMICallException):
        slave.setInteger([vr["sensor_seed"]], [3])
    assert slave.getInteger([vr["sensor_seed"]]) == [-5]
    slave.doStep(0.0, 0.05)
    slave.freeInstance()


def test_cli_export_plant_takes_the_reading_settings_and_the_seed(tmp_path):
    import json

    import fmpy

    from pwmctl.cli import main

    main(["export-plant", "--target", "fmu", "--preset", "omara-rig", "--set", "sensors.flow.noise_std_lpm=0.05",
          "--seed", "42", "--out", str(tmp_path / "fmu")])
    md = fmpy.read_model_description(str(tmp_path / "fmu" / "pwmctl_plant.fmu"))
    starts = {v.name: v.start for v in md.modelVariables}
    assert float(starts["flow_sensor_noise_std"]) == pytest.approx(0.05e-3 / 60) and starts["sensor_seed"] == "42"
    main(["export-plant", "--target", "c", "--preset", "omara-rig", "--seed", "7", "--out", str(tmp_path / "c")])
    sensors = json.loads((tmp_path / "c" / "plant.json").read_text())["sensors"]
    assert sensors["flow"]["seed"] == 7 and sensors["pressure"]["seed"] == 8
    assert sensors["pressure"]["noise_std_Pa"] == PressureSensorParams().noise_std
