"""The whole identification (``pwmctl identify``): experiments, model order by BIC, the result and its files.

From sleeve-position command to mean load flow, on the full switched plant (:mod:`pwmctl.identify.experiments`);
the models and their exact discrete form are in :mod:`pwmctl.identify.models`, the fitting in
:mod:`pwmctl.identify.fitting`, the physics-based averaged model in :mod:`pwmctl.identify.averaged`, the
nonlinear averaged model in :mod:`pwmctl.identify.nonlinear`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import control
import numpy as np

from pwmctl.identify.averaged import averaged_model
from pwmctl.identify.experiments import (
    IdentificationPoint,
    ac_sweep,
    prbs,
    respond,
    settle_point,
    settled_envelope,
    static_sweep,
    step_test,
)
from pwmctl.identify.fitting import STRUCTURES, fit_candidates, nrmse_fit, simulate_model
from pwmctl.identify.models import DelayedModel
from pwmctl.identify.nonlinear import NonlinearModel, nonlinear_model, table_check, validation_records
from pwmctl.output import json_ready, read_json
from pwmctl.params import BAR, CC, LPM, MM, ParameterError, ValveParams
from pwmctl.threads import single_threaded_blas

# ---------------------------------------------------------------------------------------------------------------
# The whole identification

#: Per-sample series of a nonlinear validation record (drawn, not written into model.json).
_RECORD_ARRAYS = ("t", "u", "y", "y_nonlinear", "y_linear", "y_reduced")

# Log-spaced, and denser from 3 to 8 Hz, where the load line's resonance (above the PWM Nyquist frequency on the
# rig) aliases to at the cycle rate.
DEFAULT_FREQUENCIES = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 3.0, 3.5, 4.0, 4.5, 5.0, 5.5, 6.0, 7.0, 8.5, 10.0, 14.0,
                       20.0, 25.0, 29.0)


def operating_point_dict(pt: IdentificationPoint) -> dict[str, float]:
    """Return the operating point as a model file writes it (display units)."""
    return {
        "sleeve_position_mm": pt.command / MM,
        "sleeve_factor": 2 * pt.command / pt.params.geometry.diamond_diagonal,
        "load_flow_lpm": pt.load_flow / LPM,
        "load_pressure_bar": pt.load_pressure / BAR,
        "needle_valve_area_mm2": pt.params.load.needle_valve_area / MM**2,
        "accumulator_volume_cc": pt.params.load.accumulator_volume / CC,
        "sample_time_s": pt.period,
    }


@dataclass
class IdentificationResult:
    """Everything :func:`identify` measured and fitted; :meth:`write` saves it."""

    point: IdentificationPoint
    model: DelayedModel
    averaged: DelayedModel
    candidates: list[dict[str, Any]]
    sweep: list[dict[str, Any]]
    static: list[dict[str, float]]
    steps: list[dict[str, Any]]
    validation: dict[str, Any]
    estimation: dict[str, Any]
    schedule: list[dict[str, float]]
    quality: dict[str, Any]
    nonlinearity: list[str] = field(default_factory=list)
    candidate_models: dict[tuple[int, bool], DelayedModel] = field(default_factory=dict)
    nonlinear: NonlinearModel | None = None
    nonlinear_validation: list[dict[str, Any]] = field(default_factory=list)
    nonlinear_table_check: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """Return the contents of ``model.json`` (a value that is not finite is written as null)."""
        return json_ready(self._json())

    def _json(self) -> dict[str, Any]:
        pt = self.point
        return {
            "operating_point": operating_point_dict(pt),
            "model": self.model.to_dict(),
            "averaged_model": self.averaged.to_dict(),
            "order_selection": {"criterion": "BIC on the AC sweep (complex relative error, coherence-weighted)",
                                "candidates": self.candidates},
            "validation": {k: v for k, v in self.validation.items() if k not in ("u", "y", "y_model")},
            "estimation": {k: v for k, v in self.estimation.items() if k not in ("u", "y", "y_model")},
            "quality": self.quality,
            "step_tests": [{k: v for k, v in s.items() if k not in ("u", "y")} for s in self.steps],
            "gain_schedule": self.schedule,
            "static_sweep": self.static,
            "nonlinearity": self.nonlinearity,
            # The switched plant's AC-sweep points, so that a report can overlay them on the model's Bode plot
            # from model.json alone (magnitude in (L/min)/mm, as in frequency_response.csv).
            "ac_sweep": [{k: r[k] for k in ("frequency_hz", "magnitude", "phase_deg", "coherence",
                                            "magnitude_sigma")} for r in self.frequency_rows()],
            **({} if self.nonlinear is None else {
                "nonlinear_model": self.nonlinear.to_dict(),
                "nonlinear_validation": {
                    "note": "Fit of each model on records of the switched plant, over the window after the "
                            "sleeve step: 100 (1 - |y - y_model| / |y - mean y|). The linear model is offset by "
                            "the record's flow before the step (it has no needle input).",
                    "table": self.nonlinear_table_check,
                    "records": [{k: v for k, v in r.items() if k not in _RECORD_ARRAYS}
                                for r in self.nonlinear_validation]}}),
        }

    def frequency_rows(self) -> list[dict[str, float]]:
        """Return the rows of ``frequency_response.csv``."""
        f = np.array([p["frequency_hz"] for p in self.sweep])
        Hm = self.model.discrete_response(f)
        Ha = self.averaged.discrete_response(f)
        rows = []
        for pt, hm, ha in zip(self.sweep, Hm, Ha):
            H = pt["response"]
            rows.append({
                "frequency_hz": pt["frequency_hz"],
                "magnitude": abs(H) * MM / LPM, "phase_deg": math.degrees(np.angle(H)),
                "coherence": pt["coherence"], "magnitude_sigma": pt["magnitude_sigma"] * MM / LPM,
                "model_magnitude": abs(hm) * MM / LPM, "model_phase_deg": math.degrees(np.angle(hm)),
                "averaged_magnitude": abs(ha) * MM / LPM, "averaged_phase_deg": math.degrees(np.angle(ha)),
            })
        return rows

    def write(self, directory: str | Path) -> list[Path]:
        """Write model.json, frequency_response.csv, static_sweep.csv, bode.png and validation.png."""
        import csv

        from pwmctl.output import write_outputs
        from pwmctl.reports.figures import (
            identification_bode_figure,
            identification_validation_figure,
            nonlinear_validation_figure,
            save_figure,
        )

        def write_json(path: str) -> None:
            with open(path, "w") as fh:
                json.dump(self.to_json(), fh, indent=2, allow_nan=False)

        def table(rows: list[dict[str, float]]) -> Callable[[str], None]:
            def write(path: str) -> None:
                with open(path, "w", newline="") as fh:
                    writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
                    writer.writeheader()
                    writer.writerows(rows)
            return write

        return write_outputs(directory, {
            "model.json": write_json,
            "frequency_response.csv": table(self.frequency_rows()),
            "static_sweep.csv": table(self.static),
            "gain_schedule.csv": table(self.schedule),
            "bode.png": lambda path: save_figure(identification_bode_figure(self), path),
            "validation.png": lambda path: save_figure(identification_validation_figure(self), path),
            **({} if not self.nonlinear_validation else {
                "nonlinear_validation.png": lambda path: save_figure(
                    nonlinear_validation_figure(self.nonlinear_validation), path)}),
        })


def _time_fit(model: DelayedModel, u: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    y_model = simulate_model(model, u)
    return nrmse_fit(y, y_model), y_model


def _gain_schedule(params: ValveParams, sleeve_factors: Sequence[float], needle_areas: Sequence[float]
                   ) -> list[dict[str, float]]:
    rows = []
    for area, X, pt in settled_envelope(params, sleeve_factors, needle_areas, settle=1.0):
        if pt is not None:
            m = averaged_model(pt)
            rows.append({"needle_area_mm2": area / MM**2, "sleeve_factor": X,
                         "load_pressure_bar": pt.load_pressure / BAR, "load_flow_lpm": pt.load_flow / LPM,
                         "dc_gain_lpm_per_mm": m.dc_gain * MM / LPM,
                         "dominant_pole_hz": -m.dominant_pole / (2 * math.pi), "delay_ms": m.delay * 1e3})
    return rows


@single_threaded_blas
def identify(
    params: ValveParams,
    *,
    frequencies: Sequence[float] = DEFAULT_FREQUENCIES,
    sweep_amplitude: float = 0.1 * MM,
    step_amplitudes: Sequence[float] = (0.15 * MM, 0.4 * MM),
    step_factors: Sequence[float] = (2.5, 3.5, 4.5),
    static_factors: Sequence[float] = (1.0, 1.75, 2.5, 3.25, 4.0, 4.75, 5.5),
    needle_areas: Sequence[float] = (0.6e-6, 0.8e-6, 1.0e-6),
    schedule_factors: Sequence[float] = (2.0, 3.0, 4.0, 5.0),
    prbs_amplitude: float = 0.25 * MM,
    prbs_seconds: float = 40.0,
    progress: Callable[[str, int, int], None] | None = None,
) -> IdentificationResult:
    """Identify the cycle-averaged plant at ``params``' operating point, by experiments on the switched plant.

    1. Settle at the operating point. 2. Static sweep (sleeve factor x needle opening). 3. Step tests, up and
    down, two amplitudes, three operating points. 4. Broadband: a PRBS for estimation and another (other seed
    and clock) for validation. 5. AC sweep. 6. Fit the candidates (order 1, 2, 3, 3 + actuator, 3 with a zero +
    actuator), each driven at the PWM's closing edge, to the sweep, choose by BIC,
    report the time-domain NRMSE fit on both PRBS runs. 7. The physics-based averaged model. 8. A gain schedule
    over sleeve factor x needle opening from the averaged model. 9. Quality: the fitted model against the sweep
    from the lowest sweep frequency to a third of the PWM Nyquist frequency (2 dB, 10 deg).
    """
    def tick(stage: str, done: int, total: int) -> None:
        if progress:
            progress(stage, done, total)

    nyquist = 0.5 / params.cycle_period
    freqs = sorted(float(f) for f in frequencies)
    if len(freqs) < 3 or not all(0 < f < nyquist for f in freqs) or freqs[0] > nyquist / 3:
        raise ParameterError(f"frequencies = {list(frequencies)!r}: give at least 3, all in (0, {nyquist:g}) Hz "
                             f"(the PWM Nyquist band), the lowest at or below {nyquist / 3:g} Hz")
    if not step_amplitudes or any(a <= 0 for a in step_amplitudes):
        raise ParameterError(f"step_amplitudes = {list(step_amplitudes)!r}: give at least one, each > 0")
    tick("settle", 0, 1)
    point = settle_point(params)
    T = point.period
    tick("settle", 1, 1)
    static = static_sweep(params, static_factors, needle_areas, lambda d, n: tick("static sweep", d, n))
    steps = []
    nominal_factor = 2 * point.command / params.geometry.diamond_diagonal
    factors = [nominal_factor] + [X for X in step_factors if abs(X - nominal_factor) > 1e-9]  # always the point
    total = len(factors) * len(step_amplitudes) * 2
    for X in factors:
        pt = point if X == nominal_factor else settle_point(params, X * params.geometry.diamond_diagonal / 2)
        for a in step_amplitudes:
            for sign in (1, -1):
                steps.append(step_test(pt, sign * a))
                tick("step tests", len(steps), total)
    n_prbs = round(prbs_seconds / T)
    u_est = prbs_amplitude * prbs(n_prbs, 30, seed=3)
    u_val = prbs_amplitude * prbs(n_prbs, 45, seed=11)
    y_est = respond(point, point.command + u_est) - point.load_flow
    y_val = respond(point, point.command + u_val) - point.load_flow
    tick("broadband", 1, 1)
    sweep = ac_sweep(point, frequencies, sweep_amplitude, progress=lambda d, n: tick("AC sweep", d, n))
    nominal = [s for s in steps if abs(s["sleeve_position_mm"] - point.command / MM) < 1e-9]
    taus = [s["time_constant_s"] for s in nominal if math.isfinite(s["time_constant_s"])]
    guess = {"gain": float(np.mean([s["gain_lpm_per_mm"] for s in nominal])) * LPM / MM,
             "time_constant": float(np.mean(taus)) if taus else 1.0, "delay": 0.005}
    f_line = _natural_frequency(point)
    candidates, models = [], {}
    # Order 3 carries the load line's resonance, which may lie above the PWM Nyquist frequency and alias into the
    # band as a sharp peak: it starts where the measured peak says it is (see _resonance_seeds).
    for model, crit, _ in fit_candidates(sweep, T, guess, STRUCTURES, _resonance_seeds(sweep, T, f_line),
                                         damping=0.02):
        crit["estimation_fit_percent"] = _time_fit(model, u_est, y_est)[0]
        crit["validation_fit_percent"] = _time_fit(model, u_val, y_val)[0]
        candidates.append(crit)
        models[(crit["order"], crit["actuator"])] = model
    best = min(candidates, key=lambda c: c["bic"])
    model = models[(best["order"], best["actuator"])]
    averaged = averaged_model(point)
    fit_val, ym_val = _time_fit(model, u_val, y_val)
    fit_est, ym_est = _time_fit(model, u_est, y_est)
    fit_avg = _time_fit(averaged, u_val, y_val)[0]
    validation = {"fit_percent": fit_val, "averaged_model_fit_percent": fit_avg,
                  "run": f"PRBS, {prbs_seconds:g} s, clock {45 * T:.2f} s, amplitude {prbs_amplitude / MM:g} mm, "
                         "seed 11 (not used in fitting)", "u": u_val, "y": y_val, "y_model": ym_val}
    estimation = {"fit_percent": fit_est, "run": f"PRBS, clock {30 * T:.2f} s, seed 3", "u": u_est, "y": y_est,
                  "y_model": ym_est}
    f = np.array([p["frequency_hz"] for p in sweep])
    H = np.array([p["response"] for p in sweep])
    band = (f >= f.min()) & (f <= (0.5 / T) / 3 * (1 + 1e-9))
    err_db = 20 * np.log10(np.abs(model.discrete_response(f) / H))
    err_deg = np.degrees(np.angle(model.discrete_response(f) / H))
    quality = {"band_hz": [float(f[band].min()), float(f[band].max())],
               "max_magnitude_error_db": float(np.abs(err_db[band]).max()),
               "max_phase_error_deg": float(np.abs(err_deg[band]).max()),
               "meets_2db_10deg": bool(np.abs(err_db[band]).max() <= 2 and np.abs(err_deg[band]).max() <= 10),
               "note": f"The band runs from the lowest sweep frequency to a third of the PWM Nyquist frequency "
                       f"({(0.5 / T) / 3:.0f} Hz); the load line's natural frequency is {f_line:.0f} Hz."}
    tick("gain schedule", 0, 1)
    schedule = _gain_schedule(params, schedule_factors, needle_areas)
    tick("gain schedule", 1, 1)
    notes = _nonlinearity(steps, static, schedule, sweep)
    nonlinear = nonlinear_model(params, operating_point=point, progress=lambda d, n: tick("nonlinear model", d, n))
    table = table_check(params, nonlinear)
    records = validation_records(params, nonlinear, model.discrete,
                                 progress=lambda d, n: tick("nonlinear validation", d, n))
    return IdentificationResult(point=point, model=model, averaged=averaged, candidates=candidates, sweep=sweep,
                                static=static, steps=steps, validation=validation, estimation=estimation,
                                schedule=schedule, quality=quality, nonlinearity=notes,
                                candidate_models=models,
                                nonlinear=nonlinear, nonlinear_validation=records, nonlinear_table_check=table)


def _resonance_seeds(sweep: list[dict[str, Any]], T: float, f_line: float) -> list[float]:
    """Candidate continuous resonance frequencies [Hz] for the order-3 fit.

    Above a first-order pole |H|*f is flat, so a resonance shows as the sweep point where |H|*f stands highest
    above its neighbours. Sampled once per cycle, a resonance at f_r appears at |f_r - k/T|: the seeds are the
    frequencies that alias onto that peak (nearest the line's computed natural frequency first), a little either
    side because the peak is sharp, and the line's computed frequency itself.
    """
    f = np.array([p["frequency_hz"] for p in sweep])
    score = np.abs([p["response"] for p in sweep]) * f
    inner = np.arange(1, len(f) - 1)
    bump = score[inner] / np.sqrt(score[inner - 1] * score[inner + 1])
    f_peak = float(f[inner[np.argmax(bump)]])
    fs = 1.0 / T
    images = sorted((k * fs + sign * f_peak for k in (1, 2) for sign in (-1, 1)), key=lambda c: abs(c - f_line))
    seeds = [images[0] + d for d in (-0.2, 0.0, 0.2)] + [images[1]]
    return [s for s in seeds if s > 0] + [f_line]


def _natural_frequency(point: IdentificationPoint) -> float:
    from pwmctl.rig.plant import hydraulic_natural_frequency

    return hydraulic_natural_frequency(point.params, point.load_pressure)


def _nonlinearity(steps: list[dict[str, Any]], static: list[dict[str, float]], schedule: list[dict[str, float]],
                  sweep: list[dict[str, Any]]) -> list[str]:
    """Where the switched plant departs from one linear model: said plainly, not fitted around."""
    notes = []
    by_point: dict[float, list[dict[str, Any]]] = {}
    for s in steps:
        by_point.setdefault(s["sleeve_position_mm"], []).append(s)
    for x, tests in by_point.items():
        gains = [t["gain_lpm_per_mm"] for t in tests]
        spread = (max(gains) - min(gains)) / abs(np.mean(gains))
        if spread > 0.05:
            notes.append(f"step gain at x = {x:.2f} mm varies by {100 * spread:.0f} % with the step's size and "
                         "direction")
    gains = [r["dc_gain_lpm_per_mm"] for r in schedule]
    notes.append(f"across the envelope the DC gain spans {min(gains):.3f} to {max(gains):.3f} L/min per mm "
                 f"({max(gains) / min(gains):.2f}x), the dominant pole "
                 f"{min(r['dominant_pole_hz'] for r in schedule):.3f} to "
                 f"{max(r['dominant_pole_hz'] for r in schedule):.3f} Hz, the PWM delay "
                 f"{min(r['delay_ms'] for r in schedule):.1f} to {max(r['delay_ms'] for r in schedule):.1f} ms")
    outside = [r for r in static if math.isnan(r["load_flow_lpm"])]
    if outside:
        notes.append("not measured, the load pressure there falls below the accumulator precharge and the empty "
                     "accumulator leaves a stiff line on which the check valve chatters: " + ", ".join(
                         f"X = {r['sleeve_factor']:g} at {r['needle_area_mm2']:g} mm^2" for r in outside))
    for area in sorted({r["needle_area_mm2"] for r in static}):
        rows = sorted((r for r in static if r["needle_area_mm2"] == area and not math.isnan(r["load_flow_lpm"])),
                      key=lambda r: r["sleeve_factor"])
        if len(rows) < 3:
            continue
        slopes = np.diff([r["load_flow_lpm"] for r in rows]) / np.diff([r["sleeve_position_mm"] for r in rows])
        if abs(slopes[-1]) < 0.5 * abs(np.median(slopes)) or abs(slopes[0]) < 0.5 * abs(np.median(slopes)):
            notes.append(f"needle {area:g} mm^2: the static map flattens at the end of the stroke "
                         f"(slopes {slopes[0]:.3f} ... {slopes[-1]:.3f} L/min per mm)")
        low = [r for r in rows if r["load_pressure_bar"] < 10]
        if low:
            notes.append(f"needle {area:g} mm^2: load pressure below 10 bar at X >= {low[0]['sleeve_factor']:g};"
                         " there the square-law bleed makes the flow sensitive to load pressure (§3.2)")
    weak = [p["frequency_hz"] for p in sweep if p["coherence"] < 0.9]
    if weak:
        notes.append("coherence below 0.9 at " + ", ".join(f"{f:g}" for f in weak) + " Hz: near the PWM Nyquist "
                     "frequency the line's resonance aliases and the ripple is not fully averaged out")
    return notes


def load_model(path: str | Path) -> dict[str, Any]:
    """Load ``model.json`` into python-control objects.

    Returns
    -------
    dict
        ``continuous`` (TransferFunction, rational part), ``delay`` [s], ``discrete`` (TransferFunction in z
        with the delay inside, dt = the cycle period), ``averaged_continuous``, ``averaged_delay``,
        ``averaged_discrete``, ``operating_point`` and ``validation``.

    """
    data = read_json(path, "model")
    try:
        out: dict[str, Any] = {"operating_point": data["operating_point"], "validation": data["validation"]}
        for key, prefix in (("model", ""), ("averaged_model", "averaged_")):
            m = data[key]
            out[prefix + "continuous"] = control.tf(m["continuous"]["num"], m["continuous"]["den"])
            out[prefix + "delay"] = float(m["continuous"]["delay_s"])
            out[prefix + "discrete"] = control.tf(m["discrete"]["num"], m["discrete"]["den"], m["discrete"]["dt"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ParameterError(f"{path}: not a pwmctl model file (missing or bad {exc})") from None
    return out
