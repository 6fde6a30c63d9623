"""A rig's logged record: the sleeve command, the turbine meter and the pump-pressure transducer (issue 16).

The record format is a CSV with a header, or a MATLAB v5 ``.mat`` file (one variable per column, read with
:func:`scipy.io.loadmat`), with the columns :data:`RECORD_COLUMNS` (the units are part of the names):

    time_s, sleeve_command_mm, load_flow_measured_lpm [, pump_pressure_measured_bar] [, valve_speed_rpm]

An empty field or NaN is a missing sample; a missing command holds the one before. A logger's own names map onto
these with ``columns={"time_s": "t", ...}`` (``--columns time_s=t,...`` on the command line). :func:`read_record`
checks what any use of a record needs (numbers, increasing time, values of the named units);
:func:`check_excitation` what identification needs on top (a long enough record whose command moves).
``pwmctl simulate --command`` writes records in this format (:mod:`pwmctl.rig.replay`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.output import RECORD_COLUMNS
from pwmctl.params import MM, ParameterError

REQUIRED = ("time_s", "sleeve_command_mm", "load_flow_measured_lpm")
#: (the largest plausible |median| in the column's unit, the unit a larger one suggests); and the smallest,
#: with the unit a smaller one suggests. A value outside says the column was logged in another unit.
_UNIT_GUESSES = {
    "sleeve_command_mm": ((100.0, "um"), (0.1, "m")),
    "load_flow_measured_lpm": ((500.0, "mL/min or cm^3/s"), (0.01, "m^3/s or L/s")),
    "pump_pressure_measured_bar": ((5000.0, "kPa or Pa"), (None, "")),
    "valve_speed_rpm": ((1e5, ""), (10.0, "rev/s or rad/s")),
}
#: Identification needs at least this long a record [s] and this many flow samples.
MIN_DURATION_S = 2.0
MIN_FLOW_SAMPLES = 100


class RecordError(ParameterError):
    """A record cannot be used; the message names the file, the line or column, the value and what is allowed."""


@dataclass(frozen=True, eq=False)
class Record:
    """A checked record, SI: NaN where a channel has no sample; None for a channel not logged."""

    source: str
    time: np.ndarray
    command: np.ndarray
    flow: np.ndarray
    pressure: np.ndarray | None = None
    valve_speed: np.ndarray | None = None

    @property
    def duration(self) -> float:
        """From the first sample to the last [s]."""
        return float(self.time[-1] - self.time[0])

    def summary(self) -> dict[str, Any]:
        """Return what the record holds, in display units: span, rates, missing samples, ranges."""
        out: dict[str, Any] = {"source": self.source, "samples": int(self.time.size),
                               "duration_s": self.duration, "start_s": float(self.time[0])}
        dt = np.diff(self.time)
        out["median_interval_ms"] = float(np.median(dt) * 1e3)
        out["uniform"] = bool(np.ptp(dt) <= 1e-6 * np.median(dt))
        for name, values in (("sleeve_command_mm", self.command), ("load_flow_measured_lpm", self.flow),
                             ("pump_pressure_measured_bar", self.pressure), ("valve_speed_rpm", self.valve_speed)):
            if values is None:
                continue
            scale = RECORD_COLUMNS[name][0]
            ok = np.isfinite(values)
            out[name] = {"samples": int(ok.sum()), "missing_fraction": float(1.0 - ok.mean()),
                         "min": float(np.min(values[ok]) / scale) if ok.any() else None,
                         "max": float(np.max(values[ok]) / scale) if ok.any() else None}
        return out


def parse_columns(text: str) -> dict[str, str]:
    """Return ``{record column: the file's name}`` from ``"time_s=t,load_flow_measured_lpm=Q"``."""
    out: dict[str, str] = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        name, sep, source = part.partition("=")
        name, source = name.strip(), source.strip()
        if not sep or not source:
            raise RecordError(f"--columns {text!r}: {part!r} must be NAME=SOURCE (a record column = the file's "
                              "column)")
        if name not in RECORD_COLUMNS:
            raise RecordError(f"--columns: {name!r} is not a record column (allowed: {', '.join(RECORD_COLUMNS)})")
        if name in out:
            raise RecordError(f"--columns: {name!r} is mapped twice")
        out[name] = source
    return out


def _float(text: str, file: str, where: str, column: str) -> float:
    """Return ``text`` as a number (NaN for an empty field), or say where it is not one."""
    text = text.strip()
    if text == "" or text.lower() == "nan":
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise RecordError(f"{file}: {where}, {column} = {text!r}: must be a number (or empty: no sample)") from None
    if math.isinf(value):
        raise RecordError(f"{file}: {where}, {column} = {text!r}: must be finite (or empty: no sample)")
    return value


def _read_csv(path: str | Path, file: str, wanted: set[str]) -> tuple[list[str], list[np.ndarray], list[int]]:
    """Return the header, the wanted columns as numbers, and each row's line number.

    The other columns are left as NaN: a logger's notes are not read.
    """
    from pwmctl.output import read_csv_table

    header, rows = read_csv_table(path, RecordError, not_text="; a record is a CSV or a MATLAB v5 .mat file")
    if not header:
        raise RecordError(f"{file}: empty; a record has a header ({', '.join(REQUIRED)} at least) and its rows")
    columns = [[] for _ in header]
    for line_no, fields in rows:
        for j, text in enumerate(fields):
            columns[j].append(_float(text, file, f"line {line_no}", header[j]) if header[j] in wanted else math.nan)
    return header, [np.array(c, dtype=float) for c in columns], [n for n, _ in rows]


def _read_mat(path: str | Path, file: str, wanted: set[str]) -> tuple[list[str], list[np.ndarray], list[int]]:
    """Return the file's numeric vectors (names, values) and the sample numbers; only the wanted are checked."""
    import scipy.io

    try:
        data = scipy.io.loadmat(str(path), squeeze_me=True)
    except Exception as e:  # noqa: BLE001 - scipy's reader raises IndexError, KeyError, ... on a damaged file
        raise RecordError(f"{file}: not a MATLAB v5 .mat file scipy can read ({e}); save it with "
                          "save(..., '-v7') or write a CSV") from None
    header, columns = [], []
    for name, value in data.items():
        if name.startswith("__"):
            continue
        arr = np.asarray(value)
        if arr.dtype.kind not in "fiub" or arr.ndim > 1:
            continue  # not a column: a struct, a string, a matrix
        header.append(name)
        columns.append(np.atleast_1d(arr).astype(float))
    used = [(n, c) for n, c in zip(header, columns, strict=True) if n in wanted]  # metadata (fs = 100) is not
    if len({c.size for _, c in used}) > 1:
        listing = ", ".join(f"{n} ({c.size})" for n, c in used)
        raise RecordError(f"{file}: its vectors differ in length ({listing}); a record's columns are one "
                          "sample each")
    for name, c in used:
        if np.isinf(c).any():
            raise RecordError(f"{file}: {name} holds an infinite value; NaN marks a missing sample")
    n = used[0][1].size if used else 0
    # The names it has, for the messages, then the used vectors: names that the record does not use read as NaN.
    return header, [c if n_ in wanted else np.full(n, math.nan) for n_, c in zip(header, columns, strict=True)], \
        list(range(1, n + 1))


def read_record(path: str | Path, columns: Mapping[str, str] | None = None) -> Record:
    """Read and check a record (see the module docstring).

    Parameters
    ----------
    path
        A ``.csv`` or a ``.mat`` file.
    columns
        ``{record column: the file's name for it}`` for the columns a logger names otherwise.

    Raises
    ------
    RecordError
        Naming the file, the line (CSV) or sample (.mat), the column, the value and what is allowed.

    """
    file = str(path)
    mapping = dict(columns or {})
    is_mat = str(path).lower().endswith(".mat")
    wanted = {mapping.get(name, name) for name in RECORD_COLUMNS}
    header, data, lines = _read_mat(path, file, wanted) if is_mat else _read_csv(path, file, wanted)
    where = (lambda i: f"sample {lines[i]}") if is_mat else (lambda i: f"line {lines[i]}")
    source_of = {name: mapping.get(name, name) for name in RECORD_COLUMNS}
    for name, source in mapping.items():
        if source not in header:
            raise RecordError(f"{file}: no column {source!r} (mapped to {name}); it has {', '.join(header)}")
    found: dict[str, np.ndarray] = {}
    for name, source in source_of.items():
        if source in header:
            found[name] = data[header.index(source)]
    for name in REQUIRED:
        if name not in found:
            raise RecordError(f"{file}: no {name} column (it has {', '.join(header) or 'none'}; a logger's own "
                              f"name maps with --columns {name}=NAME)")
    t = found["time_s"]
    if t.size < 2:
        raise RecordError(f"{file}: {t.size} sample(s); a record needs at least two")
    if np.isnan(t).any():
        i = int(np.nonzero(np.isnan(t))[0][0])
        raise RecordError(f"{file}: {where(i)}, {source_of['time_s']} is empty: every sample needs its time")
    back = np.nonzero(np.diff(t) <= 0)[0]
    if back.size:
        i = int(back[0]) + 1
        raise RecordError(f"{file}: {where(i)}, {source_of['time_s']} = {t[i]:g}: must be after {t[i - 1]:g} s "
                          "(time must increase)")
    dt = float(np.median(np.diff(t)))
    if dt >= 1.0:
        raise RecordError(f"{file}: {source_of['time_s']} steps by a median of {dt:g}: as seconds that is too slow "
                          "a logger for a 60 Hz PWM plant; are they milliseconds? (the column is in s)")
    x = found["sleeve_command_mm"].copy()
    if np.isnan(x[0]):
        raise RecordError(f"{file}: {where(0)}, {source_of['sleeve_command_mm']} is empty: the first sample "
                          "needs the command (later empty ones hold the one before)")
    for i in np.nonzero(np.isnan(x))[0]:
        x[i] = x[i - 1]
    found["sleeve_command_mm"] = x
    for name, ((high, big), (low, small)) in _UNIT_GUESSES.items():
        if name not in found:
            continue
        values = found[name][np.isfinite(found[name])]
        if values.size == 0:
            if name in REQUIRED:
                raise RecordError(f"{file}: {source_of[name]} has no sample at all")
            continue
        if float(np.max(np.abs(values))) > 1e300:  # no such reading; and the median of two would overflow
            raise RecordError(f"{file}: {source_of[name]} holds {float(np.max(np.abs(values))):g}: no "
                              f"{RECORD_COLUMNS[name][1]} is that large")
        typical = float(np.median(np.abs(values)))
        if typical > high and big:
            raise RecordError(f"{file}: {source_of[name]} has a median of {typical:g}: that looks like {big}, "
                              f"not the column's unit ({RECORD_COLUMNS[name][1]})")
        if low is not None and 0 < typical < low:
            raise RecordError(f"{file}: {source_of[name]} has a median of {typical:g}: that looks like {small}, "
                              f"not the column's unit ({RECORD_COLUMNS[name][1]})")
    if np.any(found["sleeve_command_mm"] < 0):
        i = int(np.nonzero(found["sleeve_command_mm"] < 0)[0][0])
        raise RecordError(f"{file}: {where(i)}, {source_of['sleeve_command_mm']} = "
                          f"{found['sleeve_command_mm'][i]:g}: a sleeve command is >= 0 mm")
    if "valve_speed_rpm" in found:
        v = found["valve_speed_rpm"]
        for i in np.nonzero(np.isnan(v))[0]:
            v[i] = v[i - 1] if i > 0 else math.nan
        if np.isnan(v).any() or np.any(v <= 0):
            i = int(np.nonzero(np.isnan(v) | (v <= 0))[0][0])
            raise RecordError(f"{file}: {where(i)}, {source_of['valve_speed_rpm']} = {v[i]:g}: must be > 0 rpm "
                              "(the first sample needs one; later empty ones hold the one before)")

    def si(name: str) -> np.ndarray | None:
        return found[name] * RECORD_COLUMNS[name][0] if name in found else None

    return Record(source=file, time=t, command=si("sleeve_command_mm"), flow=si("load_flow_measured_lpm"),
                  pressure=si("pump_pressure_measured_bar"), valve_speed=si("valve_speed_rpm"))


def check_excitation(record: Record, *, stroke: float, min_duration: float = MIN_DURATION_S,
                     min_flow_samples: int = MIN_FLOW_SAMPLES) -> None:
    """Refuse a record identification cannot use, saying why.

    Too short, too few flow samples, a command beyond the stroke, or one that does not move.

    Raises
    ------
    RecordError
        Saying what is missing and what would do.

    """
    file = record.source
    if record.duration < min_duration:
        raise RecordError(f"{file}: {record.duration:g} s long; identification needs at least {min_duration:g} s "
                          "(pwmctl experiment plans records of the right length)")
    n_flow = int(np.isfinite(record.flow).sum())
    if n_flow < min_flow_samples:
        raise RecordError(f"{file}: {n_flow} flow samples; identification needs at least {min_flow_samples}")
    if np.max(record.command) > stroke * (1 + 1e-9):
        raise RecordError(f"{file}: sleeve_command_mm reaches {np.max(record.command) / MM:g} mm, beyond the "
                          f"plant's stroke of {stroke / MM:g} mm (the wrong plant, or the wrong unit?)")
    spread = float(np.ptp(record.command))
    if spread < 0.01 * MM:
        raise RecordError(f"{file}: no excitation: sleeve_command_mm moves by only {spread / MM:.3g} mm over the "
                          "record; identification needs a command that moves (steps, PRBS or a multisine: pwmctl "
                          "experiment writes them)")
