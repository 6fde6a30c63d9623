"""A scenario, end to end: design the controller on the identified model, settle the plant, run the loop.

This is the toolkit's main job (``pwmctl run``). Design uses the identified cycle-rate model only; the run is
always against the full switched plant.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from controllers.base import Block
from controllers.kalman import EstimatedController, KalmanFlowEstimator, kalman_from_sensors, sensor_variance
from controllers.model import LinearModel, load_linear_model
from controllers.mpc import MPCController
from controllers.tuning import TuningResult, tune_pid
from pwmctl.closedloop.loop import PLANT_DISTURBANCES, LoopDisturbance, LoopResult, run_loop
from pwmctl.closedloop.metrics import loop_metrics
from pwmctl.identify.experiments import settle_point
from pwmctl.params import BAR, LPM, MM, ParameterError, ValveParams
from pwmctl.rig.plant import periodic_full
from pwmctl.threads import single_threaded_blas
from pwmctl.valve.simulate import SimulationError


@dataclass(frozen=True, eq=False)
class Design:
    """What the design step produced: the controller the loop runs, its parts and the tuning report."""

    controller: Block
    law: Block
    estimator: KalmanFlowEstimator | None
    model: LinearModel
    tuning: TuningResult | None
    stroke: tuple[float, float]

    def to_dict(self) -> dict[str, Any]:
        """Return the controller file: the block (with its estimator) plus the tuning report."""
        out = self.controller.to_dict()
        out["tuning"] = self.tuning.to_dict() if self.tuning is not None else None
        return out


@dataclass(frozen=True, eq=False)
class ScenarioResult:
    """A scenario's run: the loop result, its metrics, the design and the controller file.

    ``controller_file`` is :meth:`Design.to_dict` taken right after the bumpless reset at the initial operating
    point, before the run: loaded back and fed the run's reference and samples, it issues the run's commands.
    """

    scenario: Any
    design: Design
    loop: LoopResult
    metrics: dict[str, Any]
    controller_file: dict[str, Any]
    initial: Any = None  # the InitialPoint the run started from (its command, flow, plant state)
    limit: Any = None  # the scenario's physical limit (pwmctl.closedloop.limit.LimitResult), when computed


def controller_stroke(scenario: Any) -> tuple[float, float]:
    """Return the controller's command limits [m]: the scenario's, else the plant's full stroke."""
    spec = scenario.controller
    return (0.0 if spec.stroke_min is None else spec.stroke_min,
            scenario.params.full_stroke if spec.stroke_max is None else spec.stroke_max)


def run_from_point(scenario: Any, point: Any, controller: Any, *, estimator: Any = None,
                   stroke: tuple[float, float] | None = None,
                   progress: Callable[[int, int], None] | None = None) -> LoopResult:
    """Run ``controller`` (already reset at ``point``) in the scenario's loop, from its initial point.

    ``stroke``: the controller's limits, for the loop's violation count (default :func:`controller_stroke`).
    """
    disturbances = [LoopDisturbance(kind=d.kind, start=d.start, end=d.end, value=d.value, sensor=d.sensor)
                    for d in scenario.disturbances]
    return run_loop(point.params, controller, scenario.reference.value, scenario.duration, state=point.state,
                    command=point.command, flow_sensor=scenario.flow_sensor, pressure_sensor=scenario.pressure_sensor,
                    disturbances=disturbances, seed=scenario.seed, estimator=estimator,
                    stroke=controller_stroke(scenario) if stroke is None else stroke,
                    rate_limit=scenario.controller.rate_limit, progress=progress)


@single_threaded_blas
def design_controller(scenario: Any, *, model: LinearModel | None = None) -> Design:
    """Build the scenario's controller (and estimator) on its identified model.

    ``model``: the scenario's model file already read (:func:`controllers.model.load_linear_model`), for a caller
    that designs many times on it (``pwmctl tune``).
    """
    spec = scenario.controller
    if model is None:
        model = load_linear_model(scenario.model_path)
    if abs(model.sample_time - scenario.params.cycle_period) > 1e-9 * model.sample_time:
        raise ParameterError(f"{scenario.path}: model.file {scenario.model_path.name} was identified at a PWM cycle "
                             f"of {model.sample_time * 1e3:.4g} ms; this plant's is "
                             f"{scenario.params.cycle_period * 1e3:.4g} ms (operating.shaft_speed_rpm): identify "
                             "this plant (pwmctl identify) and design on its model, so the loop samples once per "
                             "cycle")
    if spec.sample_time is not None:
        factor = spec.sample_time / model.sample_time
        if abs(factor - round(factor)) > 1e-6 or round(factor) < 1:
            raise ParameterError(f"{scenario.path}: controller.sample_time_s = {spec.sample_time:g}: the design "
                                 f"model is identified per PWM cycle ({model.sample_time:.6g} s), so the sample "
                                 "time must be a whole number of cycles")
        model = model.resampled(int(round(factor)))
    lo, hi = controller_stroke(scenario)
    limits = {"stroke_min": lo, "stroke_max": hi, "rate_limit": spec.rate_limit}
    on_estimate = spec.feedback == "estimate"
    tau = 0.0 if on_estimate else scenario.flow_sensor.time_constant
    t = spec.tuning
    pid_kind = "pid" if spec.kind in ("pid", "scheduled-pid") else "pi"

    def tuned(plant: LinearModel) -> Any:
        return tune_pid(plant, kind=pid_kind, method=t.method, max_sensitivity=t.max_sensitivity,
                        max_complementary_sensitivity=t.max_complementary_sensitivity,
                        phase_margin=t.phase_margin, crossover_frequency=t.crossover_frequency,
                        setpoint_weight=t.setpoint_weight if spec.kind != "mpc" else 1.0,
                        derivative_weight=t.derivative_weight, derivative_filter=t.derivative_filter,
                        sensor_time_constant=tau, **limits)

    tuning = tuned(model)
    if spec.kind == "mpc":
        m = spec.mpc
        law: Block = MPCController(model, horizon=m.horizon, control_horizon=m.control_horizon,
                                   output_weight=m.output_weight, move_weight=m.move_weight,
                                   gain_schedule=m.gain_schedule, max_iter=m.max_iter,
                                   reference_time_constant=m.reference_time_constant,
                                   fallback_kp=tuning.controller.kp, fallback_ki=tuning.controller.ki, **limits)
    elif spec.kind == "nmpc":
        from controllers.nmpc import PRESSURE_MODEL_STD_BAR, NMPCController
        from controllers.nonlinear_model import load_nonlinear_model

        fs, ps = scenario.flow_sensor, scenario.pressure_sensor
        variance = sensor_variance(fs)
        nm = spec.nmpc
        # On the measurement the EKF fuses the pump-pressure transducer where the scenario's estimator reads it
        # (estimator.sensors); on the estimate the linear estimator has already fused it into the flow it passes.
        fused = not on_estimate and "pressure" in scenario.estimator.sensors
        pressure_variance = sensor_variance(ps) + (PRESSURE_MODEL_STD_BAR * BAR) ** 2 if fused else 0.0
        # On the estimate, the EKF reads the linear estimator's flow (no meter lag left in it); on the measurement,
        # the meter itself, whose lag it models.
        law = NMPCController(load_nonlinear_model(scenario.model_path), horizon=nm.horizon,
                             output_weight=nm.output_weight, move_weight=nm.move_weight,
                             conductance_rate=nm.conductance_rate, disturbance_rate=nm.disturbance_rate,
                             reference_time_constant=nm.reference_time_constant,
                             flow_time_constant=0.0 if on_estimate else fs.time_constant,
                             flow_variance=max(variance, (1e-4 * LPM) ** 2),
                             outlier_sigma=scenario.estimator.outlier_sigma, stroke_min=lo, stroke_max=hi,
                             rate_limit=spec.rate_limit, pressure_variance=pressure_variance,
                             highpass_time_constant=ps.highpass_time_constant)
    elif spec.kind in ("scheduled-pi", "scheduled-pid"):
        law, tuning = _scheduled_law(scenario, model, tuned, tuning, limits)
    else:
        law = tuning.controller
    estimator = None
    e = scenario.estimator
    if e.enabled:
        estimator = kalman_from_sensors(model, scenario.flow_sensor, scenario.pressure_sensor, sensors=e.sensors,
                                        disturbance_rate=e.disturbance_rate, outlier_sigma=e.outlier_sigma)
    controller = EstimatedController(law, estimator) if on_estimate else law
    return Design(controller=controller, law=law, estimator=estimator, model=model,
                  tuning=tuning, stroke=(lo, hi))


def _scheduled_law(scenario: Any, model: LinearModel, tuned: Callable[[LinearModel], Any], nominal: Any,
                   limits: dict[str, float]) -> tuple[Block, Any]:
    """Build the scheduled PI/PID: the same tuning at each knot's local model; its tuning record lists every knot."""
    from controllers.nonlinear_model import load_nonlinear_model
    from controllers.scheduled import (
        ScheduledPIController,
        ScheduledPIDController,
        local_model,
        schedule_knots,
        static_map_from_model,
    )

    spec = scenario.controller
    nonlinear = load_nonlinear_model(scenario.model_path)
    smap = static_map_from_model(nonlinear)
    sched = spec.schedule
    knots = schedule_knots(model, smap, sched.points, sched.pressure_min, sched.pressure_max)
    results = []
    for pressure in knots:
        try:
            plant = local_model(model, nonlinear, float(pressure), model.flow0)
            results.append(tuned(plant))
        except ParameterError as exc:
            raise ParameterError(f"{scenario.path}: controller.schedule: at the knot {pressure / BAR:.4g} bar: "
                                 f"{exc}") from None
    cls = ScheduledPIDController if spec.kind == "scheduled-pid" else ScheduledPIController
    c0 = nominal.controller
    reference_time_constant = sched.reference_time_constant
    if reference_time_constant is None:
        fc = nominal.achieved.get("crossover_hz", math.nan)
        reference_time_constant = 1.0 / (2 * math.pi * fc) if math.isfinite(fc) and fc > 0 else 0.0
    law = cls(model.sample_time, knots, [r.controller.kp for r in results], [r.controller.ki for r in results],
              [r.controller.kd for r in results], static_map=smap, feedforward=sched.feedforward,
              reference_time_constant=reference_time_constant, pressure0=model.load_pressure0,
              setpoint_weight=c0.setpoint_weight, derivative_weight=c0.derivative_weight,
              derivative_filter=c0.derivative_filter, **limits)
    record = dataclasses.replace(nominal, controller=law, achieved={
        **nominal.achieved, "schedule": [{"load_pressure_bar": float(p) / BAR, "kp": r.controller.kp,
                                          "ki": r.controller.ki, "kd": r.controller.kd, **r.achieved}
                                         for p, r in zip(knots, results)]})
    return law, record


@dataclass(frozen=True, eq=False)
class InitialPoint:
    """Where a run starts: the full plant's periodic steady state at ``command``."""

    params: ValveParams
    state: np.ndarray
    command: float
    load_flow: float


def initial_point(scenario: Any, model: LinearModel, *, tol: float = 2e-3, max_iterations: int = 12,
                  accept: float = 0.03, target: float | None = None, params: ValveParams | None = None,
                  label: str | None = None) -> InitialPoint:
    """Find the full plant's periodic steady state whose mean load flow is the reference's initial value.

    ``target`` [m^3/s] and ``params`` ask for another flow on another plant (default: the reference's initial
    value on the scenario's plant); ``label`` names it in the error.

    Iterations on the sleeve command, from the model's linear guess, each on the exact periodic state
    (:func:`pwmctl.rig.plant.periodic_full`), until the flow is within ``tol`` (relative) of the reference:
    steps by the model's local gain until the reference is bracketed, then regula falsi inside the bracket
    (bisection where that stalls).
    A transient settle would not do: the load node's slow pole leaves a few per cent of drift after 3 s.

    The static map is not continuous everywhere: near 5 L/min on the rig the load line's resonance with the PWM
    makes the periodic flow jump by about 0.1 L/min within 0.03 mm of sleeve travel. Where the iterations
    cannot close on the reference, the closest point within ``accept`` (relative) is taken; the controller
    removes the rest before the first event, and the metrics report the initial flow.
    """
    r0 = scenario.reference.initial if target is None else target
    plant = scenario.params if params is None else params
    x_max = plant.full_stroke

    periodic = [True]  # the Newton search works on this plant (until it fails once)

    def flow_at(x: float) -> dict[str, Any]:
        g = plant.geometry
        p = plant.with_operating(sleeve_factor=2.0 * x / g.diamond_diagonal)
        if periodic[0]:
            try:
                return periodic_full(p, with_state=True, rtol=1e-5, tol=1e-6, max_iterations=10)
            except SimulationError:
                # Near the line's resonance with the PWM the periodic search can fail to converge (two periodic
                # states close together; seen on 7 of 200 Monte Carlo plants, needle about 0.71 mm^2), and each
                # failure costs seconds. From then on, settle by a transient run: not exactly periodic, but the
                # plant's own state at that command.
                periodic[0] = False
        point = settle_point(plant, x, settle=6.0)
        return {"params": point.params, "state": point.state, "mean_load_flow_lpm": point.load_flow / LPM}

    x = min(max(model.command0 + (r0 - model.flow0) / model.gain_at(model.command0), 0.0), x_max)
    tried = []
    high: tuple[float, float] | None = None  # (x, q) with q > r0: the flow falls as x rises
    low: tuple[float, float] | None = None  # (x, q) with q < r0
    for _ in range(max_iterations):
        sol = flow_at(x)
        q = sol["mean_load_flow_lpm"] * LPM
        tried.append((abs(q - r0), x, sol))
        if abs(q - r0) <= tol * r0:
            break
        if q > r0:
            high = (x, q)
        else:
            low = (x, q)
        if high is not None and low is not None:
            (xa, qa), (xb, qb) = high, low
            x_new = xa + (r0 - qa) * (xb - xa) / (qb - qa)
            if not (min(xa, xb) < x_new < max(xa, xb)) or x_new in (x, xa, xb):
                x_new = 0.5 * (xa + xb)
        else:
            x_new = min(max(x + (r0 - q) / model.gain_at(x), 0.0), x_max)
            if x_new == x:  # at a stroke end and still short: unreachable
                break
        x = x_new
    err, x, sol = min(tried, key=lambda e: e[0])
    if err > accept * r0:
        what = label or f"reference.initial_lpm = {r0 / LPM:g}"
        raise ParameterError(f"{scenario.path}: {what}: no steady sleeve position "
                             f"within the stroke gives it (closest {sol['mean_load_flow_lpm']:.4g} L/min)")
    return InitialPoint(params=sol["params"], state=sol["state"], command=x,
                        load_flow=sol["mean_load_flow_lpm"] * LPM)


class DelayedFeedback:
    """A controller fed its samples ``delay`` steps late: ``step(r, y_k)`` runs the block on (r, y_{k-delay}).

    ``pwmctl run``'s loop computes the command at t_k from the samples of t_k (no computation delay). A controller
    FMU has no direct feedthrough: under an FMI master the command it gives at t_{k+1} comes from the inputs set at
    t_k. Wrapped in this, the loop has that timing, so the co-simulation can be compared with it.
    """

    def __init__(self, block: Any, y0: Any, delay: int = 1) -> None:
        if not (isinstance(delay, int) and delay >= 1):
            raise ParameterError(f"delay = {delay!r}: must be an integer >= 1")
        self.block = block
        self.sample_time = block.sample_time
        self._queue = [np.array(y0, dtype=float) for _ in range(delay)]

    def step(self, u: float, y: Any) -> float:
        """Run the block on ``u`` and the samples of ``delay`` calls ago; keep ``y`` for later."""
        self._queue.append(np.array(y, dtype=float))
        return self.block.step(u, self._queue.pop(0))

    @property
    def info(self) -> dict[str, Any]:
        """The block's info."""
        return self.block.info

    @property
    def status(self) -> int:
        """The block's status bits."""
        return self.block.status


def start_point(scenario: Any, design: Design) -> tuple[Any, list[float]]:
    """Settle the scenario's plant at its initial reference (:func:`initial_point`) and reset the design there.

    Returns the point and the samples the controller was reset on, ``[flow, nan]``. Refuses a start the
    controller's stroke does not allow (it would not be bumpless).
    """
    point = initial_point(scenario, design.model)
    command = point.command
    lo, hi = design.stroke
    if not lo <= command <= hi:
        raise ParameterError(f"{scenario.path}: reference.initial_lpm = {scenario.reference.initial / LPM:g} needs "
                             f"a sleeve position of {command / MM:.3g} mm, outside the controller's stroke "
                             f"[{lo / MM:g}, {hi / MM:g}] mm (controller.stroke_min_mm / stroke_max_mm): the start "
                             "would not be bumpless")
    # After settling the load pressure is the point's; the run's plant keeps the scenario's parameters.
    y0 = [point.load_flow, math.nan]
    design.controller.reset(command, y0)
    if design.estimator is not None and design.controller is design.law:
        design.estimator.reset(command, y0)
    return point, y0


def scenario_metrics(scenario: Any, design: Design, point: Any, loop: LoopResult) -> dict[str, Any]:
    """Return the metrics of a scenario's run (:func:`pwmctl.closedloop.metrics.loop_metrics` and the run's facts)."""
    ref = scenario.reference
    steps = [(s.at, ref.value(s.at - 1e-9), s.value) for s in ref.steps]
    disturbance_times = [(d.kind, d.start) for d in scenario.disturbances if d.kind in PLANT_DISTURBANCES]
    metrics = loop_metrics(loop, steps, disturbance_times, ref.value)
    metrics["controller"] = scenario.controller.kind
    metrics["feedback"] = scenario.controller.feedback
    metrics["estimator_sensors"] = list(scenario.estimator.sensors) if scenario.estimator.enabled else []
    metrics["initial_flow_lpm"] = point.load_flow / LPM
    metrics["tuning"] = design.tuning.to_dict() if design.tuning is not None else None
    metrics["plant"] = {"preset": str(scenario.preset), "overrides": dict(scenario.overrides)}  # which plant ran
    return metrics


@single_threaded_blas
def run_scenario(scenario: Any, *, design: Design | None = None,
                 progress: Callable[[str, int, int], None] | None = None, limit: bool = False,
                 delay_samples: int = 0) -> ScenarioResult:
    """Design, settle and run ``scenario``; return the run with its metrics.

    With ``design`` (from :func:`design_controller`, e.g. on the nominal plant of a robustness study) that
    design is used as it is: its controller is reset here, so pass a fresh one per run. With ``limit`` the
    scenario's physical limit is computed too (:func:`pwmctl.closedloop.limit.compute_limit`; its model file must
    hold a nonlinear model), and the metrics get ``limit`` and the ``*_vs_limit`` ratios. ``delay_samples`` > 0
    feeds the controller its samples that many steps late (:class:`DelayedFeedback`: the timing of a controller
    FMU without direct feedthrough under an FMI master, ``pwmctl cosim``).
    """
    def tick(stage: str, done: int, total: int) -> None:
        if progress is not None:
            progress(stage, done, total)

    tick("design", 0, 1)
    if design is None:
        design = design_controller(scenario)
    tick("design", 1, 1)
    tick("settle", 0, 1)
    point, y0 = start_point(scenario, design)
    tick("settle", 1, 1)
    monitor = design.estimator if design.controller is design.law else None
    controller_file = design.to_dict()
    controller = design.controller if delay_samples == 0 else DelayedFeedback(design.controller, y0, delay_samples)
    loop = run_from_point(scenario, point, controller, estimator=monitor, stroke=design.stroke,
                          progress=lambda d, n: tick("closed loop", d, n))
    metrics = scenario_metrics(scenario, design, point, loop)
    if delay_samples:
        metrics["feedback_delay_samples"] = delay_samples
    limit_result = None
    if limit:
        from pwmctl.closedloop.limit import compute_limit, limit_summary, ratios_to_limit

        tick("physical limit", 0, 1)
        try:
            limit_result = compute_limit(scenario, linear=design.model, point=point)
        except (ParameterError, SimulationError) as exc:  # the run stands; the limit says why it is missing
            metrics["limit"] = None
            metrics["limit_note"] = f"no physical limit: {exc}"
        else:
            metrics.update(ratios_to_limit(metrics, limit_result.metrics))
            metrics["limit"] = limit_summary(limit_result.metrics)
        tick("physical limit", 1, 1)
    return ScenarioResult(scenario=scenario, design=design, loop=loop, metrics=metrics,
                          controller_file=controller_file, initial=point, limit=limit_result)
