"""Calibrate the physical plant to a rig's record: least squares on the switched plant (issue 16, item 5).

The full plant (:mod:`pwmctl.rig`) is run open loop on the record's own command history (each sample's command held
until the next sample; from the periodic steady state at the first command, held for a lead-in of :data:`LEAD_IN_S`
before the record; the first :data:`START_SKIP_S` of the record are not compared), its load flow passed through a
noise-free model of the turbine meter (its first-order lag and range, sampled at 1 kHz and interpolated to the
record's flow sample times), and compared with the meter's samples; missing samples are skipped. The chosen
parameters, in the display names of ``pwmctl params``, are fitted by :func:`scipy.optimize.least_squares` in log
space (``value = start * exp(x)``), bounded by their fields' ranges and by a factor of two either side of the start;
the Jacobian is a forward difference of 0.1 % in each parameter, its columns run on worker processes.

Only the flow channel is used. The pump-pressure transducer is AC-coupled (a 5 s high-pass): its mean, where
the load pressure's information about the needle and the precharge is, has leaked away, a logger's drifting
offset would be model error correlated over the whole record, and what is left is the switching ripple sampled
at an aliasing rate, which depends on the PWM phase of the logger's clock.

What the flow can tell (the Jacobian at omara-rig on a PRBS of 1 mm, 40 s, the 100 Hz meter at 0.2 L/min). At
6 L/min (about 115 bar) the needle's area and the bulk modulus are one parameter (|correlation| 1.000: the flow
lost to the pump chamber's compressibility fixes A^2 beta; the pump volume, C = V/beta, is the same), and so are
the precharge and the accumulator's volume (0.993: the gas's compliance, V0 p0^(1/n)): the record tells two
numbers, e.g. the needle and the precharge (0.26 % and 4.6 %, correlation 0.18); the end accumulator's precharge
is weak (9 %) and 0.968 correlated with the other precharge. At 8 L/min (about 200 bar) they separate: needle,
precharge and bulk modulus 0.22, 1.3 and 0.43 % (|correlation| at most 0.78), the end precharge added 0.23, 3.2,
0.44 and 1.5 % (0.92). The sleeve servo's frequency moves the flow by 0.1 mL/min per 1 % (the needle: 51): its
standard error is 47-74 %, and it is flagged. A record at two command levels (6 and 9 L/min) does not separate
the needle from the bulk modulus (0.998): the same A^2 beta sets the level at both.

After the fit, the minimum is probed :data:`PROBE_SE` standard errors either way along J^T J's weakest
direction; where the cost falls there, the fit restarts from the lower point (:data:`MAX_ESCAPES` times) and
then flags that direction's parameters, rather than report a value and a small standard error from a point that
is not a minimum.

Where the load line rings (:func:`load_line_ringing`: the frictionless line's mode, swept through the PWM
frequency by a command step that moves the load pressure, grows 10-20-fold and decays over seconds), the
cycle-mean flow is not a smooth function of the parameters: least squares can stop away from the truth, with
standard errors that do not cover it. The fitted model's ringing is reported (``ringing``), and a record whose
steps are small enough not to ring (``pwmctl experiment``'s default 0.25 mm) avoids it.

Standard errors come from the Jacobian at the solution. The meter's noise is white per sample, but model error
(a plant that is not quite the model, the PWM ripple's phase, the integrator's tolerance) is not: the residuals
of a real record are correlated, and the white-noise formula ``cov = s^2 (J^T J)^-1`` then understates the
errors. The reported ``standard_errors`` are Newey-West (heteroscedasticity and autocorrelation consistent)
estimates, ``(J^T J)^-1 (sum_l w_l Gamma_l) (J^T J)^-1`` with the residual-weighted scores' autocovariances
``Gamma_l`` and Bartlett weights over a bandwidth read from the residuals' autocorrelation; with white residuals
they equal the white-noise ones (``standard_errors_white``, also reported), with correlated ones they are larger.
A parameter is flagged unidentifiable when ``J^T J`` is near singular, when it correlates with another beyond
0.95, or when its standard error exceeds a quarter of its value (the sleeve servo's frequency on a PRBS
record at 8 L/min: +-47 %; it moves the meter's flow by 0.1 mL/min per 1 %, against 51 for the needle).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import difflib
import math
import multiprocessing
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.identify.record import Record, RecordError, check_excitation
from pwmctl.params import LPM, UNITS, ParameterError, ValveParams, display_name, iter_parameters, with_overrides
from pwmctl.rig.replay import CommandHistory, replay_commands
from pwmctl.rig.sensors import FlowSensorParams, PressureSensorParams

#: The noise-free meter model is sampled this fast [Hz] and interpolated to the record's times.
MODEL_RATE_HZ = 1000.0
#: The residual compares the flows' means over bins of whole PWM cycles at least this long [s] (see the module doc).
BIN_MIN_S = 0.05
#: The model holds the record's first command this long [s] (whole PWM cycles) before the record starts, from
#: the periodic state: Newton shooting for that state can land on a periodic orbit the plant does not settle
#: on (omara-rig at 8 L/min, needle +5 %, bulk modulus -10 %: a mean flow 0.06 L/min low, decaying over
#: about 2 s), a start transient that made the objective bumpy along the parameters' valleys.
LEAD_IN_S = 2.0
#: The residual starts this far into the record [s] (at most a quarter of it): the rig's own start state is
#: not known either.
START_SKIP_S = 2.0
#: The forward-difference step of the Jacobian, in log space (0.1 %): above the integrator's noise at
#: :data:`DEFAULT_RTOL` (a step of 0.01 % gives the same derivatives within 1-4 %, see the README).
JACOBIAN_STEP = 1.0e-3
#: The integrator's tolerance in calibration: a tenth of a replay's, so that a 0.1 % step is smooth.
DEFAULT_RTOL = 1.0e-3
#: The search stays within this factor either side of the start (and within the field's range).
SEARCH_FACTOR = 2.0
#: The minimum is probed this many standard errors either way along J^T J's weakest direction (2 simulations):
#: the cost must rise there (by about the square); if it falls by more than PROBE_DROP (chi-square units) the fit
#: restarts from the lower point, at most MAX_ESCAPES times, and then flags the parameters of that direction.
PROBE_SE = 3.0
PROBE_DROP = 1.0
MAX_ESCAPES = 2
#: The load line is said to ring over a window of this length [s] where the fitted model's load-pressure ripple
#: (its standard deviation over the window) exceeds RINGING_FACTOR times the periodic state's, over the lead-in.
#: (A 2 mm step at omara-rig's 6.5 L/min raises it 3.7-fold for half a second; with the needle 18 % more open the
#: same step drives the line through its resonance with the PWM, 20-fold.)
RINGING_WINDOW_S = 0.5
RINGING_FACTOR = 6.0
#: |correlation| beyond which two fitted parameters are flagged as not separately identifiable.
CORRELATION_LIMIT = 0.95
#: A standard error beyond this fraction of the value flags the parameter as unidentifiable.
RELATIVE_SE_LIMIT = 0.25
#: A 0.1 % step that moves the model's flow by less than this RMS [m^3/s] means the parameter has no effect.
NO_EFFECT_FLOW = 1.0e-7 * LPM


@dataclass(frozen=True)
class FitParameter:
    """One parameter to fit: its display name, its start and the range searched (display units)."""

    name: str
    unit: str
    start: float
    low: float
    high: float


def fit_parameters(params: ValveParams, names: Sequence[str]) -> list[FitParameter]:
    """Check the names to fit against the plant and return them with their starts and search ranges.

    Raises
    ------
    ParameterError
        For an unknown name (with the close matches), a repeated one, an integer or non-positive parameter.

    """
    if not names:
        raise ParameterError("--fit: give at least one parameter (the names `pwmctl params` lists)")
    listed = {name: (value, unit) for name, value, unit, _ in iter_parameters(params)}
    out = []
    for name in names:
        if name in (p.name for p in out):
            raise ParameterError(f"--fit: {name!r} is given twice")
        if name not in listed:
            group = name.split(".", 1)[0]
            if group == "sensors":
                raise ParameterError(f"--fit {name}: the sensors are not fitted (the meter's lag and noise are "
                                     "given with --set sensors.flow.<name>=...); fit the plant's parameters")
            if group in ("sleeve", "load", "drive") and getattr(params, group, None) is None:
                raise ParameterError(f"--fit {name}: this plant has no {group} extension (omara-rig has them all)")
            close = difflib.get_close_matches(name, sorted(listed), n=3, cutoff=0.6)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ParameterError(f"--fit: parameter {name!r} is unknown{hint} (`pwmctl params --preset omara-rig` "
                                 "lists the names)")
        group, short = name.split(".", 1)
        fld = next(f for f in dataclasses.fields(getattr(params, group))
                   if display_name(f.name, f.metadata["unit"]) == short)
        meta = fld.metadata
        value = listed[name][0]
        if meta["integer"]:
            raise ParameterError(f"--fit {name}: a whole-number parameter is not fitted by least squares")
        if not value > 0:
            raise ParameterError(f"--fit {name}: its start is {value:g}; only a positive parameter is fitted (in "
                                 f"log space); start it above 0 with --set {name}=...")
        scale = UNITS[meta["unit"]][1]
        low, high = meta["low"] / scale, meta["high"] / scale
        if meta["low_open"] or low <= 0:
            low = math.nextafter(max(low, 0.0), math.inf)
        if meta["high_open"]:
            high = math.nextafter(high, -math.inf)
        out.append(FitParameter(name=name, unit=listed[name][1], start=value, low=max(low, value / SEARCH_FACTOR),
                                high=min(high, value * SEARCH_FACTOR)))
    return out


@dataclass(frozen=True, eq=False)
class _Problem:
    """What one evaluation of the residual needs; pickled once to each worker."""

    params: ValveParams
    fit: tuple[FitParameter, ...]
    history: CommandHistory  # the record's, with the lead-in before it
    start: float  # the record's first sample's time [s] (the history's first row is the lead-in's)
    flow_time: np.ndarray  # the record's flow sample times used, from its first sample [s]
    flow: np.ndarray  # the meter's finite samples [m^3/s]
    noise: float  # the meter's noise per sample (noise and quantization) [m^3/s]
    bins: np.ndarray  # each finite sample's bin (whole PWM cycles), 0, 1, ...
    counts: np.ndarray  # samples per bin
    meter: FlowSensorParams
    rtol: float

    def plant(self, x: np.ndarray) -> ValveParams:
        """Return the plant at log-space point ``x``."""
        return with_overrides(self.params, {p.name: p.start * math.exp(float(v)) for p, v in
                                            zip(self.fit, x, strict=True)})

    def replay(self, x: np.ndarray) -> Any:
        """Return the model's replay of the record's commands at log-space point ``x``, its meter noise-free."""
        model_meter = dataclasses.replace(self.meter, noise_std=0.0, quantization=0.0, sample_rate=MODEL_RATE_HZ)
        return replay_commands(self.plant(x), self.history, flow_sensor=model_meter,
                               pressure_sensor=PressureSensorParams(sample_rate=1.0), rtol=self.rtol)

    def model_flow(self, x: np.ndarray) -> np.ndarray:
        """Return the noise-free meter's flow at the record's flow samples [m^3/s] at log-space point ``x``."""
        result = self.replay(x)
        t = result.measured["time_s"] - self.start
        q = result.measured["load_flow_measured_lpm"] * LPM
        ok = np.isfinite(q)
        return np.interp(self.flow_time, t[ok], q[ok])

    def binned(self, flow: np.ndarray) -> np.ndarray:
        """Return the mean of ``flow`` (at the finite samples) over each bin."""
        return np.bincount(self.bins, weights=flow) / self.counts

    def residual_of(self, model_flow: np.ndarray) -> np.ndarray:
        """Model less measured flow over each bin, in units of the bin mean's noise."""
        return (self.binned(model_flow) - self.binned(self.flow)) * np.sqrt(self.counts) / self.noise

    def residual(self, x: np.ndarray) -> np.ndarray:
        """Return the residual at log-space point ``x``."""
        return self.residual_of(self.model_flow(x))


_WORKER_PROBLEM: list[_Problem] = []


def _init_worker(problem: _Problem) -> None:
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")
    _WORKER_PROBLEM[:] = [problem]


def _worker_residual(x: np.ndarray) -> np.ndarray:
    return _WORKER_PROBLEM[0].residual(x)


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """A calibration: the fitted parameters (display units), their errors and the fit's quality."""

    names: tuple[str, ...]
    units: tuple[str, ...]
    start: np.ndarray
    fitted: np.ndarray
    standard_errors: np.ndarray
    standard_errors_white: np.ndarray
    correlation: np.ndarray
    unidentifiable: dict[str, str]
    residual_rms_start: float  # [m^3/s]
    residual_rms: float  # [m^3/s]
    meter_noise: float  # the meter's noise per sample, as given [m^3/s]
    bin_width: float  # the residual's bins [s]
    fit_percent: float
    evaluations: int
    simulations: int
    wall_time: float
    bandwidth_lags: int
    at_bound: tuple[str, ...]
    record_source: str
    flow_samples: int
    params: ValveParams
    time: np.ndarray  # the record's flow sample times [s]
    measured_flow: np.ndarray
    start_flow: np.ndarray
    fitted_flow: np.ndarray
    message: str
    restarts: int = 0
    #: Where the fitted model's load line rings, in record time [s] (see :func:`load_line_ringing`), and its ripple
    #: at the most against the periodic state's.
    ringing: tuple[tuple[float, float], ...] = ()
    ringing_ratio: float = math.nan

    @property
    def ringing_seconds(self) -> float:
        """How long the fitted model's load line rings over the record [s]."""
        return float(sum(b - a for a, b in self.ringing))

    def overrides(self) -> dict[str, float]:
        """Return the fitted values by display name."""
        return {n: float(v) for n, v in zip(self.names, self.fitted, strict=True)}

    def to_dict(self) -> dict[str, Any]:
        """Return the result in display units (what ``calibration.json`` holds)."""
        n = len(self.names)
        return {
            "record": self.record_source, "flow_samples": self.flow_samples,
            "parameters": {self.names[i]: {
                "unit": self.units[i], "start": float(self.start[i]), "fitted": float(self.fitted[i]),
                "standard_error": float(self.standard_errors[i]),
                "standard_error_white": float(self.standard_errors_white[i]),
                "change_percent": float(100 * (self.fitted[i] / self.start[i] - 1)),
                "unidentifiable": self.unidentifiable.get(self.names[i])} for i in range(n)},
            "correlation": {self.names[i]: {self.names[j]: float(self.correlation[i, j]) for j in range(n)}
                            for i in range(n)},
            "residual_rms_start_lpm": self.residual_rms_start / LPM,
            "residual_rms_lpm": self.residual_rms / LPM,
            "meter_noise_lpm": self.meter_noise / LPM, "bin_s": self.bin_width,
            "fit_percent": self.fit_percent, "evaluations": self.evaluations, "simulations": self.simulations,
            "wall_time_s": self.wall_time, "newey_west_lags": self.bandwidth_lags, "at_bound": list(self.at_bound),
            "optimizer": self.message, "restarts": self.restarts,
            "load_line_ringing": {"windows_s": [list(w) for w in self.ringing], "seconds": self.ringing_seconds,
                                  "largest_ripple_ratio": self.ringing_ratio, "factor": RINGING_FACTOR},
        }

    def write_flow_csv(self, path: str | Path) -> None:
        """Write the measured, start and fitted flows at the record's flow samples."""
        from pwmctl.output import write_columns_csv

        write_columns_csv(path, {"time_s": self.time, "load_flow_measured_lpm": self.measured_flow / LPM,
                                 "load_flow_start_lpm": self.start_flow / LPM,
                                 "load_flow_fitted_lpm": self.fitted_flow / LPM})


def load_line_ringing(time: np.ndarray, load_pressure: np.ndarray, *, window: float = RINGING_WINDOW_S,
                      factor: float = RINGING_FACTOR) -> tuple[list[tuple[float, float]], float]:
    """Return the windows where the load line rings, and the largest ripple against the quiet one.

    ``time`` [s] is record time, negative over the lead-in (the periodic state at the first command), where the
    quiet ripple (the load pressure's standard deviation) is taken; from 0 on, each ``window`` whose ripple exceeds
    ``factor`` times it rings. Adjacent ringing windows are merged; the ratio is the largest window's.

    The rig's load line (no friction, no accumulator port loss in this model) has a mode near the PWM frequency
    that the command's steps excite: on a PRBS of 1 mm about 6 L/min its ripple grows from 2 to about 50 bar
    over 1.5 s and decays over 4 s. There the cycle-mean flow is not a smooth function of the parameters (a
    step of 0.2 % in the needle and 0.6 % in the precharge moved the model's 50 ms means by up to 0.16 L/min over
    windows of 1-2 s, against a median of 0.004), so least squares can stop away from the truth (a chi-square 87
    above the truth's), and its standard errors do not cover it.
    """
    lead = time < 0
    quiet = float(np.std(load_pressure[lead])) if lead.sum() > 10 else math.nan
    edges = np.arange(0.0, float(time[-1]) + window, window)
    index = np.searchsorted(edges, time[~lead], side="right") - 1
    p = load_pressure[~lead]
    count = np.bincount(index, minlength=edges.size)
    mean = np.bincount(index, weights=p, minlength=edges.size) / np.maximum(count, 1)
    var = np.bincount(index, weights=p * p, minlength=edges.size) / np.maximum(count, 1) - mean**2
    ripple = np.sqrt(np.maximum(var, 0.0))
    ripple[count < 10] = 0.0
    if not quiet > 0:
        return [], math.nan
    ratio = ripple / quiet
    windows: list[tuple[float, float]] = []
    for i in np.nonzero(ratio > factor)[0]:
        lo, hi = float(edges[i]), float(min(edges[i] + window, time[-1]))
        if windows and abs(windows[-1][1] - lo) < 1e-9:
            windows[-1] = (windows[-1][0], hi)
        else:
            windows.append((lo, hi))
    return windows, float(ratio.max())


def record_history(record: Record) -> CommandHistory:
    """Return the record's command history: each sample's command (and valve speed) held to the next sample.

    (Putting each change half-way to the sample before, the unbiased guess for a logger that sees a change at
    its next sample, changed the residual at the truth by 0.0002 L/min on a PRBS whose steps fall on the PWM
    cycles at 100 Hz, 8 L/min, and biased the fit by 0.15 standard errors on a record whose steps fall on its
    samples: not done.)
    """
    return CommandHistory(source=record.source, time=record.time, sleeve_command=record.command,
                          valve_speed=record.valve_speed)


def bin_width(params: ValveParams, record: Record) -> float:
    """Return the residual's bin [s].

    The fewest whole PWM cycles (at the record's median valve speed) that span :data:`BIN_MIN_S`.
    """
    period = _cycle_period(params, record)
    return period * max(1, math.ceil(BIN_MIN_S / period - 1e-9))


def _cycle_period(params: ValveParams, record: Record) -> float:
    """Return the PWM cycle at the record's median valve speed [s]."""
    speed = params.valve_shaft_speed
    if record.valve_speed is not None and np.isfinite(record.valve_speed).any():
        speed = float(np.nanmedian(record.valve_speed))
    return 2.0 * math.pi / (speed * params.geometry.cycles_per_revolution)


def _meter_noise(meter: FlowSensorParams) -> float:
    """Return the meter's noise per sample: white noise and the quantization's uniform error [m^3/s]."""
    return math.sqrt(meter.noise_std**2 + meter.quantization**2 / 12.0)


def _newey_west(jac: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, int]:
    """Return the middle of the sandwich, sum_l w_l Gamma_l of the scores J_i r_i, and its bandwidth.

    The bandwidth: the first lag at which the residuals' autocorrelation falls below 2/sqrt(n) (their white-noise
    band), at least the Newey-West rule 4 (n/100)^(2/9) and at most n/10.
    """
    n = r.size
    rc = r - r.mean()
    spectrum = np.fft.rfft(rc, 2 * n)
    acf = np.fft.irfft(spectrum * np.conj(spectrum))[:n]
    acf = acf / acf[0] if acf[0] > 0 else acf
    below = np.nonzero(np.abs(acf[1:]) < 2.0 / math.sqrt(n))[0]
    first = int(below[0]) + 1 if below.size else n
    lags = int(min(max(first, math.floor(4 * (n / 100.0) ** (2.0 / 9.0))), n // 10))
    scores = jac * r[:, None]
    middle = scores.T @ scores
    for lag in range(1, lags + 1):
        gamma = scores[lag:].T @ scores[:-lag]
        middle += (1.0 - lag / (lags + 1.0)) * (gamma + gamma.T)
    return middle, lags


def calibration_problem(params: ValveParams, record: Record, fit_names: Sequence[str], *,
                        flow_sensor: FlowSensorParams, rtol: float = DEFAULT_RTOL) -> _Problem:
    """Check the plant, the names and the record, and return the residual's problem (see the module doc).

    Raises
    ------
    ParameterError
        For a plant without a load line, a name that is not the plant's, or a meter without noise.
    RecordError
        For a record identification cannot use or too few flow samples.

    """
    if params.load is None or params.sleeve is None:
        raise ParameterError("calibration to a record needs the full plant (a sleeve and a load line: omara-rig)")
    fit = tuple(fit_parameters(params, fit_names))
    check_excitation(record, stroke=params.full_stroke)
    ok = np.isfinite(record.flow)
    if ok.sum() <= 2 * len(fit):
        raise RecordError(f"{record.source}: {int(ok.sum())} flow samples for {len(fit)} parameters")
    noise = _meter_noise(flow_sensor)
    if noise <= 0:
        raise ParameterError("sensors.flow.noise_std_lpm = 0 and no quantization: the residual has no scale; "
                             "give the meter's noise")
    start = float(record.time[0])
    ok &= record.time - start >= min(START_SKIP_S, 0.25 * record.duration)
    flow_time = record.time[ok] - start
    width = bin_width(params, record)
    bins = np.unique(np.floor(flow_time / width).astype(np.int64), return_inverse=True)[1].ravel()
    period = _cycle_period(params, record)
    lead = period * math.ceil(LEAD_IN_S / period - 1e-9)
    history = record_history(record)
    history = dataclasses.replace(
        history, time=np.r_[start - lead, history.time], sleeve_command=np.r_[history.sleeve_command[0],
                                                                               history.sleeve_command],
        valve_speed=None if history.valve_speed is None else np.r_[history.valve_speed[0], history.valve_speed])
    return _Problem(params=params, fit=fit, history=history, start=start, flow_time=flow_time,
                    flow=record.flow[ok], noise=noise, bins=bins, counts=np.bincount(bins).astype(float),
                    meter=flow_sensor, rtol=rtol)


def calibrate_to_record(params: ValveParams, record: Record, fit_names: Sequence[str], *,
                        flow_sensor: FlowSensorParams, rtol: float = DEFAULT_RTOL, workers: int = 2,
                        max_evaluations: int = 40,
                        progress: Callable[[str], None] | None = None) -> CalibrationResult:
    """Fit ``fit_names`` (display names) of the full plant ``params`` to ``record``'s flow (see the module doc).

    Parameters
    ----------
    params
        The plant to start from (omara-rig or one like it: sleeve, load line, pump drive).
    record
        From :func:`pwmctl.identify.record.read_record`.
    fit_names
        Display names of ``pwmctl params``, e.g. ``load.needle_valve_area_mm2``.
    flow_sensor
        The meter that logged the record: its lag and range are modelled, its noise scales the residual.
    rtol
        The integrator's tolerance.
    workers
        Processes for the Jacobian's columns (1: all in this process).
    max_evaluations
        The most residual evaluations of the optimizer (each a simulation; the Jacobians' are not counted).
    progress
        Called with a line per evaluation.

    Raises
    ------
    ParameterError
        For a name that is not the plant's, a record identification cannot use, or a parameter with no effect
        on the record's flow.

    """
    from scipy.optimize import least_squares

    started = time.perf_counter()
    problem = calibration_problem(params, record, fit_names, flow_sensor=flow_sensor, rtol=rtol)
    fit, noise = problem.fit, problem.noise
    width = bin_width(params, record)
    model_flows: dict[bytes, np.ndarray] = {}
    p = len(fit)
    counts = {"evaluations": 0, "simulations": 0}
    cache: dict[bytes, np.ndarray] = {}
    pool = None
    if workers > 1:
        ctx = multiprocessing.get_context("forkserver" if "forkserver" in multiprocessing.get_all_start_methods()
                                          else "spawn")
        pool = cf.ProcessPoolExecutor(max_workers=min(workers, p), mp_context=ctx, initializer=_init_worker,
                                      initargs=(problem,))

    def residual(x: np.ndarray) -> np.ndarray:
        key = np.asarray(x, dtype=float).tobytes()
        if key in cache:
            return cache[key]
        model_flows[key] = problem.model_flow(np.asarray(x, dtype=float))
        cache[key] = problem.residual_of(model_flows[key])
        counts["simulations"] += 1
        counts["evaluations"] += 1
        if progress is not None:
            cost = float(np.sqrt(np.mean(cache[key] ** 2)))
            values = ", ".join(f"{f.name} = {f.start * math.exp(v):.5g}" for f, v in zip(fit, x, strict=True))
            progress(f"evaluation {counts['evaluations']} ({time.perf_counter() - started:.0f} s): residual "
                     f"{cost * noise / LPM:.4f} L/min RMS at {values}")
        return cache[key]

    lower = np.array([math.log(f.low / f.start) for f in fit])
    upper = np.array([math.log(f.high / f.start) for f in fit])
    jacobians: dict[bytes, np.ndarray] = {}

    def jacobian(x: np.ndarray) -> np.ndarray:
        key = np.asarray(x, dtype=float).tobytes()
        if key in jacobians:
            return jacobians[key]
        base = residual(x)
        points = []
        for i in range(p):
            xi = np.array(x, dtype=float)
            xi[i] += JACOBIAN_STEP if xi[i] + JACOBIAN_STEP <= upper[i] else -JACOBIAN_STEP
            points.append(xi)
        columns = list(pool.map(_worker_residual, points)) if pool is not None else [problem.residual(xi)
                                                                                     for xi in points]
        counts["simulations"] += p
        jacobians[key] = np.column_stack([(c - base) / (xi[i] - x[i]) for i, (c, xi) in
                                          enumerate(zip(columns, points, strict=True))])
        return jacobians[key]

    not_minimum: dict[str, str] = {}
    try:
        x0 = np.zeros(p)
        r0 = residual(x0)
        j0 = jacobian(x0)
        dead = [f.name for f, col in zip(fit, j0.T, strict=True)
                if np.sqrt(np.mean((col * JACOBIAN_STEP * noise) ** 2)) < NO_EFFECT_FLOW]
        if dead:
            raise ParameterError(f"--fit: {', '.join(dead)} has no effect on the model's flow on this record (a "
                                 f"{100 * JACOBIAN_STEP:g} % change moves it by less than "
                                 f"{NO_EFFECT_FLOW / LPM:g} L/min): it cannot be fitted from it")
        def solve(start: np.ndarray, evaluations: int) -> Any:
            return least_squares(residual, start, jac=jacobian, bounds=(lower, upper), method="trf",
                                 x_scale=1.0, xtol=1e-3, ftol=1e-5, gtol=1e-8, max_nfev=evaluations)

        solution = solve(x0, max_evaluations)
        x = solution.x
        escapes = 0
        while True:
            # The probe: PROBE_SE standard errors either way along the weakest direction must raise the cost.
            r = residual(x)
            jac = jacobian(x)
            eig, vec = np.linalg.eigh(jac.T @ jac)
            if not eig[0] > 0:
                break
            step = PROBE_SE * vec[:, 0] / math.sqrt(eig[0])
            points = [np.clip(x + sign * step, lower, upper) for sign in (1.0, -1.0)]
            costs = [float(np.sum(residual(pt) ** 2)) for pt in points]
            drop = float(r @ r) - min(costs)
            if drop <= PROBE_DROP:
                break
            if escapes == MAX_ESCAPES:
                weak = [f.name for f, c in zip(fit, vec[:, 0], strict=True) if abs(c) > 0.3]
                not_minimum = {name: f"not a minimum: {PROBE_SE:g} standard errors along the weakest direction "
                               f"lower the cost by {drop:.3g} (chi-square units) after {escapes} restarts; the "
                               "objective is rough along it" for name in weak}
                break
            escapes += 1
            solution = solve(points[int(np.argmin(costs))], max(5, max_evaluations // 2))
            x = solution.x
        fitted_run = problem.replay(x)
        counts["simulations"] += 1
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
    ringing, ringing_ratio = load_line_ringing(fitted_run.true["time_s"] - problem.start,
                                               fitted_run.true["load_pressure_bar"])
    ringing = [(a + problem.start, b + problem.start) for a, b in ringing]
    n = r.size
    s2 = float(r @ r) / max(n - p, 1)
    jtj = jac.T @ jac
    eig = np.linalg.eigvalsh(jtj)
    condition = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
    inverse = np.linalg.pinv(jtj)
    cov_white = s2 * inverse
    middle, lags = _newey_west(jac, r)
    cov = inverse @ middle @ inverse
    fitted = np.array([f.start * math.exp(v) for f, v in zip(fit, x, strict=True)])
    se_log = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se_white = fitted * np.sqrt(np.maximum(np.diag(cov_white), 0.0))
    se = fitted * se_log
    with np.errstate(invalid="ignore", divide="ignore"):
        correlation = cov / np.outer(se_log, se_log)
    unidentifiable: dict[str, str] = {}
    for i, f in enumerate(fit):
        partners = [fit[j].name for j in range(p) if j != i and abs(correlation[i, j]) > CORRELATION_LIMIT]
        if condition > 1e12:
            unidentifiable[f.name] = f"J^T J is near singular (condition {condition:.3g})"
        elif partners:
            unidentifiable[f.name] = f"correlated beyond {CORRELATION_LIMIT} with {', '.join(partners)}"
        elif se[i] > RELATIVE_SE_LIMIT * fitted[i]:
            unidentifiable[f.name] = f"standard error {100 * se[i] / fitted[i]:.0f} % of the value"
        if f.name in not_minimum:
            unidentifiable[f.name] = "; ".join(filter(None, [unidentifiable.get(f.name), not_minimum[f.name]]))
    at_bound = tuple(f.name for f, v, lo, hi in zip(fit, x, lower, upper, strict=True)
                     if v <= lo + 1e-9 or v >= hi - 1e-9)
    measured = problem.binned(problem.flow)
    fitted_binned = problem.binned(model_flows[x.tobytes()])
    fit_percent = 100.0 * (1.0 - np.linalg.norm(fitted_binned - measured) / np.linalg.norm(measured - measured.mean()))
    return CalibrationResult(
        names=tuple(f.name for f in fit), units=tuple(f.unit for f in fit), start=np.array([f.start for f in fit]),
        fitted=fitted, standard_errors=se, standard_errors_white=se_white, correlation=correlation,
        unidentifiable=unidentifiable, residual_rms_start=float(np.sqrt(np.mean(r0**2))) * noise,
        residual_rms=float(np.sqrt(np.mean(r**2))) * noise, meter_noise=noise, bin_width=width,
        fit_percent=float(fit_percent),
        evaluations=counts["evaluations"], simulations=counts["simulations"], wall_time=time.perf_counter() - started,
        bandwidth_lags=lags, at_bound=at_bound, record_source=record.source, flow_samples=int(n),
        params=problem.plant(x), time=problem.flow_time + problem.start, measured_flow=problem.flow,
        start_flow=model_flows[x0.tobytes()], fitted_flow=model_flows[x.tobytes()], message=str(solution.message),
        restarts=escapes, ringing=tuple(ringing), ringing_ratio=ringing_ratio)
