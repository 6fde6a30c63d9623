"""Co-simulation of a scenario: the exported controller FMU against the exported plant FMU (``pwmctl cosim``).

:func:`cosim_scenario` designs the controller as ``pwmctl run`` does and settles the plant at the same initial
point (:func:`pwmctl.closedloop.runner.start_point`), exports both (:func:`pwmctl.export.fmu.build_fmu` of the
controller's C, :func:`pwmctl.export.plant_fmu.build_plant_fmu` of the point's plant from its periodic state, with
the scenario's sensors) and runs them under a small FMI 2.0 master on FMPy's ``FMU2Slave``. The result is a
:class:`pwmctl.closedloop.runner.ScenarioResult`: ``timeseries.csv``, ``metrics.json`` and the report are
written as ``pwmctl run`` writes them.

The master steps both FMUs at the loop's sample instants t_k (:func:`pwmctl.closedloop.loop.sample_instant`),
and the plant also at the plant disturbances' times, so the plant FMU integrates over exactly the spans the loop
gives the kernel. At t_k:

* the controller FMU gets ``reference_flow`` = r(t_{k+1}) (a known signal) and the samples read at t_k;
* the plant FMU gets ``sleeve_command`` = the controller FMU's output at t_k, and the plant disturbances' values
  (needle, pump speed, valve speed) at their times;
* both step to t_{k+1}. From the plant's outputs the master takes the interval's exact means (the advance's
  integrals), the cycle rows (the completed and the open cycle), and each sensor's samples: the plant FMU
  carries the transducers' filters (:mod:`pwmctl.rig.sensors`, on the kernel's own steps); the master draws
  their noise from the scenario's seeds, quantizes and clips them (:func:`pwmctl.rig.sensors.readout`), and
  applies the scenario's sensor disturbances (:func:`pwmctl.closedloop.loop.read_samples`).

Timing: the controller FMU has no direct feedthrough, so its command at t_{k+1} comes from the samples of t_k:
one sample of feedback delay more than ``pwmctl run``, whose controller acts on the samples of t_{k+1} at once.
``run_scenario(..., delay_samples=1)`` is ``pwmctl run``'s loop with that delay; the co-simulation meets it to
round-off, and the metrics' difference from ``pwmctl run`` is what one sample of delay costs.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from controllers.base import block_from_dict
from pwmctl.closedloop.loop import (
    PLANT_DISTURBANCES,
    LoopDisturbance,
    LoopResult,
    constraint_violations,
    read_samples,
    sample_instant,
)
from pwmctl.closedloop.runner import (
    DelayedFeedback,
    ScenarioResult,
    design_controller,
    scenario_metrics,
    start_point,
)
from pwmctl.params import MM, ParameterError
from pwmctl.rig import kernel
from pwmctl.rig.sensors import readout

from .c import generate_c
from .fmu import FmuError, build_fmu, fmi_headers, fmu_compiler, operating_outputs
from .fmu_common import one_line
from .plant_c import STATUS
from .plant_fmu import VR_STATUS, build_plant_fmu

#: The plant FMU's input for each plant disturbance kind.
_DISTURBANCE_INPUT = {"needle": "needle_valve_area", "pump_speed": "pump_speed", "valve_speed": "valve_speed"}
#: The plant FMU's outputs the master reads (see pwmctl.export.plant_fmu.OUTPUTS).
_SUMS = ("advance_duration", "advance_load_volume", "advance_int_pump_pressure", "advance_int_load_pressure",
         "advance_int_sleeve_position")
#: The cycle outputs (``last_cycle_*``, ``open_cycle_*``) and their columns of the kernel's cycle table; the sums
#: add up over a cycle's fragments, the extremes do not.
_CYCLE_COLUMNS = {"duration": kernel.F_DURATION, "load_volume": kernel.F_LOAD_VOLUME,
                  "load_energy": kernel.F_LOAD_ENERGY, "pump_energy": kernel.F_PUMP_ENERGY,
                  "load_flow_max": kernel.F_Q_MAX, "load_flow_min": kernel.F_Q_MIN}
_EXTREMES = ("load_flow_max", "load_flow_min")
_SENSORS = (("flow", "flow_sensor"), ("pressure", "pressure_sensor"))


class CosimError(Exception):
    """A co-simulation failed: an FMU could not be built, or refused a call or a step."""


def _call(what: str, t: float | None, function: Callable[..., Any], *args: Any) -> Any:
    """Call an FMU function; an FMPy exception (a status above fmi2Warning) becomes one :class:`CosimError`."""
    try:
        return function(*args)
    except Exception as exc:  # noqa: BLE001 - FMPy's FMICallException, OSError from the library, a bad file
        when = "" if t is None else f" at t = {t:g} s"
        raise CosimError(f"{what}{when} failed: {' '.join(str(exc).split())}") from None


class _Slave:
    """An FMU2Slave from instantiation to free, its variables by name; every call's failure a :class:`CosimError`."""

    def __init__(self, path: Path, name: str, duration: float, unzip: Path) -> None:
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave

        self.name = name
        self._live = False
        md = _call(f"reading the {name} FMU", 0.0, read_model_description, str(path))
        directory = _call(f"unpacking the {name} FMU", 0.0, lambda: extract(str(path), unzipdir=str(unzip / name)))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.fmu = _call(f"loading the {name} FMU", 0.0, lambda: FMU2Slave(
            guid=md.guid, unzipDirectory=directory, modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName=name))
        _call(f"the {name} FMU's fmi2Instantiate", 0.0, self.fmu.instantiate)
        self._live = True
        try:
            _call(f"the {name} FMU's initialization", 0.0, self._initialize, duration)
        except CosimError:
            self.close()
            raise

    def _initialize(self, duration: float) -> None:
        self.fmu.setupExperiment(startTime=0.0, stopTime=duration)
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()

    def reals(self, names: tuple[str, ...]) -> list[float]:
        return _call(f"reading the {self.name} FMU's {', '.join(names)}", None, self.fmu.getReal,
                     [self.vr[n] for n in names])

    def integers(self, names: tuple[str, ...]) -> list[int]:
        return _call(f"reading the {self.name} FMU's {', '.join(names)}", None, self.fmu.getInteger,
                     [self.vr[n] for n in names])

    def set_reals(self, values: dict[str, float], t: float) -> None:
        _call(f"setting the {self.name} FMU's {', '.join(values)}", t, self.fmu.setReal,
              [self.vr[n] for n in values], list(values.values()))

    def close(self) -> None:
        """Terminate and free the instance, once; a failure here is not the run's (it has ended or failed)."""
        if self._live:
            self._live = False
            try:
                self.fmu.terminate()
            except Exception:  # noqa: BLE001 - an instance that failed may refuse fmi2Terminate
                pass
            try:
                self.fmu.freeInstance()
            except Exception:  # noqa: BLE001
                pass


def check_cosim(scenario: Any, sample_time: float) -> None:
    """Refuse, in one line, what the master cannot run: a sweep, or a sample longer than a PWM cycle.

    The master rebuilds the loop's cycle table from the plant FMU's last completed and open cycle, so a
    communication step may complete at most one cycle (two where the previous step ended exactly on a cycle's end):
    the controller's sample must not be longer than the PWM cycle at the fastest valve speed the scenario reaches.
    """
    from pwmctl.closedloop.loop import _constants

    if scenario.sweep is not None:
        raise ParameterError(f"{scenario.path}: has a [sweep] table; a co-simulation runs one plant (give a "
                             "scenario without [sweep])")
    speeds = [(None, "the plant's valve speed")] + [
        (d.value, f"disturbances[{i}].valve_speed_rpm = {d.value * 60 / (2 * math.pi):g}")
        for i, d in enumerate(scenario.disturbances) if d.kind == "valve_speed"]
    for speed, where in speeds:
        k = _constants(scenario.params, None, None, speed)
        period = 2 * math.pi / (k[kernel.VALVE_SPEED] * k[kernel.CYCLES_PER_REV])
        if sample_time > period * (1 + 1e-9):
            raise ParameterError(f"{scenario.path}: controller.sample_time_s = {sample_time:g} is longer than the "
                                 f"PWM cycle ({period:g} s) at {where}: pwmctl cosim steps the plant FMU once per "
                                 "sample and logs at most one PWM cycle a step; give a sample time of at most one "
                                 "cycle (pwmctl run has no such limit)")


def cosim_scenario(scenario: Any, *, workdir: str | Path | None = None, keep_fmus: str | Path | None = None,
                   progress: Callable[[str, int, int], None] | None = None,
                   commands_from: str = "fmu") -> ScenarioResult:
    """Run ``scenario`` with the exported controller FMU against the exported plant FMU.

    Parameters
    ----------
    scenario
        A scenario without a ``[sweep]`` table.
    workdir
        Where the FMUs are built and unpacked (default: a temporary folder, removed afterwards).
    keep_fmus
        A folder to copy the two FMUs into (``controller.fmu``, ``plant.fmu``), or None.
    progress
        Called with (stage, done, total): "design", "settle", "build FMUs", then "co-simulation" per sample.
    commands_from
        "fmu": the plant FMU takes the controller FMU's commands (the co-simulation). "python": it takes the
        controller's Python twin's (fed the same samples), and the controller FMU runs beside it; a check that
        separates the plant's path from the controller C's last bits.

    Returns
    -------
    ScenarioResult
        As :func:`pwmctl.closedloop.runner.run_scenario` returns it; its metrics carry
        ``feedback_delay_samples`` = 1 and ``cosim`` (the FMUs' names and the master's step count).

    Raises
    ------
    CosimError
        An FMU could not be built, or refused a call or a step.

    """
    if commands_from not in ("fmu", "python"):
        raise ParameterError(f"commands_from = {commands_from!r}: must be 'fmu' or 'python'")
    if scenario.sweep is not None:
        check_cosim(scenario, math.inf)
    try:  # the tools first: a refusal after the design's seconds helps nobody
        fmi_headers("pwmctl cosim")
        fmu_compiler("pwmctl cosim")
    except FmuError as exc:
        raise CosimError(str(exc)) from None
    def tick(stage: str, done: int, total: int) -> None:
        if progress is not None:
            progress(stage, done, total)

    tick("design", 0, 1)
    design = design_controller(scenario)
    check_cosim(scenario, float(design.controller.sample_time))
    tick("design", 1, 1)
    tick("settle", 0, 1)
    point, y0 = start_point(scenario, design)
    tick("settle", 1, 1)
    controller_file = design.to_dict()
    with tempfile.TemporaryDirectory(prefix="pwmctl-cosim-", dir=workdir) as tmp:
        work = Path(tmp)
        tick("build FMUs", 0, 1)
        try:
            build_fmu(generate_c(design.controller), work / "controller.fmu", model_name="pwmctl_ctrl",
                      initial_outputs=operating_outputs(design.controller))
            build_plant_fmu(point.params, work / "plant.fmu", model_name="pwmctl_plant", periodic_state=point.state,
                            flow_sensor=scenario.flow_sensor, pressure_sensor=scenario.pressure_sensor)
        except FmuError as exc:
            raise CosimError(f"building the FMUs: {one_line(exc)}") from None
        tick("build FMUs", 1, 1)
        loop, steps, twin_gap = _master(scenario, design, point, y0, work,
                                        lambda d, n: tick("co-simulation", d, n), commands_from)
        if keep_fmus is not None:
            import shutil

            for name in ("controller.fmu", "plant.fmu"):
                shutil.copyfile(work / name, Path(keep_fmus) / name)
    metrics = scenario_metrics(scenario, design, point, loop)
    metrics["feedback_delay_samples"] = 1
    metrics["cosim"] = {"controller_fmu": "pwmctl_ctrl", "plant_fmu": "pwmctl_plant", "plant_steps": steps,
                        "command_vs_python_max_mm": twin_gap / MM}
    return ScenarioResult(scenario=scenario, design=design, loop=loop, metrics=metrics,
                          controller_file=controller_file, initial=point)


class _Cycles:
    """The loop's cycle table, rebuilt from the plant FMU's cycle outputs: one row per (advance, cycle touched).

    After each advance the plant reports its completed-cycle count, the last completed cycle's sums and the open
    cycle's running sums. An advance that completed one cycle contributed that cycle's sums less what the earlier
    advances gave it, and the open cycle's sums so far; one that completed none, the open cycle's growth.
    """

    def __init__(self, slave: _Slave) -> None:
        self.slave = slave
        self.rows: list[np.ndarray] = []
        self.completed, self.open = self._read()

    def _cycle(self, which: str) -> dict[str, float]:
        values = self.slave.reals(tuple(f"{which}_cycle_{f}" for f in _CYCLE_COLUMNS))
        fields = dict(zip(_CYCLE_COLUMNS, values, strict=True))
        fields["index"] = float(self.slave.integers((f"{which}_cycle_index",))[0])
        return fields

    def _read(self) -> tuple[int, dict[str, float]]:
        return self.slave.integers(("cycles_completed",))[0], self._cycle("open")

    def _row(self, fields: dict[str, float], before: dict[str, float] | None) -> np.ndarray:
        row = np.full(kernel.N_FULL_STATS, math.nan)  # the columns the FMU does not report (steps, valve flow...)
        row[kernel.F_CYCLE] = fields["index"]
        for name, column in _CYCLE_COLUMNS.items():
            row[column] = fields[name] - (before[name] if before is not None and name not in _EXTREMES else 0.0)
        return row

    def after_advance(self, t: float, duration: float) -> None:
        """Log the rows of the advance that ended at ``t`` and integrated ``duration``."""
        completed, now = self._read()
        closed = completed - self.completed
        last = self._cycle("last") if closed in (1, 2) else None
        # A call that ends exactly on a cycle's end closes that cycle at the start of the next call: then the cycle
        # open before this advance got nothing from it (the advance's time is the last cycle's and the open one's),
        # and one more cycle than it crossed is completed.
        deferred = (closed == 2 and self.open["duration"] > 0
                    and abs(duration - last["duration"] - now["duration"]) <= 1e-12 * duration)
        if closed == 1 or deferred:
            same = self.open["duration"] > 0 and self.open["index"] == last["index"]
            row = self._row(last, self.open if same else None)
            if row[kernel.F_DURATION] > 0:  # not the cycle that a call ended exactly on
                self.rows.append(row)
            if now["duration"] > 0:
                self.rows.append(self._row(now, None))
        elif closed == 0:
            if now["duration"] > 0:
                same = self.open["duration"] > 0 and self.open["index"] == now["index"]
                self.rows.append(self._row(now, self.open if same else None))
        else:
            raise CosimError(f"the plant FMU completed {closed} PWM cycles in one communication step ending at "
                             f"t = {t:g} s; the master can log at most one (give a controller.sample_time_s of at "
                             "most one PWM cycle)")
        self.completed, self.open = completed, now

    def table(self) -> np.ndarray:
        return np.array(self.rows) if self.rows else np.zeros((0, kernel.N_FULL_STATS))


def _master(scenario: Any, design: Any, point: Any, y0: list[float], work: Path,
            progress: Callable[[int, int], None], commands_from: str) -> tuple[LoopResult, int, float]:
    """Run the FMI master's loop (see the module docstring).

    Returns the run as the loop's result, the plant FMU's step count, and the largest difference between the
    controller FMU's commands and its Python twin's.

    The ``flow_estimated`` column comes from Python twins, as the loop fills it: on the measurement the design's
    estimator watches (fed the samples of t_{k+1}, as the loop feeds it); on the estimate the controller's twin
    (fed the samples of t_k, as the FMU is) gives its estimate, and its commands check the FMU's.
    """
    Ts = float(design.controller.sample_time)
    duration = scenario.duration
    n = int(round(duration / Ts))
    fs, ps = scenario.flow_sensor, scenario.pressure_sensor
    disturbances = [LoopDisturbance(kind=d.kind, start=d.start, end=d.end, value=d.value, sensor=d.sensor)
                    for d in scenario.disturbances]
    plant_changes = sorted((d.start, d.kind, d.value) for d in disturbances if d.kind in PLANT_DISTURBANCES)
    rngs = {"flow": np.random.default_rng(scenario.seed), "pressure": np.random.default_rng(scenario.seed + 1)}
    extra_rng = np.random.default_rng(scenario.seed + 2)
    names = ("t", "reference", "flow_true", "flow_measured", "pressure_measured", "flow_estimated", "command",
             "sleeve_position", "pump_pressure", "load_pressure", "status", "solve_time")
    cols = {name: np.full(n + 1, math.nan) for name in names}
    cols["t"][0], cols["reference"][0] = 0.0, scenario.reference.value(0.0)
    cols["command"][0], cols["status"][0] = point.command, 0
    # twins rebuilt from their files (a casadi solver does not copy), at the state the design was reset to
    monitor = None
    if design.estimator is not None and design.controller is design.law:
        monitor = block_from_dict(design.estimator.to_dict())
    twin = DelayedFeedback(block_from_dict(design.controller.to_dict()), y0)
    twin_gap = 0.0
    ctrl = plant = None
    steps = 0
    events: list[dict[str, Any]] = []
    try:
        ctrl = _Slave(work / "controller.fmu", "controller", duration, work)
        plant = _Slave(work / "plant.fmu", "plant", duration, work)
        cycles = _Cycles(plant)
        counts = {s: plant.integers((f"{prefix}_samples",))[0] for s, prefix in _SENSORS}
        y = np.array(y0, dtype=float)
        command = point.command
        t = 0.0
        change = 0
        for i in range(n):
            t_next = sample_instant(i + 1, Ts, fs, ps)
            r = scenario.reference.value(t_next)
            ctrl.set_reals({"reference_flow": r, "measured_flow": float(y[0]), "pump_pressure": float(y[1])}, t)
            plant.set_reals({"sleeve_command": command}, t)
            started = time.perf_counter()
            _call("the controller FMU's fmi2DoStep", t, ctrl.fmu.doStep, t, t_next - t)
            cols["solve_time"][i + 1] = time.perf_counter() - started  # the C's step, with FMPy's call around it
            sums = np.zeros(len(_SUMS))
            a = t
            while a < t_next - 1e-12 * Ts:
                while change < len(plant_changes) and plant_changes[change][0] <= a + 1e-12 * Ts:
                    _, kind, value = plant_changes[change]
                    plant.set_reals({_DISTURBANCE_INPUT[kind]: value}, a)
                    events.append({"t": a, "event": f"{kind} change", "value": value})
                    change += 1
                b = t_next
                if change < len(plant_changes) and plant_changes[change][0] < t_next:
                    b = plant_changes[change][0]
                try:
                    plant.fmu.doStep(a, b - a)
                except Exception as exc:  # noqa: BLE001 - FMPy's FMICallException: fmi2Discard or fmi2Error
                    try:
                        code = plant.fmu.getInteger([VR_STATUS])[0]
                        status = next((name for name, c in STATUS.items() if c == code), str(code))
                    except Exception:  # noqa: BLE001 - an instance that failed may refuse this too
                        status = "unknown"
                    raise CosimError(f"the plant FMU's fmi2DoStep from t = {a:g} to {b:g} s failed ("
                                     f"{' '.join(str(exc).split())}; plant status {status}, sleeve command "
                                     f"{command / MM:.6g} mm)") from None
                steps += 1
                advance = plant.reals(_SUMS)
                sums += advance
                cycles.after_advance(b, advance[0])
                a = b
            samples = {}
            for sensor, prefix in _SENSORS:
                count = plant.integers((f"{prefix}_samples",))[0]
                ts, filtered = plant.reals((f"{prefix}_sample_time", f"{prefix}_filtered"))
                new = count - counts[sensor]
                counts[sensor] = count
                params = fs if sensor == "flow" else ps
                # the sensor's readout of each new sample draws one number; the controller reads the last
                samples[sensor] = readout(params, np.full(new, ts), np.full(new, filtered), rngs[sensor])
            flow, pressure = read_samples(samples["flow"], samples["pressure"], disturbances, t, t_next, extra_rng)
            y = np.array([flow, pressure])
            new_command = float(ctrl.reals(("sleeve_command",))[0])
            if monitor is not None:
                cols["flow_estimated"][i + 1] = monitor.step(command, y)
            twin_command = twin.step(r, y)
            twin_gap = max(twin_gap, abs(twin_command - new_command))
            if commands_from == "python":
                new_command = twin_command
            if "estimate" in twin.info:
                cols["flow_estimated"][i + 1] = twin.info["estimate"]
            duration_k = sums[0]
            cols["t"][i + 1] = t_next
            cols["reference"][i + 1] = r
            cols["flow_true"][i + 1] = sums[1] / duration_k
            cols["flow_measured"][i + 1] = flow
            cols["pressure_measured"][i + 1] = pressure
            cols["command"][i + 1] = new_command
            cols["sleeve_position"][i + 1] = sums[4] / duration_k
            cols["pump_pressure"][i + 1] = sums[2] / duration_k
            cols["load_pressure"][i + 1] = sums[3] / duration_k
            cols["status"][i + 1] = ctrl.integers(("status",))[0]
            if not math.isfinite(new_command):
                raise CosimError(f"the controller FMU returned a non-finite command at t = {t_next:g} s")
            command = new_command
            t = t_next
            if progress is not None:
                progress(i + 1, n)
        table = cycles.table()
    finally:
        for slave in (ctrl, plant):
            if slave is not None:
                slave.close()
    for name in ("flow_true", "sleeve_position", "pump_pressure", "load_pressure"):
        cols[name][0] = cols[name][1]
    rate_limit = scenario.controller.rate_limit
    viol = constraint_violations(cols["command"], design.stroke, rate_limit, Ts)
    events.append({"t": duration, "event": "constraint check", "violations": viol})
    lo, hi = design.stroke
    return LoopResult(samples=cols, cycle_table=table, params=point.params, sample_time=Ts, stroke=(lo, hi),
                      rate_limit=rate_limit, events=events), steps, twin_gap


#: The timeseries columns the comparison reports (flow_estimated is NaN where no estimator runs).
COMPARED_COLUMNS = ("flow_true", "flow_measured", "pressure_measured", "command", "sleeve_position", "pump_pressure",
                    "load_pressure", "flow_estimated")


def _numbers(metrics: dict[str, Any]) -> dict[str, float | None]:
    """Return the metrics' numbers by name, the steps' and disturbances' as ``steps[0].rise_time_s`` and so on."""
    out: dict[str, float | None] = {}
    for key, value in metrics.items():
        if key in ("feedback_delay_samples", "cosim", "tuning", "limit") or key.startswith("solve_time"):
            continue  # the machine's wall time, not the run's
        if isinstance(value, bool):
            continue
        if value is None or isinstance(value, (int, float)):
            out[key] = None if value is None else float(value)
        elif key in ("steps", "disturbances") and isinstance(value, list):
            for i, row in enumerate(value):
                for name, number in row.items():
                    if number is None or (isinstance(number, (int, float)) and not isinstance(number, bool)):
                        out[f"{key}[{i}].{name}"] = None if number is None else float(number)
    return out


def compare_runs(cosim: ScenarioResult, reference: ScenarioResult) -> dict[str, Any]:
    """How a co-simulation's run differs from a ``pwmctl run`` of the same scenario.

    Returns ``{"metrics": {key: {"cosim", "run", "difference"}}, "timeseries": {column: largest absolute
    difference (SI)}, "max_relative_metric_difference": the largest |cosim - run| / max(|run|, 1e-12)}``, over the
    numeric metrics either holds (the steps' and disturbances' too; not the solve times, which time the machine). A
    metric one run has and the other has not (a settling time against "never", None) differs by infinity.
    """
    mine, theirs = _numbers(cosim.metrics), _numbers(reference.metrics)
    rows: dict[str, Any] = {}
    worst = 0.0
    for key in dict.fromkeys([*theirs, *mine]):
        a, b = mine.get(key), theirs.get(key)
        if (a is None) != (b is None) or key not in mine or key not in theirs:
            diff = math.inf
        elif a is None or (math.isnan(a) and math.isnan(b)):
            diff = 0.0
        else:
            diff = abs(a - b) if not (math.isnan(a) or math.isnan(b)) else math.inf
        if diff:
            worst = max(worst, diff / max(abs(b), 1e-12)) if b is not None and math.isfinite(diff) else math.inf
        rows[key] = {"cosim": a, "run": b, "difference": diff}
    series = {}
    for name in COMPARED_COLUMNS:
        x, y = cosim.loop.samples[name], reference.loop.samples[name]
        both = np.isfinite(x) & np.isfinite(y)
        if np.any(np.isfinite(x) != np.isfinite(y)):
            series[name] = math.inf
        else:
            series[name] = float(np.max(np.abs(x[both] - y[both]))) if both.any() else 0.0
    return {"metrics": rows, "timeseries": series, "max_relative_metric_difference": worst}
