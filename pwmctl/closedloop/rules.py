"""The checking of scenario values: rules with units and ranges, and the one error every problem raises.

A :class:`_Rule` says what one key may hold (its display unit and scale to SI, its range, a choice or a name);
the schema (:mod:`pwmctl.closedloop.scenario`) attaches one to each field, and the reader
(:mod:`pwmctl.closedloop.scenario_file`) checks every value against it, so that a message names the key, the value
as given and the real range.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pwmctl.output import path_problem
from pwmctl.params import (
    UNITS,
    ParameterError,
    _range_text,
    display_name,
)
from pwmctl.rig.sensors import PUMP_PRESSURE_TRANSDUCER, TURBINE_FLOW_METER

if sys.version_info >= (3, 11):
    pass
else:  # pragma: no cover - python 3.10
    pass


class ScenarioError(ParameterError):
    """A scenario is invalid; the message names the file, the dotted key, the bad value and what is allowed."""


# --- message formatting ----------------------------------------------------------------------------------------

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _key(parts: Sequence[str | int]) -> str:
    """Dotted TOML key of a path: ``plant.set."load.accumulator_volume_cc"``, ``reference.steps[1].at_s``."""
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            name = part if _BARE_KEY.fullmatch(part) else json.dumps(part, ensure_ascii=False)
            out += f".{name}" if out else name
    return out


def _value(v: Any) -> str:
    """Write a value as TOML would (strings quoted, true/false), shortened if long."""
    if isinstance(v, bool):
        text = "true" if v else "false"
    elif isinstance(v, str):
        text = json.dumps(v, ensure_ascii=False)
    elif isinstance(v, float):
        text = "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    elif isinstance(v, (list, tuple)):
        text = "[" + ", ".join(_value(x) for x in v) + "]"
    elif isinstance(v, Mapping):
        text = "{" + ", ".join(f"{_key([str(k)])} = {_value(x)}" for k, x in v.items()) + "}"
    else:
        text = str(v)
    return text if len(text) <= 80 else text[:77] + "..."


def _shown(si: float, scale: float) -> float:
    """Convert an SI value to display units: the shortest d with ``d * scale == si`` exactly, where one exists.

    Loading multiplies by ``scale``; choosing d this way makes ``scenario_from_dict(scenario_to_dict(s)) == s``
    hold bit for bit.
    """
    si = float(si)
    if scale == 1.0 or not math.isfinite(si):
        return si / scale
    d = si / scale
    for digits in range(1, 18):
        c = float(f"{d:.{digits}g}")
        if c * scale == si:
            return c
    up = down = d
    for _ in range(4):
        up, down = math.nextafter(up, math.inf), math.nextafter(down, -math.inf)
        for c in (up, down):
            if c * scale == si:
                return c
    return d


def _as_float(v: int | float) -> float:
    try:
        return float(v)
    except OverflowError:
        return math.inf if v > 0 else -math.inf


# --- rules: one declaration per key gives its name, unit, default and range ------------------------------------

_REQUIRED: Any = type("_Required", (), {"__repr__": lambda self: "<required>"})()


@dataclass(frozen=True)
class _Rule:
    """What one TOML key holds: its kind, display unit and scale to SI, default (display units) and range."""

    key: str
    kind: str = "number"  # number | integer | bool | choice | string | name | subset
    default: Any = _REQUIRED
    scale: float = 1.0
    unit: str = ""
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    nonzero: bool = False
    options: tuple[str, ...] = ()
    note: str = ""

    def allowed(self) -> str:
        """Say what the key allows, e.g. ``a number in (1, 4]`` or ``one of "pi", "pid"``."""
        if self.kind in ("number", "integer"):
            noun = "an integer" if self.kind == "integer" else "a number"
            lo, hi = math.isfinite(self.low), math.isfinite(self.high)
            if lo and hi:
                left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
                text = f"{noun} in {left}{self.low:g}, {self.high:g}{right}"
            elif lo:
                text = f"{noun} {'>' if self.low_open else '>='} {self.low:g}"
            elif hi:
                text = f"{noun} {'<' if self.high_open else '<='} {self.high:g}"
            else:
                text = f"a finite {noun[2:].lstrip()}"
            if self.nonzero:
                text = "a nonzero " + text.split(" ", 1)[1].removeprefix("finite ")
            text += f" {self.unit}" if self.unit else ""
        elif self.kind == "bool":
            text = "true or false"
        elif self.kind == "choice":
            text = "one of " + ", ".join(json.dumps(o) for o in self.options)
        elif self.kind == "subset":
            text = "a non-empty array of distinct names from " + ", ".join(json.dumps(o) for o in self.options)
        elif self.kind == "name":
            text = "a non-empty string"
        elif self.kind == "path":
            text = "a file's path"
        else:
            text = "a string"
        return f"{text} ({self.note})" if self.note else text

    def problem(self, v: Any) -> str | None:
        """None if the display value ``v`` is allowed, else ``must be ...``."""
        if self.kind in ("number", "integer"):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or (self.kind == "integer" and
                                                                          not isinstance(v, int)):
                return "must be " + self.allowed()
            x = _as_float(v)
            below = x <= self.low if self.low_open else x < self.low
            above = x >= self.high if self.high_open else x > self.high
            ok = math.isfinite(x) and not below and not above and not (self.nonzero and x == 0.0)
        elif self.kind == "bool":
            ok = isinstance(v, bool)
        elif self.kind == "choice":
            ok = isinstance(v, str) and v in self.options
        elif self.kind == "subset":
            ok = (isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, str) for x in v)
                  and len(set(v)) == len(v) and set(v) <= set(self.options))
        elif self.kind == "name":
            ok = isinstance(v, str) and v.strip() != ""
        elif self.kind == "path":
            if not isinstance(v, str) or not v.strip():
                return "must be " + self.allowed()
            why = path_problem(v)  # the one check of a path (NUL, encoding, NAME_MAX, PATH_MAX)
            if why is not None:
                return "must be " + self.allowed() + f" this filesystem can hold ({why})"
            ok = True
        else:
            ok = isinstance(v, str)
        return None if ok else "must be " + self.allowed()

    def to_si(self, v: Any) -> Any:
        """Convert an allowed display value to SI."""
        if v is None:
            return None
        if self.kind == "number":
            return _as_float(v) * self.scale
        if self.kind == "subset":
            return tuple(v)
        return v

    def shown(self, v: Any) -> Any:
        """Convert an SI value to display units (inverse of :meth:`to_si`)."""
        if v is None:
            return None
        if self.kind == "number" and isinstance(v, (int, float)) and not isinstance(v, bool):
            return _shown(v, self.scale)
        if self.kind == "subset" and isinstance(v, tuple):
            return list(v)
        return v

    def within(self, **changes: Any) -> _Rule:
        """Return the rule with its range narrowed by context (duration, pump flow, stroke)."""
        return dataclasses.replace(self, **changes)


def _spec(rule: _Rule, *, with_default: bool = True) -> Any:
    """Declare a dataclass field by a rule; its default is the rule's default in SI."""
    if with_default and rule.default is not _REQUIRED:
        return field(default=rule.to_si(rule.default), metadata={"rule": rule})
    return field(metadata={"rule": rule})


def _rules(cls_or_obj: Any) -> list[tuple[str, _Rule]]:
    return [(f.name, f.metadata["rule"]) for f in dataclasses.fields(cls_or_obj) if "rule" in f.metadata]


def _rule(cls_or_obj: Any, name: str) -> _Rule:
    return dict(_rules(cls_or_obj))[name]


def _fail(key: str, value: Any, problem: str) -> ScenarioError:
    return ScenarioError(f"{key} = {_value(value)}: {problem}")


def _check(rule: _Rule, si: Any, key: str | None = None) -> None:
    """Raise ``<key> = <display value>: must be ...`` unless the SI value is allowed."""
    shown = rule.shown(si)
    problem = rule.problem(shown)
    if problem:
        raise _fail(key or rule.key, shown, problem)


def _check_rules(obj: Any) -> None:
    for name, rule in _rules(obj):
        value = getattr(obj, name)
        if value is None and rule.default is None:
            continue
        _check(rule, value)


def _need(obj: Any, name: str, kind: type | tuple[type, ...], what: str) -> None:
    value = getattr(obj, name)
    if not isinstance(value, kind):
        raise ScenarioError(f"{name} = {_value(value)}: must be {what}")


def _model_file(model_path: Any, scenario_path: Path) -> str:
    """Write the model path as in the file: relative to the scenario's folder when it can be."""
    try:
        return os.path.relpath(model_path, scenario_path.parent.resolve())
    except (TypeError, ValueError):
        return str(model_path)


def _param_fields(obj: Any) -> dict[str, dataclasses.Field]:
    """Map a parameter dataclass's display names (``noise_std_lpm``, as ``pwmctl params`` lists them) to fields."""
    return {display_name(f.name, f.metadata["unit"]): f for f in dataclasses.fields(obj)}


def _param_problem(value: Any, meta: Mapping[str, Any]) -> tuple[float, str | None]:
    """SI value and None, or NaN and ``must be ...``, for a display value of a ``_param`` field."""
    text = "must be " + ("" if meta["integer"] else "a number in ") + _range_text(meta)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return math.nan, text
    si = _as_float(value) * UNITS[meta["unit"]][1]
    below = si <= meta["low"] if meta["low_open"] else si < meta["low"]
    above = si >= meta["high"] if meta["high_open"] else si > meta["high"]
    if not math.isfinite(si) or below or above or (meta["integer"] and si != int(si)):
        return math.nan, text
    return si, None


#: The sensors a scenario's ``[sensors.*]`` tables start from (their display names are the keys).
_SENSOR_BASES = {"flow": TURBINE_FLOW_METER, "pressure": PUMP_PRESSURE_TRANSDUCER}
