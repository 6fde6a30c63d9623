"""Transducer models, kept apart from the plant: a controller sees only what a sensor reports.

A sensor turns a signal known at the simulator's non-uniform, adaptive steps into the samples a controller
reads. The signal is taken as piecewise linear between its points. It passes through a first-order low-pass
(bandwidth f, time constant tau = 1/(2*pi*f)) and, optionally, a first-order high-pass (time constant
tau_h; the charge leakage of a piezoelectric transducer). Both are solved in closed form on each linear
segment, so the result does not depend on how the signal was sampled. The filter output is evaluated exactly
at the sample times k/sample_rate, then seeded Gaussian noise is added, the value is rounded to the nearest
multiple of the quantization step and clipped to the measurement range.

State of the cascade on one segment u(tau) = u0 + s*tau, with a = 1/tau_l and b = 1/tau_h:

* low-pass y: ``y(tau) = u0 + s*tau + (y0 - u0)*e^(-a tau) - s*tau_l*(1 - e^(-a tau))``
* high-pass output w (tau_h dw/dt + w = tau_h dy/dt):
  ``w(tau) = w0*e^(-b tau) + s*tau_h*(1 - e^(-b tau)) - c*a*(e^(-b tau) - e^(-a tau))/(a - b)``,
  with c = y0 - u0 + s*tau_l; the last fraction is evaluated without cancellation, also for a = b.

The sensor reports y without a high-pass, w with one. "At rest" at a value v means y = v and w = 0.

:func:`measure` is the offline form; :class:`SensorStream` the streaming form for closed-loop use, which gives
the same samples, bit for bit, when it is fed the same signal in consecutive chunks.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numba import njit

from pwmctl.params import BAR, LPM, UNITS, ParameterError, _param, _validate_fields, display_name

__all__ = [
    "FlowSensorParams",
    "Measurement",
    "PUMP_PRESSURE_TRANSDUCER",
    "PressureSensorParams",
    "SensorParams",
    "SensorStream",
    "TURBINE_FLOW_METER",
    "measure",
    "readout",
    "response",
]

# Frequencies are shown in Hz; time constants have no unit entry and are in seconds.
_HZ = "hz"


@dataclass(frozen=True)
class SensorParams:
    """A transducer and its sampling: low-pass, optional high-pass, noise, quantization, range (SI).

    The quantity-carrying fields (noise, quantization, range) are shown in SI here; the subclasses
    :class:`PressureSensorParams` and :class:`FlowSensorParams` show them in bar and L/min.
    """

    owner: ClassVar[str] = "sensor"

    bandwidth: float = _param(1.0e3, _HZ, "first-order low-pass bandwidth f [Hz]; tau = 1/(2*pi*f)")
    noise_std: float = _param(0.0, "", "standard deviation of white measurement noise", low_open=False)
    quantization: float = _param(0.0, "", "quantization step; 0 = none", low_open=False)
    sample_rate: float = _param(60.0, _HZ, "sample rate [Hz]; samples at k/sample_rate")
    range_min: float = _param(-1.0e9, "", "lower end of the measurement range (saturation)", low=-math.inf)
    range_max: float = _param(1.0e9, "", "upper end of the measurement range (saturation)", low=-math.inf)
    highpass_time_constant: float = _param(
        0.0, "", "first-order high-pass time constant [s] (charge leakage); 0 = none", low_open=False
    )

    def __post_init__(self) -> None:
        _validate_fields(self, self.owner)
        if not self.range_min < self.range_max:
            meta = {f.name: f.metadata for f in dataclasses.fields(self)}
            lo_name = display_name("range_min", meta["range_min"]["unit"])
            hi_name = display_name("range_max", meta["range_max"]["unit"])
            scale = UNITS[meta["range_min"]["unit"]][1]
            raise ParameterError(
                f"{self.owner}.{lo_name} = {self.range_min / scale:g} must be below "
                f"{self.owner}.{hi_name} = {self.range_max / scale:g}"
            )

    @property
    def time_constant(self) -> float:
        """Low-pass time constant tau = 1/(2*pi*bandwidth) [s]."""
        return 1.0 / (2.0 * math.pi * self.bandwidth)


# Assumed values throughout: Omara (1992) gives no sensor data.
@dataclass(frozen=True)
class PressureSensorParams(SensorParams):
    """A pressure transducer; defaults are the piezoelectric pump-pressure transducer of the rig (assumed)."""

    owner: ClassVar[str] = "pressure_sensor"

    # Piezo element and charge amplifier resolve the tens-of-microsecond switching edges only partly; a few
    # kHz is typical of an amplifier's low-pass / a short mounting passage in the check-valve housing.
    bandwidth: float = _param(5.0e3, _HZ, "first-order low-pass bandwidth f [Hz]; tau = 1/(2*pi*f)")
    # About 0.025 % of a 200 bar full scale, typical of charge-amplifier noise.
    noise_std: float = _param(0.05 * BAR, "bar", "standard deviation of white measurement noise", low_open=False)
    # 12-bit ADC over the bipolar range below: 400 bar / 4096.
    quantization: float = _param(400.0 / 4096.0 * BAR, "bar", "quantization step; 0 = none", low_open=False)
    # Once per PWM cycle: 1800 rpm = 30 rev/s, two cycles per revolution, so 60 Hz. Any rate is allowed.
    sample_rate: float = _param(60.0, _HZ, "sample rate [Hz]; samples at k/sample_rate")
    # Bipolar: the output of an AC-coupled (leaking) transducer goes negative once the mean has leaked away
    # (a mean of ~40 bar decays within a few tau_h); a 0..200 bar range would clip the low phase of each cycle.
    range_min: float = _param(-200.0 * BAR, "bar", "lower end of the measurement range (saturation)", low=-math.inf)
    range_max: float = _param(200.0 * BAR, "bar", "upper end of the measurement range (saturation)", low=-math.inf)
    # Charge leakage, "short" time-constant setting of a charge amplifier.
    highpass_time_constant: float = _param(
        5.0, "", "first-order high-pass time constant [s] (charge leakage); 0 = none", low_open=False
    )


@dataclass(frozen=True)
class FlowSensorParams(SensorParams):
    """A flow meter; defaults are the turbine flow meter on the rig's load line (assumed)."""

    owner: ClassVar[str] = "flow_sensor"

    # Rotor inertia in the oil: a lag of about 20 ms (tau = 1/(2*pi*8 Hz) = 19.9 ms).
    bandwidth: float = _param(8.0, _HZ, "first-order low-pass bandwidth f [Hz]; tau = 1/(2*pi*f)")
    # 0.5 % of the 20 L/min full scale.
    noise_std: float = _param(0.1 * LPM, "lpm", "standard deviation of white measurement noise", low_open=False)
    # Resolution of the pulse-rate conversion.
    quantization: float = _param(0.01 * LPM, "lpm", "quantization step; 0 = none", low_open=False)
    # Once per PWM cycle at 1800 rpm (60 Hz); any rate is allowed.
    sample_rate: float = _param(60.0, _HZ, "sample rate [Hz]; samples at k/sample_rate")
    # A turbine meter does not register reverse flow; 20 L/min covers the 12 L/min pump flow.
    range_min: float = _param(0.0, "lpm", "lower end of the measurement range (saturation)", low=-math.inf)
    range_max: float = _param(20.0 * LPM, "lpm", "upper end of the measurement range (saturation)", low=-math.inf)
    highpass_time_constant: float = _param(
        0.0, "", "first-order high-pass time constant [s] (charge leakage); 0 = none", low_open=False
    )


PUMP_PRESSURE_TRANSDUCER = PressureSensorParams()
TURBINE_FLOW_METER = FlowSensorParams()


@dataclass(frozen=True, eq=False)
class Measurement:
    """Samples a sensor reports.

    Attributes
    ----------
    t
        Sample times k/sample_rate [s].
    value
        What the controller sees: filtered + noise, quantized, saturated (SI).
    filtered
        Noise-free filtered value at the sample times, before quantization and saturation (SI).

    """

    t: np.ndarray
    value: np.ndarray
    filtered: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)


# --- compiled kernel -------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _phi(x):  # pragma: no cover - compiled
    """(1 - e^-x)/x for x >= 0, with phi(0) = 1."""
    if x == 0.0:
        return 1.0
    return -math.expm1(-x) / x


@njit(cache=True, inline="always")
def _propagate(y0, w0, u0, s, tau, tau_l, tau_h):  # pragma: no cover - compiled
    """Exact state (y, w) after a time tau on the segment u = u0 + s*tau, from (y0, w0)."""
    a = 1.0 / tau_l
    ea = math.exp(-a * tau)
    y = u0 + s * tau + (y0 - u0) * ea + s * tau_l * math.expm1(-a * tau)
    if tau_h <= 0.0:
        return y, 0.0
    b = 1.0 / tau_h
    eb = math.exp(-b * tau)
    d = (a - b) * tau
    # e_ab = (e^-b tau - e^-a tau) / ((a - b) tau), evaluated on the side that does not overflow
    e_ab = eb * _phi(d) if d >= 0.0 else ea * _phi(-d)
    c = y0 - u0 + s * tau_l
    w = w0 * eb - s * tau_h * math.expm1(-b * tau) - c * a * tau * e_ab
    return y, w


@njit(cache=True)
def _run(t, u, y, w, tau_l, tau_h, ts, out):  # pragma: no cover - compiled
    """Filter the piecewise-linear (t, u) from state (y, w); write the output at sorted ts into out.

    Every ts must lie in [t[0], t[-1]]. A sample on a point of t takes the state there, so it has the same bits
    whichever segment it is seen from. Returns the state at t[-1].
    """
    hp = tau_h > 0.0
    m = ts.size
    j = 0
    for i in range(t.size - 1):
        t0 = t[i]
        t1 = t[i + 1]
        u0 = u[i]
        s = (u[i + 1] - u0) / (t1 - t0)
        while j < m and ts[j] < t1:
            tau = ts[j] - t0
            if tau > 0.0:
                yj, wj = _propagate(y, w, u0, s, tau, tau_l, tau_h)
            else:
                yj, wj = y, w
            out[j] = wj if hp else yj
            j += 1
        y, w = _propagate(y, w, u0, s, t1 - t0, tau_l, tau_h)
    while j < m:
        out[j] = w if hp else y
        j += 1
    return y, w


# --- input checks ----------------------------------------------------------------------------------------------


def _series(name: str, x: Any) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a 1-D array of numbers, got {type(x).__name__}") from None
    if arr.ndim != 1:
        raise ParameterError(f"{name} must be a 1-D array, got {arr.ndim} dimensions (shape {arr.shape})")
    if arr.size == 0:
        raise ParameterError(f"{name} is empty; it needs at least one point")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ParameterError(f"{name}[{bad[0]}] = {arr[bad[0]]!r} is not finite")
    return np.ascontiguousarray(arr)


def _signal(t: Any, signal: Any) -> tuple[np.ndarray, np.ndarray]:
    t = _series("t", t)
    u = _series("signal", signal)
    if t.size != u.size:
        raise ParameterError(f"signal has {u.size} points but t has {t.size}; they must have the same length")
    steps = np.diff(t)
    bad = np.flatnonzero(~(steps > 0.0))
    if bad.size:
        i = int(bad[0])
        raise ParameterError(f"t must be strictly increasing, but t[{i + 1}] = {t[i + 1]!r} <= t[{i}] = {t[i]!r}")
    return t, u


def _scalar(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ParameterError(f"{name} = {value!r} is not a number")
    value = float(value)
    if not math.isfinite(value):
        raise ParameterError(f"{name} = {value!r} is not finite")
    return value


def _rng(seed: Any) -> np.random.Generator:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParameterError(f"seed = {seed!r} must be a non-negative integer")
    return np.random.default_rng(int(seed))


def _params(params: Any) -> SensorParams:
    if not isinstance(params, SensorParams):
        raise ParameterError(f"params must be a SensorParams, got {type(params).__name__}")
    return params


def _first_index(t: float, rate: float) -> int:
    """Smallest k with k/rate >= t."""
    k = math.ceil(t * rate)
    while k / rate < t:
        k += 1
    while (k - 1) / rate >= t:
        k -= 1
    return k


def _last_index(t: float, rate: float) -> int:
    """Largest k with k/rate <= t."""
    k = math.floor(t * rate)
    while k / rate > t:
        k -= 1
    while (k + 1) / rate <= t:
        k += 1
    return k


def _sample_times(first: int, last: int, rate: float) -> np.ndarray:
    return np.arange(first, last + 1, dtype=np.int64).astype(float) / rate if last >= first else np.empty(0)


def readout(params: SensorParams, ts: np.ndarray, filtered: np.ndarray, rng: np.random.Generator) -> Measurement:
    """Add noise (one draw of ``rng`` per sample), quantize and saturate the filtered samples.

    What the controller sees: the last step of :func:`measure` and :meth:`SensorStream.advance`; a co-simulation
    master applies it to the filter outputs of the plant FMU's transducers.
    """
    value = filtered + params.noise_std * rng.standard_normal(ts.size)
    if params.quantization > 0.0:
        value = params.quantization * np.round(value / params.quantization)
    value = np.clip(value, params.range_min, params.range_max)
    for arr in (ts, value, filtered):
        arr.flags.writeable = False
    return Measurement(t=ts, value=value, filtered=filtered)


# --- public API ------------------------------------------------------------------------------------------------


def response(
    params: SensorParams, t: np.ndarray, signal: np.ndarray, at: np.ndarray, *, initial_value: float | None = None
) -> np.ndarray:
    """Noise-free filter output at arbitrary times, exact for the piecewise-linear signal.

    Parameters
    ----------
    params
        The sensor.
    t, signal
        Strictly increasing times [s] and the signal there (SI); linear in between.
    at
        Times at which to evaluate the output, within [t[0], t[-1]], in any order.
    initial_value
        Value at which the filter is at rest at t[0]; default signal[0].

    Returns
    -------
    numpy.ndarray
        The low-passed (and, if configured, high-passed) signal at ``at``.

    """
    params = _params(params)
    t, u = _signal(t, signal)
    at = _series("at", at)
    if at.min() < t[0] or at.max() > t[-1]:
        raise ParameterError(f"at must lie within [t[0], t[-1]] = [{t[0]:g}, {t[-1]:g}] s")
    y0 = u[0] if initial_value is None else _scalar("initial_value", initial_value)
    order = np.argsort(at, kind="stable")
    out = np.empty(at.size)
    _run(t, u, y0, 0.0, params.time_constant, params.highpass_time_constant, at[order], out)
    result = np.empty(at.size)
    result[order] = out
    return result


def measure(
    params: SensorParams,
    t: np.ndarray,
    signal: np.ndarray,
    *,
    seed: int,
    t_start: float | None = None,
    t_end: float | None = None,
    initial_value: float | None = None,
) -> Measurement:
    """Sample a signal through a sensor, offline.

    Parameters
    ----------
    params
        The sensor.
    t, signal
        Strictly increasing, possibly non-uniform times [s] and the signal there (SI); linear in between.
    seed
        Seed of ``numpy.random.default_rng`` for the measurement noise.
    t_start, t_end
        Samples k/sample_rate are taken within [t_start, t_end]; default [t[0], t[-1]]. The filter always
        starts at t[0].
    initial_value
        Value at which the filter is at rest at t[0]; default signal[0].

    Returns
    -------
    Measurement
        Sample times, reported values and noise-free filtered values.

    Raises
    ------
    ParameterError
        For bad arrays or times, naming the argument.

    """
    params = _params(params)
    t, u = _signal(t, signal)
    rng = _rng(seed)
    lo = t[0] if t_start is None else _scalar("t_start", t_start)
    hi = t[-1] if t_end is None else _scalar("t_end", t_end)
    if not t[0] <= lo <= t[-1]:
        raise ParameterError(f"t_start = {lo:g} s lies outside the signal's times [{t[0]:g}, {t[-1]:g}] s")
    if not t[0] <= hi <= t[-1]:
        raise ParameterError(f"t_end = {hi:g} s lies outside the signal's times [{t[0]:g}, {t[-1]:g}] s")
    if hi < lo:
        raise ParameterError(f"t_end = {hi:g} s is before t_start = {lo:g} s")
    y0 = u[0] if initial_value is None else _scalar("initial_value", initial_value)
    rate = params.sample_rate
    ts = _sample_times(_first_index(lo, rate), _last_index(hi, rate), rate)
    filtered = np.empty(ts.size)
    _run(t, u, y0, 0.0, params.time_constant, params.highpass_time_constant, ts, filtered)
    return readout(params, ts, filtered, rng)


class SensorStream:
    """A sensor fed chunk by chunk, for closed-loop use; gives the same samples as :func:`measure`.

    Parameters
    ----------
    params
        The sensor.
    seed
        Seed of ``numpy.random.default_rng`` for the measurement noise.
    initial_value
        Value at which the filter is at rest at the first chunk's start; default that chunk's first value.
    initial_highpass
        The high-pass output at the first chunk's start (0: the transducer just switched on; the signal less its
        mean: one that has run for many of its time constants).
    t_start
        First time at which a sample may be taken; default the first chunk's start.

    Attributes
    ----------
    lowpass_state, highpass_state
        Filter state (y, w) at ``t_last``; None before the first chunk.
    t_last, signal_last
        End point of the last chunk, which the next chunk must start with.
    next_index
        k of the next sample time k/sample_rate.
    rng
        The noise generator, advanced by one draw per sample.

    """

    def __init__(
        self, params: SensorParams, seed: int, initial_value: float | None = None, *, t_start: float | None = None,
        initial_highpass: float = 0.0,
    ) -> None:
        self.params = _params(params)
        self.rng = _rng(seed)
        self.initial_value = None if initial_value is None else _scalar("initial_value", initial_value)
        self.initial_highpass = _scalar("initial_highpass", initial_highpass)
        self.t_start = None if t_start is None else _scalar("t_start", t_start)
        self.lowpass_state: float | None = None
        self.highpass_state: float | None = None
        self.t_last: float | None = None
        self.signal_last: float | None = None
        self.next_index: int | None = None

    @property
    def next_sample_time(self) -> float | None:
        """Time of the next sample [s]; None before the first chunk."""
        return None if self.next_index is None else self.next_index / self.params.sample_rate

    def advance(self, t: np.ndarray, signal: np.ndarray) -> Measurement:
        """Feed the next chunk of the signal and return the samples that fall in it.

        Parameters
        ----------
        t, signal
            Strictly increasing times [s] and the signal there (SI), linear in between. After the first call,
            a chunk starts with the previous chunk's last point.

        Returns
        -------
        Measurement
            The samples with times in (previous end, t[-1]], or [t_start, t[-1]] on the first call.

        """
        t, u = _signal(t, signal)
        rate = self.params.sample_rate
        if self.t_last is None:
            start = t[0] if self.t_start is None else self.t_start
            if start < t[0]:
                raise ParameterError(f"t_start = {start:g} s is before the first chunk's start t[0] = {t[0]:g} s")
            y = u[0] if self.initial_value is None else self.initial_value
            w = self.initial_highpass
            first = _first_index(start, rate)
        else:
            if t[0] != self.t_last:
                raise ParameterError(f"t[0] = {t[0]!r} must equal the previous chunk's last time {self.t_last!r}")
            if u[0] != self.signal_last:
                raise ParameterError(
                    f"signal[0] = {u[0]!r} must equal the previous chunk's last value {self.signal_last!r}"
                )
            y, w = self.lowpass_state, self.highpass_state
            first = self.next_index
        last = _last_index(t[-1], rate)
        ts = _sample_times(first, last, rate)
        filtered = np.empty(ts.size)
        y, w = _run(t, u, y, w, self.params.time_constant, self.params.highpass_time_constant, ts, filtered)
        self.lowpass_state, self.highpass_state = float(y), float(w)
        self.t_last, self.signal_last = float(t[-1]), float(u[-1])
        self.next_index = max(first, last + 1)
        return readout(self.params, ts, filtered, self.rng)
