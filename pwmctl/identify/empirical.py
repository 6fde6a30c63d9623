"""The frequency response a logged record shows, before any model (issue 16, item 4: the first step).

:func:`cycle_series` puts a record (:mod:`pwmctl.identify.record`) on the PWM cycle's grid, as the models are
sampled: the command in force at each cycle's start, and the meter's flow interpolated there (NaN across a gap of
more than ``max_gap`` cycles). :func:`empirical_response` then estimates the plant's response from the command to
the load flow by Welch-averaged cross-spectra (Bendat & Piersol): H = S_uy / S_uu, the coherence
|S_uy|^2 / (S_uu S_yy), and the random error of |H| and of its phase, sqrt((1 - coh) / (2 n coh)) for n averaged
segments. The turbine meter's lag is divided out when its bandwidth is given: what is left is the plant's
response to the sampled command, the quantity the identified models carry.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pwmctl.identify.record import Record
from pwmctl.params import ParameterError


def cycle_series(record: Record, period: float, *, max_gap: int = 2,
                 flow_phase: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the cycle starts [s], the command in force at each [m] and the flow [m^3/s] (NaN in a gap).

    Parameters
    ----------
    record
        A checked record.
    period
        The PWM cycle [s].
    max_gap
        The longest run of cycles without a flow sample that is interpolated across.
    flow_phase
        Where in each cycle the flow is read, as a fraction of it: 0 at its start, 0.5 at its midpoint (where a
        slow signal's value is the cycle's mean).

    """
    if not (math.isfinite(period) and period > 0):
        raise ParameterError(f"period = {period!r} s: must be a finite number > 0")
    if not 0.0 <= flow_phase < 1.0:
        raise ParameterError(f"flow_phase = {flow_phase!r}: must be in [0, 1)")
    t0 = float(record.time[0])
    n = int(math.floor(record.duration / period + 1e-9)) + 1
    grid = t0 + np.arange(n) * period
    held = np.clip(np.searchsorted(record.time, grid + 1e-9 * period, side="right") - 1, 0, record.time.size - 1)
    command = record.command[held]
    ok = np.isfinite(record.flow)
    ts, qs = record.time[ok], record.flow[ok]
    if ts.size < 2:
        raise ParameterError(f"{record.source}: fewer than two flow samples")
    read = grid + flow_phase * period
    flow = np.interp(read, ts, qs, left=math.nan, right=math.nan)
    # A grid point further than max_gap cycles from its nearest samples on both sides lies in a gap.
    after = np.searchsorted(ts, read, side="left")
    before = np.clip(after - 1, 0, ts.size - 1)
    after = np.clip(after, 0, ts.size - 1)
    span = ts[after] - ts[before]
    flow[span > (max_gap + 1) * period * (1 + 1e-9)] = math.nan
    return grid, command, flow


def _welch_setup(n: int, period: float, segment_s: float) -> tuple[dict[str, Any], int]:
    """Return Welch's settings (Hann segments of ``segment_s``, halves overlapping) and the segments in ``n``."""
    nper = int(round(segment_s / period))
    if nper < 8 or n < nper:
        raise ParameterError(f"segment_s = {segment_s:g} s: must span at least 8 cycles and at most the series "
                             f"({n * period:g} s)")
    kw = {"fs": 1.0 / period, "nperseg": nper, "noverlap": nper // 2, "window": "hann", "detrend": "constant"}
    return kw, max(1, 1 + (n - nper) // (nper - nper // 2))


def empirical_response(command: np.ndarray, flow: np.ndarray, period: float, *, segment_s: float = 20.0,
                       meter_bandwidth_hz: float | None = None, band_hz: float | None = None) -> list[dict[str, Any]]:
    """Return the response rows (frequency, H, coherence, error bounds) of the flow to the command, cycle series.

    Parameters
    ----------
    command, flow
        From :func:`cycle_series` (SI; the flow without NaN: give the longest gapless part).
    period
        The cycle [s].
    segment_s
        Welch's segment [s]: the resolution is 1/segment_s; halves overlap (Hann window).
    meter_bandwidth_hz
        Divide out the meter's first-order lag of this bandwidth (None: the response includes it).
    band_hz
        The highest frequency reported (default: the cycle's Nyquist frequency).

    Returns
    -------
    list of dict
        Each row: ``frequency_hz``, ``response`` (complex, (m^3/s)/m), ``magnitude``, ``phase_deg``,
        ``coherence``, ``magnitude_std`` and ``phase_std_deg`` (the random error, one standard deviation),
        ``segments``.

    """
    f, s_uu, s_yy, s_uy, segments = welch_spectra(command, flow, period, segment_s)
    return response_rows(f, s_uu, s_yy, s_uy, segments, meter_bandwidth_hz=meter_bandwidth_hz,
                         band_hz=0.5 / period if band_hz is None else band_hz)


def welch_spectra(command: np.ndarray, flow: np.ndarray, period: float, segment_s: float, *,
                  detrend: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Return Welch's f, S_uu, S_yy, S_uy and the number of segments of a gapless cycle series (SI).

    Hann segments of ``segment_s``, halves overlapping; the series' linear trend is removed first (unless
    ``detrend`` is False: the caller has removed it) and each segment's mean. Spectra of several stretches pool
    by summing each weighted by its segments.
    """
    from scipy import signal

    u, y = np.asarray(command, dtype=float), np.asarray(flow, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise ParameterError("command and flow: must be one-dimensional and of one length")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ParameterError("command and flow: must be finite (give a part of the record without gaps)")
    kw, segments = _welch_setup(u.size, period, segment_s)
    if detrend:
        u = signal.detrend(u)
        y = signal.detrend(y)
    f, s_uu = signal.welch(u, **kw)
    _, s_yy = signal.welch(y, **kw)
    _, s_uy = signal.csd(u, y, **kw)  # scipy's csd(x, y) = E[conj(X) Y]: the response is S_uy / S_uu
    return f, s_uu, s_yy, s_uy, segments


def response_rows(f: np.ndarray, s_uu: np.ndarray, s_yy: np.ndarray, s_uy: np.ndarray, segments: int, *,
                  band_hz: float, meter_bandwidth_hz: float | None = None) -> list[dict[str, Any]]:
    """Return :func:`empirical_response`'s rows from (pooled) spectra over ``segments`` segments."""
    top = band_hz
    rows = []
    for k in range(1, f.size):
        if f[k] > top * (1 + 1e-12) or s_uu[k] <= 0:
            continue
        h = s_uy[k] / s_uu[k]
        coherence = float(min(abs(s_uy[k]) ** 2 / (s_uu[k] * s_yy[k]), 1.0)) if s_yy[k] > 0 else 0.0
        if meter_bandwidth_hz is not None:
            h = h * (1.0 + 1j * f[k] / meter_bandwidth_hz)  # the meter's lag 1/(1 + j f/f_m), divided out
        rel = math.sqrt((1.0 - coherence) / (2.0 * segments * coherence)) if coherence > 0 else math.inf
        rows.append({"frequency_hz": float(f[k]), "response": complex(h), "magnitude": float(abs(h)),
                     "phase_deg": float(np.degrees(np.angle(h))), "coherence": coherence,
                     "magnitude_std": float(abs(h) * rel), "phase_std_deg": float(np.degrees(rel)),
                     "segments": segments})
    return rows


#: The relative random error of |H| that is "within 1 dB" (10^(1/20) - 1).
ONE_DB = 10 ** (1 / 20) - 1


def predicted_error(command: np.ndarray, flow: np.ndarray, period: float, noise_std: float, *,
                    segment_s: float = 20.0, band_hz: float | None = None) -> dict[str, Any]:
    """Predict what an experiment's record will show: its estimate's random error against a meter's white noise.

    ``flow`` is the noise-free response the simulator predicts to ``command`` (cycle series, SI); the meter adds
    white noise of ``noise_std`` [m^3/s] per sample, whose one-sided density is 2 noise_std^2 period. The
    coherence is then S_yy / (S_yy + S_nn) at each frequency, and the relative error of |H|
    sqrt((1 - coh) / (2 n coh)) for the record's n segments.

    Returns
    -------
    dict
        ``frequency_hz`` and ``relative_error`` (arrays), ``band_hz`` (the highest frequency up to which every
        estimate is within 1 dB at one standard deviation; 0 if none) and ``seconds_for_band`` (the record
        length that would bring every frequency up to ``band_hz`` within 1 dB).

    """
    from scipy import signal

    u, y = np.asarray(command, dtype=float), np.asarray(flow, dtype=float)
    kw, segments = _welch_setup(u.size, period, segment_s)
    nper = kw["nperseg"]
    fs = 1.0 / period
    f, s_yy = signal.welch(signal.detrend(y), **kw)
    s_nn = 2.0 * noise_std ** 2 / fs
    top = 0.5 * fs if band_hz is None else band_hz
    keep = (f > 0) & (f <= top * (1 + 1e-12))
    f, s_yy = f[keep], s_yy[keep]
    coherence = s_yy / (s_yy + s_nn)
    with np.errstate(divide="ignore"):
        per_segment = (1.0 - coherence) / (2.0 * coherence)  # relative variance of |H| for one segment
    rel = np.sqrt(per_segment / segments)
    bad = np.nonzero(rel > ONE_DB)[0]
    band = float(f[bad[0] - 1]) if bad.size and bad[0] > 0 else (0.0 if bad.size else float(f[-1]))
    needed = float(np.max(per_segment) / ONE_DB ** 2)  # segments for the worst frequency up to the band asked
    seconds = (needed - 1) * (nper - nper // 2) * period + nper * period if math.isfinite(needed) else math.inf
    return {"frequency_hz": f, "relative_error": rel, "band_hz": band, "seconds_for_band": float(seconds),
            "segments": segments}
