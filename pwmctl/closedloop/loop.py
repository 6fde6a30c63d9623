"""The closed loop: a discrete controller, sampled sensors and the full switched plant.

Each sample interval [t_k, t_k+1) the sleeve command is held and the compiled full plant
(:func:`pwmctl.rig.kernel.integrate_full`) runs across it, split where a disturbance changes the plant. The
sensors (:class:`pwmctl.rig.sensors.SensorStream`) are fed the plant's load flow and pump pressure at its own steps,
exactly; the latest sample each took in the interval is what the controller reads at t_k+1 (NaN if it took none
or the scenario drops it). By default the interval is one PWM cycle, so the flow the controller sees is a
cycle-synchronous sample and the switching ripple does not alias into the loop.

The loop is controller-agnostic: ``controller.step(reference, y)`` and, when given, a monitoring estimator's
``step(command, y)``. Nothing here knows which kind either is.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pwmctl.params import BAR, LPM, MM, ParameterError, ValveParams
from pwmctl.rig import kernel
from pwmctl.rig.plant import plant_constants
from pwmctl.rig.sensors import FlowSensorParams, PressureSensorParams, SensorStream
from pwmctl.valve import integrator

#: Disturbance kinds that change the plant, and those that act on a sensor's samples.
PLANT_DISTURBANCES = ("needle", "pump_speed", "valve_speed")
SENSOR_DISTURBANCES = ("dropout", "outlier", "noise")


@dataclass(frozen=True)
class LoopDisturbance:
    """A disturbance: ``kind`` in PLANT_DISTURBANCES + SENSOR_DISTURBANCES; SI ``value``; [start, end] [s]."""

    kind: str
    start: float
    end: float
    value: float = 0.0
    sensor: str | None = None


@dataclass(frozen=True, eq=False)
class LoopResult:
    """A closed-loop run: per-sample series (SI), the plant's per-cycle table and the run's events.

    ``samples`` columns: t, reference, flow_true (mean over the interval that ends at t), flow_measured,
    pressure_measured, flow_estimated, command (issued at t), sleeve_position (mean over the interval),
    pump_pressure, load_pressure (means over the interval), status (bit flags), solve_time (s; NaN if none).
    """

    samples: dict[str, np.ndarray]
    cycle_table: np.ndarray
    params: ValveParams
    sample_time: float
    stroke: tuple[float, float]
    rate_limit: float
    events: list[dict[str, Any]] = field(default_factory=list)

    def columns(self) -> dict[str, np.ndarray]:
        """Return the series in display units, as written to ``timeseries.csv``."""
        s = self.samples
        return {"time_s": s["t"], "reference_lpm": s["reference"] / LPM, "load_flow_true_lpm": s["flow_true"] / LPM,
                "load_flow_measured_lpm": s["flow_measured"] / LPM,
                "load_flow_estimated_lpm": s["flow_estimated"] / LPM,
                "sleeve_command_mm": s["command"] / MM, "sleeve_position_mm": s["sleeve_position"] / MM,
                "pump_pressure_bar": s["pump_pressure"] / BAR, "load_pressure_bar": s["load_pressure"] / BAR,
                "pump_pressure_measured_bar": s["pressure_measured"] / BAR, "status": s["status"],
                "solve_time_ms": s["solve_time"] * 1e3}

    def write_csv(self, path: str) -> None:
        """Write :meth:`columns` as CSV (NaN where a value is missing)."""
        from pwmctl.output import write_columns_csv

        write_columns_csv(path, self.columns())


def _constants(params: ValveParams, needle: float | None, pump_speed: float | None,
               valve_speed: float | None) -> np.ndarray:
    p = params
    if needle is not None:
        p = dataclasses.replace(p, load=dataclasses.replace(p.load, needle_valve_area=needle))
    return plant_constants(p, valve_speed=valve_speed, pump_speed=pump_speed)


def _check_disturbances(params: ValveParams, disturbances: Sequence[LoopDisturbance]) -> None:
    for i, d in enumerate(disturbances):
        where = f"disturbances[{i}]"
        if d.kind not in PLANT_DISTURBANCES + SENSOR_DISTURBANCES:
            raise ParameterError(f"{where}.kind = {d.kind!r}: must be one of "
                                 f"{', '.join(PLANT_DISTURBANCES + SENSOR_DISTURBANCES)}")
        if d.kind == "needle" and params.load is None:
            raise ParameterError(f"{where}: a needle-valve change needs a plant with a load line (load.*)")
        if d.kind == "pump_speed" and params.drive is None:
            raise ParameterError(f"{where}: a pump-speed change needs a pump drive (drive.*)")
        if d.kind in SENSOR_DISTURBANCES and d.sensor not in ("flow", "pressure"):
            raise ParameterError(f"{where}.sensor = {d.sensor!r}: must be 'flow' or 'pressure'")


def sample_instant(k: int, sample_time: float, flow_sensor: FlowSensorParams,
                   pressure_sensor: PressureSensorParams) -> float:
    """Return the loop's sample instant ``t_k = k Ts``, snapped onto a sensor's sample grid where it coincides."""
    t_next = k * sample_time
    for rate in (flow_sensor.sample_rate, pressure_sensor.sample_rate):
        k_sample = round(t_next * rate)  # snap onto a sensor's sample grid where it coincides
        if abs(t_next * rate - k_sample) < 1e-9:
            t_next = k_sample / rate
            break
    return t_next


def read_samples(mf: Any, mp: Any, disturbances: Sequence[LoopDisturbance], interval_start: float, t_next: float,
                 extra_rng: np.random.Generator) -> tuple[float, float]:
    """Return the (flow, pressure) samples the controller reads at ``t_next``.

    Each stream's latest, with the sensor disturbances (dropout, outlier, extra noise) applied; NaN where a
    stream took none.

    Parameters
    ----------
    mf, mp
        The flow and pressure streams' :class:`pwmctl.rig.sensors.Measurement` over the interval.
    disturbances
        The run's disturbances (the plant's are skipped).
    interval_start, t_next
        The interval (interval_start, t_next] whose samples are read.
    extra_rng
        The extra noise's generator (seed + 2), drawn from in the loop's order.

    """
    flow = float(mf.value[-1]) if len(mf) else math.nan
    pressure = float(mp.value[-1]) if len(mp) else math.nan
    for d in disturbances:
        if d.kind not in SENSOR_DISTURBANCES:
            continue
        ts = (mf.t[-1] if len(mf) else math.nan) if d.sensor == "flow" else (mp.t[-1] if len(mp) else math.nan)
        if d.kind == "dropout" and d.start <= ts < d.end:
            flow, pressure = (math.nan, pressure) if d.sensor == "flow" else (flow, math.nan)
        elif d.kind == "outlier" and interval_start < d.start <= t_next:  # the sample read for this interval
            if d.sensor == "flow":
                flow += d.value
            else:
                pressure += d.value
        elif d.kind == "noise" and d.start <= ts < d.end:
            extra = float(extra_rng.normal(0.0, d.value))
            if d.sensor == "flow":
                flow += extra
            else:
                pressure += extra
    return flow, pressure


def constraint_violations(command: np.ndarray, stroke: tuple[float, float], rate_limit: float,
                          sample_time: float) -> int:
    """Count the samples whose command leaves the stroke or moves faster than ``rate_limit`` [m/s]."""
    lo, hi = stroke
    tol = 1e-9 * max(abs(hi), 1.0) if math.isfinite(hi) else 0.0
    du = np.abs(np.diff(command))
    return int(np.sum((command < lo - tol) | (command > hi + tol))
               + np.sum(du > rate_limit * sample_time * (1 + 1e-9) + 1e-15))


def run_loop(params: ValveParams, controller: Any, reference: Callable[[float], float], duration: float, *,
             state: np.ndarray, command: float, flow_sensor: FlowSensorParams, pressure_sensor: PressureSensorParams,
             disturbances: Sequence[LoopDisturbance] = (), seed: int = 0, estimator: Any = None,
             stroke: tuple[float, float] | None = None, rate_limit: float = math.inf, rtol: float = 1e-2,
             max_steps: int = 10**8, progress: Callable[[int, int], None] | None = None) -> LoopResult:
    """Run ``controller`` in closed loop with the full plant from ``state`` at t = 0 for ``duration`` seconds.

    Parameters
    ----------
    params
        The plant (extensions on: sleeve, load line, pump drive).
    controller
        A :class:`controllers.base.Block`, reset by the caller at ``command``.
    reference
        r(t) [m^3/s].
    duration
        Length of the run [s]; a whole number of sample times.
    state
        Full-plant state at t = 0, at the start of a PWM cycle.
    command
        Sleeve command held before t = 0 [m].
    flow_sensor, pressure_sensor
        The turbine meter on the load flow and the transducer on the pump pressure.
    disturbances
        Plant and sensor disturbances.
    seed
        Seeds the sensor noise (flow: seed, pressure: seed + 1, extra noise: seed + 2).
    estimator
        Optional block run alongside for monitoring (``step(command, y)``), when the controller itself does
        not run on an estimate.
    stroke, rate_limit
        The actuator's limits [m], [m/s], used only to count violations in ``events``.
    rtol, max_steps
        The plant integrator's relative tolerance and step budget per interval.
    progress
        Called with (samples done, total).

    """
    Ts = float(controller.sample_time)
    n = int(round(duration / Ts)) if math.isfinite(duration) else 0
    if not (duration > 0 and n >= 1 and abs(duration / Ts - n) <= 1e-6 * n):
        raise ParameterError(f"duration = {duration!r} s: must be a whole number of sample times ({Ts:g} s)")
    _check_disturbances(params, disturbances)
    st = np.array(state, dtype=float)
    plant_changes = sorted((d.start, d.kind, d.value) for d in disturbances if d.kind in PLANT_DISTURBANCES)
    regime: dict[str, float | None] = {"needle": None, "pump_speed": None, "valve_speed": None}
    k = _constants(params, None, None, None)
    flow_stream = SensorStream(flow_sensor, seed, t_start=0.0)
    pressure_stream = SensorStream(pressure_sensor, seed + 1, t_start=0.0)
    extra_rng = np.random.default_rng(seed + 2)
    cols = {name: np.full(n + 1, math.nan) for name in ("t", "reference", "flow_true", "flow_measured",
                                                        "pressure_measured", "flow_estimated", "command",
                                                        "sleeve_position", "pump_pressure", "load_pressure",
                                                        "status", "solve_time")}
    cols["t"][0] = 0.0
    cols["reference"][0] = reference(0.0)
    cols["command"][0] = command
    cols["status"][0] = 0
    tables = []
    events: list[dict[str, Any]] = []
    last_flow = last_pressure = math.nan
    xc = command
    t = 0.0
    change = 0
    for i in range(n):
        t_next = sample_instant(i + 1, Ts, flow_sensor, pressure_sensor)
        interval_start = t
        segments_t, segments_q, segments_p = [], [], []
        vol = dur = int_p = int_pl = int_x = 0.0
        while t < t_next - 1e-12 * Ts:
            while change < len(plant_changes) and plant_changes[change][0] <= t + 1e-12 * Ts:
                _, kind, value = plant_changes[change]
                regime[kind] = value
                k = _constants(params, regime["needle"], regime["pump_speed"], regime["valve_speed"])
                events.append({"t": t, "event": f"{kind} change", "value": value})
                change += 1
            t_end = t_next
            if change < len(plant_changes) and plant_changes[change][0] < t_next:
                t_end = plant_changes[change][0]
            cycles = (t_end - t) * k[kernel.VALVE_SPEED] * k[kernel.CYCLES_PER_REV] / (2 * math.pi)
            capacity = int(600 * (cycles + 2))
            while True:
                status, end, table, rec, nrec = kernel.integrate_full(st, t, t_end, xc, k, rtol, 1.0, capacity,
                                                                  max_steps)
                if status != integrator.RECORD_FULL:
                    break
                capacity *= 2
            if status != integrator.OK:
                from pwmctl.valve.simulate import _STATUS_TEXT, SimulationError

                raise SimulationError(f"{_STATUS_TEXT[status]} (closed loop, t = {t:g} to {t_end:g} s)")
            tables.append(table)
            first = 0 if not segments_t and i == 0 else 1
            segments_t.append(rec[first:nrec, kernel.R_T])
            segments_q.append(rec[first:nrec, kernel.R_Q])
            segments_p.append(rec[first:nrec, kernel.R_P])
            d = table[:, kernel.F_DURATION].sum()
            vol += table[:, kernel.F_LOAD_VOLUME].sum()
            int_p += table[:, kernel.F_INT_P].sum()
            int_pl += table[:, kernel.F_INT_PLOAD].sum()
            int_x += table[:, kernel.F_INT_X].sum()
            dur += d
            st = end
            t = t_end
        if i == 0:
            tt, qq, pp = np.concatenate(segments_t), np.concatenate(segments_q), np.concatenate(segments_p)
        else:  # a chunk starts with the previous chunk's last point
            tt = np.concatenate([[flow_stream.t_last], *segments_t])
            qq = np.concatenate([[flow_stream.signal_last], *segments_q])
            pp = np.concatenate([[pressure_stream.signal_last], *segments_p])
        mf = flow_stream.advance(tt, qq)
        mp = pressure_stream.advance(tt, pp)
        flow, pressure = read_samples(mf, mp, disturbances, interval_start, t_next, extra_rng)
        last_flow, last_pressure = flow, pressure
        y = np.array([last_flow, last_pressure])
        r = reference(t_next)
        if estimator is not None:
            cols["flow_estimated"][i + 1] = estimator.step(xc, y)
        new_command = controller.step(r, y)
        info = controller.info
        if "estimate" in info:
            cols["flow_estimated"][i + 1] = info["estimate"]
        cols["solve_time"][i + 1] = info.get("solve_time_s", math.nan)
        cols["t"][i + 1] = t_next
        cols["reference"][i + 1] = r
        cols["flow_true"][i + 1] = vol / dur
        cols["flow_measured"][i + 1] = flow
        cols["pressure_measured"][i + 1] = pressure
        cols["command"][i + 1] = new_command
        cols["sleeve_position"][i + 1] = int_x / dur
        cols["pump_pressure"][i + 1] = int_p / dur
        cols["load_pressure"][i + 1] = int_pl / dur
        cols["status"][i + 1] = controller.status
        if not math.isfinite(new_command):
            raise ParameterError(f"the controller returned a non-finite command at t = {t_next:g} s")
        xc = new_command
        if progress is not None:
            progress(i + 1, n)
    # Sample 0 has no interval behind it: give it the first interval's means.
    for name in ("flow_true", "sleeve_position", "pump_pressure", "load_pressure"):
        cols[name][0] = cols[name][1]
    lo, hi = stroke if stroke is not None else (-math.inf, math.inf)
    viol = constraint_violations(cols["command"], (lo, hi), rate_limit, Ts)
    events.append({"t": duration, "event": "constraint check", "violations": viol})
    return LoopResult(samples=cols, cycle_table=np.concatenate(tables), params=params, sample_time=Ts,
                      stroke=(lo, hi), rate_limit=rate_limit, events=events)
