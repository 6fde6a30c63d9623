"""The linear analysis of a controller on an identified plant (its report is :mod:`pwmctl.reports.linear`).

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
from pwmctl.output import json_ready, read_json
from pwmctl.params import LPM, ParameterError
from pwmctl.threads import single_threaded_blas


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
    data = read_json(model_path, "model")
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
    return frequency_evaluator(system)(f)


def frequency_evaluator(system: Any) -> Callable[[Any], np.ndarray]:
    """Return :func:`frequency_response_hz` of ``system`` as a function of ``f`` alone, its matrices read once.

    The margins' root finders evaluate one frequency at a time, some sixty times a change in ``pwmctl tune``;
    reading python-control's matrices for each was a third of that time. The arithmetic is the same.
    """
    A, B, C, D = (np.asarray(m, dtype=float) for m in (system.A, system.B, system.C, system.D))
    n = A.shape[0]
    dt = system.dt
    eye = np.eye(n)[None]
    b = B[:, :1].astype(complex)
    c = C[:1]

    def response(f: Any) -> np.ndarray:
        f = np.atleast_1d(np.asarray(f, dtype=float))
        if n == 0:
            return np.full(f.shape, complex(D[0, 0]))
        z = np.exp(2j * math.pi * f * dt)
        M = z[:, None, None] * eye - A[None]
        x = np.linalg.solve(M, np.broadcast_to(b, (len(z), n, 1)))
        return (c @ x)[:, 0, 0] + D[0, 0]

    return response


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
    # A pole and its conjugate give the same frequency to round-off: two points 1e-15 apart are one point (an
    # interpolating spline through the response, as python-control's FRD smoothing builds, refuses them).
    f = f[np.r_[True, np.diff(f) > 1e-9 * f[1:]]]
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
        k = np.atleast_1d(np.asarray(gains, dtype=float))
        # e = -k y, y = C x + D e  =>  e = -k C x / (1 + k D); one batched call, the same LAPACK routine per gain
        return np.linalg.eigvals(A[None] - (k / (1.0 + k * D[0, 0]))[:, None, None] * (B @ C)[None])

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


def _at_controller_rate(controller: Block, model: LinearModel) -> LinearModel:
    """Return the model resampled exactly at the controller's rate (a whole number of PWM cycles)."""
    Ts = controller.sample_time
    factor = Ts / model.sample_time
    if abs(factor - round(factor)) > 1e-6 * factor or round(factor) < 1:
        raise ParameterError(f"controller sample_time = {Ts:g} s: must be a whole number of the model's "
                             f"{model.sample_time:.6g} s")
    return model.resampled(int(round(factor))) if round(factor) != 1 else model


def _loop_margins(L: Any, model: LinearModel) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Return the sampled loop's closed-loop poles, its refined frequency grid [Hz] and its margins on it."""
    poles = np.linalg.eigvals(np.asarray(L.A) - np.asarray(L.B) @ np.asarray(L.C) / (1.0 + float(L.D[0, 0])))
    f = _refined_grid(model, [np.linalg.eigvals(np.asarray(L.A)) if L.nstates else np.zeros(0), poles])
    return poles, f, _margins(frequency_evaluator(L), f, model.sample_time)


def controller_view(controller: Block, model: LinearModel) -> LinearView:
    """Return the controller's exact linear view at the model's operating point, its estimator settled.

    A copy of the block is reset at ``model.command0`` and ``model.flow0``, stepped until its linear view stops
    changing (a Kalman estimator's covariance reaches its steady state) and linearized there.
    """
    block = block_from_dict(controller.to_dict(), source="controller")
    y_op = [model.flow0, 0.0]  # the AC-coupled pressure transducer reads 0 at rest
    block.reset(model.command0, y_op)
    settle(block, model.flow0, y_op)
    return linearize(block, model.flow0, y_op)


@single_threaded_blas
def analyze_loop(controller: Block, model: LinearModel, *, sensor_time_constant: float = 0.0,
                 ac_sweep: Sequence[Mapping[str, float]] = (), run: RunStep | None = None,
                 label: str | None = None, view: LinearView | None = None,
                 encirclements: bool = True) -> LoopAnalysis:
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
    view
        The controller's linear view (:func:`controller_view`), where the caller has it already: the same
        controller on many plants (a robustness study) is linearized once. Its deviations do not depend on the
        plant's operating point: the controller's own model, gains and covariances set them.
    encirclements
        Count the Nyquist curve's encirclements of -1 (python-control's count, a tenth of a second); False leaves
        ``margins["nyquist_encirclements"]`` None (``pwmctl tune`` redraws on every change; the poles give
        ``stable`` either way).

    """
    model = _at_controller_rate(controller, model)
    if not (math.isfinite(sensor_time_constant) and sensor_time_constant >= 0):
        raise ParameterError(f"sensor_time_constant = {sensor_time_constant!r} s: must be a finite number >= 0")
    if view is None:
        view = controller_view(controller, model)
    G = plant_system(model)
    H = feedback_path(model.sample_time, sensor_time_constant)
    C = view.feedback_controller()
    R = view.reference_to_command()
    L = C * H * G
    poles, f, margins = _loop_margins(L, model)
    margins["stable"] = bool(np.max(np.abs(poles)) < 1.0)
    margins["nyquist_encirclements"] = None
    if encirclements:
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


def controller_file_lag(controller: Block, data: Mapping[str, Any]) -> float:
    """Return the meter lag [s] in the feedback path of the loop a controller file ran in.

    y is the turbine meter's sample, so its lag is in the loop. The file says what that lag was: an estimator
    models it (``flow_time_constant``); a PI/PID on the raw meter was tuned with it
    (``tuning.spec.sensor_time_constant_s``); else none.
    """
    from controllers.kalman import EstimatedController

    if isinstance(controller, EstimatedController):
        return float(controller.estimator.flow_time_constant)
    tuning = data.get("tuning") if isinstance(data, Mapping) else None
    spec = (tuning.get("spec") if isinstance(tuning, Mapping) else None) or {}
    return float(spec.get("sensor_time_constant_s") or 0.0) if isinstance(spec, Mapping) else 0.0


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


#: The loop figures a robustness study reports per plant (and how each is worse: lower or higher).
PLANT_MARGINS = ("gain_margin_db", "phase_margin_deg", "delay_margin_s", "max_sensitivity")


def margins_on_plant(controller: Block, params: Any, command: float, *, sensor_time_constant: float = 0.0,
                     view: LinearView | None = None) -> dict[str, float]:
    """Margins of ``controller`` on one plant, from that plant's physics-based averaged model at ``command``.

    The plant is settled at the sleeve position ``command`` [m] (:func:`pwmctl.identify.experiments.settle_point`)
    and linearized by :func:`pwmctl.identify.averaged.averaged_model`; the loop is then analysed exactly as
    ``pwmctl report`` does. Returns ``gain_margin_db``, ``phase_margin_deg``, ``delay_margin_s`` and
    ``max_sensitivity`` (``inf`` for a margin that no crossover limits). ``view`` as :func:`analyze_loop` takes it.
    """
    from controllers.model import linear_model_from_dict
    from pwmctl.identify.averaged import averaged_model
    from pwmctl.identify.experiments import settle_point
    from pwmctl.identify.pipeline import operating_point_dict

    point = settle_point(params, command)
    data = {"operating_point": operating_point_dict(point), "model": averaged_model(point).to_dict()}
    model = _at_controller_rate(controller, linear_model_from_dict(data, "the plant's averaged model"))
    if view is None:
        view = controller_view(controller, model)
    L = view.feedback_controller() * feedback_path(model.sample_time, sensor_time_constant) * plant_system(model)
    _, _, margins = _loop_margins(L, model)
    return {key: float(margins[key]) for key in PLANT_MARGINS}
