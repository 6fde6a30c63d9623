"""The empirical frequency response of a record (issue 16, item 4's first step): the cycle grid, gaps, and the
Welch estimate against a known system, within the error it states."""

import math

import numpy as np
import pytest
from scipy import signal

from pwmctl.identify.empirical import cycle_series, empirical_response
from pwmctl.identify.record import Record
from pwmctl.params import ParameterError

T = 1 / 60


def known_system(u, rng, noise):
    """y = G(z) u + noise, G a lightly damped second-order lag at the cycle rate; return y and G's response."""
    sys = signal.dlti([0.02, 0.01], [1.0, -1.6, 0.67], dt=T)
    y = signal.dlsim(sys, u)[1].ravel() + noise * rng.standard_normal(u.size)
    return y, lambda f: sys.freqresp(w=2 * np.pi * np.asarray(f) * T)[1]


def test_the_estimate_recovers_a_known_system_within_its_stated_error():
    rng = np.random.default_rng(7)
    u = rng.choice([-1.0, 1.0], size=60 * 600)  # 10 min of a white binary input
    y, response = known_system(u, rng, noise=0.05)
    rows = empirical_response(u, y, T, segment_s=10.0, band_hz=20.0)
    f = np.array([r["frequency_hz"] for r in rows])
    H = np.array([r["response"] for r in rows])
    true = response(f)
    mag_err = np.abs(np.abs(H) - np.abs(true)) / np.array([r["magnitude_std"] for r in rows])
    phase_err = np.abs(np.degrees(np.angle(H / true))) / np.array([r["phase_std_deg"] for r in rows])
    assert np.median(mag_err) < 1.0 and np.mean(mag_err < 3.0) > 0.97  # the stated standard deviations hold
    assert np.median(phase_err) < 1.0 and np.mean(phase_err < 3.0) > 0.97
    quiet = empirical_response(u, known_system(u, np.random.default_rng(7), noise=0.0)[0], T, segment_s=10.0,
                               band_hz=20.0)
    assert min(r["coherence"] for r in quiet) > 0.95  # no noise: the only loss is the window's leakage
    assert np.max(np.abs(np.array([r["response"] for r in quiet]) / true - 1)) < 0.05


def test_the_meters_lag_is_divided_out():
    rng = np.random.default_rng(3)
    u = rng.choice([-1.0, 1.0], size=60 * 300)
    y, response = known_system(u, rng, noise=0.0)
    # The meter: a first-order lag of 8 Hz, applied at every frequency of the record (its DFT), as a continuous
    # lag acts on the signal's components.
    spectrum = np.fft.rfft(y)
    freqs = np.fft.rfftfreq(y.size, T)
    metered = np.fft.irfft(spectrum / (1 + 1j * freqs / 8.0), n=y.size)
    rows = empirical_response(u, metered, T, segment_s=10.0, meter_bandwidth_hz=8.0, band_hz=5.0)
    f = np.array([r["frequency_hz"] for r in rows])
    ratio = np.array([r["response"] for r in rows]) / response(f)
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 0.5
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 3.0
    uncorrected = empirical_response(u, metered, T, segment_s=10.0, band_hz=5.0)
    assert abs(np.degrees(np.angle(uncorrected[-1]["response"] / response(5.0)))) > 20  # the lag it removes


def test_the_cycle_grid_holds_the_command_and_marks_a_gap():
    t = np.arange(0, 2, 0.01)  # a 100 Hz logger
    flow = 8e-5 + 1e-6 * np.sin(t)
    flow[(t > 1.0) & (t < 1.2)] = math.nan  # a 0.2 s dropout: twelve cycles
    command = np.where(t < 0.5, 0.013, 0.012)
    record = Record(source="r", time=t, command=command, flow=flow)
    grid, u, y = cycle_series(record, T)
    assert grid[0] == 0 and grid.size == 120
    assert np.all(u[grid < 0.5 - 1e-9] == 0.013) and np.all(u[grid >= 0.5] == 0.012)
    inside = (grid > 1.02) & (grid < 1.18)
    assert np.all(np.isnan(y[inside])) and not np.any(np.isnan(y[grid < 0.99]))
    # linear interpolation between 100 Hz samples: within h^2/8 max|y''| = 1.25e-11 of the sine
    np.testing.assert_allclose(y[grid < 0.99], 8e-5 + 1e-6 * np.sin(grid[grid < 0.99]), rtol=0, atol=1.25e-11)
    with pytest.raises(ParameterError, match="must be finite"):
        empirical_response(u, y, T)
    with pytest.raises(ParameterError, match="segment_s = 100"):
        empirical_response(u[:50], np.zeros(50), T, segment_s=100.0)
