import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pwmctl.params import BAR, LPM, ParameterError, iter_parameters
from pwmctl.rig.sensors import (
    PUMP_PRESSURE_TRANSDUCER,
    TURBINE_FLOW_METER,
    FlowSensorParams,
    PressureSensorParams,
    SensorParams,
    SensorStream,
    measure,
    response,
)

WIDE = {"range_min": -1.0e12, "range_max": 1.0e12}


def ideal(**changes):
    """A noise-free, unquantized, unsaturated sensor."""
    return SensorParams(**{**WIDE, "noise_std": 0.0, "quantization": 0.0, **changes})


def switching_pressure(seed=0, n_cycles=6, rate=1200.0):
    """A pump-pressure-like signal at non-uniform steps: 0.07 <-> 65 bar edges within ~20 us, 60 Hz cycles.

    Some points fall exactly on sample times k/rate, so that samples on chunk boundaries are exercised.
    """
    rng = np.random.default_rng(seed)
    period = 1.0 / 60.0
    knots = [0.0]
    for c in range(n_cycles):
        t0 = c * period
        edges = [t0 + 0.3 * period, t0 + 0.3 * period + 2e-5, t0 + 0.8 * period, t0 + 0.8 * period + 3e-5]
        filler = np.sort(rng.uniform(t0, t0 + period, 25))
        knots.extend(edges)
        knots.extend(filler)
    on_samples = np.arange(0, int(n_cycles * period * rate)) / rate
    t = np.unique(np.concatenate([knots, on_samples[::3], [n_cycles * period]]))
    phase = (t % period) / period
    high = ((phase > 0.3) & (phase < 0.8)).astype(float)
    p = (0.07 + (65.0 - 0.07) * high + rng.normal(0.0, 0.5, t.size) * high) * BAR
    return t, p


# (a) step through the low-pass
def test_step_reaches_one_minus_inverse_e_at_one_time_constant():
    bw = 25.0
    tau = 1.0 / (2.0 * math.pi * bw)
    p = ideal(bandwidth=bw, sample_rate=1.0 / tau)  # the sample k = 1 falls at t = tau
    m = measure(p, [0.0, 10 * tau], [2.0, 2.0], seed=0, initial_value=0.5)  # step 0.5 -> 2 at t = 0
    assert m.t[1] == pytest.approx(tau, rel=1e-15)
    frac = (m.filtered - 0.5) / 1.5
    assert frac[1] == pytest.approx(1.0 - math.exp(-1.0), abs=1e-9)
    assert np.allclose(frac, 1.0 - np.exp(-m.t / tau), rtol=0, atol=1e-12)


def test_at_rest_by_default_and_ramp_lags_by_one_time_constant():
    p = ideal(bandwidth=50.0, sample_rate=1000.0)
    tau = p.time_constant
    m = measure(p, [0.0, 1.0], [3.0, 3.0], seed=0)
    assert np.allclose(m.filtered, 3.0, rtol=0, atol=1e-15)
    # a ramp of slope s is followed with a lag tau once the transient is gone
    m = measure(p, [0.0, 1.0], [0.0, 4.0], seed=0, t_start=0.5)
    assert np.allclose(m.filtered, 4.0 * (m.t - tau), rtol=0, atol=1e-12)


# (b) sinusoid at the bandwidth
def test_sinusoid_at_the_bandwidth_is_attenuated_by_root_two_and_lags_45_degrees():
    f = 10.0
    rng = np.random.default_rng(3)
    t = np.cumsum(np.concatenate([[0.0], rng.uniform(2e-5, 1.5e-4, 25000)]))  # non-uniform, about 2.2 s
    u = np.sin(2 * np.pi * f * t)
    p = ideal(bandwidth=f, sample_rate=1000.0)
    m = measure(p, t, u, seed=0, t_start=1.0, t_end=2.0)  # 1 s = 63 time constants: transient gone
    w = 2 * np.pi * f * m.t
    (a, b), *_ = np.linalg.lstsq(np.column_stack([np.sin(w), np.cos(w)]), m.filtered, rcond=None)
    assert math.hypot(a, b) == pytest.approx(1 / math.sqrt(2), abs=1e-3)
    assert math.degrees(math.atan2(b, a)) == pytest.approx(-45.0, abs=1e-3 * 45)


# (c) exactness for piecewise-linear input
@pytest.mark.parametrize("highpass", [0.0, 0.2])
def test_inserting_points_on_the_linear_segments_changes_nothing(highpass):
    t, u = switching_pressure(seed=1)
    u = u / BAR
    rng = np.random.default_rng(2)
    extra = rng.uniform(t[0], t[-1], 5000)
    t2 = np.unique(np.concatenate([t, extra]))
    u2 = np.interp(t2, t, u)
    p = ideal(bandwidth=3000.0, sample_rate=2400.0, highpass_time_constant=highpass)
    m1 = measure(p, t, u, seed=0)
    m2 = measure(p, t2, u2, seed=0)
    assert np.array_equal(m1.t, m2.t)
    assert np.allclose(m1.filtered, m2.filtered, rtol=0, atol=1e-12 * np.abs(u).max())
    at = rng.uniform(t[0], t[-1], 300)
    assert np.allclose(response(p, t, u, at), response(p, t2, u2, at), rtol=0, atol=1e-12 * np.abs(u).max())


def test_response_matches_measure_and_accepts_unsorted_times():
    t, u = switching_pressure(seed=4)
    p = dataclasses.replace(PUMP_PRESSURE_TRANSDUCER, sample_rate=1200.0)
    m = measure(p, t, u, seed=0)
    order = np.random.default_rng(0).permutation(m.t.size)
    assert np.allclose(response(p, t, u, m.t[order]), m.filtered[order], rtol=0, atol=1e-9 * BAR)


# (d) noise
def test_noise_statistics_and_seeding():
    sigma = 0.1
    p = ideal(bandwidth=5.0, sample_rate=1000.0, noise_std=sigma)
    t, u = np.array([0.0, 20.0]), np.array([1.5, 1.5])
    m = measure(p, t, u, seed=11)
    assert m.t.size > 20000
    noise = m.value - m.filtered
    assert np.std(noise) == pytest.approx(sigma, rel=0.05)
    assert abs(np.mean(noise)) < 5 * sigma / math.sqrt(noise.size)
    assert np.array_equal(m.value, measure(p, t, u, seed=11).value)
    assert not np.array_equal(m.value, measure(p, t, u, seed=12).value)
    assert np.array_equal(m.filtered, measure(p, t, u, seed=12).filtered)


# (e) quantization and saturation
def test_outputs_are_multiples_of_the_step_and_clipped_to_the_range():
    step = 0.25
    p = SensorParams(
        bandwidth=100.0, sample_rate=500.0, noise_std=0.05, quantization=step, range_min=-2.0, range_max=2.5
    )
    t = np.linspace(0.0, 2.0, 4001)
    u = 3.0 * np.sin(2 * np.pi * 1.5 * t)
    m = measure(p, t, u, seed=5)
    codes = m.value / step
    assert np.allclose(codes, np.round(codes), rtol=0, atol=1e-9)
    assert m.value.min() == -2.0 and m.value.max() == 2.5
    inside = (m.filtered > -1.5) & (m.filtered < 2.0)
    noisy = m.value[inside] - m.filtered[inside]
    assert np.all(np.abs(noisy) <= step / 2 + 6 * 0.05)
    assert np.all(m.value[m.filtered > 3.0] == 2.5) and np.all(m.value[m.filtered < -2.5] == -2.0)


# (f) streaming equals offline
@settings(max_examples=60, deadline=None)
@given(
    cuts=st.sets(st.integers(min_value=1, max_value=10_000), max_size=40),
    seed=st.integers(min_value=0, max_value=2**32),
    highpass=st.sampled_from([0.0, 0.05, PUMP_PRESSURE_TRANSDUCER.highpass_time_constant]),
)
def test_streaming_in_random_chunks_equals_offline(cuts, seed, highpass):
    t, u = switching_pressure(seed=7)
    p = dataclasses.replace(PUMP_PRESSURE_TRANSDUCER, sample_rate=1200.0, highpass_time_constant=highpass)
    whole = measure(p, t, u, seed=seed)
    bounds = [0, *sorted(c % (t.size - 1) for c in cuts if c % (t.size - 1)), t.size - 1]
    stream = SensorStream(p, seed, u[0])
    parts = [stream.advance(t[a : b + 1], u[a : b + 1]) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    for name in ("t", "value", "filtered"):
        assert np.array_equal(np.concatenate([getattr(m, name) for m in parts]), getattr(whole, name)), name
    assert stream.t_last == t[-1] and stream.next_sample_time > t[-1]


def test_streaming_two_points_at_a_time_with_late_start_and_initial_value():
    t, u = switching_pressure(seed=8)
    p = dataclasses.replace(TURBINE_FLOW_METER, sample_rate=900.0)
    u = u / BAR * LPM / 6.0  # some flow-like signal
    whole = measure(p, t, u, seed=3, t_start=0.031, initial_value=2 * LPM)
    stream = SensorStream(p, 3, 2 * LPM, t_start=0.031)
    parts = [stream.advance(t[i : i + 2], u[i : i + 2]) for i in range(t.size - 1)]
    assert np.array_equal(np.concatenate([m.value for m in parts]), whole.value)
    assert np.array_equal(np.concatenate([m.t for m in parts]), whole.t)
    assert whole.t[0] >= 0.031 and whole.t[0] - 1 / 900.0 < 0.031


# (g) bad input
@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"t": [0.0, 1.0, 1.0], "signal": [1.0, 2.0, 3.0]}, "t"),
        ({"t": [0.0, 2.0, 1.0], "signal": [1.0, 2.0, 3.0]}, "t"),
        ({"t": [0.0, 1.0], "signal": [1.0, 2.0, 3.0]}, "signal"),
        ({"t": [0.0, 1.0], "signal": [1.0, float("nan")]}, "signal[1]"),
        ({"t": [0.0, float("inf")], "signal": [1.0, 1.0]}, "t[1]"),
        ({"t": [], "signal": []}, "t"),
        ({"t": [0.0, 1.0], "signal": []}, "signal"),
        ({"t": [[0.0, 1.0]], "signal": [1.0, 2.0]}, "t"),
        ({"t": [0.0, 1.0], "signal": ["a", "b"]}, "signal"),
        ({"t": [0.0, 1.0], "signal": [1.0, 2.0], "seed": -1}, "seed"),
        ({"t": [0.0, 1.0], "signal": [1.0, 2.0], "seed": 1.5}, "seed"),
        ({"t": [0.0, 1.0], "signal": [1.0, 2.0], "t_start": -0.5}, "t_start"),
        ({"t": [0.0, 1.0], "signal": [1.0, 2.0], "t_end": 1.5}, "t_end"),
        ({"t": [0.0, 1.0], "signal": [1.0, 2.0], "t_start": 0.8, "t_end": 0.2}, "t_end"),
        ({"t": [0.0, 1.0], "signal": [1.0, 2.0], "initial_value": float("nan")}, "initial_value"),
    ],
)
def test_bad_input_raises_a_one_line_error_naming_the_argument(kwargs, name):
    kwargs = {"seed": 0, **kwargs}
    with pytest.raises(ParameterError) as err:
        measure(ideal(), **kwargs)
    msg = str(err.value)
    assert msg.startswith(name) and "\n" not in msg


def test_stream_rejects_chunks_that_do_not_continue():
    stream = SensorStream(ideal(sample_rate=10.0), seed=0, initial_value=None)
    stream.advance([0.0, 1.0], [1.0, 2.0])
    with pytest.raises(ParameterError, match=r"^t\[0\]"):
        stream.advance([1.5, 2.0], [2.0, 2.0])
    with pytest.raises(ParameterError, match=r"^signal\[0\]"):
        stream.advance([1.0, 2.0], [2.5, 2.0])
    with pytest.raises(ParameterError, match=r"^t "):
        stream.advance([1.0, 0.5], [2.0, 2.0])
    assert stream.advance([1.0, 2.0], [2.0, 2.0]).t.size == 10  # state untouched by the rejected chunks
    with pytest.raises(ParameterError, match="^params"):
        SensorStream("piezo", seed=0)
    with pytest.raises(ParameterError, match="^t_start"):
        SensorStream(ideal(), seed=0, t_start=-1.0).advance([0.0, 1.0], [1.0, 1.0])


@pytest.mark.parametrize(
    "build, label",
    [
        (lambda: PressureSensorParams(bandwidth=0.0), "pressure_sensor.bandwidth"),
        (lambda: PressureSensorParams(noise_std=-0.01 * BAR), "pressure_sensor.noise_std_bar = -0.01"),
        (lambda: FlowSensorParams(quantization=-1.0 * LPM), "flow_sensor.quantization_lpm = -1"),
        (lambda: FlowSensorParams(sample_rate=float("nan")), "flow_sensor.sample_rate"),
        (lambda: SensorParams(highpass_time_constant=-1.0), "sensor.highpass_time_constant = -1"),
        (lambda: FlowSensorParams(range_min=30 * LPM), "flow_sensor.range_min_lpm = 30"),
        (lambda: SensorParams(bandwidth="fast"), "sensor.bandwidth"),
    ],
)
def test_bad_parameters_name_the_field_value_and_range(build, label):
    with pytest.raises(ParameterError) as err:
        build()
    msg = str(err.value)
    assert msg.startswith(label) and "\n" not in msg
    assert "allowed" in msg or "must be below" in msg


def test_rig_sensors_show_units_and_sample_once_per_pwm_cycle(thesis):
    names = {name for name, *_ in iter_parameters(PUMP_PRESSURE_TRANSDUCER)}
    assert {"noise_std_bar", "quantization_bar", "range_min_bar", "range_max_bar"} <= names
    flow_names = {name for name, *_ in iter_parameters(TURBINE_FLOW_METER)}
    assert {"noise_std_lpm", "quantization_lpm", "range_min_lpm", "range_max_lpm"} <= flow_names
    for sensor in (PUMP_PRESSURE_TRANSDUCER, TURBINE_FLOW_METER):
        assert sensor.sample_rate == pytest.approx(1.0 / thesis.cycle_period)
    # the piezo resolves the pressure pulses, the turbine meter averages the ripple of a 60 Hz cycle
    assert PUMP_PRESSURE_TRANSDUCER.time_constant < 0.01 * thesis.cycle_period
    assert TURBINE_FLOW_METER.time_constant > thesis.cycle_period
    assert PUMP_PRESSURE_TRANSDUCER.range_max > 65 * BAR and TURBINE_FLOW_METER.range_max > thesis.circuit.pump_flow


# (h) high-pass
def test_highpass_removes_a_constant_offset_with_its_time_constant():
    th, bw, c = 0.5, 2000.0, 3.0
    p = ideal(bandwidth=bw, sample_rate=100.0, highpass_time_constant=th)
    m = measure(p, [0.0, 10 * th], [c, c], seed=0, initial_value=0.0)  # offset c switched on at t = 0
    a, b = 1 / p.time_constant, 1 / th
    exact = c * a / (a - b) * (np.exp(-b * m.t) - np.exp(-a * m.t))
    assert np.allclose(m.filtered, exact, rtol=0, atol=1e-9 * c)
    k = np.flatnonzero(np.isclose(m.t, th))[0]
    assert m.filtered[k] == pytest.approx(c * math.exp(-1.0), rel=1e-3)  # the low-pass lag is 80 us of 0.5 s
    assert abs(m.filtered[-1]) < 1e-4 * c
    # at rest at the offset from the start: nothing to remove, the output stays zero
    m = measure(p, [0.0, 1.0], [c, c], seed=0)
    assert np.all(m.filtered == 0.0)


def test_highpass_with_equal_time_constants_is_exact():
    p = ideal(bandwidth=1.0, sample_rate=20.0)
    p = dataclasses.replace(p, highpass_time_constant=p.time_constant)
    m = measure(p, [0.0, 2.0], [1.0, 1.0], seed=0, initial_value=0.0)
    a = 1 / p.time_constant
    assert np.allclose(m.filtered, a * m.t * np.exp(-a * m.t), rtol=0, atol=1e-14)


def test_highpass_removes_the_offset_of_a_switching_pressure():
    t, u = switching_pressure(seed=9, n_cycles=60)
    th = 0.05
    p = dataclasses.replace(PUMP_PRESSURE_TRANSDUCER, highpass_time_constant=th, noise_std=0.0, quantization=0.0)
    at = np.linspace(t[-1] - 6 / 60.0, t[-1], 6000, endpoint=False)  # six whole cycles after 20 th
    assert abs(np.mean(response(p, t, u, at))) < 0.01 * np.mean(u)
    lowpassed = response(dataclasses.replace(p, highpass_time_constant=0.0), t, u, at)
    assert np.mean(lowpassed) > 30 * BAR
