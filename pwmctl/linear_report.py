"""The linear analysis of a controller on the identified plant, and its report.

:func:`analyze_loop` takes any controller block and the identified model, linearizes the block exactly at the
model's operating point (:mod:`controllers.linear`; the block is copied, reset there and settled, so that an
estimator's covariance is at its steady state) and closes the sampled loop as implemented::

    L(z) = C(z) H(z) G(z),    C = -(measured flow -> command),   H = z^-1 or (1 - a)/(z - a)

G is the identified plant (sleeve command -> the mean load flow over the interval the command is held), H the
feedback path: the controller reads the last interval's mean flow (one sample of delay), through the turbine
meter's first-order lag tau when one is given (a = exp(-Ts/tau)). An estimator's pump-pressure channel is held
at its operating value: the identified model has no pressure output.

What it measures, with python-control where python-control has it: the gain, phase and delay margins
(``stability_margins``; the delay margin PM/wc at each gain crossover, the smallest, in seconds and samples),
the peaks of S = 1/(1 + L) and T = L/(1 + L) and the bandwidth (|T| = 1/sqrt 2) on a grid that is dense near
every lightly damped pole (:func:`controllers.tuning.frequency_grid`, plus the loop's own), the closed-loop
poles, the Nyquist encirclements (``nyquist_response``), the root locus against a gain multiplier k on the
controller (the closed loop's eigenvalues, k = 1 being the loop itself) and the step response of the linear
closed loop from the reference to the logged true flow (``step_response``), beside a switched-plant run's step
when one is given.

:func:`write_loop_report` writes ``report.html`` (one self-contained file), ``loop.json`` and every figure as
PNG and SVG, all or nothing.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import control
import numpy as np
from scipy.optimize import brentq, minimize_scalar

from controllers.base import Block, block_from_dict
from controllers.linear import LinearView, linearize, settle
from controllers.model import INPUT_SCALE, OUTPUT_SCALE, LinearModel
from controllers.tuning import frequency_grid
from pwmctl.html_report import (
    RenderedFigure,
    document,
    escape,
    figure_html,
    mapping_table,
    render_figure,
    section,
    table_html,
    versions_table,
)
from pwmctl.output import json_ready
from pwmctl.params import LPM, MM, ParameterError

FIGURES = ("plant-bode", "controller-bode", "loop-bode", "sensitivity", "nyquist", "root-locus", "step-response")
TABLES = ("margins", "operating-point", "closed-loop-poles", "ac-sweep", "versions")


@dataclass(frozen=True)
class RunStep:
    """A switched-plant run's response to its first reference step, as deviations from just before it.

    ``t`` [s] from the step, ``flow`` [m^3/s] the true cycle-mean flow minus its value before the step,
    ``step`` [m^3/s] the reference's change, ``at`` [s] the step's time, ``source`` a label.
    """

    t: np.ndarray
    flow: np.ndarray
    step: float
    at: float
    source: str


def run_step(t: Any, reference: Any, flow_true: Any, source: str = "run") -> RunStep | None:
    """Return the first reference step of a run (None if the reference never steps).

    The sample at which the reference first differs from its initial value is the step; the response runs to
    the next change of the reference or the end.
    """
    t, r, q = (np.asarray(a, dtype=float) for a in (t, reference, flow_true))
    change = np.nonzero(np.abs(np.diff(r)) > 1e-12 * max(np.max(np.abs(r)), 1e-300))[0]
    if change.size == 0:
        return None
    k = int(change[0]) + 1
    end = int(change[1]) + 1 if change.size > 1 else len(t)
    return RunStep(t=t[k:end] - t[k], flow=q[k:end] - q[k - 1], step=float(r[k] - r[k - 1]), at=float(t[k]),
                   source=source)


def run_step_from_loop(loop: Any, source: str = "switched-plant run") -> RunStep | None:
    """:func:`run_step` of a :class:`pwmctl.closedloop.loop.LoopResult`."""
    s = loop.samples
    return run_step(s["t"], s["reference"], s["flow_true"], source)


def load_run_step(directory: str | Path) -> RunStep | None:
    """:func:`run_step` of a run folder's ``timeseries.csv`` (what ``pwmctl run --out`` writes)."""
    import csv

    path = Path(directory) / "timeseries.csv"
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        cols = {k: np.array([float(r[k]) for r in rows]) for k in ("time_s", "reference_lpm", "load_flow_true_lpm")}
    except (OSError, KeyError, ValueError) as exc:
        raise ParameterError(f"{path}: not a pwmctl run's timeseries.csv ({exc})") from None
    return run_step(cols["time_s"], cols["reference_lpm"] * LPM, cols["load_flow_true_lpm"] * LPM, f"run {directory}")


def load_ac_sweep(model_path: str | Path) -> list[dict[str, float]]:
    """Return the switched plant's AC-sweep points stored in a model file (``ac_sweep``; [] when it has none)."""
    try:
        data = json.loads(Path(model_path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ParameterError(f"{model_path}: cannot read a model ({exc})") from None
    points = data.get("ac_sweep", []) if isinstance(data, Mapping) else []
    keys = ("frequency_hz", "magnitude", "phase_deg")
    if not isinstance(points, list) or not all(isinstance(p, Mapping) and all(k in p for k in keys) for p in points):
        raise ParameterError(f"{model_path}: ac_sweep must be a list of points with {', '.join(keys)}")
    return [dict(p) for p in points]


def plant_system(model: LinearModel) -> Any:
    """Return the identified plant as a python-control discrete system in SI (sleeve m -> mean load flow m^3/s)."""
    return control.ss(model.A, (model.B / INPUT_SCALE).reshape(-1, 1), (model.C * OUTPUT_SCALE).reshape(1, -1),
                      [[model.D * OUTPUT_SCALE / INPUT_SCALE]], model.sample_time)


def feedback_path(sample_time: float, sensor_time_constant: float = 0.0) -> Any:
    """H(z): z^-1, or the sampled first-order meter (1 - a)/(z - a) with a = exp(-Ts/tau)."""
    a = math.exp(-sample_time / sensor_time_constant) if sensor_time_constant > 0 else 0.0
    return control.ss([[a]], [[1.0 - a]], [[1.0]], [[0.0]], sample_time)


def frequency_response_hz(system: Any, f: Any) -> np.ndarray:
    """Evaluate a SISO discrete state-space system at z = exp(j 2 pi f Ts), for frequencies ``f`` [Hz] (vectorized)."""
    f = np.atleast_1d(np.asarray(f, dtype=float))
    z = np.exp(2j * math.pi * f * system.dt)
    A, B, C, D = (np.asarray(m, dtype=float) for m in (system.A, system.B, system.C, system.D))
    n = A.shape[0]
    if n == 0:
        return np.full(f.shape, complex(D[0, 0]))
    M = z[:, None, None] * np.eye(n)[None] - A[None]
    x = np.linalg.solve(M, np.broadcast_to(B[:, :1].astype(complex), (len(z), n, 1)))
    return (C[:1] @ x)[:, 0, 0] + D[0, 0]


def _oscillatory_frequencies(poles: np.ndarray, sample_time: float) -> list[float]:
    out = []
    for p in np.atleast_1d(poles):
        if abs(p) > 0 and abs(p.imag) > 1e-9:
            out.append(abs(np.angle(p)) / (2 * math.pi * sample_time))
    return out


def _refined_grid(model: LinearModel, poles: Sequence[np.ndarray]) -> np.ndarray:
    nyquist = 0.5 / model.sample_time
    parts = [frequency_grid(model)]
    for group in poles:
        for fp in _oscillatory_frequencies(group, model.sample_time):
            if 1e-3 < fp < nyquist:
                parts.append(fp * np.linspace(0.9, 1.1, 201))
    f = np.unique(np.concatenate(parts))
    return f[(f > 0) & (f < nyquist)]


@dataclass(frozen=True, eq=False)
class LoopAnalysis:
    """The sampled loop of a controller on the identified plant (see the module docstring); SI throughout.

    Attributes
    ----------
    view
        The controller's exact linearization.
    model
        The plant (at the controller's sample time).
    sensor_time_constant
        The meter lag in H [s]; 0 for H = z^-1.
    plant, controller, reference_controller, feedback, loop
        python-control systems: G, C (error -> command), R (reference -> command), H and L = C H G.
    closed_loop
        Reference -> [logged true flow (the mean over the last interval), command], from the controller's
        joint realization.
    frequency
        The analysis grid [Hz].
    margins
        See :meth:`to_dict`.
    poles
        The feedback loop's closed-loop poles (z-plane).
    ac_sweep
        The switched plant's measured sweep (display units, as stored in the model file).
    run
        A switched-plant step to compare with, if given.
    label
        What the controller is, for titles.

    """

    view: LinearView
    model: LinearModel
    sensor_time_constant: float
    plant: Any
    controller: Any
    reference_controller: Any
    feedback: Any
    loop: Any
    closed_loop: Any
    frequency: np.ndarray
    margins: dict[str, Any]
    poles: np.ndarray
    ac_sweep: list[dict[str, float]] = field(default_factory=list)
    run: RunStep | None = None
    label: str = ""

    @property
    def sample_time(self) -> float:
        """Ts [s]."""
        return self.model.sample_time

    def response(self, system: Any, f: Any) -> np.ndarray:
        """``system`` (SISO) at z = exp(j 2 pi f Ts) for frequencies ``f`` [Hz]."""
        return frequency_response_hz(system, f)

    def loop_response(self, f: Any) -> np.ndarray:
        """L at frequencies ``f`` [Hz]."""
        return self.response(self.loop, f)

    def root_locus(self, gains: Any) -> np.ndarray:
        """Closed-loop poles of 1 + k L = 0 for each gain multiplier k: shape (len(gains), loop order)."""
        A, B, C, D = (np.asarray(m) for m in (self.loop.A, self.loop.B, self.loop.C, self.loop.D))
        out = []
        for k in np.atleast_1d(np.asarray(gains, dtype=float)):
            # e = -k y, y = C x + D e  =>  e = -k C x / (1 + k D)
            out.append(np.linalg.eigvals(A - (k / (1.0 + k * D[0, 0])) * (B @ C)))
        return np.array(out)

    def step_response(self, duration: float = 3.0, step: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Return the linear closed loop's logged true flow after a reference step of ``step`` [m^3/s] at t = 0.

        The default step is the run's, else 1 L/min. Returns (t [s], flow deviation [m^3/s]).
        """
        size = step if step is not None else (self.run.step if self.run is not None else LPM)
        t = np.arange(int(round(duration / self.sample_time)) + 1) * self.sample_time
        resp = control.step_response(self.closed_loop, timepts=t, input_indices=0, output_indices=0)
        return np.asarray(resp.time), size * np.asarray(resp.outputs).reshape(-1)

    def to_dict(self) -> dict[str, Any]:
        """Plain data: the margins and peaks, the poles, the operating point and the controller's view."""
        v = self.view
        return {"controller": self.label, "kind": v.kind, "sample_time_s": self.sample_time,
                "sensor_time_constant_s": self.sensor_time_constant, **json_ready(self.margins),
                "closed_loop_poles": [[float(p.real), float(p.imag)] for p in self.poles],
                "operating_point": {"command_m": v.operating_output, "reference_m3_s": v.operating_input,
                                    "flow_m3_s": float(v.operating_measurement[0])},
                "view": {"signal_states": list(v.state_names), "order_feedback": int(self.controller.nstates),
                         "order_loop": int(self.loop.nstates), "nonlinearity": v.nonlinearity,
                         "max_drift": float(np.max(np.abs(v.drift), initial=0.0))}}


def _closed_loop(ctrl: Any, model: LinearModel, sensor_time_constant: float) -> Any:
    """Return the closed loop, reference -> [logged true flow, command]: plant, H, controller, a logging delay."""
    Ts = model.sample_time
    a = math.exp(-Ts / sensor_time_constant) if sensor_time_constant > 0 else 0.0
    Ac, Bc, Cc, Dc = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (ctrl.A, ctrl.B, ctrl.C, ctrl.D))
    ng, nc = model.order, Ac.shape[0]
    gin, gout = 1.0 / INPUT_SCALE, OUTPUT_SCALE
    N = ng + 1 + nc + 1
    ig, im, ic, iw = slice(0, ng), ng, slice(ng + 1, ng + 1 + nc), ng + 1 + nc
    # u = Cc xc + Dc_r r + Dc_y m, as a row over the state and a column for r
    u_row = np.zeros(N)
    u_row[ic] = Cc[0]
    u_row[im] = Dc[0, 1]
    u_r = Dc[0, 0]
    q_row = np.zeros(N)
    q_row[ig] = gout * model.C
    q_row += gout * model.D * gin * u_row
    q_r = gout * model.D * gin * u_r
    A = np.zeros((N, N))
    B = np.zeros((N, 1))
    A[ig] = np.outer(model.B * gin, u_row)
    A[ig, ig] += model.A
    B[ig, 0] = model.B * gin * u_r
    A[im] = (1.0 - a) * q_row
    A[im, im] += a
    B[im, 0] = (1.0 - a) * q_r
    A[ic] = np.outer(Bc[:, 1], np.eye(N)[im])
    A[ic, ic] += Ac
    B[ic, 0] = Bc[:, 0]
    A[iw] = q_row
    B[iw, 0] = q_r
    C = np.zeros((2, N))
    C[0, iw] = 1.0
    C[1] = u_row
    D = np.array([[0.0], [u_r]])
    return control.ss(A, B, C, D, Ts)


def _margins(an_loop: Callable[[np.ndarray], np.ndarray], f: np.ndarray, Ts: float) -> dict[str, Any]:
    """Crossovers, margins, delay margin, S and T peaks and bandwidth on the grid ``f`` [Hz], refined by brentq."""
    L = an_loop(f)
    mag = np.abs(L)

    def scalar(fq: float) -> complex:
        return complex(an_loop(np.array([fq]))[0])

    crossings = []
    logm = np.log(mag)
    for i in np.nonzero(np.sign(logm[:-1]) != np.sign(logm[1:]))[0]:
        fc = brentq(lambda x: math.log(abs(scalar(x))), f[i], f[i + 1], xtol=1e-13 * f[i])
        Lc = scalar(fc)
        lag = (np.angle(Lc) + math.pi) % (2 * math.pi)  # the phase lag that would bring L to -1
        pm = (math.degrees(lag) + 180.0) % 360.0 - 180.0
        delay = float(lag) / (2 * math.pi * fc)
        crossings.append({"frequency_hz": fc, "phase_margin_deg": float(pm), "delay_margin_s": delay,
                          "delay_margin_samples": delay / Ts})
    phase_cross = []
    for i in np.nonzero((np.sign(L.imag[:-1]) != np.sign(L.imag[1:])) & (L.real[:-1] < 0))[0]:
        fq = brentq(lambda x: scalar(x).imag, f[i], f[i + 1], xtol=1e-13 * f[i])
        Lq = scalar(fq)
        if Lq.real < 0:
            phase_cross.append({"frequency_hz": fq, "gain_margin": 1.0 / abs(Lq),
                                "gain_margin_db": -20.0 * math.log10(abs(Lq))})
    out: dict[str, Any] = {"gain_crossovers": crossings, "phase_crossovers": phase_cross}
    if crossings:
        c = min(crossings, key=lambda x: abs(x["phase_margin_deg"]))
        out["crossover_hz"] = c["frequency_hz"]
        out["phase_margin_deg"] = c["phase_margin_deg"]
        d = min(crossings, key=lambda x: x["delay_margin_s"])
        out["delay_margin_s"] = d["delay_margin_s"]
        out["delay_margin_samples"] = d["delay_margin_samples"]
        out["delay_margin_crossover_hz"] = d["frequency_hz"]
    else:
        out.update({"crossover_hz": math.nan, "phase_margin_deg": math.inf, "delay_margin_s": math.inf,
                    "delay_margin_samples": math.inf, "delay_margin_crossover_hz": math.nan})
    upper = [p for p in phase_cross if p["gain_margin"] > 1.0]
    lower = [p for p in phase_cross if p["gain_margin"] <= 1.0]
    gm = min(upper, key=lambda p: p["gain_margin"]) if upper else None
    out["gain_margin"] = gm["gain_margin"] if gm else math.inf
    out["gain_margin_db"] = gm["gain_margin_db"] if gm else math.inf
    out["phase_crossover_hz"] = gm["frequency_hz"] if gm else math.nan
    out["lower_gain_margin"] = max(p["gain_margin"] for p in lower) if lower else 0.0

    def peak(values: Callable[[complex], float]) -> tuple[float, float]:
        grid = np.array([values(x) for x in L])
        i = int(np.argmax(grid))
        lo, hi = f[max(i - 1, 0)], f[min(i + 1, len(f) - 1)]
        if hi > lo:
            res = minimize_scalar(lambda x: -values(scalar(x)), bounds=(lo, hi), method="bounded",
                                  options={"xatol": 1e-10 * hi})
            if -res.fun > grid[i]:
                return float(-res.fun), float(res.x)
        return float(grid[i]), float(f[i])

    out["max_sensitivity"], out["max_sensitivity_hz"] = peak(lambda x: 1.0 / abs(1.0 + x))
    out["max_complementary_sensitivity"], out["max_complementary_sensitivity_hz"] = peak(
        lambda x: abs(x / (1.0 + x)))
    out["stability_margin"] = 1.0 / out["max_sensitivity"]
    T = np.abs(L / (1.0 + L))
    level = 1.0 / math.sqrt(2.0)
    below = np.nonzero((T[:-1] >= level) & (T[1:] < level))[0]
    if below.size:
        i = below[0]
        out["bandwidth_hz"] = brentq(lambda x: abs(scalar(x) / (1.0 + scalar(x))) - level, f[i], f[i + 1],
                                     xtol=1e-13 * f[i])
    else:
        out["bandwidth_hz"] = math.nan
    return out


def analyze_loop(controller: Block, model: LinearModel, *, sensor_time_constant: float = 0.0,
                 ac_sweep: Sequence[Mapping[str, float]] = (), run: RunStep | None = None,
                 label: str | None = None) -> LoopAnalysis:
    """Linearize ``controller`` at the model's operating point and analyse the sampled loop.

    Parameters
    ----------
    controller
        Any controller block (copied; the caller's block is not touched).
    model
        The identified plant; resampled exactly when the controller samples every m-th cycle.
    sensor_time_constant
        The flow meter's lag in the feedback path [s]; 0 for H = z^-1 (the loop the tuning assumes).
    ac_sweep
        The switched plant's sweep points, for the plant's Bode plot (:func:`load_ac_sweep`).
    run
        A switched-plant step to show beside the linear one (:func:`run_step_from_loop`, :func:`load_run_step`).
    label
        A name for the titles (default: the controller's kind).

    """
    Ts = controller.sample_time
    factor = Ts / model.sample_time
    if abs(factor - round(factor)) > 1e-6 * factor or round(factor) < 1:
        raise ParameterError(f"controller sample_time = {Ts:g} s: must be a whole number of the model's "
                             f"{model.sample_time:.6g} s")
    if round(factor) != 1:
        model = model.resampled(int(round(factor)))
    if not (math.isfinite(sensor_time_constant) and sensor_time_constant >= 0):
        raise ParameterError(f"sensor_time_constant = {sensor_time_constant!r} s: must be a finite number >= 0")
    block = block_from_dict(controller.to_dict(), source="controller")
    y_op = [model.flow0, 0.0]  # the AC-coupled pressure transducer reads 0 at rest
    block.reset(model.command0, y_op)
    settle(block, model.flow0, y_op)
    view = linearize(block, model.flow0, y_op)
    G = plant_system(model)
    H = feedback_path(model.sample_time, sensor_time_constant)
    C = view.feedback_controller()
    R = view.reference_to_command()
    L = C * H * G
    poles = np.linalg.eigvals(np.asarray(L.A) - np.asarray(L.B) @ np.asarray(L.C) / (1.0 + float(L.D[0, 0])))
    f = _refined_grid(model, [np.linalg.eigvals(np.asarray(L.A)) if L.nstates else np.zeros(0), poles])

    margins = _margins(lambda fq: frequency_response_hz(L, fq), f, model.sample_time)
    margins["stable"] = bool(np.max(np.abs(poles)) < 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nyq = control.nyquist_response(L, omega=2 * math.pi * f)
    margins["nyquist_encirclements"] = int(nyq.count)
    margins["open_loop_poles_outside_unit_circle"] = int(np.sum(np.abs(np.linalg.eigvals(np.asarray(G.A))) > 1))
    closed = _closed_loop(view.controller_system(), model, sensor_time_constant)
    name = label or controller.kind
    return LoopAnalysis(view=view, model=model, sensor_time_constant=sensor_time_constant, plant=G, controller=C,
                        reference_controller=R, feedback=H, loop=L, closed_loop=closed, frequency=f,
                        margins=margins, poles=poles, ac_sweep=[dict(p) for p in ac_sweep], run=run, label=name)


def describe_controller(block: Block) -> str:
    """Return a short name: "pi", "mpc", or "pi on the estimate" for a law running on an estimator."""
    law = getattr(block, "law", None)
    if isinstance(law, Block) and isinstance(getattr(block, "estimator", None), Block):
        return f"{law.kind} on the estimate"
    return block.kind


def python_control_margins(analysis: LoopAnalysis) -> dict[str, Any]:
    """Return ``control.stability_margins`` of the same loop (all crossings), frequencies in Hz, to cross-check.

    The loop is given as its frequency response on the analysis grid (python-control's ``frd`` method: its
    polynomial method finds spurious crossings on a loop of this order); the crossings are refined by brentq.
    """
    frd = control.frd(analysis.loop, 2 * math.pi * analysis.frequency)
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(frd, returnall=True)
    two_pi = 2 * math.pi
    return {"gain_margins": np.atleast_1d(gm), "phase_margins_deg": np.atleast_1d(pm),
            "stability_margins": np.atleast_1d(sm), "phase_crossovers_hz": np.atleast_1d(wpc) / two_pi,
            "gain_crossovers_hz": np.atleast_1d(wgc) / two_pi, "stability_margin_hz": np.atleast_1d(wms) / two_pi}


def run_on_scenario(scenario: Any, controller: Block) -> Any:
    """Run ``controller`` (a copy) against the scenario's full switched plant, from its settled initial point.

    What ``pwmctl run`` does after its design step, with this controller instead; returns the
    :class:`pwmctl.closedloop.loop.LoopResult`.
    """
    from controllers.model import load_linear_model
    from pwmctl.closedloop.runner import initial_point, run_from_point

    block = block_from_dict(controller.to_dict(), source="controller")
    point = initial_point(scenario, load_linear_model(scenario.model_path))
    block.reset(point.command, [point.load_flow, math.nan])
    return run_from_point(scenario, point, block)


# --- figures -------------------------------------------------------------------------------------------------

def _plt() -> Any:
    from pwmctl.html_report import plt

    return plt


def _phase_deg(h: np.ndarray, start_near: float) -> np.ndarray:
    ph = np.degrees(np.unwrap(np.angle(h)))
    return ph - 360.0 * round((ph[0] - start_near) / 360.0)


def _mark_nyquist(ax: Any, analysis: LoopAnalysis) -> None:
    ax.axvline(0.5 / analysis.sample_time, color="0.5", ls=":", lw=0.8)


def plant_bode_figure(analysis: LoopAnalysis) -> Any:
    """Bode plot of the identified plant in (L/min)/mm, with the switched plant's AC-sweep points."""
    plt = _plt()
    f = analysis.frequency
    g = analysis.response(analysis.plant, f) * (MM / LPM)
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True)
    phase = _phase_deg(g, 180.0 if g[0].real < 0 else 0.0)
    ax_m.loglog(f, np.abs(g), lw=1.2, label="identified model")
    ax_p.semilogx(f, phase, lw=1.2, label="identified model")
    if analysis.ac_sweep:
        pts = analysis.ac_sweep
        fs = np.array([p["frequency_hz"] for p in pts])
        mag = np.array([p["magnitude"] for p in pts])
        sig = np.array([p.get("magnitude_sigma", 0.0) or 0.0 for p in pts])
        ph = np.array([p["phase_deg"] for p in pts])
        ref = np.interp(np.log(fs), np.log(f), phase)
        ph = ph + 360.0 * np.round((ref - ph) / 360.0)
        ax_m.errorbar(fs, mag, yerr=sig, fmt="o", ms=4, mfc="none", color="C3", label="switched plant, AC sweep")
        ax_p.plot(fs, ph, "o", ms=4, mfc="none", color="C3", label="switched plant, AC sweep")
    ax_m.set_ylabel("|G| [(L/min)/mm]")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        _mark_nyquist(ax, analysis)
        ax.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize=8)
    fig.suptitle("Plant: sleeve command → cycle-mean load flow", fontsize=10)
    fig.tight_layout()
    return fig


def controller_bode_figure(analysis: LoopAnalysis) -> Any:
    """Bode plot of the controller's linear view: C (from the error) and R (from the reference), mm/(L/min)."""
    plt = _plt()
    f = analysis.frequency
    scale = LPM / MM
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True)
    for sys, label in ((analysis.controller, "C: error → command"),
                       (analysis.reference_controller, "R: reference → command")):
        h = analysis.response(sys, f) * scale
        ax_m.loglog(f, np.abs(h), lw=1.2, label=label)
        ax_p.semilogx(f, _phase_deg(h, 180.0 if h[-1].real < 0 else 0.0), lw=1.2, label=label)
    ax_m.set_ylabel("|C|, |R| [mm/(L/min)]")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        _mark_nyquist(ax, analysis)
        ax.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize=8)
    fig.suptitle(f"Controller ({analysis.label}), linearized at the operating point", fontsize=10)
    fig.tight_layout()
    return fig


def loop_bode_figure(analysis: LoopAnalysis) -> Any:
    """Bode plot of L with the crossovers and margins marked."""
    plt = _plt()
    f = analysis.frequency
    L = analysis.loop_response(f)
    m = analysis.margins
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True)
    ax_m.semilogx(f, 20 * np.log10(np.abs(L)), lw=1.2)
    ax_m.axhline(0.0, color="k", lw=0.6)
    phase = _phase_deg(L, 0.0)
    ax_p.semilogx(f, phase, lw=1.2)
    for k in range(math.floor((phase.min() + 180.0) / 360.0), math.ceil((phase.max() + 180.0) / 360.0) + 1):
        ax_p.axhline(360.0 * k - 180.0, color="k", lw=0.6)
    if math.isfinite(m["crossover_hz"]):
        ax_m.axvline(m["crossover_hz"], color="C2", ls="--", lw=0.8)
        ax_p.axvline(m["crossover_hz"], color="C2", ls="--", lw=0.8,
                     label=f"gain crossover {m['crossover_hz']:.3g} Hz: PM {m['phase_margin_deg']:.1f}°, "
                           f"delay margin {1e3 * m['delay_margin_s']:.1f} ms")
    if math.isfinite(m["phase_crossover_hz"]):
        ax_m.axvline(m["phase_crossover_hz"], color="C3", ls="--", lw=0.8)
        ax_p.axvline(m["phase_crossover_hz"], color="C3", ls="--", lw=0.8,
                     label=f"phase crossover {m['phase_crossover_hz']:.3g} Hz: GM {m['gain_margin_db']:.1f} dB")
    ax_m.set_ylabel("|L| [dB]")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        _mark_nyquist(ax, analysis)
        ax.grid(True, which="both", alpha=0.3)
    ax_p.legend(fontsize=8, loc="lower left")
    fig.suptitle(f"Loop L = C H G ({analysis.label}; H: {_feedback_label(analysis)})", fontsize=10)
    fig.tight_layout()
    return fig


def sensitivity_figure(analysis: LoopAnalysis) -> Any:
    """|S| and |T| against frequency, with their peaks."""
    plt = _plt()
    f = analysis.frequency
    L = analysis.loop_response(f)
    m = analysis.margins
    fig, ax = plt.subplots(figsize=(7.5, 4))
    ax.semilogx(f, 20 * np.log10(np.abs(1 / (1 + L))), lw=1.2, label=f"|S|, peak Ms = {m['max_sensitivity']:.3f}")
    ax.semilogx(f, 20 * np.log10(np.abs(L / (1 + L))), lw=1.2,
                label=f"|T|, peak Mt = {m['max_complementary_sensitivity']:.3f}")
    ax.plot([m["max_sensitivity_hz"]], [20 * math.log10(m["max_sensitivity"])], "o", color="C0", ms=4)
    ax.plot([m["max_complementary_sensitivity_hz"]], [20 * math.log10(m["max_complementary_sensitivity"])], "o",
            color="C1", ms=4)
    ax.axhline(-3.01, color="0.5", lw=0.6, ls=":")
    if math.isfinite(m["bandwidth_hz"]):
        ax.axvline(m["bandwidth_hz"], color="C1", ls="--", lw=0.8, label=f"bandwidth {m['bandwidth_hz']:.3g} Hz")
    _mark_nyquist(ax, analysis)
    ax.set_ylim(max(ax.get_ylim()[0], -60), ax.get_ylim()[1])
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("[dB]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle("Sensitivity S = 1/(1 + L) and complementary sensitivity T = L/(1 + L)", fontsize=10)
    fig.tight_layout()
    return fig


def nyquist_figure(analysis: LoopAnalysis) -> Any:
    """Nyquist curve of L near -1, with the unit circle and the Ms circle."""
    plt = _plt()
    f = analysis.frequency
    L = analysis.loop_response(f)
    m = analysis.margins
    fig, ax = plt.subplots(figsize=(6.5, 6))
    ax.plot(L.real, L.imag, lw=1.2, label="L, 0 → Nyquist")
    ax.plot(L.real, -L.imag, lw=0.8, ls="--", color="C0", alpha=0.6, label="mirror")
    th = np.linspace(0, 2 * math.pi, 361)
    ax.plot(np.cos(th), np.sin(th), color="0.6", lw=0.6, label="unit circle")
    r = 1.0 / m["max_sensitivity"]
    ax.plot(-1 + r * np.cos(th), r * np.sin(th), color="C3", lw=0.8, ls=":", label=f"1/Ms = {r:.3f} around -1")
    ax.plot([-1], [0], "+", color="C3", ms=10, mew=1.5)
    ax.set_xlim(-3, 1.5)
    ax.set_ylim(-2.5, 2.5)
    ax.set_aspect("equal")
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"Nyquist: {m['nyquist_encirclements']} encirclement(s) of -1", fontsize=10)
    fig.tight_layout()
    return fig


def root_locus_gains(analysis: LoopAnalysis, n: int = 400) -> np.ndarray:
    """Gain multipliers for the root locus: 0 to a few times the gain margin, dense near 1, with k = 1 itself."""
    top = max(3.0, 1.5 * analysis.margins["gain_margin"]) if math.isfinite(analysis.margins["gain_margin"]) else 10.0
    return np.unique(np.r_[0.0, np.geomspace(1e-3, top, n), np.linspace(0.5, 1.5, 101), 1.0])


def root_locus_figure(analysis: LoopAnalysis) -> Any:
    """Root locus of 1 + k L = 0 over k, with k = 1 (the loop) marked; the whole disk and a zoom near z = 1."""
    plt = _plt()
    gains = root_locus_gains(analysis)
    loci = analysis.root_locus(gains)
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    th = np.linspace(0, 2 * math.pi, 361)
    branches = root_locus_branches(loci)
    open_poles = analysis.root_locus([0.0])[0]
    at_one = analysis.root_locus([1.0])[0]
    zeros = _zeros(analysis.loop)
    for ax in axes:
        ax.plot(np.cos(th), np.sin(th), color="0.6", lw=0.6)
        for b in branches.T:
            ax.plot(b.real, b.imag, lw=1.0, color="C0")
        for k, marker in ((analysis.margins["gain_margin"], "d"),):
            if math.isfinite(k):
                pk = analysis.root_locus([k])[0]
                ax.plot(pk.real, pk.imag, marker, color="C1", ms=5, mfc="none", label=f"k = GM = {k:.3g}")
        ax.plot(open_poles.real, open_poles.imag, "x", color="k", ms=7, label="open loop (k = 0)")
        if zeros.size:
            ax.plot(zeros.real, zeros.imag, "o", mfc="none", color="k", ms=6, label="zeros")
        ax.plot(at_one.real, at_one.imag, "s", color="C3", ms=6, mfc="none", mew=1.5, label="k = 1 (the loop)")
        ax.set_aspect("equal")
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("Re z")
    axes[0].set_xlim(-1.3, 1.3)
    axes[0].set_ylim(-1.3, 1.3)
    axes[0].set_ylabel("Im z")
    axes[1].set_xlim(0.6, 1.05)
    axes[1].set_ylim(-0.25, 0.25)
    axes[1].set_title("near z = 1", fontsize=9)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"Root locus against the gain multiplier k on the controller ({analysis.label})", fontsize=10)
    return fig


def root_locus_branches(loci: np.ndarray) -> np.ndarray:
    """Order each row's poles so that every column follows one branch (nearest match to the row before)."""
    from scipy.optimize import linear_sum_assignment

    out = np.array(loci, dtype=complex)
    for i in range(1, len(out)):
        cost = np.abs(out[i - 1][:, None] - out[i][None, :])
        _, cols = linear_sum_assignment(cost)
        out[i] = out[i][cols]
    return out


def _zeros(sys: Any) -> np.ndarray:
    try:
        z = np.asarray(control.zeros(sys))
    except Exception:  # noqa: BLE001 - a zero computation that fails leaves the plot without zeros
        return np.zeros(0, dtype=complex)
    return z[np.isfinite(z) & (np.abs(z) < 10)]


def step_figure(analysis: LoopAnalysis, duration: float | None = None) -> Any:
    """Plot the linear closed loop's step (reference -> logged true flow), beside the switched-plant run's."""
    plt = _plt()
    run = analysis.run
    if duration is None:
        duration = float(run.t[-1]) if run is not None and run.t.size > 1 else 3.0
    t, y = analysis.step_response(duration)
    size = run.step if run is not None else LPM
    fig, ax = plt.subplots(figsize=(7.5, 4))
    ax.axhline(size / LPM, color="k", lw=0.6, ls=":", label="reference step")
    ax.step(t, y / LPM, where="post", lw=1.2, label="linear closed loop (identified model)")
    if run is not None:
        ax.step(run.t, run.flow / LPM, where="post", lw=1.0, color="C3",
                label=f"{run.source} (step at {run.at:g} s)")
    ax.set_xlabel("time from the step [s]")
    ax.set_ylabel("true flow − before the step [L/min]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"Reference step of {size / LPM:.3g} L/min: the cycle-mean true flow", fontsize=10)
    fig.tight_layout()
    return fig


def _feedback_label(analysis: LoopAnalysis) -> str:
    tau = analysis.sensor_time_constant
    return "z⁻¹" if tau <= 0 else f"meter lag {1e3 * tau:.3g} ms, (1 − a)/(z − a)"


def loop_figures(analysis: LoopAnalysis) -> list[RenderedFigure]:
    """Every figure of the report, rendered (PNG, SVG), in :data:`FIGURES` order."""
    m = analysis.margins
    captions = {
        "plant-bode": ("Plant", "The identified model G (sleeve command to cycle-mean load flow) and the switched "
                       "plant's measured AC-sweep points" + ("" if analysis.ac_sweep else " (none in the model file)")
                       + "; the dotted line is the Nyquist frequency."),
        "controller-bode": ("Controller", "The controller's exact linearization at the operating point: C from "
                            "the error (the measured flow's path, sign flipped) and R from the reference."),
        "loop-bode": ("Loop", f"L = C H G, H = {_feedback_label(analysis)}; gain margin {m['gain_margin_db']:.2f} dB, "
                      f"phase margin {m['phase_margin_deg']:.2f}°."),
        "sensitivity": ("Sensitivities", f"Ms = {m['max_sensitivity']:.4f} at {m['max_sensitivity_hz']:.3g} Hz, "
                        f"Mt = {m['max_complementary_sensitivity']:.4f}."),
        "nyquist": ("Nyquist", "L from 0 to the Nyquist frequency (solid) and its mirror (dashed); the dotted "
                    "circle is 1/Ms around -1."),
        "root-locus": ("Root locus", "Closed-loop poles of 1 + k L = 0 against the gain multiplier k on the "
                       "controller; crosses: k = 0, squares: k = 1 (the loop as tuned), diamonds: k at the gain "
                       "margin, on the unit circle."),
        "step-response": ("Step response", "Reference step, linear closed loop"
                          + (f" beside the switched-plant run ({analysis.run.source})" if analysis.run else "")
                          + ", as deviations from the flow before the step."),
    }
    makers = {"plant-bode": plant_bode_figure, "controller-bode": controller_bode_figure,
              "loop-bode": loop_bode_figure, "sensitivity": sensitivity_figure, "nyquist": nyquist_figure,
              "root-locus": root_locus_figure, "step-response": step_figure}
    return [render_figure(makers[k](analysis), k, *captions[k]) for k in FIGURES]


# --- the report ------------------------------------------------------------------------------------------------

def _margins_rows(analysis: LoopAnalysis) -> list[tuple[str, Any, str]]:
    m = analysis.margins
    return [
        ("gain crossover", m["crossover_hz"], "Hz"),
        ("phase margin", m["phase_margin_deg"], "deg"),
        ("delay margin", m["delay_margin_s"] * 1e3, "ms"),
        ("delay margin", m["delay_margin_samples"], "samples"),
        ("phase crossover", m["phase_crossover_hz"], "Hz"),
        ("gain margin", m["gain_margin_db"], "dB"),
        ("gain margin", m["gain_margin"], "×"),
        ("lower gain margin", m["lower_gain_margin"], "× (0: none)"),
        ("max |S| (Ms)", m["max_sensitivity"], f"at {m['max_sensitivity_hz']:.4g} Hz"),
        ("max |T| (Mt)", m["max_complementary_sensitivity"], f"at {m['max_complementary_sensitivity_hz']:.4g} Hz"),
        ("stability margin 1/Ms", m["stability_margin"], ""),
        ("closed-loop bandwidth (|T| = −3 dB)", m["bandwidth_hz"], "Hz"),
        ("closed loop stable", m["stable"], ""),
        ("Nyquist encirclements of −1", m["nyquist_encirclements"], ""),
    ]


def _pole_rows(analysis: LoopAnalysis) -> list[list[Any]]:
    Ts = analysis.sample_time
    rows = []
    for p in sorted(analysis.poles, key=lambda p: -abs(p)):
        if p.imag < -1e-12:
            continue
        r = abs(p)
        s = complex(np.log(p)) / Ts if r > 0 else complex(-math.inf)
        wn = abs(s)
        zeta = -s.real / wn if wn > 0 and math.isfinite(wn) else math.nan
        tau = -1.0 / s.real if s.real < 0 and math.isfinite(s.real) else math.nan
        label = f"{p.real:.6f}" + (f" ± {abs(p.imag):.6f}j" if abs(p.imag) > 1e-12 else "")
        rows.append([label, r, wn / (2 * math.pi) if math.isfinite(wn) else math.nan, zeta, tau])
    return rows


def _sweep_rows(analysis: LoopAnalysis) -> list[list[Any]]:
    rows = []
    for p in analysis.ac_sweep:
        g = analysis.response(analysis.plant, [p["frequency_hz"]])[0] * (MM / LPM)
        dphase = (p["phase_deg"] - math.degrees(np.angle(g)) + 180.0) % 360.0 - 180.0
        rows.append([p["frequency_hz"], p["magnitude"], abs(g), 20 * math.log10(p["magnitude"] / abs(g)),
                     p["phase_deg"], dphase, p.get("coherence")])
    return rows


def loop_report_html(analysis: LoopAnalysis, figures: Sequence[RenderedFigure] | None = None) -> str:
    """Return the report as one self-contained HTML page."""
    figures = list(figures) if figures is not None else loop_figures(analysis)
    by_key = {f.key: f for f in figures}
    v = analysis.view
    op = {"controller": analysis.label, "kind": v.kind, "sample time [s]": analysis.sample_time,
          "feedback path H": _feedback_label(analysis),
          "operating command [mm]": v.operating_output / MM, "operating flow [L/min]": v.operating_input / LPM,
          "signal states linearized": ", ".join(v.state_names),
          "order of C (after dropping dead states)": int(analysis.controller.nstates),
          "order of L": int(analysis.loop.nstates),
          "linearization: largest forward/backward gap": v.nonlinearity,
          "linearization: drift at the operating point": float(np.max(np.abs(v.drift), initial=0.0))}
    m = analysis.margins
    parts = [
        section("Margins", table_html("margins", ["quantity", "value", "unit"], _margins_rows(analysis)),
                '<p class="note">Delay margin: the smallest PM/ωc over the gain crossovers. Peaks refined on a grid '
                "that is dense near every lightly damped pole of the plant and of the loop.</p>", key="margins"),
        section("Operating point and linear view", mapping_table("operating-point", op), key="operating-point"),
        section("Plant", figure_html(by_key["plant-bode"]),
                table_html("ac-sweep", ["f [Hz]", "sweep |G|", "model |G|", "error [dB]", "sweep phase [deg]",
                                        "phase error [deg]", "coherence"], _sweep_rows(analysis),
                           caption="AC sweep of the switched plant against the model, (L/min)/mm"),
                key="plant"),
        section("Controller", figure_html(by_key["controller-bode"]), key="controller"),
        section("Loop", figure_html(by_key["loop-bode"]), figure_html(by_key["sensitivity"]),
                figure_html(by_key["nyquist"]), key="loop"),
        section("Closed loop", figure_html(by_key["root-locus"]),
                table_html("closed-loop-poles", ["pole z", "|z|", "f [Hz]", "damping ζ", "time constant [s]"],
                           _pole_rows(analysis), caption="Closed-loop poles of the feedback loop (k = 1)"),
                figure_html(by_key["step-response"]), key="closed-loop"),
        section("Software", versions_table(), key="software"),
    ]
    intro = (f"{escape(analysis.label)} on the identified plant: crossover {m['crossover_hz']:.3g} Hz, phase margin "
             f"{m['phase_margin_deg']:.1f}°, gain margin {m['gain_margin_db']:.1f} dB, delay margin "
             f"{1e3 * m['delay_margin_s']:.1f} ms ({m['delay_margin_samples']:.2f} samples), "
             f"Ms {m['max_sensitivity']:.3f}, Mt {m['max_complementary_sensitivity']:.3f}.")
    return document(f"Linear analysis: {analysis.label}", parts, intro)


def loop_report_writers(analysis: LoopAnalysis) -> dict[str, Callable[[str], None]]:
    """``{file name: writer}`` for :func:`pwmctl.output.write_outputs`: report.html, loop.json, PNG and SVG."""
    figures = loop_figures(analysis)
    page = loop_report_html(analysis, figures)
    summary = analysis.to_dict()

    def write_html(path: str) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(page)

    def write_json(path: str) -> None:
        with open(path, "w") as fh:
            json.dump(summary, fh, indent=1)
            fh.write("\n")

    writers: dict[str, Callable[[str], None]] = {"report.html": write_html, "loop.json": write_json}
    for fig in figures:
        writers.update(fig.writers())
    return writers


def write_loop_report(analysis: LoopAnalysis, directory: str | Path) -> list[Path]:
    """Write the report into ``directory``, all or nothing; return the files."""
    from pwmctl.output import write_outputs

    return write_outputs(directory, loop_report_writers(analysis))
