"""The physical limit: the best response the plant permits, computed on the averaged model, replayed on the rig.

For every reference step and every plant disturbance of a scenario, an optimal control problem on the nonlinear
cycle-averaged model (:mod:`controllers.nonlinear_model`) finds the sleeve commands, one per sample as a
controller issues them, that bring the load flow to the reference with the least IAE::

    min  sum_j (y_j - y*)^2 Ts + w sum_j (u_j - u_{j-1})^2
    s.t. z_{j+1}, y_j = F(z_j, u_j, p)            (the model's discrete step; the servo's force limit inside)
         stroke_min <= u_j <= stroke_max,  |u_j - u_{j-1}| <= rate_limit Ts
         z_N = z*(x*),  u_{N-1} = x*              (at rest at the end, at the command x* that holds the target)

solved by IPOPT (casadi, multiple shooting, limited-memory Hessian) on the reduced model
(:attr:`controllers.nonlinear_model.NonlinearModel.reduced_step_function`, which fits the switched plant as well
as the full one and costs a tenth). The least-squares error is used, not the IAE: with |.| the optimum is flat once
the flow is on target, and IPOPT wandered there for 1000 iterations (380 s) moving the command 0.2 mm to and
fro; the squared error settles in about 25 iterations to the same response. x* is the switched plant's own
steady command for the target (its periodic state, as a run's initial point), and y* the model's flow there, so
the model's table error does not leave an offset. A disturbance is taken as known the sample it happens: no
controller can do better. The commands are then replayed on the full switched plant through the scenario's own
loop (sensors, disturbances, timing), whose metrics are the limit's: the rise, settling and recovery times the
plant permits.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from controllers.nonlinear_model import N_REDUCED, NonlinearModel, load_nonlinear_model
from pwmctl.closedloop.loop import LoopResult
from pwmctl.closedloop.metrics import loop_metrics
from pwmctl.params import LPM, MM, ParameterError, ValveParams

#: Longest optimization window after an event [s] (shorter when the next event or the run's end comes first).
WINDOW = 1.5
#: Weight of the squared moves [(L/min)^2 s per mm^2]: only to make the optimum unique.
MOVE_WEIGHT = 1e-5
#: Disturbance kinds the averaged model carries (a valve-speed change it does not: no limit is computed for it).
MODELLED = ("needle", "pump_speed")


@dataclass(frozen=True, eq=False)
class LimitResult:
    """The physical limit of a scenario: the optimal commands, the model's prediction and the switched replay.

    ``commands[i]`` is held over sample interval i, [t_i, t_i+1); ``events`` describes each optimization
    (kind, time, target, window, solver status and time, which limits bind); ``metrics`` are
    :func:`pwmctl.closedloop.metrics.loop_metrics` of ``replay``, as for a controller's run.
    """

    scenario: Any
    commands: np.ndarray
    flow_model: np.ndarray
    replay: LoopResult
    metrics: dict[str, Any]
    events: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """Return ``limit.json``: the limit's metrics and how each event's optimum was found."""
        from pwmctl.output import json_ready

        return json_ready({"scenario": self.scenario.name, "method": __doc__.split("\n\n")[1].split("::")[0]
                           .replace("\n", " ").strip(), "events": self.events, "metrics": self.metrics})

    def columns(self) -> dict[str, np.ndarray]:
        """Return the trajectories in display units (``limit_timeseries.csv``)."""
        s = self.replay.samples
        return {"time_s": s["t"], "reference_lpm": s["reference"] / LPM,
                "sleeve_command_mm": s["command"] / MM, "load_flow_model_lpm": self.flow_model / LPM,
                "load_flow_true_lpm": s["flow_true"] / LPM, "sleeve_position_mm": s["sleeve_position"] / MM,
                "load_pressure_bar": s["load_pressure"] / 1e5}


class _Playback:
    """A 'controller' that issues a fixed command sequence: what the loop needs of a block, and no more."""

    def __init__(self, commands: np.ndarray, sample_time: float) -> None:
        self.commands = commands
        self.sample_time = sample_time
        self.status = 0
        self.info: dict[str, float] = {}
        self.k = 0

    def step(self, reference: float, y: Any) -> float:
        del reference, y
        self.k += 1
        return float(self.commands[min(self.k, self.commands.size - 1)])


def plant_after(params: ValveParams, kind: str, value: float) -> ValveParams:
    """Return the plant after a plant disturbance (needle opening [m^2], pump speed [rad/s])."""
    if kind == "needle":
        return dataclasses.replace(params, load=dataclasses.replace(params.load, needle_valve_area=value))
    if kind == "pump_speed":
        return dataclasses.replace(params, drive=dataclasses.replace(params.drive, pump_speed=value))
    raise ParameterError(f"kind = {kind!r}: the averaged model carries only {', '.join(MODELLED)} changes")


@contextlib.contextmanager
def _interrupts_kept() -> Iterator[list[int]]:
    """Note each SIGINT and SIGTERM while the block runs, then pass it to the handler that was there.

    casadi polls for Ctrl-C inside IPOPT, takes the KeyboardInterrupt that the handler raises and ends the solve
    as failed ("NonIpopt_Exception_Thrown"), so the interrupt never reaches the caller: the list it yields says
    that one came. Outside the main thread (no handlers can be set there) it yields an empty list.
    """
    seen: list[int] = []
    previous: dict[int, Any] = {}

    def noted(signum: int, frame: Any) -> None:
        seen.append(signum)
        handler = previous[signum]
        if callable(handler):
            handler(signum, frame)
        elif handler != signal.SIG_IGN:
            raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield seen
        return
    for signum in (signal.SIGINT, signal.SIGTERM):
        previous[signum] = signal.signal(signum, noted)
    try:
        yield seen
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def optimal_commands(model: NonlinearModel, z0: np.ndarray, u_prev: float, x_target: float, p: np.ndarray,
                     samples: int, stroke: tuple[float, float], rate_limit: float) -> dict[str, Any]:
    """Solve the minimum-IAE problem of the module docstring over ``samples`` samples from state ``z0``.

    Returns the commands [m], the model's flow over each sample [m^3/s], its states, and the solver's report.
    """
    n = int(samples)
    Ts = model.sample_time
    z_star = model.steady_state(x_target, needle_area=p[0] * model.needle_area, pump_speed=p[1] * model.pump_speed0)
    y_star = float(model.reduced_step_function(model.reduce(z_star), x_target / MM, p)[1])
    lo, hi = stroke[0] / MM, stroke[1] / MM
    rate = rate_limit * Ts / MM if math.isfinite(rate_limit) else math.inf
    z0 = model.reduce(z0) if len(z0) != N_REDUCED else np.asarray(z0, dtype=float)
    z_star = model.reduce(z_star)
    opti = ca.Opti()
    U = opti.variable(n)
    Z = opti.variable(N_REDUCED, n + 1)
    step = model.reduced_step_function.map(n)
    z_next, y = step(Z[:, :n], U.T, ca.repmat(ca.DM(p), 1, n))
    e = y.T - y_star
    du = U - ca.vertcat(u_prev / MM, U[:-1])
    opti.subject_to(Z[:, 0] == z0)
    opti.subject_to(Z[:, 1:] == z_next)
    opti.subject_to(opti.bounded(lo, U, hi))
    if math.isfinite(rate):
        opti.subject_to(opti.bounded(-rate, du, rate))
    opti.subject_to(Z[:, n] == z_star)
    opti.subject_to(U[n - 1] == x_target / MM)
    opti.minimize(ca.sumsqr(e) * Ts + MOVE_WEIGHT * ca.sumsqr(du))
    opti.set_initial(U, x_target / MM)
    opti.set_initial(Z, np.linspace(z0, z_star, n + 1).T)
    opti.solver("ipopt", {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                          "ipopt.max_iter": 500, "ipopt.tol": 1e-8, "ipopt.bound_relax_factor": 0.0,
                          "ipopt.hessian_approximation": "limited-memory"})
    started = time.perf_counter()
    with _interrupts_kept() as interrupted:
        try:
            sol = opti.solve()
            status = "solved"
        except RuntimeError:
            if interrupted:  # casadi turned Ctrl-C (or TERM) in IPOPT into a failed solve: it was the user's
                raise KeyboardInterrupt from None
            sol = opti.debug
            status = "not solved: " + str(opti.stats().get("return_status", "unknown"))
    seconds = time.perf_counter() - started
    u = np.asarray(sol.value(U), dtype=float).reshape(-1) * MM
    # IPOPT meets its constraints to its tolerance (and relaxes bounds by 1e-8 by default): put the commands
    # exactly inside the stroke and the rate limit, as the actuator would have them (the loop counts the rest).
    step_max = rate_limit * Ts if math.isfinite(rate_limit) else math.inf
    previous = u_prev
    for j in range(n):
        u[j] = min(max(u[j], previous - step_max, stroke[0]), previous + step_max, stroke[1])
        previous = u[j]
    z = np.asarray(sol.value(Z), dtype=float).reshape(N_REDUCED, n + 1)
    flow = np.asarray(step(z[:, :n], (u / MM).reshape(1, -1), np.tile(p, (n, 1)).T)[1]).ravel() * LPM
    return {"commands": u, "flow": flow, "states": z, "status": status, "seconds": seconds,
            "iterations": int(opti.stats().get("iter_count", -1)), "model_target_lpm": y_star}


def _binding(model: NonlinearModel, states: np.ndarray, u: np.ndarray, u_prev: float, stroke: tuple[float, float],
             rate_limit: float) -> dict[str, float]:
    """Fraction of the window's samples at each limit: stroke, rate, and the servo's force (the model's)."""
    Ts = model.sample_time
    tol = 0.01 * (stroke[1] - stroke[0])  # within 1 % of the stroke: the table's flow is flat at its ends
    du = np.diff(np.r_[u_prev, u])
    force = model.servo_kp * (u - states[0, :-1] * MM) - model.servo_kd * states[1, :-1] * 0.1
    return {"at_stroke_limit": float(np.mean((u <= stroke[0] + tol) | (u >= stroke[1] - tol))),
            "at_rate_limit": float(np.mean(np.abs(du) >= rate_limit * Ts * 0.99)) if math.isfinite(rate_limit)
            else 0.0,
            "at_force_limit": float(np.mean(np.abs(force) >= 0.98 * model.force_limit))}


def compute_limit(scenario: Any, *, model: NonlinearModel | None = None, linear: Any = None, point: Any = None,
                  progress: Any = None) -> LimitResult:
    """Compute the physical limit of ``scenario`` (see the module docstring).

    Parameters
    ----------
    scenario
        A checked scenario; its model file must hold a nonlinear model (``pwmctl identify`` writes one).
    model, linear
        The nonlinear and the linear model (default: read from the scenario's model file).
    point
        The run's initial point (:func:`pwmctl.closedloop.runner.initial_point`), if already found.
    progress
        Called with (events done, total).

    """
    from controllers.model import load_linear_model
    from pwmctl.closedloop.runner import controller_stroke, initial_point, run_from_point

    model = model or load_nonlinear_model(scenario.model_path)
    linear = linear or load_linear_model(scenario.model_path)
    if abs(model.sample_time - scenario.params.cycle_period) > 1e-9 * model.sample_time:
        raise ParameterError(f"{scenario.path}: model.file {scenario.model_path.name}'s nonlinear model is per PWM "
                             f"cycle of {model.sample_time * 1e3:.4g} ms; this plant's is "
                             f"{scenario.params.cycle_period * 1e3:.4g} ms: identify this plant (pwmctl identify)")
    Ts = model.sample_time
    point = point or initial_point(scenario, linear)
    n_total = int(round(scenario.duration / Ts))
    stroke = controller_stroke(scenario)
    rate_limit = scenario.controller.rate_limit
    ref = scenario.reference
    events: list[tuple[float, str, float]] = [(s.at, "step", s.value) for s in ref.steps]
    skipped = []
    for d in scenario.disturbances:
        if d.kind in MODELLED:
            events.append((d.start, d.kind, d.value))
        elif d.kind == "valve_speed":
            skipped.append({"kind": d.kind, "at_s": d.start, "note": "the averaged model has no valve-speed "
                            "input: no limit computed for this event"})
    events.sort(key=lambda e: e[0])
    commands = np.full(n_total + 1, point.command)
    flow_model = np.full(n_total + 1, point.load_flow)
    plant = scenario.params
    p = model.parameters(needle_area=plant.load.needle_valve_area,
                         pump_speed=plant.drive.pump_speed if plant.drive is not None else None)
    target = ref.initial
    current = point.command
    rows: list[dict[str, Any]] = []
    for i, (at, kind, value) in enumerate(events):
        # The first sample at or after the event; interval 0 holds the initial command (the loop's convention:
        # the first command a block issues is held over interval 1), so an event at 0 is acted on from there.
        k = max(int(math.ceil(at / Ts - 1e-9)), 1)
        k_next = n_total
        for later in events[i + 1:]:
            k_next = min(k_next, max(int(math.ceil(later[0] / Ts - 1e-9)), 1))
        window = min(k_next - k, int(round(WINDOW / Ts)))
        z0 = model.steady_state(current, needle_area=p[0] * model.needle_area, pump_speed=p[1] * model.pump_speed0)
        # The plant and the target change with the event whether or not it gets a window of its own: the
        # reference as it is after the event (steps and ramps alike), the plant after its disturbance.
        target = ref.value(at)
        if kind != "step":
            plant = plant_after(plant, kind, value)
            p = model.parameters(needle_area=plant.load.needle_valve_area,
                                 pump_speed=plant.drive.pump_speed if plant.drive is not None else None)
        if window < 4:
            rows.append({"kind": kind, "at_s": at, "note": "too close to the next event or the run's end: "
                         "optimized with the next one"})
            continue
        label = f"the physical limit at {at:g} s (target {target / LPM:.4g} L/min)"
        x_target = initial_point(scenario, linear, target=target, params=plant, label=label).command
        x_target = min(max(x_target, stroke[0]), stroke[1])
        sol = optimal_commands(model, z0, current, x_target, p, window, stroke, rate_limit)
        commands[k:k + window] = sol["commands"]
        commands[k + window:] = x_target
        flow_model[k + 1:k + window + 1] = sol["flow"]
        flow_model[k + window + 1:] = sol["flow"][-1]
        rows.append({"kind": kind, "at_s": at, "target_lpm": target / LPM, "command_before_mm": current / MM,
                     "command_after_mm": x_target / MM, "window_s": window * Ts, "solver": sol["status"],
                     "solve_time_s": sol["seconds"], "iterations": sol["iterations"],
                     "binding": _binding(model, sol["states"], sol["commands"], current, stroke, rate_limit)})
        current = x_target
        if progress is not None:
            progress(i + 1, len(events))
    playback = _Playback(commands, Ts)
    replay = run_from_point(scenario, point, playback, stroke=stroke)
    steps = [(s.at, ref.value(s.at - 1e-9), s.value) for s in ref.steps]
    from pwmctl.closedloop.loop import PLANT_DISTURBANCES

    # Only the disturbances the model carries have a limit (a valve-speed change is held through, not optimized).
    disturbance_times = [(d.kind, d.start) for d in scenario.disturbances
                         if d.kind in PLANT_DISTURBANCES and d.kind in MODELLED]
    metrics = loop_metrics(replay, steps, disturbance_times, ref.value)
    return LimitResult(scenario=scenario, commands=commands, flow_model=flow_model, replay=replay, metrics=metrics,
                       events=rows + skipped)


def limit_summary(metrics: dict[str, Any]) -> dict[str, Any]:
    """Return the limit's step and disturbance figures, for a run's ``metrics.json`` (key ``limit``)."""
    keys = ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_pct", "iae")
    return {**{k: metrics.get(k) for k in keys},
            "disturbances": [{k: d.get(k) for k in ("kind", "at_s", "peak_error_lpm", "recovery_time_s")}
                             for d in metrics.get("disturbances", [])]}


def ratios_to_limit(metrics: dict[str, Any], limit: dict[str, Any]) -> dict[str, float | None]:
    """Return a run's rise, settling and recovery time over the limit's (None where either is missing).

    The recovery is the limit's first disturbance's, against the run's recovery from that same disturbance.
    """
    def ratio(a: Any, b: Any) -> float | None:
        return float(a) / float(b) if a is not None and b is not None and b > 0 and math.isfinite(a) else None

    limited = limit.get("disturbances", [])
    first = limited[0] if limited else None
    rec_lim = first.get("recovery_time_s") if first else None
    rec_run = next((d.get("recovery_time_s") for d in metrics.get("disturbances", [])
                    if first and d.get("kind") == first.get("kind") and d.get("at_s") == first.get("at_s")), None)
    return {"rise_time_vs_limit": ratio(metrics.get("rise_time_s"), limit.get("rise_time_s")),
            "settling_time_vs_limit": ratio(metrics.get("settling_time_s"), limit.get("settling_time_s")),
            "recovery_time_vs_limit": ratio(rec_run, rec_lim)}
