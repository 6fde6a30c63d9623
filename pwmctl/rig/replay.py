"""Replay a command history on the full switched plant, open loop, through the sensor models.

A command file is what a rig's logger or test sequencer holds: a CSV with a header and one row per change::

    time_s, sleeve_command_mm [, valve_speed_rpm] [, pump_speed_rpm] [, needle_valve_area_mm2]

Each row's values are held from its time until the next row's; the last row's time ends the run. An empty field
of an optional column holds that column's previous value (the preset's on the first row). The run starts at the
first row's time, from the plant's periodic steady state at the first row's values (or from rest), and the sensors
(:mod:`pwmctl.rig.sensors`) sample the load flow and the pump pressure on their own clocks, as a logger would:
:func:`replay_commands` returns both the record a logger would write (:data:`RECORD_COLUMNS`, an empty field
where a channel took no sample) and the true signals at the same instants.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.output import RECORD_COLUMNS
from pwmctl.params import BAR, LPM, MM, RPM, ParameterError, ValveParams
from pwmctl.rig import kernel
from pwmctl.rig.plant import initial_state, periodic_full, plant_constants
from pwmctl.rig.sensors import FlowSensorParams, PressureSensorParams, SensorStream
from pwmctl.valve import integrator

#: The columns a command file may have: (SI scale, what it is). The first two are required.
COMMAND_COLUMNS = {
    "time_s": (1.0, "time [s], strictly increasing"),
    "sleeve_command_mm": (MM, "sleeve position command [mm], within the stroke"),
    "valve_speed_rpm": (RPM, "valve shaft speed [rpm]"),
    "pump_speed_rpm": (RPM, "pump shaft speed [rpm]"),
    "needle_valve_area_mm2": (1e-6, "needle valve opening [mm^2]"),
}
REQUIRED_COLUMNS = ("time_s", "sleeve_command_mm")
#: The longest command history replayed [s of plant time]: about a minute and a half of computing on one core.
MAX_REPLAY_S = 600.0
#: The most samples a replay's two sensors may take together (about 80 MB of record).
MAX_RECORD_SAMPLES = 5_000_000


class CommandFileError(ParameterError):
    """A command file cannot be replayed; the message names the file, the row or column and what is allowed."""


@dataclass(frozen=True, eq=False)
class CommandHistory:
    """A checked command history (SI): times and the values held from each; None for a column not given."""

    source: str
    time: np.ndarray
    sleeve_command: np.ndarray
    valve_speed: np.ndarray | None = None
    pump_speed: np.ndarray | None = None
    needle_area: np.ndarray | None = None

    @property
    def duration(self) -> float:
        """From the first row's time to the last's [s]."""
        return float(self.time[-1] - self.time[0])


def _field_range(group: Any, name: str) -> tuple[float, float]:
    """Return the [low, high] range (SI) a parameter's field allows, its open ends nudged inward."""
    meta = next(f.metadata for f in dataclasses.fields(group) if f.name == name)
    low, high = float(meta["low"]), float(meta["high"])
    if meta.get("low_open"):
        low = math.nextafter(low, math.inf)
    if meta.get("high_open"):
        high = math.nextafter(high, -math.inf)
    return low, high


def _number(text: str, file: str, row: int, column: str) -> float:
    """Return ``text`` as a finite number, or say which line and column it is not one in."""
    try:
        value = float(text)
    except ValueError:
        raise CommandFileError(f"{file}: line {row}, {column} = {text!r}: must be a number") from None
    if not math.isfinite(value):
        raise CommandFileError(f"{file}: line {row}, {column} = {text!r}: must be a finite number")
    return value


def read_command_history(path: str | Path, params: ValveParams) -> CommandHistory:
    """Read and check a command file (see the module docstring) for the plant ``params``.

    Raises
    ------
    CommandFileError
        Naming the file, the line (the file's own: header and comments counted) or the column, the value and
        what is allowed.

    """
    from pwmctl.output import read_csv_table

    file = str(path)
    header, rows = read_csv_table(path, CommandFileError)
    if not header:
        raise CommandFileError(f"{file}: empty; a command file has a header ({', '.join(REQUIRED_COLUMNS)}, "
                               "and optionally " + ", ".join(c for c in COMMAND_COLUMNS if c not in
                                                            REQUIRED_COLUMNS) + ") and at least two rows")
    for name in header:
        if name not in COMMAND_COLUMNS:
            raise CommandFileError(f"{file}: column {name!r} is not one a command file has (allowed: "
                                   f"{', '.join(COMMAND_COLUMNS)}; units are part of the name)")
        if header.count(name) > 1:
            raise CommandFileError(f"{file}: column {name!r} appears {header.count(name)} times")
    for name in REQUIRED_COLUMNS:
        if name not in header:
            raise CommandFileError(f"{file}: no {name} column (the header has {', '.join(header) or 'nothing'}; "
                                   f"required: {', '.join(REQUIRED_COLUMNS)})")
    if len(rows) < 2:
        raise CommandFileError(f"{file}: {len(rows)} row(s) after the header; a command file needs at least "
                               "two (the last row's time ends the run)")
    if params.drive is not None and params.drive.valve_on_pump_shaft and "valve_speed_rpm" in header:
        raise CommandFileError(f"{file}: column 'valve_speed_rpm': this plant's valve is on the pump shaft "
                               "(drive.valve_on_pump_shaft = 1); give pump_speed_rpm instead")
    if "pump_speed_rpm" in header and params.drive is None:
        raise CommandFileError(f"{file}: column 'pump_speed_rpm': this plant has a constant pump flow (no drive.*); "
                               "the omara-rig preset has a pump drive")
    if "needle_valve_area_mm2" in header and params.load is None:
        raise CommandFileError(f"{file}: column 'needle_valve_area_mm2': this plant has no load line (load.*)")
    stroke = params.full_stroke
    # The ranges the plant's own parameters allow (a row's speed or needle becomes one of them).
    limits = {"sleeve_command_mm": (0.0, stroke),
              "valve_speed_rpm": _field_range(params.operating, "shaft_speed"),
              "pump_speed_rpm": _field_range(params.drive, "pump_speed") if params.drive else (0.0, 0.0),
              "needle_valve_area_mm2": _field_range(params.load, "needle_valve_area") if params.load else (0.0, 0.0)}
    values: dict[str, list[float]] = {name: [] for name in header}
    for line_no, fields in rows:
        for name, text in zip(header, fields, strict=True):
            text = text.strip()
            scale = COMMAND_COLUMNS[name][0]
            if text == "" or text.lower() == "nan":
                if name in REQUIRED_COLUMNS:
                    raise CommandFileError(f"{file}: line {line_no}, {name} is empty: every row needs one")
                values[name].append(values[name][-1] if values[name] else math.nan)
                continue
            value = _number(text, file, line_no, name) * scale
            if name == "time_s" and values[name] and not value > values[name][-1]:
                raise CommandFileError(f"{file}: line {line_no}, time_s = {text}: must be after the row before's "
                                       f"{values[name][-1]:g} s (time must increase)")
            if name in limits:
                lo, hi = limits[name]
                if not lo <= value <= hi:
                    raise CommandFileError(f"{file}: line {line_no}, {name} = {text}: must be in [{lo / scale:g}, "
                                           f"{hi / scale:g}] ({COMMAND_COLUMNS[name][1]})")
            values[name].append(value)
    time = np.array(values["time_s"])
    if time[-1] - time[0] > MAX_REPLAY_S:
        raise CommandFileError(f"{file}: the rows span {time[-1] - time[0]:g} s; a replay may span at most "
                               f"{MAX_REPLAY_S:g} s of plant time (split the file)")

    def column(name: str) -> np.ndarray | None:
        return np.array(values[name]) if name in values else None

    return CommandHistory(source=file, time=time, sleeve_command=np.array(values["sleeve_command_mm"]),
                          valve_speed=column("valve_speed_rpm"), pump_speed=column("pump_speed_rpm"),
                          needle_area=column("needle_valve_area_mm2"))


@dataclass(frozen=True, eq=False)
class ReplayResult:
    """A replayed command history: the logger's record and the true signals at its instants (SI inside).

    ``measured`` and ``true`` are keyed by column name in display units (:meth:`write_measured`,
    :meth:`write_true`). ``volume_balance_error`` is the run's relative volume error (pumped against leaked,
    delivered and stored).
    """

    history: CommandHistory
    measured: dict[str, np.ndarray]
    true: dict[str, np.ndarray]
    volume_balance_error: float
    params: ValveParams

    def write_measured(self, path: str | Path) -> None:
        """Write the logger's record (``measured.csv``): NaN written as an empty field (a missing sample)."""
        from pwmctl.output import write_columns_csv

        write_columns_csv(path, self.measured, exact=True, empty_nan=True)

    def write_true(self, path: str | Path) -> None:
        """Write the true signals at the record's instants (``timeseries.csv``)."""
        from pwmctl.output import write_columns_csv

        write_columns_csv(path, self.true, exact=True)

    def summary(self) -> dict[str, Any]:
        """Return counts and ranges, in display units."""
        m = self.measured
        flow = m["load_flow_measured_lpm"]
        pressure = m["pump_pressure_measured_bar"]
        return {"source": self.history.source, "rows": int(self.history.time.size),
                "duration_s": self.history.duration, "records": int(m["time_s"].size),
                "flow_samples": int(np.isfinite(flow).sum()), "pressure_samples": int(np.isfinite(pressure).sum()),
                "mean_load_flow_lpm": float(np.mean(self.true["load_flow_lpm"])),
                "mean_load_pressure_bar": float(np.mean(self.true["load_pressure_bar"])),
                "volume_balance_error": self.volume_balance_error}


def _regime(params: ValveParams, history: CommandHistory, i: int) -> tuple[ValveParams, np.ndarray]:
    """Return the plant of row ``i`` (its needle) and its kernel constants (its speeds); NaN holds the preset's."""

    def value(arr: np.ndarray | None) -> float | None:
        return None if arr is None or math.isnan(arr[i]) else float(arr[i])

    p = params
    needle = value(history.needle_area)
    if needle is not None:
        p = dataclasses.replace(p, load=dataclasses.replace(p.load, needle_valve_area=needle))
    return p, plant_constants(p, valve_speed=value(history.valve_speed), pump_speed=value(history.pump_speed))


def _row_changes(history: CommandHistory, i: int) -> bool:
    """Return whether row ``i`` holds anything other than row ``i - 1`` did."""
    for arr in (history.sleeve_command, history.valve_speed, history.pump_speed, history.needle_area):
        if arr is not None and not (arr[i] == arr[i - 1] or (math.isnan(arr[i]) and math.isnan(arr[i - 1]))):
            return True
    return False


def _start_state(params: ValveParams, history: CommandHistory, start: str) -> np.ndarray:
    p, _ = _regime(params, history, 0)
    x0 = float(history.sleeve_command[0])
    if start == "rest":
        st = initial_state(p)
        st[kernel.S_X] = x0 if p.sleeve is None else st[kernel.S_X]
        return st
    p = p.with_operating(sleeve_factor=2.0 * x0 / p.geometry.diamond_diagonal)
    speeds = {}
    for name, arr in (("valve_speed", history.valve_speed), ("pump_speed", history.pump_speed)):
        if arr is not None and not math.isnan(arr[0]):
            speeds[name] = float(arr[0])
    if "valve_speed" in speeds:
        p = p.with_operating(shaft_speed=speeds["valve_speed"])
    if "pump_speed" in speeds:
        p = dataclasses.replace(p, drive=dataclasses.replace(p.drive, pump_speed=speeds["pump_speed"]))
    return periodic_full(p, with_state=True)["state"]


def replay_commands(params: ValveParams, history: CommandHistory, *, flow_sensor: FlowSensorParams,
                    pressure_sensor: PressureSensorParams, seed: int = 0, start: str = "periodic",
                    rtol: float = 1e-2, max_steps: int = 10**8) -> ReplayResult:
    """Run the full plant open loop on ``history`` and sample it through the two sensors.

    Parameters
    ----------
    params
        The plant (the omara-rig preset or one like it: sleeve, load line and pump drive).
    history
        From :func:`read_command_history`.
    flow_sensor, pressure_sensor
        The turbine meter on the load flow and the transducer on the pump pressure, with their sample rates.
    seed
        Seeds the sensors' noise (flow: seed, pressure: seed + 1).
    start
        ``"periodic"``: the periodic steady state at the first row's values; ``"rest"``: from rest.
    rtol, max_steps
        The integrator's tolerance and its step budget per row.

    """
    if start not in ("periodic", "rest"):
        raise ParameterError(f"start = {start!r}: must be 'periodic' or 'rest'")
    if params.load is None or params.sleeve is None:
        raise ParameterError("a command replay needs the full plant (a sleeve and a load line: the omara-rig "
                             "preset)")
    from pwmctl.valve.simulate import _STATUS_TEXT, SimulationError

    samples = history.duration * (flow_sensor.sample_rate + pressure_sensor.sample_rate)
    if samples > MAX_RECORD_SAMPLES:
        raise ParameterError(f"sensors.flow.sample_rate_hz = {flow_sensor.sample_rate:g} and "
                             f"sensors.pressure.sample_rate_hz = {pressure_sensor.sample_rate:g} over "
                             f"{history.source}'s {history.duration:g} s take {samples:.3g} samples; a replay takes at "
                             f"most {MAX_RECORD_SAMPLES:.0e} (lower a rate or split the file)")
    t0 = float(history.time[0])
    times = history.time - t0  # the plant runs from 0 (a PWM cycle starts there); the record keeps the file's
    st = _start_state(params, history, start)
    flow_stream = SensorStream(flow_sensor, seed, t_start=0.0)
    pressure_stream: SensorStream | None = None  # made with the first chunk (its high-pass start needs it)
    flow_t, flow_v, press_t, press_v = [], [], [], []
    chunks = []  # each interval's step-end records, for the true signals at the sample instants
    pumped = out = 0.0
    first_p = float(st[kernel.S_P])
    first_va, first_vb = float(st[kernel.S_VA]), float(st[kernel.S_VB])
    last = None
    hold_start: list[float] = []
    hold_speed: list[float] = []
    # A logger's file repeats a command at every sample: a row that changes nothing extends the hold before it.
    changes = [0] + [i for i in range(1, times.size - 1) if _row_changes(history, i)] + [times.size - 1]
    for i, j in zip(changes[:-1], changes[1:], strict=True):
        _, k = _regime(params, history, i)
        a, b = float(times[i]), float(times[j])
        xc = float(history.sleeve_command[i])
        cycles = (b - a) * k[kernel.VALVE_SPEED] * k[kernel.CYCLES_PER_REV] / (2 * math.pi)
        capacity = int(600 * (cycles + 2))
        while True:
            status, end, table, rec, nrec = kernel.integrate_full(st, a, b, xc, k, rtol, 1.0, capacity, max_steps)
            if status != integrator.RECORD_FULL:
                break
            capacity *= 2
        if status != integrator.OK:
            raise SimulationError(f"{_STATUS_TEXT[status]} (command replay of {history.source}, "
                                  f"t = {a + t0:g} to {b + t0:g} s)")
        rec = rec[:nrec].copy()
        rec[-1, kernel.R_T] = b  # the kernel's last step may end an ulp short of b: a sample at b is taken
        if rec.shape[0] > 2 and rec[-2, kernel.R_T] >= b:  # a step before it ended at b already (or an ulp past)
            rec = np.delete(rec, -2, axis=0)
        if last is not None:  # a chunk starts with the previous chunk's last point
            rec = np.vstack([last, rec[1:]])
        last = rec[-1].copy()
        tt = rec[:, kernel.R_T]
        if pressure_stream is None:
            # From the periodic state the transducer has been running for many of its high-pass time constants:
            # its output starts at the signal less its mean (the first cycle's), not at 0 (switched on just now).
            highpass = 0.0
            if start == "periodic" and pressure_sensor.highpass_time_constant > 0 and table.shape[0]:
                highpass = float(rec[0, kernel.R_P] - table[0, kernel.F_INT_P] / table[0, kernel.F_DURATION])
            pressure_stream = SensorStream(pressure_sensor, seed + 1, t_start=0.0, initial_highpass=highpass)
        hold_start.append(a)
        hold_speed.append(float(k[kernel.VALVE_SPEED]))
        mf = flow_stream.advance(tt, rec[:, kernel.R_Q])
        mp = pressure_stream.advance(tt, rec[:, kernel.R_P])
        flow_t.append(mf.t)
        flow_v.append(mf.value)
        press_t.append(mp.t)
        press_v.append(mp.value)
        chunks.append(rec)
        pumped += table[:, kernel.F_PUMP_VOLUME].sum()
        out += table[:, kernel.F_LEAK_VOLUME].sum() + table[:, kernel.F_VALVE_VOLUME].sum() + \
            table[:, kernel.F_LOAD_VOLUME].sum()
        st = end
    stored = params.circuit.compliance * (st[kernel.S_P] - first_p) + (st[kernel.S_VA] - first_va) + \
        (st[kernel.S_VB] - first_vb)
    balance = float((pumped - out - stored) / pumped) if pumped > 0 else 0.0
    ft, fv = np.concatenate(flow_t), np.concatenate(flow_v)
    pt, pv = np.concatenate(press_t), np.concatenate(press_v)
    instants = np.union1d(ft, pt)
    flow = np.full(instants.size, math.nan)
    flow[np.searchsorted(instants, ft)] = fv
    pressure = np.full(instants.size, math.nan)
    pressure[np.searchsorted(instants, pt)] = pv
    row = np.clip(np.searchsorted(times, instants, side="right") - 1, 0, times.size - 1)
    command = history.sleeve_command[row]
    # The valve's speed in force at each instant, as the plant ran it (a pump-shaft valve turns with the pump).
    hold = np.clip(np.searchsorted(np.array(hold_start), instants, side="right") - 1, 0, len(hold_start) - 1)
    speed = np.array(hold_speed)[hold]
    records = np.vstack(chunks)
    keep = np.concatenate([[True], np.diff(records[:, kernel.R_T]) > 0])  # the chunks' shared points once
    records = records[keep]

    def at(column: int) -> np.ndarray:
        return np.interp(instants, records[:, kernel.R_T], records[:, column])

    si = {"time_s": instants + t0, "sleeve_command_mm": command, "load_flow_measured_lpm": flow,
          "pump_pressure_measured_bar": pressure, "valve_speed_rpm": speed}
    measured = {name: si[name] / scale for name, (scale, _) in RECORD_COLUMNS.items()}  # the record format's units
    true = {"time_s": instants + t0, "sleeve_command_mm": command / MM, "sleeve_position_mm": at(kernel.R_X) / MM,
            "load_flow_lpm": at(kernel.R_Q) / LPM, "pump_pressure_bar": at(kernel.R_P) / BAR,
            "load_pressure_bar": at(kernel.R_PLOAD) / BAR}
    return ReplayResult(history=history, measured=measured, true=true, volume_balance_error=balance, params=params)


def sensor_overrides(overrides: Sequence[tuple[str, Any]]) -> tuple[list[tuple[str, Any]], FlowSensorParams,
                                                                     PressureSensorParams]:
    """Split ``--set`` pairs into the plant's and the sensors'; return the plant's and the two sensors.

    A sensor's pair is ``sensors.flow.<name>`` or ``sensors.pressure.<name>``, with the display names of
    :class:`FlowSensorParams` and :class:`PressureSensorParams` fields.

    Raises
    ------
    ParameterError
        For an unknown sensor or field, or a value outside its range, naming the key as given.

    """
    from pwmctl.params import UNITS, display_name

    sensors: dict[str, Any] = {"flow": FlowSensorParams(), "pressure": PressureSensorParams()}
    plant = []
    for key, value in overrides:
        if not key.startswith("sensors."):
            plant.append((key, value))
            continue
        _, sensor, name = (key.split(".", 2) + ["", ""])[:3]
        if sensor not in sensors:
            raise ParameterError(f"--set {key}: no sensor {sensor!r} (sensors.flow.<name> or "
                                 "sensors.pressure.<name>)")
        fields = {display_name(f.name, f.metadata["unit"]): f for f in dataclasses.fields(sensors[sensor])
                  if "unit" in f.metadata}
        if name not in fields:
            raise ParameterError(f"--set {key}: sensors.{sensor} has no {name!r} (allowed: {', '.join(fields)})")
        fld = fields[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"--set {key} = {value!r}: must be a number")
        try:
            sensors[sensor] = dataclasses.replace(sensors[sensor], **{fld.name: value * UNITS[fld.metadata["unit"]][1]})
        except ParameterError as e:
            raise ParameterError(f"--set {key} = {value!r}: {e}") from None
    return plant, sensors["flow"], sensors["pressure"]
