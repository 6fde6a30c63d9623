"""Closed-loop metrics: step response, disturbance recovery, IAE, ripple, efficiency, solve times.

Step metrics use the cycle-averaged true load flow (the mean over each sample interval), never the sensors:
a metric describes the plant's behaviour, not what a noisy meter said. The ripple is reported on its own, from
the instantaneous load flow within each PWM cycle.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pwmctl.closedloop.loop import LoopResult
from pwmctl.output import json_ready
from pwmctl.params import LPM
from pwmctl.rig import kernel

BAND = 0.02  # settling band, as a fraction of the step (or, for a disturbance, of the reference)


def _first_time(t: np.ndarray, mask: np.ndarray) -> float:
    idx = np.nonzero(mask)[0]
    return float(t[idx[0]]) if idx.size else math.nan


def _entered_band(t: np.ndarray, outside: np.ndarray) -> float:
    """Time from which the signal stays inside the band (t[0] if always inside; NaN if outside at the end)."""
    idx = np.nonzero(outside)[0]
    if idx.size == 0:
        return float(t[0])
    if idx[-1] == t.size - 1:
        return math.nan
    return float(t[idx[-1] + 1])


def _tail(t: np.ndarray) -> np.ndarray:
    """Select the window a steady-state error is read over: the last 10 % of a window, at least 0.2 s."""
    return t >= t[-1] - max(0.1 * (t[-1] - t[0]), 0.2)


def interval_reference(r: np.ndarray) -> np.ndarray:
    """Return the reference held over each interval: y[i] is the mean over (t[i-1], t[i]], when r[i-1] held."""
    return np.concatenate([r[:1], r[:-1]])


def rise_instants(t: np.ndarray, y: np.ndarray, start: float, end: float, y_before: float, target: float
                  ) -> tuple[float, float]:
    """When the step's response first reaches 10 % and 90 % of the step [s, absolute]; NaN where it does not."""
    sel = (t > start) & (t <= end)
    size = target - y_before
    if not np.any(sel) or size == 0:
        return math.nan, math.nan
    frac = (y[sel] - y_before) / size
    ts = t[sel] - start  # as step_metrics takes them
    return start + _first_time(ts, frac >= 0.1), start + _first_time(ts, frac >= 0.9)


def step_metrics(t: np.ndarray, y: np.ndarray, start: float, end: float, y_before: float, target: float
                 ) -> dict[str, float]:
    """Rise time (10-90 %), overshoot [%], 2 % settling time and steady-state error [%] of one step.

    Parameters
    ----------
    t, y
        Sample times [s] and the cycle-averaged true flow; ``y[i]`` is the mean over (t[i-1], t[i]].
    start, end
        The step's time and the end of its window (the next event or the run's end) [s].
    y_before, target
        The reference before and after the step.

    """
    sel = (t > start) & (t <= end)
    ts, ys = t[sel] - start, y[sel]
    size = target - y_before
    if ts.size < 4 or size == 0:
        return {"rise_time_s": math.nan, "overshoot_pct": math.nan, "settling_time_s": math.nan,
                "steady_state_error_pct": math.nan}
    frac = (ys - y_before) / size
    t10 = _first_time(ts, frac >= 0.1)
    t90 = _first_time(ts, frac >= 0.9)
    settling = _entered_band(ts, np.abs(ys - target) > BAND * abs(size))
    tail = ys[_tail(ts)]
    return {"rise_time_s": t90 - t10 if math.isfinite(t90) and math.isfinite(t10) else math.nan,
            "overshoot_pct": float(max(0.0, (frac.max() - 1.0) * 100.0)),
            "settling_time_s": settling,
            "steady_state_error_pct": float(abs(tail.mean() - target) / abs(target) * 100.0)}


def disturbance_metrics(t: np.ndarray, y: np.ndarray, r: np.ndarray, start: float, end: float) -> dict[str, float]:
    """Peak deviation [L/min], recovery time into the 2 % band of the reference, and the final error [%]."""
    sel = (t > start) & (t <= end)
    ts, ys, rs = t[sel] - start, y[sel], r[sel]
    if ts.size < 4:
        return {"peak_error_lpm": math.nan, "recovery_time_s": math.nan, "steady_state_error_pct": math.nan}
    err = ys - rs
    recovery = _entered_band(ts, np.abs(err) > BAND * np.abs(rs))
    tail = _tail(ts)
    return {"peak_error_lpm": float(np.abs(err).max() / LPM), "recovery_time_s": recovery,
            "steady_state_error_pct": float(abs(err[tail].mean()) / abs(rs[tail].mean()) * 100.0)}


def cycle_ripple(table: np.ndarray) -> np.ndarray:
    """Peak-to-peak instantaneous load flow of each whole PWM cycle [m^3/s].

    The loop integrates sample interval by interval, so a cycle can come in fragments (rows sharing F_CYCLE, the
    shaft's cycle index); they are merged. The first and last cycles of the run are partial and left out.
    """
    cycle = np.round(table[:, kernel.F_CYCLE]).astype(np.int64)
    ids, first = np.unique(cycle, return_index=True)
    if ids.size <= 2:
        return np.empty(0)
    q_max = np.maximum.reduceat(table[:, kernel.F_Q_MAX], np.sort(first))
    q_min = np.minimum.reduceat(table[:, kernel.F_Q_MIN], np.sort(first))
    return (q_max - q_min)[1:-1]


def interval_mean_reference(t: np.ndarray, reference: Any, points: int = 32) -> np.ndarray:
    """Mean of r(t) over each sample interval (t[i-1], t[i]] (midpoint rule on ``points`` sub-intervals).

    A reference step between two samples counts from when it happens, not from the sample that first sees it:
    the delay is a cost of the sampling, and the IAE should carry it.
    """
    out = np.empty(t.size)
    out[0] = reference(t[0])
    frac = (np.arange(points) + 0.5) / points
    for i in range(1, t.size):
        out[i] = np.mean([reference(t[i - 1] + f * (t[i] - t[i - 1])) for f in frac])
    return out


def loop_metrics(result: LoopResult, steps: list[tuple[float, float, float]],
                 disturbance_times: list[tuple[str, float]], reference: Any = None) -> dict[str, Any]:
    """All metrics of a run (JSON-ready; NaN becomes None).

    Parameters
    ----------
    result
        The run.
    steps
        Reference steps as (time, value before, value after).
    disturbance_times
        Plant and sensor disturbances as (kind, time).
    reference
        r(t), to average the reference over each interval (:func:`interval_mean_reference`); without it, the
        value at each interval's start (exact when every event falls on a sample instant).

    """
    s = result.samples
    t, y = s["t"], s["flow_true"]
    r = interval_reference(s["reference"]) if reference is None else interval_mean_reference(t, reference)
    events = sorted([st[0] for st in steps] + [d[1] for d in disturbance_times])
    duration = float(t[-1])

    def window_end(start: float) -> float:
        later = [e for e in events if e > start + 1e-9]
        return later[0] if later else duration

    out: dict[str, Any] = {}
    step_rows = [{"at_s": at, "from_lpm": a / LPM, "to_lpm": b / LPM, **step_metrics(t, y, at, window_end(at), a, b)}
                 for at, a, b in steps]
    keys = ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_pct")
    if step_rows:
        out.update({k: step_rows[0][k] for k in keys})
    else:
        out.update({k: math.nan for k in keys})
        tail = _tail(t)
        out["steady_state_error_pct"] = float(abs((y[tail] - r[tail]).mean()) / abs(r[tail].mean()) * 100.0)
    out["steps"] = step_rows
    out["disturbances"] = [{"kind": kind, "at_s": at, **disturbance_metrics(t, y, r, at, window_end(at))}
                           for kind, at in disturbance_times]
    dt = np.diff(t)
    out["iae"] = float(np.sum(np.abs(r[1:] - y[1:]) * dt) / LPM)
    out["iae_unit"] = "(L/min) s"
    table = result.cycle_table
    q_pp = cycle_ripple(table)
    out["load_flow_ripple_lpm"] = float(np.mean(q_pp) / LPM) if q_pp.size else math.nan
    out["load_flow_ripple_max_lpm"] = float(np.max(q_pp) / LPM) if q_pp.size else math.nan
    # Efficiency (Eq. 3.23: load power over pump power) over the run's last quarter. Over the whole run the
    # accumulators' stored energy enters it: after a needle-valve opening the load pressure falls from 88 to
    # 55 bar and the released gas energy lifts the whole-run ratio to 0.98 (measured on load-disturbance.toml).
    # Both are reported; "efficiency" is the final window's.
    t_end = np.cumsum(table[:, kernel.F_DURATION])
    # A row is in the window when its middle is: the window's start (a quarter before the end) is often a sample
    # instant, where rows end, and a row ending on it would fall in or out by the last bit of the sum of durations.
    window = t_end - 0.5 * table[:, kernel.F_DURATION] > 0.75 * t_end[-1]
    for key, sel in (("efficiency", window), ("efficiency_whole_run", np.ones_like(window))):
        pump = table[sel, kernel.F_PUMP_ENERGY].sum()
        out[key] = float(table[sel, kernel.F_LOAD_ENERGY].sum() / pump) if pump > 0 else math.nan
    out["efficiency_window_s"] = [float(0.75 * t_end[-1]), float(t_end[-1])]
    solve = s["solve_time"][np.isfinite(s["solve_time"])]
    if solve.size:
        out["solve_time_median_ms"] = float(np.median(solve) * 1e3)
        out["solve_time_max_ms"] = float(np.max(solve) * 1e3)
    status = s["status"][1:].astype(int)
    from controllers.base import STATUS_BITS

    out["status_counts"] = {name: int(np.sum((status & bit) != 0)) for name, bit in STATUS_BITS.items()}
    out["constraint_violations"] = next(e["violations"] for e in result.events if e["event"] == "constraint check")
    out["sample_time_s"] = result.sample_time
    return json_ready(out)
