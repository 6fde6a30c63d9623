"""Identify the cycle-averaged plant from a rig's logged record (``pwmctl identify --data``; issue 16, item 4).

The same model structures as the simulator's identification (:mod:`pwmctl.identify.pipeline`: orders 1 to 3,
the PWM's closing edge, the sleeve's actuator, the aliased line resonance; chosen by BIC), fitted to what a
record shows instead of to an AC sweep of the switched plant:

1. The record on the PWM cycle's grid (:func:`pwmctl.identify.empirical.cycle_series`), the flow read at each
   cycle's midpoint, so that it stands for the cycle's mean; gaps of more than two cycles are left out.
2. The record split into operating points where the command's slow level moves (:func:`operating_segments`);
   each is identified on its own, and their models make the gain schedule.
3. In each, the first part estimates and the last part (``validation_fraction``) is held out.
4. Welch's estimate of the response on the estimation part: the spectra of its gapless stretches (each
   linearly detrended: the meter's offset and drift; each segment's mean removed) pooled by their segments, at
   least :data:`MIN_SEGMENTS` of them. Three known effects of the measurement are divided out: the cycle mean
   against its midpoint value, sinc(fT); the linear interpolation of the logger's samples onto the grid
   (:func:`interpolation_response`, from the record's own sample times); and the meter's lag, when its
   bandwidth is given. Given none, the lag is fitted with each model as one more parameter.
5. Each structure fitted to that estimate, weighted by the inverse of each point's random error; BIC chooses,
   and where it cannot tell the best from a structure with the plant's own sleeve loop, that one is taken.
6. The chosen model simulated over the whole operating point on the logged command and compared, through the
   meter's lag, with the held-out part's measured flow, its offset and linear drift (fitted on the estimation
   part) removed: ``validation.fit_percent``. Meter noise bounds that fit below 100 %:
   ``validation.noise_limited_fit_percent`` is what a perfect model would reach, from the noise the record
   itself shows (the spread of successive differences of its raw samples).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import uniform_filter1d

from pwmctl.identify.empirical import ONE_DB, cycle_series, welch_spectra
from pwmctl.identify.experiments import IdentificationPoint
from pwmctl.identify.fitting import STRUCTURES, fit_candidates, nrmse_fit, simulate_model
from pwmctl.identify.models import DelayedModel
from pwmctl.identify.record import Record, RecordError, check_excitation
from pwmctl.output import json_ready
from pwmctl.params import BAR, LPM, MM, RPM, ParameterError, ValveParams
from pwmctl.threads import single_threaded_blas

#: Welch's segment on the estimation part [s]: a resolution of 0.1 Hz.
SEGMENT_S = 10.0
#: An operating point needs at least this much record [s] to be identified.
MIN_POINT_S = 20.0
#: Welch's estimate needs at least this many segments (a single segment's coherence is 1 whatever the noise):
#: the segment is shortened below SEGMENT_S where the estimation part is short.
MIN_SEGMENTS = 8
#: A simulated part starts from the steady state at its first command: this long held first [s].
PRE_ROLL_S = 20.0
#: The fits use the record's estimate up to this fraction of the PWM Nyquist frequency (see _identify_part).
FIT_BAND_FRACTION = 1 / 3
#: The noise's spectrum is smoothed over this many neighbouring frequencies of Welch's estimate.
NOISE_SMOOTHING_BINS = 9
#: The held-out part needs at least this many flow samples on the cycle grid.
MIN_HELD_OUT = 100
#: Where in each cycle the flow is read: its midpoint, where a slow signal's value is the cycle's mean.
FLOW_PHASE = 0.5
#: A record's valve speed may move by this fraction at most (the cycle grid is one period).
MAX_SPEED_SPREAD = 0.02
#: Two operating points closer than this [m] are one in the gain schedule (the longer's model is kept).
SCHEDULE_RESOLUTION = 0.1e-3
#: Candidates within this much BIC of the best are indistinguishable on the record (Kass & Raftery 1995).
BIC_TIE = 2.0
#: Per-sample series of a validation (drawn, not written into model.json).
_ARRAYS = ("t", "u", "y", "y_model", "y_plant", "split")
#: The simulator's structures, and two with the plant's own sleeve loop (servo_frequency, servo_damping) in
#: series, unfitted: a record rarely resolves the loop, but its phase at a few Hz is what the equivalent delay
#: of a first-order fit gets wrong.
CANDIDATES: tuple[tuple[int, bool | str], ...] = ((1, "fixed"), (2, "fixed"), *STRUCTURES)


@dataclass(frozen=True)
class DataSettings:
    """How a record is identified.

    Attributes
    ----------
    meter_bandwidth
        The flow meter's first-order bandwidth [Hz]; None: estimated with the model.
    validation_fraction
        The held-out last part of each operating point.
    segment_s
        Welch's segment [s].
    max_gap
        The longest run of cycles without a flow sample that is interpolated across.

    """

    meter_bandwidth: float | None = None
    validation_fraction: float = 0.3
    segment_s: float = SEGMENT_S
    max_gap: int = 2

    def __post_init__(self) -> None:
        if self.meter_bandwidth is not None and not (math.isfinite(self.meter_bandwidth)
                                                     and 0.1 <= self.meter_bandwidth <= 1e4):
            raise ParameterError(f"meter_bandwidth_hz = {self.meter_bandwidth!r}: must be in [0.1, 1e4] Hz (or "
                                 "not given: estimated)")
        if not 0.1 <= self.validation_fraction <= 0.5:
            raise ParameterError(f"validation_fraction = {self.validation_fraction!r}: must be in [0.1, 0.5]")
        if not (math.isfinite(self.segment_s) and 1.0 <= self.segment_s <= 100.0):
            raise ParameterError(f"segment_s = {self.segment_s!r}: must be in [1, 100] s")


def record_period(params: ValveParams, record: Record) -> tuple[float, list[str]]:
    """Return the PWM cycle [s] of the record (its logged valve speed, else the plant's) and any warnings."""
    notes: list[str] = []
    if record.valve_speed is None:
        return params.cycle_period, notes
    speed = float(np.median(record.valve_speed))
    spread = float(np.ptp(record.valve_speed)) / speed
    if spread > MAX_SPEED_SPREAD:
        raise RecordError(f"{record.source}: valve_speed_rpm moves from {np.min(record.valve_speed) / RPM:g} to "
                          f"{np.max(record.valve_speed) / RPM:g} rpm; identification needs one PWM cycle, within "
                          f"{100 * MAX_SPEED_SPREAD:g} % (split the record where the speed changes)")
    if spread > 0.001:
        notes.append(f"the valve speed moves by {100 * spread:.2f} % over the record; the cycle is taken at its "
                     f"median, {speed / RPM:g} rpm")
    return at_valve_speed(params, speed).cycle_period, notes


def at_valve_speed(params: ValveParams, speed: float) -> ValveParams:
    """Return ``params`` with its valve shaft turning at ``speed`` [rad/s] (the pump's, on a pump-shaft valve)."""
    if abs(speed - params.valve_shaft_speed) <= 1e-12 * speed:
        return params
    if params.drive is not None and params.drive.valve_on_pump_shaft:
        return dataclasses.replace(params, drive=dataclasses.replace(params.drive, pump_speed=speed))
    return params.with_operating(shaft_speed=speed)


def operating_segments(command: np.ndarray, period: float, *, window_s: float = 10.0,
                       min_s: float = MIN_POINT_S) -> list[tuple[int, int]]:
    """Split a cycle series where the command's slow level moves; return (start, stop) indices of each part.

    The level is the mean over windows of ``window_s``; a window starts a new part when its level departs from
    the part's by more than half the command's own swing within a window (and 0.1 mm): a PRBS's or a
    multisine's window means move far less than that, a planned change of operating point more. Parts shorter than
    ``min_s`` are dropped (a transition between two points).
    """
    n = command.size
    w = max(1, int(round(window_s / period)))
    edges = list(range(0, n, w))
    means = [float(np.mean(command[a:a + w])) for a in edges]
    swing = float(np.median([np.ptp(command[a:a + w]) for a in edges]))
    threshold = max(0.5 * swing, 0.1 * MM)
    groups: list[list[int]] = [[0]]  # the windows of each part; the level is the mean of a part's windows
    for i in range(1, len(edges)):
        if abs(means[i] - np.mean([means[j] for j in groups[-1]])) > threshold:
            groups.append([i])
        else:
            groups[-1].append(i)
    parts = []
    for g in groups:
        # A window that straddles a change of level starts the next part: it goes, if it stands apart from the rest.
        if len(g) > 1 and g[0] > 0 and abs(means[g[0]] - np.mean([means[j] for j in g[1:]])) > 0.5 * threshold:
            g = g[1:]
        # And a window that straddles the change ending it (the part's held-out tail would hold the step).
        if len(g) > 1 and g[-1] < len(edges) - 1 and \
                abs(means[g[-1]] - np.mean([means[j] for j in g[:-1]])) > 0.5 * threshold:
            g = g[:-1]
        parts.append((edges[g[0]], edges[g[-1] + 1] if g[-1] + 1 < len(edges) else n))
    return [(a, b) for a, b in parts if (b - a) * period >= min_s * (1 - 1e-9)]


def interpolation_response(sample_times: np.ndarray, grid: np.ndarray, frequency: np.ndarray) -> np.ndarray:
    """Return the mean response of reading a signal at ``grid`` by linear interpolation between samples.

    For e^(jwt) read at g between samples t_i and t_i + D (g = t_i + a D) the interpolated value is
    e^(jwg) ((1 - a) e^(-jwaD) + a e^(jw(1 - a)D)); the mean of that factor over the grid is what an estimate
    from the interpolated series carries. It is 1 where the samples fall on the read instants, and sinc^2(f D)
    for an asynchronous logger whose samples fall anywhere in between.
    """
    a, span = _interpolation_fractions(sample_times, grid)
    w = 2 * math.pi * np.asarray(frequency, dtype=float)[:, None]
    total = np.zeros(w.shape[0], dtype=complex)
    for k in range(0, a.size, 20_000):  # in chunks: frequencies x reads of an hour's record would not fit
        ak, dk = a[k:k + 20_000], span[k:k + 20_000]
        total += ((1 - ak) * np.exp(-1j * w * ak * dk) + ak * np.exp(1j * w * (1 - ak) * dk)).sum(axis=1)
    return total / a.size


def interpolation_noise_factor(sample_times: np.ndarray, reads: np.ndarray) -> float:
    """Return the ratio of the white noise's standard deviation on the interpolated series to the samples'.

    A value read a fraction a of the way between two samples carries (1 - a)^2 + a^2 of their noise's variance.
    """
    a, _ = _interpolation_fractions(sample_times, reads)
    return float(np.sqrt(np.mean((1 - a) ** 2 + a**2)))


def _interpolation_fractions(sample_times: np.ndarray, reads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return where each read falls between its two samples (0 to 1) and their spacing [s]."""
    after = np.clip(np.searchsorted(sample_times, reads, side="right"), 1, sample_times.size - 1)
    t_a, t_b = sample_times[after - 1], sample_times[after]
    span = t_b - t_a
    return np.clip((reads - t_a) / span, 0.0, 1.0), span


def _gapless_runs(ok: np.ndarray) -> list[tuple[int, int]]:
    """Return the (start, stop) of each run of True."""
    padded = np.r_[False, ok, False].astype(int)
    d = np.diff(padded)
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist(), strict=True))


def _response_points(command: np.ndarray, flow: np.ndarray, period: float, segment_s: float,
                     correction: Callable[[np.ndarray], np.ndarray], where: str) -> list[dict[str, Any]]:
    """Welch's estimate over the gapless stretches of a part: their spectra summed by segments, then H and coherence.

    Pooling the spectra (not each stretch's H and coherence) keeps the coherence an estimate over all the
    segments; a stretch shorter than a segment is not used.
    """
    ok = np.isfinite(flow)
    runs = [(a, b) for a, b in _gapless_runs(ok) if (b - a) * period >= segment_s]
    # One linear trend over the whole part (the meter's offset and drift), not one per stretch: a stretch between
    # two dropouts is short, and its own trend would take the lowest frequencies' content with it.
    k = np.arange(flow.size, dtype=float)
    flow = flow - _trend(k, np.where(ok, flow, 0.0), ok)
    command = command - _trend(k, command, np.ones(command.size, dtype=bool))
    sums: list[np.ndarray] = []
    segments = 0
    f = np.zeros(0)
    for a, b in runs:
        f, s_uu, s_yy, s_uy, n = welch_spectra(command[a:b], flow[a:b], period, segment_s, detrend=False)
        spectra = [n * s_uu, n * s_yy, n * s_uy]
        sums = spectra if not sums else [x + y for x, y in zip(sums, spectra, strict=True)]
        segments += n
    if segments < MIN_SEGMENTS:
        raise RecordError(f"{where}: its gapless stretches of {segment_s:g} s or more give {segments} Welch "
                          f"segment(s); an estimate needs at least {MIN_SEGMENTS} (a longer record, or fewer "
                          "missing flow samples)")
    s_uu, s_yy, s_uy = (x / segments for x in sums)
    keep = (f > 0) & (s_uu > 0)
    f, s_uu, s_yy, s_uy = f[keep], s_uu[keep], s_yy[keep], s_uy[keep]
    # The error of each frequency's H from the noise's spectrum, S_nn = S_yy - |S_uy|^2 / S_uu, smoothed over
    # neighbouring frequencies (the meter's noise is broadband), against the input's: var |H| = S_nn / (2 n S_uu)
    # (Bendat & Piersol). Taken from each frequency's own coherence instead, a frequency where the noise happens
    # to line up with the input would carry a small error, and its chance value would steer the fits.
    s_nn = np.maximum(s_yy - np.abs(s_uy) ** 2 / s_uu, 0.0)
    s_nn = uniform_filter1d(s_nn, size=NOISE_SMOOTHING_BINS, mode="nearest")
    correction_f = correction(f)
    H = s_uy / s_uu / correction_f
    sigma = np.sqrt(s_nn / (2 * segments * s_uu)) / np.abs(correction_f)
    coherence = np.clip(np.abs(s_uy) ** 2 / (s_uu * s_yy), 0.0, 1.0)
    points = []
    for k in range(f.size):
        rel = float(sigma[k] / abs(H[k])) if abs(H[k]) > 0 else math.inf
        points.append({"frequency_hz": float(f[k]), "response": complex(H[k]), "coherence": float(coherence[k]),
                       "relative_error": rel, "segments": segments,
                       "weight": float(abs(H[k]) / sigma[k]) if sigma[k] > 0 else 1e3,
                       "magnitude_sigma": float(sigma[k])})
    return points


def _meter_filter(y: np.ndarray, bandwidth: float | None, period: float) -> np.ndarray:
    """Pass a cycle series through the meter's first-order lag, read at each cycle's midpoint.

    ``y[k]`` is held over cycle k; the lag's output half a cycle in is sqrt(a) s_k + (1 - sqrt(a)) y[k], with
    s_k its state at the cycle's start and a = exp(-2 pi f_m T).
    """
    if bandwidth is None:
        return y
    from scipy import signal

    a = math.exp(-2 * math.pi * bandwidth * period)
    half = math.sqrt(a)
    # The state at each cycle's start, s_{k+1} = a s_k + (1 - a) y[k], from s_0 = y[0] (settled).
    state, _ = signal.lfilter([0.0, 1.0 - a], [1.0, -a], y, zi=[a * y[0]])
    return half * state + (1.0 - half) * y


def _trend(t: np.ndarray, residual: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Return the offset and linear drift fitted to ``residual`` on ``use``, over all of ``t``."""
    centre = float(t[use].mean())
    basis = np.vstack([np.ones(int(use.sum())), t[use] - centre]).T
    coef, *_ = np.linalg.lstsq(basis, residual[use], rcond=None)
    return coef[0] + coef[1] * (t - centre)


def _simulate_settled(model: DelayedModel, u: np.ndarray, period: float) -> np.ndarray:
    """Simulate the model on ``u`` from the steady state at ``u[0]`` (the rig was settled at its first command)."""
    lead = int(round(PRE_ROLL_S / period))
    return simulate_model(model, np.r_[np.full(lead, u[0]), u])[lead:]


def raw_noise_std(record: Record) -> float:
    """Estimate the flow meter's white noise [m^3/s] from the record: successive differences, robustly.

    Between two samples a few ms apart the meter's lagged signal hardly moves, so their difference is mostly
    twice the noise's variance; the median absolute deviation keeps steps out.
    """
    q = record.flow[np.isfinite(record.flow)]
    d = np.diff(q)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))


def _trusted_band(points: list[dict[str, Any]]) -> list[float] | None:
    """Return [lowest, highest] frequency of the run of points from the lowest whose error is within 1 dB."""
    band = []
    for p in points:
        if p["relative_error"] >= ONE_DB:
            break
        band.append(p["frequency_hz"])
    return [band[0], band[-1]] if band else None


@dataclass
class PointIdentification:
    """One operating point of a record: its data, the estimate, the candidates and the chosen model."""

    start_s: float
    stop_s: float
    command_mean: float
    flow_mean: float
    point: IdentificationPoint
    points: list[dict[str, Any]]
    model: DelayedModel
    meter_bandwidth: float | None
    meter_estimated: bool
    candidates: list[dict[str, Any]]
    validation: dict[str, Any]
    quality: dict[str, Any]
    meter_std: float | None = None
    notes: list[str] = field(default_factory=list)
    averaged: DelayedModel | None = None  # the preset's physics-based averaged model at this point


@dataclass(frozen=True)
class _Part:
    """A part of the record on the cycle grid (record time), and what its identification needs besides."""

    where: str
    t: np.ndarray
    command: np.ndarray
    flow: np.ndarray
    period: float
    correction: Callable[[np.ndarray], np.ndarray]
    noise_std: float


def _guess(points: list[dict[str, Any]]) -> dict[str, float]:
    """Start the fits from the well-measured low band: the gain there, the pole where it falls by 3 dB."""
    good = [p for p in points if p["relative_error"] < ONE_DB]
    low = good[0]
    below = [p["frequency_hz"] for p in good if abs(p["response"]) < abs(low["response"]) / math.sqrt(2)]
    return {"gain": float(np.real(low["response"])), "time_constant": 1.0 / (2 * math.pi * below[0]) if below
            else 1.0, "delay": 0.005, "meter_hz": 8.0}


def _identify_part(part: _Part, point: IdentificationPoint, settings: DataSettings, line_hz: float,
                   servo: tuple[float, float] | None, edge: float | None) -> PointIdentification:
    from pwmctl.identify.pipeline import _resonance_seeds

    t, command, flow, period = part.t, part.command, part.flow, part.period
    n = command.size
    split = int(round(n * (1 - settings.validation_fraction)))
    swing = float(np.ptp(command[:split]))
    if swing < 0.01 * MM:
        raise RecordError(f"{part.where}: the command moves by only {swing / MM:.3g} mm in the estimation part; "
                          "identification needs it to move (steps, PRBS or a multisine: pwmctl experiment)")
    held_flow = np.isfinite(flow[split:])
    if held_flow.sum() < MIN_HELD_OUT:
        raise RecordError(f"{part.where}: the held-out last {100 * settings.validation_fraction:g} % has "
                          f"{int(held_flow.sum())} flow samples on the cycle grid; validation needs {MIN_HELD_OUT}")
    u = command - float(np.mean(command[:split]))
    # At least MIN_SEGMENTS half-overlapping segments (2 L / s - 1 of them, less the floors): a margin of one.
    segment_s = min(settings.segment_s, 2 * split * period / (MIN_SEGMENTS + 2))
    points = _response_points(u[:split], flow[:split], period, segment_s, part.correction, part.where)
    band = _trusted_band(points)
    if band is None:
        raise RecordError(f"{part.where}: the record's estimate is within 1 dB at no frequency (the flow's "
                          "response is below the meter's noise, or the meter is stuck): a larger amplitude or a "
                          "longer record")
    estimate_meter = settings.meter_bandwidth is None
    # The resonance starts where the simulator's identification starts it: the line's computed mode and the
    # images of the estimate's peak.
    # The fits see the band up to a third of the PWM Nyquist frequency, as the simulator's check does: above it
    # an asynchronous logger's estimate carries the PWM ripple, aliased by its sampling and the grid and
    # modulated by the command (on a 100 Hz logger, peaks near 12 and 20 Hz at 100 times the plant's response).
    fit_points = [p for p in points if p["frequency_hz"] <= FIT_BAND_FRACTION * 0.5 / period * (1 + 1e-12)]
    starts = _resonance_seeds(fit_points, period, line_hz)
    fitted = fit_candidates(fit_points, period, _guess(points), CANDIDATES, starts, damping=0.02,
                            meter=estimate_meter, fixed_actuator=servo, fixed_edge=edge)
    candidates = [crit for _, crit, _ in fitted]
    best = min(range(len(fitted)), key=lambda i: candidates[i]["bic"])
    notes = []
    # Where the record cannot tell the structures apart (BIC within 2, "not worth more than a bare mention" on
    # Kass and Raftery's scale), the one with the plant's own sleeve loop is taken: physics breaks the tie.
    known = [i for i, c in enumerate(candidates) if c["actuator"] == "fixed"
             and c["bic"] <= candidates[best]["bic"] + BIC_TIE]
    if known and candidates[best]["actuator"] != "fixed":
        best = min(known, key=lambda i: candidates[i]["bic"])
        notes.append(f"{part.where}: the record cannot tell {fitted[best][0].name} from the best-scoring structure "
                     f"(BIC within {BIC_TIE:g}); the preset's sleeve loop ({servo[0]:g} Hz, damping {servo[1]:g}) "
                     "and PWM edge are taken: above a few Hz the model is as right as that assumption")
    candidates[best]["chosen"] = True
    model, crit, _ = fitted[best]
    ok = np.isfinite(flow)
    est = ok.copy()
    est[split:] = False
    meter = crit.get("meter_bandwidth_hz", settings.meter_bandwidth)
    meter_std = crit.get("meter_bandwidth_std_hz")
    # The time domain: the model on the whole part's command, through the meter, against the held-out flow; the
    # meter's offset and drift are fitted on the estimation part and extrapolated.
    y_plant = _simulate_settled(model, u, period)
    y_model = _meter_filter(y_plant, meter, period)
    trend = _trend(t, np.where(ok, flow - y_model, 0.0), est)
    flow_detrended = flow - trend
    val = ok.copy()
    val[:split] = False
    fit_val = nrmse_fit(flow_detrended[val], y_model[val])
    fit_est = nrmse_fit(flow_detrended[est], y_model[est])
    spread = float(np.linalg.norm(flow_detrended[val] - np.mean(flow_detrended[val])))
    ceiling = 100.0 * (1.0 - part.noise_std * math.sqrt(val.sum()) / spread) if spread > 0 else math.nan
    stop = float(t[-1] + period)
    validation = {"fit_percent": fit_val, "estimation_fit_percent": fit_est,
                  "noise_limited_fit_percent": ceiling, "held_out_s": [float(t[split]), stop],
                  "note": "the model on the record's command, through the meter's lag, against the held-out "
                          "last part's measured flow, its offset and linear drift (fitted on the estimation part) "
                          "removed; the meter's noise alone keeps a perfect model at noise_limited_fit_percent",
                  "t": t, "u": u, "y": flow, "y_model": y_model + trend, "y_plant": y_plant + trend, "split": split}
    f = np.array([p["frequency_hz"] for p in points])
    H = np.array([p["response"] for p in points])
    rel = np.array([p["relative_error"] for p in points])
    inside = f <= band[1] * (1 + 1e-12)
    ratio = model.discrete_response(f[inside]) / H[inside]
    quality = {"trusted_band_hz": band,
               "max_magnitude_error_db": float(np.abs(20 * np.log10(np.abs(ratio))).max()),
               "max_phase_error_deg": float(np.abs(np.degrees(np.angle(ratio))).max()),
               "rms_normalized_error": float(np.sqrt(np.mean(np.abs((ratio - 1) / rel[inside]) ** 2))),
               "welch_segment_s": segment_s,
               "note": "the band from the lowest frequency up to where the estimate's random error first exceeds "
                       "1 dB (one standard deviation); the model against the estimate there"}
    return PointIdentification(start_s=float(t[0]), stop_s=stop, command_mean=float(np.mean(command)),
                               flow_mean=float(np.nanmean(flow)), point=point, points=points, model=model,
                               meter_bandwidth=meter, meter_estimated=estimate_meter,
                               meter_std=meter_std, candidates=candidates,
                               validation=validation, quality=quality, notes=notes)


@dataclass
class DataIdentificationResult:
    """What :func:`identify_record` found: one identification per operating point, the longest the main one."""

    record: Record
    params: ValveParams
    period: float
    parts: list[PointIdentification]
    noise_std: float
    notes: list[str] = field(default_factory=list)

    @property
    def main(self) -> PointIdentification:
        """The operating point the model file describes: the longest."""
        return max(self.parts, key=lambda p: p.stop_s - p.start_s)

    @property
    def averaged(self) -> DelayedModel:
        """The preset's physics-based averaged model at the main operating point."""
        return self.main.averaged

    def operating_point(self) -> dict[str, float]:
        """Return model.json's operating point (display units): the record's command and flow."""
        from pwmctl.identify.pipeline import operating_point_dict

        m = self.main
        return {**operating_point_dict(m.point), "sleeve_position_mm": m.command_mean / MM,
                "sleeve_factor": 2 * m.command_mean / self.params.geometry.diamond_diagonal,
                "load_flow_lpm": m.flow_mean / LPM, "sample_time_s": self.period}

    def schedule(self) -> list[dict[str, float]]:
        """Return the gain schedule: each operating point's model (one per sleeve position), model.json's rows."""
        kept: list[PointIdentification] = []
        for p in sorted(self.parts, key=lambda p: p.stop_s - p.start_s, reverse=True):
            if all(abs(p.command_mean - q.command_mean) >= SCHEDULE_RESOLUTION for q in kept):
                kept.append(p)
        rows = []
        for p in sorted(kept, key=lambda p: p.command_mean):
            rows.append({"needle_area_mm2": p.point.params.load.needle_valve_area / MM**2,
                         "sleeve_factor": 2 * p.command_mean / self.params.geometry.diamond_diagonal,
                         "sleeve_position_mm": p.command_mean / MM, "load_flow_lpm": p.flow_mean / LPM,
                         "load_pressure_bar": p.point.load_pressure / BAR,
                         "dc_gain_lpm_per_mm": p.model.dc_gain * MM / LPM,
                         "dominant_pole_hz": -p.model.dominant_pole / (2 * math.pi), "delay_ms": p.model.delay * 1e3,
                         "validation_fit_percent": p.validation["fit_percent"], "start_s": p.start_s,
                         "stop_s": p.stop_s})
        return rows

    def to_json(self) -> dict[str, Any]:
        """Return the contents of ``model.json``."""
        m = self.main
        meter = {"bandwidth_hz": m.meter_bandwidth, "estimated": m.meter_estimated,
                 "bandwidth_std_hz": m.meter_std,
                 "note": "a first-order lag; estimated with the model where not given (its standard error from the "
                         "fit's Jacobian; it trades with the PWM edge's phase, so it is often loosely determined)"}
        band = m.quality["trusted_band_hz"]
        return json_ready({
            "source": {"record": self.record.source, "identified_from": "a logged record (pwmctl identify --data)",
                       "duration_s": self.record.duration,
                       "operating_points": len(self.parts), "meter_noise_std_lpm": self.noise_std / LPM},
            "operating_point": self.operating_point(),
            "model": m.model.to_dict(),
            "averaged_model": self.averaged.to_dict(),
            "flow_meter": meter,
            "order_selection": {"criterion": "BIC on the record's frequency response (complex relative error, "
                                             "weighted by the inverse of each point's random error); within "
                                             f"{BIC_TIE:g} of the best, a structure with the plant's sleeve loop",
                                "candidates": m.candidates},
            "validation": {k: v for k, v in m.validation.items() if k not in _ARRAYS},
            "quality": m.quality,
            "gain_schedule": self.schedule(),
            # The record's estimate where it is trusted, as the simulator's files give their AC sweep: a report
            # overlays it on the model's Bode plot from model.json alone.
            "ac_sweep": [{k: r[k] for k in ("frequency_hz", "magnitude", "phase_deg", "coherence",
                                            "magnitude_sigma")} for r in self.frequency_rows()
                         if r["frequency_hz"] <= band[1]],
            "notes": self.notes + [n for p in self.parts for n in p.notes],
        })

    def frequency_rows(self) -> list[dict[str, float]]:
        """Return the rows of ``frequency_response.csv``: the record's estimate, its bounds and the models."""
        m = self.main
        f = np.array([p["frequency_hz"] for p in m.points])
        Hm = m.model.discrete_response(f)
        Ha = self.averaged.discrete_response(f)
        scale = MM / LPM
        rows = []
        for p, hm, ha in zip(m.points, Hm, Ha, strict=True):
            h, rel = p["response"], p["relative_error"]
            bound = 2 * rel  # two standard deviations
            rows.append({"frequency_hz": p["frequency_hz"], "magnitude": abs(h) * scale,
                         "phase_deg": math.degrees(np.angle(h)), "coherence": p["coherence"],
                         "magnitude_sigma": abs(h) * rel * scale,
                         "magnitude_low": abs(h) * max(1 - bound, 0.0) * scale,
                         "magnitude_high": abs(h) * (1 + bound) * scale,
                         "phase_bound_deg": math.degrees(math.asin(min(bound, 1.0))),
                         "model_magnitude": abs(hm) * scale, "model_phase_deg": math.degrees(np.angle(hm)),
                         "averaged_magnitude": abs(ha) * scale, "averaged_phase_deg": math.degrees(np.angle(ha))})
        return rows

    def write(self, directory: str | Path) -> list[Path]:
        """Write model.json, frequency_response.csv, gain_schedule.csv, bode.png and validation.png."""
        from pwmctl.output import write_columns_csv, write_json, write_outputs
        from pwmctl.reports.figures import data_bode_figure, data_validation_figure, save_figure

        def table(rows: list[dict[str, float]]) -> Callable[[str], None]:
            return lambda path: write_columns_csv(path, {k: np.array([r[k] for r in rows]) for k in rows[0]})

        return write_outputs(directory, {
            "model.json": lambda path: write_json(path, self.to_json()),
            "frequency_response.csv": table(self.frequency_rows()),
            "gain_schedule.csv": table(self.schedule()),
            "bode.png": lambda path: save_figure(data_bode_figure(self), path),
            "validation.png": lambda path: save_figure(data_validation_figure(self), path),
        })


@single_threaded_blas
def identify_record(params: ValveParams, record: Record, settings: DataSettings = DataSettings(),
                    progress: Callable[[str, int, int], None] | None = None) -> DataIdentificationResult:
    """Identify the cycle-averaged plant from ``record``, logged on a rig like ``params`` (see the module doc).

    Parameters
    ----------
    params
        The plant the record was logged on: its stroke, its valve speed (unless the record logs it), its sleeve
        loop, and the physics-based averaged model that the result sets beside the identified one.
    record
        From :func:`pwmctl.identify.record.read_record`.
    settings
        The meter's lag (given or estimated), the held-out part, Welch's segment.
    progress
        Called with (stage, done, total) as the operating points are identified.

    Raises
    ------
    RecordError
        Naming the record (and the part, in record time) and what identification needs.

    """
    from pwmctl.identify.averaged import averaged_model
    from pwmctl.identify.experiments import settle_point
    from pwmctl.rig.plant import hydraulic_natural_frequency

    if params.load is None:
        raise ParameterError("identification from a record needs a plant with a load line (omara-rig)")
    check_excitation(record, stroke=params.full_stroke, min_duration=MIN_POINT_S)
    period, notes = record_period(params, record)
    plant = at_valve_speed(params, 2 * math.pi / (period * params.geometry.cycles_per_revolution))
    grid, command, flow = cycle_series(record, period, max_gap=settings.max_gap, flow_phase=FLOW_PHASE)
    ok = np.isfinite(record.flow)
    segments = operating_segments(command, period)
    if not segments:
        raise RecordError(f"{record.source}: no operating point holds for {MIN_POINT_S:g} s (the command's level "
                          "keeps moving); identification needs each point held that long")
    noise = raw_noise_std(record)
    servo = None if plant.sleeve is None else (plant.sleeve.servo_frequency, plant.sleeve.servo_damping)
    parts = []
    for i, (a, b) in enumerate(segments):
        if progress:
            progress("operating points", i, len(segments))
        reads = grid[a:b][np.isfinite(flow[a:b])] + FLOW_PHASE * period

        def correction(f: np.ndarray, reads: np.ndarray = reads) -> np.ndarray:
            c = interpolation_response(record.time[ok], reads, f) / np.sinc(f * period)
            if settings.meter_bandwidth is not None:
                c = c / (1.0 + 1j * f / settings.meter_bandwidth)
            return c

        where = f"{record.source}, {grid[a]:g} to {grid[b - 1] + period:g} s"
        part = _Part(where=where, t=grid[a:b], command=command[a:b], flow=flow[a:b], period=period,
                     correction=correction,
                     noise_std=noise * interpolation_noise_factor(record.time[ok], reads) if reads.size else noise)
        point = settle_point(plant, float(np.mean(command[a:b])))
        line_hz = hydraulic_natural_frequency(point.params, point.load_pressure)
        # The PWM edge's phase in the cycle is the geometry's at this command (the averaged model's, 2x/S): a record
        # sees a millisecond of delay no better than the sleeve loop.
        averaged = averaged_model(point)
        identified = _identify_part(part, point, settings, line_hz, servo, averaged.edge_phase)
        identified.averaged = averaged
        if abs(point.load_flow - identified.flow_mean) > 0.05 * abs(identified.flow_mean):
            notes.append(f"{where}: the preset's plant at the record's mean command {identified.command_mean / MM:.3f}"
                         f" mm delivers {point.load_flow / LPM:.3f} L/min, the record {identified.flow_mean / LPM:.3f}"
                         " L/min: the meter reads off by that, or the averaged model and the load pressure are of "
                         "another plant (pwmctl calibrate --data fits its parameters)")
        parts.append(identified)
    if progress:
        progress("operating points", len(segments), len(segments))
    return DataIdentificationResult(record=record, params=plant, period=period, parts=parts, noise_std=noise,
                                    notes=notes)
