"""The model layer of ``pwmctl tune``: a tuning specification in, a design with its linear views and margins out.

No Bokeh here: :class:`Tuner` takes the page's control values (display units, as in a scenario file's
``[controller.tuning]`` and ``[controller.mpc]`` tables), checks them with the scenario's own rules, designs the
controller on the identified model (read once), analyses its loop (:func:`pwmctl.closedloop.loop_analysis.
analyze_loop`, the numbers ``pwmctl report`` draws) and returns the figures' data; or, for a value the scenario
or the tuner refuses, a one-line message. :meth:`Tuner.run` runs a candidate on the switched plant from the
scenario's settled initial point (found once) and :meth:`Tuner.save` writes ``controller.json`` and
``scenario.toml``. The Bokeh app is :mod:`pwmctl.reports.tune_app`.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controllers.base import block_from_dict
from controllers.linear import LinearView, linearize, settle
from controllers.model import load_linear_model
from pwmctl.closedloop.loop_analysis import LoopAnalysis, analyze_loop, run_step_from_loop
from pwmctl.closedloop.runner import Design, design_controller, initial_point, run_from_point, scenario_metrics
from pwmctl.closedloop.scenario import Scenario
from pwmctl.closedloop.scenario_file import scenario_from_dict, scenario_to_dict, scenario_to_toml
from pwmctl.params import LPM, ParameterError
from pwmctl.valve.simulate import SimulationError

#: The controller kinds the tuner designs (its linear views are of these). A scheduled PI/PID is tuned by the
#: PI/PID controls at each knot of its schedule (a change costs a tuning per knot); its views are at the model's
#: operating point.
TUNE_KINDS = ("pi", "pid", "scheduled-pi", "scheduled-pid", "mpc")
PI_KINDS = ("pi", "pid", "scheduled-pi", "scheduled-pid")
PID_KINDS = ("pid", "scheduled-pid")


@dataclass(frozen=True)
class Control:
    """One control of the page: a key of the scenario's controller tables, in the file's display units."""

    key: str
    table: str  # "" for [controller], "tuning" or "mpc"
    label: str
    step: float = 0.0
    kinds: tuple[str, ...] = TUNE_KINDS  # the controller kinds it matters for
    options: tuple[str, ...] = ()  # a choice, else a number
    integer: bool = False

    @property
    def name(self) -> str:
        """The control's name on the page."""
        return f"{self.table}.{self.key}" if self.table else self.key


CONTROLS = (
    Control("kind", "", "controller kind", options=TUNE_KINDS),
    # (the MPC's fallback PI is tuned with these too, but the MPC's loop does not depend on them)
    Control("method", "tuning", "PI/PID tuning method", options=("ms-constrained", "loop-shaping"),
            kinds=PI_KINDS),
    Control("max_sensitivity", "tuning", "Ms bound (ms-constrained)", 0.05, kinds=PI_KINDS),
    Control("max_complementary_sensitivity", "tuning", "Mt bound (ms-constrained)", 0.05, kinds=PI_KINDS),
    Control("crossover_hz", "tuning", "crossover [Hz] (loop-shaping)", 0.1, kinds=PI_KINDS),
    Control("phase_margin_deg", "tuning", "phase margin [deg] (loop-shaping)", 5.0, kinds=PI_KINDS),
    Control("setpoint_weight", "tuning", "setpoint weight b", 0.05, kinds=PI_KINDS),
    Control("derivative_weight", "tuning", "derivative setpoint weight c", 0.05, kinds=PID_KINDS),
    Control("derivative_filter", "tuning", "derivative filter N", 1.0, kinds=PID_KINDS),
    Control("horizon", "mpc", "MPC prediction horizon [samples]", 1, kinds=("mpc",), integer=True),
    Control("control_horizon", "mpc", "MPC control horizon [samples]", 1, kinds=("mpc",), integer=True),
    Control("output_weight", "mpc", "MPC output weight", 0.1, kinds=("mpc",)),
    Control("move_weight", "mpc", "MPC move weight", 0.01, kinds=("mpc",)),
)
CONTROLS_BY_NAME = {c.name: c for c in CONTROLS}


@dataclass(frozen=True, eq=False)
class Views:
    """The data of the page's figures (display units: Hz, dB, degrees, L/min, seconds)."""

    frequency_hz: np.ndarray
    magnitude_db: np.ndarray
    phase_deg: np.ndarray
    nyquist: np.ndarray  # L on the grid (complex)
    locus: list[np.ndarray]  # one branch of 1 + k L = 0 per entry (complex, over the gain multiplier k)
    open_poles: np.ndarray
    loop_poles: np.ndarray
    step_t: np.ndarray
    step_flow_lpm: np.ndarray
    step_lpm: float


@dataclass(frozen=True, eq=False)
class Candidate:
    """A design of the page's control values: the scenario it is of, the design, its loop and its views."""

    values: dict[str, Any]
    scenario: Scenario
    design: Design
    analysis: LoopAnalysis
    views: Views

    @property
    def margins(self) -> dict[str, Any]:
        """The loop's margins and peaks (:func:`pwmctl.closedloop.loop_analysis.analyze_loop`)."""
        return self.analysis.margins


@dataclass(frozen=True)
class Refusal:
    """A control value (or a combination) the scenario's rules or the tuner refuse, in one line."""

    message: str


@dataclass(frozen=True, eq=False)
class RunOverlay:
    """A candidate's switched-plant run: its first reference step as deviations, and its metrics."""

    t: np.ndarray
    flow_lpm: np.ndarray
    metrics: dict[str, Any]
    label: str


def margins_rows(margins: Mapping[str, Any]) -> list[tuple[str, str]]:
    """Return the margins table's rows: (what, value with its unit)."""
    def num(key: str, fmt: str, scale: float = 1.0, unit: str = "") -> str:
        value = margins.get(key)
        if value is None or not math.isfinite(float(value)):
            return "none"
        return f"{float(value) * scale:{fmt}}{unit}"

    return [("stable (closed-loop poles in the unit disk)", "yes" if margins.get("stable") else "NO"),
            ("crossover", num("crossover_hz", ".3g", unit=" Hz")),
            ("phase margin", num("phase_margin_deg", ".1f", unit=" deg")),
            ("gain margin", num("gain_margin_db", ".1f", unit=" dB")),
            ("delay margin", num("delay_margin_s", ".1f", 1e3, " ms")),
            ("Ms = max |S|", num("max_sensitivity", ".3f")),
            ("Mt = max |T|", num("max_complementary_sensitivity", ".3f")),
            ("bandwidth (|T| = -3 dB)", num("bandwidth_hz", ".3g", unit=" Hz"))]


def _phase(h: np.ndarray) -> np.ndarray:
    """Unwrapped phase [deg], shifted by whole turns so that it starts within (-180, 180]."""
    p = np.degrees(np.unwrap(np.angle(h)))
    return p - 360.0 * np.round(p[0] / 360.0) if p.size else p


def _branches(loci: np.ndarray) -> list[np.ndarray]:
    from pwmctl.reports.linear import root_locus_branches

    return [b for b in root_locus_branches(loci).T]


class Tuner:
    """Design, analyse, run and save candidates of one scenario; the model file is read once.

    Parameters
    ----------
    scenario
        The scenario whose controller is tuned (without ``[sweep]``: the tuner designs for one plant).

    """

    def __init__(self, scenario: Scenario) -> None:
        if scenario.sweep is not None:
            raise ParameterError(f"{scenario.path}: has a [sweep] table; pwmctl tune tunes one plant's loop (give a "
                                 "scenario without [sweep])")
        self.scenario = scenario
        self.model = load_linear_model(scenario.model_path)
        self._base = scenario_to_dict(scenario)
        self._point: Any = None
        self._point_lock = threading.Lock()
        self._settled: dict[str, np.ndarray] = {}  # an estimator's settled state, by its parameters
        on_estimate = scenario.controller.feedback == "estimate"
        # the loop's feedback path: the scenario's flow meter, as pwmctl report --scenario analyses it
        self.sensor_time_constant = scenario.flow_sensor.time_constant
        self._on_estimate = on_estimate
        ref = scenario.reference
        self.step_lpm = (ref.steps[0].value - ref.initial) / LPM if ref.steps else 1.0
        at = ref.steps[0].at if ref.steps else 0.0
        self.step_duration = min(max(scenario.duration - at, 1.0), 10.0)

    def kinds(self) -> tuple[str, ...]:
        """Return the controller kinds offered: the tuner's, and the scenario's own if it is another."""
        own = self.scenario.controller.kind
        return TUNE_KINDS if own in TUNE_KINDS else (*TUNE_KINDS, own)

    def initial_values(self) -> dict[str, Any]:
        """Return the scenario's own values of the controls (display units)."""
        c = self._base["controller"]
        return {ctl.name: (c[ctl.table] if ctl.table else c).get(ctl.key) for ctl in CONTROLS}

    def scenario_for(self, values: Mapping[str, Any]) -> Scenario:
        """Return the scenario with the control values in its controller tables; a ScenarioError names a bad one."""
        data = copy.deepcopy(self._base)
        for name, value in values.items():
            ctl = CONTROLS_BY_NAME.get(name)
            if ctl is None:
                raise ParameterError(f"{name}: not a control of the tuner")
            if value is None or (isinstance(value, str) and not value.strip()):
                raise ParameterError(f"{ctl.label}: no value (give a number)")
            if not ctl.options and not isinstance(value, (int, float)) or isinstance(value, bool):
                try:
                    value = float(value)
                except (TypeError, ValueError):
                    raise ParameterError(f"{ctl.label}: {value!r} is not a number") from None
            if ctl.integer and isinstance(value, float) and value.is_integer():
                value = int(value)
            (data["controller"][ctl.table] if ctl.table else data["controller"])[ctl.key] = value
        return scenario_from_dict(data, self.scenario.path)

    def evaluate(self, values: Mapping[str, Any]) -> Candidate | Refusal:
        """Design and analyse the control values; a refused value or a tuner failure gives a :class:`Refusal`."""
        try:
            scenario = self.scenario_for(values)
            design = design_controller(scenario, model=self.model)
            analysis = analyze_loop(design.controller, self.model, sensor_time_constant=self.sensor_time_constant,
                                    label=scenario.controller.kind, encirclements=False,
                                    view=self.controller_view(design.controller))
            views = self.views(analysis)
        except (ParameterError, SimulationError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            text = " ".join(str(exc).split()).removeprefix(f"{self.scenario.path}: ")
            return Refusal(text or type(exc).__name__)
        return Candidate(values=dict(values), scenario=scenario, design=design, analysis=analysis, views=views)

    def controller_view(self, controller: Any) -> LinearView:
        """Return the controller's linear view at the model's operating point, as ``controller_view`` finds it.

        Settling a Kalman estimator's covariance takes 200 steps and two linearizations (48 ms of a change's
        270). At the operating point the law's error is zero, so the estimator settles the same whatever the
        law's gains: its settled state is kept by its parameters and reused while only the law changes.
        """
        block = block_from_dict(controller.to_dict(), source="controller")
        y = [self.model.flow0, 0.0]  # the AC-coupled pressure transducer reads 0 at rest
        block.reset(self.model.command0, y)
        estimator = getattr(block, "estimator", None)
        if estimator is None:
            settle(block, self.model.flow0, y)
            return linearize(block, self.model.flow0, y)
        key = json.dumps({"kind": estimator.kind, "params": estimator.to_dict()["params"]}, sort_keys=True,
                         default=str)
        if key not in self._settled:
            settle(block, self.model.flow0, y)
            self._settled[key] = np.array(estimator.state, dtype=float)
        else:
            state = np.array(block.state, dtype=float)
            nl = len(block.law.state_names)
            state[nl:nl + len(estimator.state_names)] = self._settled[key]
            block.set_state(state)
        return linearize(block, self.model.flow0, y)

    def views(self, analysis: LoopAnalysis) -> Views:
        """Return the figures' data of a loop: Bode and Nyquist of L, the root locus over k, the linear step."""
        from pwmctl.reports.linear import root_locus_gains

        f = analysis.frequency
        L = analysis.loop_response(f)
        loci = analysis.root_locus(root_locus_gains(analysis, n=150))
        t, y = analysis.step_response(self.step_duration, step=self.step_lpm * LPM)
        return Views(frequency_hz=f, magnitude_db=20 * np.log10(np.abs(L)), phase_deg=_phase(L), nyquist=L,
                     locus=_branches(loci), open_poles=loci[0], loop_poles=analysis.root_locus([1.0])[0],
                     step_t=t, step_flow_lpm=y / LPM, step_lpm=self.step_lpm)

    def initial_point(self) -> Any:
        """Return the scenario's settled initial point (the full plant's periodic state), found once."""
        with self._point_lock:
            if self._point is None:
                self._point = initial_point(self.scenario, self.model)
            return self._point

    def run(self, candidate: Candidate, progress: Callable[[str, int, int], None] | None = None) -> RunOverlay:
        """Run a candidate on the switched plant with the scenario's disturbances, from its initial point."""
        def tick(stage: str, done: int, total: int) -> None:
            if progress is not None:
                progress(stage, done, total)

        tick("settle", 0, 1)
        point = self.initial_point()
        tick("settle", 1, 1)
        scenario = candidate.scenario
        design = design_controller(scenario, model=self.model)  # a fresh one: the candidate's stays as analysed
        lo, hi = design.stroke
        if not lo <= point.command <= hi:
            raise ParameterError(f"the initial sleeve position {point.command * 1e3:.3g} mm is outside the "
                                 "controller's stroke")
        y0 = [point.load_flow, math.nan]
        design.controller.reset(point.command, y0)
        monitor = design.estimator if design.controller is design.law else None
        if monitor is not None:
            monitor.reset(point.command, y0)
        loop = run_from_point(scenario, point, design.controller, estimator=monitor, stroke=design.stroke,
                              progress=lambda d, n: tick("closed loop", d, n))
        metrics = scenario_metrics(scenario, design, point, loop)
        step = run_step_from_loop(loop)
        if step is None:  # no reference step: the whole run, as the flow's deviation from its start
            s = loop.samples
            t, q = np.asarray(s["t"]), np.asarray(s["flow_true"])
            return RunOverlay(t=t, flow_lpm=(q - q[0]) / LPM, metrics=metrics, label=scenario.controller.kind)
        return RunOverlay(t=step.t, flow_lpm=step.flow / LPM, metrics=metrics, label=scenario.controller.kind)

    def save(self, candidate: Candidate, out: str | Path) -> list[Path]:
        """Write ``controller.json`` and ``scenario.toml`` (the scenario with the candidate's values) to ``out``."""
        from pwmctl.output import json_ready, write_outputs

        target = Path(out) / "scenario.toml"
        scenario = dataclasses.replace(candidate.scenario, path=target.resolve())
        changed = {k: v for k, v in candidate.values.items() if self.initial_values().get(k) != v}
        header = (f"{self.scenario.name}, tuned with pwmctl tune from {self.scenario.path}"
                  + (f"; changed: {', '.join(f'{k} = {v}' for k, v in changed.items())}" if changed else ""))
        text = scenario_to_toml(scenario, header)
        controller = candidate.design.to_dict()

        def write_controller(path: str) -> None:
            Path(path).write_text(json.dumps(json_ready(controller), indent=1, allow_nan=False) + "\n")

        def write_scenario(path: str) -> None:
            Path(path).write_text(text)

        return write_outputs(out, {"controller.json": write_controller, "scenario.toml": write_scenario},
                             command="pwmctl tune")
