"""Scenario files: one closed-loop test case in TOML, checked and converted to SI once, on load.

A scenario names the plant (a preset and overrides), the identified model the controller is designed on, the
controller and the estimator, the sensors, the flow reference and the disturbances. Keys carry their display
unit (``duration_s``, ``initial_lpm``, ``needle_valve_area_mm2``); the dataclasses here hold SI only.

Keys (defaults in brackets; ``*`` marks a required key)::

    name [file stem], description [""], duration_s* (0, 600], seed [0] integer >= 0
    [plant]       preset*, set [{}] (dotted display names of `pwmctl params`, values in their unit)
    [model]       file* (relative to the scenario's folder)
    [controller]  kind* pi|pid|mpc, feedback [estimate]|measurement, sample_time_s [model's],
                  stroke_min_mm [0], stroke_max_mm [full stroke], rate_limit_mm_per_s [400]
    [controller.tuning]  method [ms-constrained]|loop-shaping, max_sensitivity [1.4],
                  max_complementary_sensitivity [1], phase_margin_deg [60],
                  crossover_hz [1], setpoint_weight [1], derivative_weight [0], derivative_filter [10]
    [controller.mpc]     horizon [40], control_horizon [8], output_weight [1], move_weight [0.05],
                  gain_schedule [false], max_iter [100], reference_time_constant_s [0.3]
    [estimator]   enabled [true], sensors [["flow"]], disturbance_rate_lpm_per_s [1], outlier_sigma [5]
    [sensors.flow], [sensors.pressure]   display names of FlowSensorParams / PressureSensorParams fields
    [reference]   initial_lpm*, steps [[]] {at_s, to_lpm}, ramps [[]] {start_s, end_s, to_lpm}
    [[disturbances]]  kind = needle {at_s, needle_valve_area_mm2} | pump_speed {at_s, pump_speed_rpm}
                  | valve_speed {at_s, valve_speed_rpm} | dropout {sensor, start_s, end_s}
                  | outlier {sensor, at_s, offset_lpm | offset_bar} | noise {sensor, start_s, end_s,
                  noise_std_lpm | noise_std_bar}
    [sweep]       mode* grid|monte-carlo, runs (monte-carlo*, [1, 10000]), seed [0], design [nominal]|per-run,
                  noise_seeds [per-run]|common   (pwmctl.closedloop.sweep runs it; run_scenario ignores it)
    [[sweep.parameters]]  name* (a plant.set name, or sensors.flow.<name> / sensors.pressure.<name>), then
                  monte-carlo: distribution = uniform {low, high} | normal {mean, std, [low, high]}
                  | lognormal {median, sigma, [low, high]};  grid: values = [...] or {low, high, count}
    [sweep.spec]  overshoot_pct, steady_state_error_pct, rise_time_s, settling_time_s, iae (upper bounds),
                  min_efficiency, settles   [overshoot_pct = 10, steady_state_error_pct = 1, settles = true]

Every problem is one :class:`ScenarioError` whose message names the file, the dotted key, the bad value and
what is allowed.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.closedloop.loop import PLANT_DISTURBANCES, SENSOR_DISTURBANCES
from pwmctl.params import (
    BAR,
    LPM,
    MM,
    PRESETS,
    RPM,
    UNITS,
    ParameterError,
    ValveParams,
    _range_text,
    display_name,
    iter_parameters,
    with_overrides,
)
from pwmctl.rig.sensors import PUMP_PRESSURE_TRANSDUCER, TURBINE_FLOW_METER, FlowSensorParams, PressureSensorParams

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - python 3.10
    import tomli as tomllib

__all__ = [
    "ControllerSpec",
    "DEG",
    "Disturbance",
    "DISTURBANCE_KINDS",
    "EstimatorSpec",
    "MPCSpec",
    "Reference",
    "ReferenceRamp",
    "ReferenceStep",
    "SENSORS",
    "Scenario",
    "ScenarioError",
    "SweepCriteria",
    "SweepParameter",
    "SweepSpec",
    "TuningSpec",
    "load_scenario",
    "scenario_from_dict",
    "scenario_to_dict",
    "sweep_parameter_names",
]

DEG = math.pi / 180.0  # rad per degree
SENSORS = ("flow", "pressure")
DISTURBANCE_KINDS = PLANT_DISTURBANCES + SENSOR_DISTURBANCES
_STEP_KINDS = ("needle", "pump_speed", "valve_speed", "outlier")  # end == start
_SENSOR_KINDS = SENSOR_DISTURBANCES
# Without sample_time_s the controller runs once per PWM cycle, 60 Hz on the rig at 1800 rpm.
_DEFAULT_NYQUIST_HZ = 30.0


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


# --- the reference ---------------------------------------------------------------------------------------------

_TIME = _Rule("at_s", unit="s", low=0.0)
_FLOW = _Rule("to_lpm", scale=LPM, unit="L/min", low=0.0, low_open=True)


@dataclass(frozen=True)
class ReferenceStep:
    """The reference jumps to ``value`` [m^3/s] at time ``at`` [s]."""

    at: float = _spec(_TIME)
    value: float = _spec(_FLOW)

    def __post_init__(self) -> None:
        _check_rules(self)


@dataclass(frozen=True)
class ReferenceRamp:
    """The reference goes linearly from its value at ``start`` to ``value`` [m^3/s] at ``end`` [s]."""

    start: float = _spec(_TIME.within(key="start_s"))
    end: float = _spec(_TIME.within(key="end_s"))
    value: float = _spec(_FLOW)

    def __post_init__(self) -> None:
        _check_rules(self)
        if not self.end > self.start:
            raise _fail("end_s", self.end, f"must be after start_s = {_value(self.start)}")


@dataclass(frozen=True)
class Reference:
    """The flow reference [m^3/s]: an initial value, then steps and ramps in time order.

    A step applies from its time on (right-continuous); a ramp starts from the value at its start. Steps are
    strictly increasing in time, ramps do not overlap, and no step falls strictly inside a ramp.
    """

    initial: float = _spec(_FLOW.within(key="initial_lpm"))
    steps: tuple[ReferenceStep, ...] = ()
    ramps: tuple[ReferenceRamp, ...] = ()

    def __post_init__(self) -> None:
        _check_rules(self)
        for name, kind in (("steps", ReferenceStep), ("ramps", ReferenceRamp)):
            items = getattr(self, name)
            if not isinstance(items, (tuple, list)) or not all(isinstance(x, kind) for x in items):
                raise ScenarioError(f"{name}: must be a sequence of {kind.__name__}")
            object.__setattr__(self, name, tuple(items))
        for i in range(1, len(self.steps)):
            if not self.steps[i].at > self.steps[i - 1].at:
                raise _fail(f"steps[{i}].at_s", self.steps[i].at,
                            f"must be after steps[{i - 1}].at_s = {_value(self.steps[i - 1].at)} (steps in time order)")
        for i in range(1, len(self.ramps)):
            if self.ramps[i].start < self.ramps[i - 1].end:
                raise _fail(f"ramps[{i}].start_s", self.ramps[i].start,
                            f"must be at or after ramps[{i - 1}].end_s = {_value(self.ramps[i - 1].end)} "
                            "(ramps in time order, not overlapping)")
        for i, s in enumerate(self.steps):
            for j, r in enumerate(self.ramps):
                if r.start < s.at < r.end:
                    raise _fail(f"steps[{i}].at_s", s.at, f"must not fall inside ramps[{j}] "
                                f"(start_s = {_value(r.start)}, end_s = {_value(r.end)})")

    def values(self, t: np.ndarray) -> np.ndarray:
        """Evaluate the reference [m^3/s] at the times ``t`` [s] (any shape); before 0 it is the initial value."""
        t = np.asarray(t, dtype=float)
        v = np.full(t.shape, self.initial)
        events = [(s.at, 0, s) for s in self.steps] + [(r.start, 1, r) for r in self.ramps]
        current = self.initial
        for _, _, ev in sorted(events, key=lambda e: (e[0], e[1])):
            if isinstance(ev, ReferenceStep):
                v = np.where(t >= ev.at, ev.value, v)
            else:
                frac = np.clip((t - ev.start) / (ev.end - ev.start), 0.0, 1.0)
                ramp = np.where(t >= ev.end, ev.value, current + (ev.value - current) * frac)
                v = np.where(t >= ev.start, ramp, v)
            current = ev.value
        return v

    def value(self, t: float) -> float:
        """Evaluate the reference [m^3/s] at time ``t`` [s]."""
        if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)):
            raise ScenarioError(f"t = {t!r}: must be a number")
        return float(self.values(np.asarray(float(t))))


# --- disturbances ----------------------------------------------------------------------------------------------

_KIND = _Rule("kind", kind="choice", options=DISTURBANCE_KINDS)
_SENSOR = _Rule("sensor", kind="choice", options=SENSORS)
_START = _TIME.within(key="start_s")
_END = _TIME.within(key="end_s")
_DISTURBANCE_VALUES: dict[tuple[str, str | None], _Rule] = {
    ("needle", None): _Rule("needle_valve_area_mm2", scale=UNITS["mm2"][1], unit="mm^2", low=0.0, low_open=True),
    ("pump_speed", None): _Rule("pump_speed_rpm", scale=RPM, unit="rpm", low=0.0, low_open=True),
    ("valve_speed", None): _Rule("valve_speed_rpm", scale=RPM, unit="rpm", low=0.0, low_open=True),
    # Bounded at 10x the instruments' spans (20 L/min, 400 bar): beyond that a value is a typo, and a 1e300
    # "noise" would only overflow the estimator.
    ("outlier", "flow"): _Rule("offset_lpm", scale=LPM, unit="L/min", nonzero=True, low=-200.0, high=200.0),
    ("outlier", "pressure"): _Rule("offset_bar", scale=BAR, unit="bar", nonzero=True, low=-4000.0, high=4000.0),
    ("noise", "flow"): _Rule("noise_std_lpm", scale=LPM, unit="L/min", low=0.0, low_open=True, high=200.0),
    ("noise", "pressure"): _Rule("noise_std_bar", scale=BAR, unit="bar", low=0.0, low_open=True, high=4000.0),
}


def _disturbance_rules(kind: str, sensor: str | None) -> dict[str, _Rule]:
    """Rules of a disturbance's keys other than kind and sensor, by Disturbance field (start, end, value)."""
    rules = {"start": _TIME} if kind in _STEP_KINDS else {"start": _START, "end": _END}
    value = _DISTURBANCE_VALUES.get((kind, sensor))
    if value is not None:
        rules["value"] = value
    return rules


@dataclass(frozen=True)
class Disturbance:
    """An event in the run, in SI.

    Attributes
    ----------
    kind
        One of ``DISTURBANCE_KINDS``.
    start, end
        Time [s]; ``end == start`` for the step-like kinds (needle, pump_speed, valve_speed, outlier). A
        dropout or extra noise acts on the samples in [start, end).
    value
        Needle opening area [m^2], speed [rad/s], outlier offset or noise std [m^3/s or Pa]; 0 for a dropout.
    sensor
        ``"flow"`` or ``"pressure"`` for dropout, outlier and noise; None otherwise.

    """

    kind: str
    start: float
    end: float
    value: float
    sensor: str | None = None

    def __post_init__(self) -> None:
        _check(_KIND, self.kind)
        if self.kind in _SENSOR_KINDS:
            _check(_SENSOR, self.sensor)
        elif self.sensor is not None:
            raise _fail("sensor", self.sensor, f'not allowed for kind = "{self.kind}" (only for '
                        + ", ".join(f'"{k}"' for k in _SENSOR_KINDS) + ")")
        rules = _disturbance_rules(self.kind, self.sensor)
        _check(rules["start"], self.start)
        if self.kind in _STEP_KINDS:
            if self.end != self.start:
                raise _fail("end", self.end, f'must equal start = {_value(self.start)} for kind = "{self.kind}"')
        else:
            _check(rules["end"], self.end)
            if not self.end > self.start:
                raise _fail("end_s", self.end, f"must be after start_s = {_value(self.start)}")
        if "value" in rules:
            _check(rules["value"], self.value)
        elif self.value != 0.0:
            raise _fail("value", self.value, f'must be 0 for kind = "{self.kind}"')

    def to_dict(self) -> dict[str, Any]:
        """Return the disturbance as its TOML table, in display units."""
        rules = _disturbance_rules(self.kind, self.sensor)
        out: dict[str, Any] = {"kind": self.kind}
        if self.sensor is not None:
            out["sensor"] = self.sensor
        for name, rule in rules.items():
            out[rule.key] = rule.shown(getattr(self, name))
        return out


# --- controller and estimator ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class TuningSpec:
    """How a PI/PID is tuned (also the MPC's fallback PI); phase margin in rad, crossover in Hz."""

    method: str = _spec(_Rule("method", kind="choice", options=("ms-constrained", "loop-shaping"),
                              default="ms-constrained"))
    max_sensitivity: float = _spec(_Rule("max_sensitivity", default=1.4, low=1.0, low_open=True, high=4.0))
    max_complementary_sensitivity: float = _spec(_Rule("max_complementary_sensitivity", default=1.0, low=1.0,
                                                       high=4.0))
    phase_margin: float = _spec(_Rule("phase_margin_deg", default=60.0, scale=DEG, unit="deg", low=0.0,
                                      low_open=True, high=90.0, high_open=True))
    crossover_frequency: float = _spec(_Rule("crossover_hz", default=1.0, unit="Hz", low=0.0, low_open=True))
    setpoint_weight: float = _spec(_Rule("setpoint_weight", default=1.0, low=0.0, high=1.0))
    derivative_weight: float = _spec(_Rule("derivative_weight", default=0.0, low=0.0, high=1.0))
    derivative_filter: float = _spec(_Rule("derivative_filter", default=10.0, low=2.0, high=100.0))

    def __post_init__(self) -> None:
        _check_rules(self)


@dataclass(frozen=True)
class MPCSpec:
    """Horizons, weights and solver limit of the MPC."""

    horizon: int = _spec(_Rule("horizon", kind="integer", default=40, low=2, high=400))
    control_horizon: int = _spec(_Rule("control_horizon", kind="integer", default=8, low=1, high=400))
    output_weight: float = _spec(_Rule("output_weight", default=1.0, low=0.0, low_open=True))
    # at least 1e-3 (relative to output_weight, checked by the controller): lighter leaves the QP near-singular
    move_weight: float = _spec(_Rule("move_weight", default=0.05, low=1e-3))
    gain_schedule: bool = _spec(_Rule("gain_schedule", kind="bool", default=False))
    max_iter: int = _spec(_Rule("max_iter", kind="integer", default=100, low=1))
    # 0.3 s: measured on setpoint-step.toml, the overshoot falls from 18 % (0, the bare step) to 5 %.
    reference_time_constant: float = _spec(_Rule("reference_time_constant_s", default=0.3, unit="s", low=0.0))

    def __post_init__(self) -> None:
        _check_rules(self)
        _check(_rule(self, "control_horizon").within(high=self.horizon, note="at most horizon"),
               self.control_horizon)


@dataclass(frozen=True)
class ControllerSpec:
    """The controller: kind, feedback signal, sample time [s], stroke limits [m] and rate limit [m/s].

    ``sample_time`` None is the model's sample time (one PWM cycle); ``stroke_min`` None is 0 and
    ``stroke_max`` None the plant's full stroke.
    """

    kind: str = _spec(_Rule("kind", kind="choice", options=("pi", "pid", "mpc")))
    feedback: str = _spec(_Rule("feedback", kind="choice", options=("estimate", "measurement"),
                                default="estimate"))
    sample_time: float | None = _spec(_Rule("sample_time_s", default=None, unit="s", low=0.0, low_open=True))
    stroke_min: float | None = _spec(_Rule("stroke_min_mm", default=None, scale=MM, unit="mm", low=0.0))
    stroke_max: float | None = _spec(_Rule("stroke_max_mm", default=None, scale=MM, unit="mm", low=0.0,
                                           low_open=True))
    rate_limit: float = _spec(_Rule("rate_limit_mm_per_s", default=400.0, scale=MM, unit="mm/s", low=0.0,
                                    low_open=True))
    tuning: TuningSpec = field(default_factory=TuningSpec)
    mpc: MPCSpec = field(default_factory=MPCSpec)

    def __post_init__(self) -> None:
        _check_rules(self)
        _need(self, "tuning", TuningSpec, "a TuningSpec")
        _need(self, "mpc", MPCSpec, "an MPCSpec")
        if self.stroke_min is not None and self.stroke_max is not None:
            _check(_rule(self, "stroke_min").within(high=self.stroke_max / MM, high_open=True,
                                                    note="below stroke_max_mm"), self.stroke_min)
        if self.sample_time is None:
            nyquist, note = _DEFAULT_NYQUIST_HZ, "below the Nyquist frequency of the rig's 60 Hz PWM cycle"
        else:
            nyquist, note = 0.5 / self.sample_time, "below the Nyquist frequency 1/(2*sample_time_s)"
        rule = _rule(TuningSpec, "crossover_frequency").within(high=nyquist, high_open=True, note=note)
        _check(rule, self.tuning.crossover_frequency, "tuning.crossover_hz")


@dataclass(frozen=True)
class EstimatorSpec:
    """The flow estimator: on or off, the sensors it reads, its disturbance model and its outlier gate."""

    enabled: bool = _spec(_Rule("enabled", kind="bool", default=True))
    sensors: tuple[str, ...] = _spec(_Rule("sensors", kind="subset", options=SENSORS, default=("flow",)))
    disturbance_rate: float = _spec(_Rule("disturbance_rate_lpm_per_s", default=1.0, scale=LPM, unit="(L/min)/s",
                                          low=0.0, low_open=True))
    outlier_sigma: float = _spec(_Rule("outlier_sigma", default=5.0, low=1.0, low_open=True))

    def __post_init__(self) -> None:
        _check_rules(self)


_SENSOR_BASES = {"flow": TURBINE_FLOW_METER, "pressure": PUMP_PRESSURE_TRANSDUCER}


# --- sweeps and Monte Carlo ------------------------------------------------------------------------------------

SWEEP_MODES = ("grid", "monte-carlo")
SWEEP_DESIGNS = ("nominal", "per-run")
SWEEP_NOISE_SEEDS = ("per-run", "common")
SWEEP_DISTRIBUTIONS = ("uniform", "normal", "lognormal")
#: Most runs a sweep may ask for (a grid's product of value counts, or monte-carlo runs).
MAX_SWEEP_RUNS = 10000
#: The keys each distribution needs; normal and lognormal may also take low and high (truncation).
_DISTRIBUTION_KEYS = {"uniform": ("low", "high"), "normal": ("mean", "std"), "lognormal": ("median", "sigma")}
_GRID_KEYS = ("values", "low", "high", "count")
#: Criteria that read a reference step's response (steady_state_error_pct and the rest need none).
_STEP_CRITERIA = ("overshoot_pct", "rise_time_s", "settling_time_s", "settles")


def _normal_mass(a: float, b: float) -> float:
    """P(a < Z < b) for a standard normal Z, accurate in either tail."""
    if a > 0.0:
        return 0.5 * (math.erfc(a / math.sqrt(2.0)) - math.erfc(b / math.sqrt(2.0)))
    return 0.5 * (math.erfc(-b / math.sqrt(2.0)) - math.erfc(-a / math.sqrt(2.0)))


@dataclass(frozen=True)
class SweepParameter:
    """One swept parameter, in its display unit (as in ``plant.set``).

    Attributes
    ----------
    name
        A ``plant.set`` name (``circuit.bulk_modulus_bar``, as ``pwmctl params`` lists them), or
        ``sensors.flow.<name>`` / ``sensors.pressure.<name>`` (the ``[sensors.*]`` display names).
    distribution
        Monte Carlo: ``"uniform"`` (low, high), ``"normal"`` (mean, std) or ``"lognormal"`` (median, sigma:
        ln x is normal about ln median); normal and lognormal are truncated to [low, high] when those are given
        (an untruncated draw outside the parameter's range makes that run fail). None on a grid.
    values
        Grid: the values. A grid axis may instead give ``low``, ``high`` and ``count`` (evenly spaced, ends
        included).

    """

    name: str = _spec(_Rule("name", kind="name"))
    distribution: str | None = _spec(_Rule("distribution", kind="choice", options=SWEEP_DISTRIBUTIONS,
                                           default=None))
    low: float | None = _spec(_Rule("low", default=None))
    high: float | None = _spec(_Rule("high", default=None))
    mean: float | None = _spec(_Rule("mean", default=None))
    std: float | None = _spec(_Rule("std", default=None, low=0.0, low_open=True))
    median: float | None = _spec(_Rule("median", default=None, low=0.0, low_open=True))
    sigma: float | None = _spec(_Rule("sigma", default=None, low=0.0, low_open=True))
    count: int | None = _spec(_Rule("count", kind="integer", default=None, low=2, high=MAX_SWEEP_RUNS))
    values: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        _check_rules(self)
        if self.values is not None:
            v = self.values
            if (not isinstance(v, (tuple, list)) or not v
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                               for x in v)):
                raise _fail("values", v, "must be a non-empty array of finite numbers")
            object.__setattr__(self, "values", tuple(float(x) for x in v))
            if len(set(self.values)) != len(self.values):
                raise _fail("values", list(self.values), "must not repeat a value")
        given = [k for k in ("low", "high", "mean", "std", "median", "sigma", "count", "values")
                 if getattr(self, k) is not None]
        if self.distribution is None:
            required = ("values",) if self.values is not None else ("low", "high", "count")
            allowed = required
            context = ("a grid axis with values (give values, or low, high and count)" if self.values is not None
                       else "a grid axis (no distribution): values, or low, high and count")
        else:
            required = _DISTRIBUTION_KEYS[self.distribution]
            allowed = required if self.distribution == "uniform" else (*required, "low", "high")
            context = f'distribution = "{self.distribution}" (keys: ' + ", ".join(allowed) + ")"
        for k in given:
            if k not in allowed:
                raise _fail(k, list(self.values) if k == "values" else getattr(self, k), f"not allowed for {context}")
        for k in required:
            if getattr(self, k) is None:
                raise ScenarioError(f"{k}: missing (needed by {context})")
        if self.low is not None and self.high is not None and not self.high > self.low:
            raise _fail("high", self.high, f"must be above low = {_value(self.low)}")
        if self.distribution == "lognormal" and self.low is not None and self.low < 0.0:
            raise _fail("low", self.low, "must be >= 0 (a lognormal value is positive)")
        if self.distribution in ("normal", "lognormal") and (self.low is not None or self.high is not None):
            if _normal_mass(*self.standard_bounds()) < 1e-6:
                key = "low" if self.low is not None else "high"
                raise _fail(key, getattr(self, key), f"leaves less than 1e-6 of the {self.distribution} "
                            "distribution between low and high")

    def standard_bounds(self) -> tuple[float, float]:
        """Return low and high (normal, lognormal) as standard-normal quantiles; -inf and inf where not given."""
        def z(x: float | None, default: float) -> float:
            if x is None:
                return default
            if self.distribution == "normal":
                return (x - self.mean) / self.std
            return (math.log(x) - math.log(self.median)) / self.sigma if x > 0.0 else -math.inf

        return z(self.low, -math.inf), z(self.high, math.inf)

    def grid_values(self) -> tuple[float, ...]:
        """Return the grid axis's values: ``values``, or ``count`` values evenly spaced from low to high."""
        if self.values is not None:
            return self.values
        if self.count is None:
            raise ScenarioError(f"{self.name}: not a grid axis (it has a distribution)")
        return tuple(float(x) for x in np.linspace(self.low, self.high, self.count))

    def checked_values(self) -> list[tuple[str, float]]:
        """Return the (key, value) pairs that must lie in the parameter's range: grid values, bounds, mean or median."""
        out = [(f"values[{i}]", v) for i, v in enumerate(self.values or ())]
        for k in ("low", "high", "mean", "median"):
            if getattr(self, k) is not None:
                out.append((k, getattr(self, k)))
        return out


@dataclass(frozen=True)
class SweepCriteria:
    """What "meets the step specification" means, for a sweep's robustness fraction; None leaves a test out.

    ``overshoot_pct``, ``steady_state_error_pct``, ``rise_time_s``, ``settling_time_s`` and ``iae`` are upper
    bounds on the run's metrics of those names; ``min_efficiency`` a lower bound on ``efficiency``; ``settles``
    true asks that the flow settle into the 2 % band (``settling_time_s`` not null).
    """

    overshoot_pct: float | None = _spec(_Rule("overshoot_pct", default=None, unit="%", low=0.0))
    steady_state_error_pct: float | None = _spec(_Rule("steady_state_error_pct", default=None, unit="%", low=0.0))
    rise_time_s: float | None = _spec(_Rule("rise_time_s", default=None, unit="s", low=0.0, low_open=True))
    settling_time_s: float | None = _spec(_Rule("settling_time_s", default=None, unit="s", low=0.0, low_open=True))
    iae: float | None = _spec(_Rule("iae", default=None, unit="(L/min) s", low=0.0, low_open=True))
    min_efficiency: float | None = _spec(_Rule("min_efficiency", default=None, low=0.0, high=1.0))
    settles: bool | None = _spec(_Rule("settles", kind="bool", default=None))

    def __post_init__(self) -> None:
        _check_rules(self)

    def tests(self) -> dict[str, tuple[str, str, float | bool]]:
        """Return the criteria in force: ``{criterion: (metric, "<=" | ">=" | "settles", limit)}``."""
        out: dict[str, tuple[str, str, float | bool]] = {}
        for name, _ in _rules(self):
            limit = getattr(self, name)
            if limit is None or limit is False:
                continue
            if name == "min_efficiency":
                out[name] = ("efficiency", ">=", limit)
            elif name == "settles":
                out[name] = ("settling_time_s", "settles", True)
            else:
                out[name] = (name, "<=", limit)
        return out

    def check(self, metrics: Mapping[str, Any]) -> dict[str, bool]:
        """Return whether a run's (flat) metrics meet each criterion in force; a null metric fails its test."""
        out = {}
        for name, (metric, op, limit) in self.tests().items():
            v = metrics.get(metric)
            finite = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if op == "settles":
                out[name] = finite
            else:
                out[name] = finite and (v <= limit if op == "<=" else v >= limit)
        return out


#: The criteria when a sweep gives no [sweep.spec]: what the test suite asks of the shipped setpoint steps.
DEFAULT_SWEEP_CRITERIA = SweepCriteria(overshoot_pct=10.0, steady_state_error_pct=1.0, settles=True)


@dataclass(frozen=True)
class SweepSpec:
    """A sweep of the scenario over plant and sensor parameters: a grid or a Monte Carlo study.

    Attributes
    ----------
    mode
        ``"grid"`` (the Cartesian product of the parameters' values, the first parameter varying slowest) or
        ``"monte-carlo"`` (``runs`` independent draws).
    parameters
        The swept parameters.
    runs
        Monte Carlo only: the number of runs.
    seed
        Seeds the draws (each parameter has its own stream, so run i's values do not depend on ``runs``).
    design
        ``"nominal"``: one controller, designed on the nominal scenario, runs on every plant (the robustness of
        one design); ``"per-run"``: each run designs its own.
    noise_seeds
        ``"per-run"``: run i's sensor noise is seeded with the scenario's seed + 3 i (the loop takes three
        streams from a seed: seed, seed + 1, seed + 2); ``"common"``: every run uses the scenario's seed
        (common random numbers: the runs differ by their parameters alone).
    spec
        What meeting the step specification means (:class:`SweepCriteria`).

    """

    mode: str = _spec(_Rule("mode", kind="choice", options=SWEEP_MODES))
    parameters: tuple[SweepParameter, ...] = ()
    runs: int | None = _spec(_Rule("runs", kind="integer", default=None, low=1, high=MAX_SWEEP_RUNS))
    seed: int = _spec(_Rule("seed", kind="integer", default=0, low=0))
    design: str = _spec(_Rule("design", kind="choice", options=SWEEP_DESIGNS, default="nominal"))
    noise_seeds: str = _spec(_Rule("noise_seeds", kind="choice", options=SWEEP_NOISE_SEEDS, default="per-run"))
    spec: SweepCriteria = DEFAULT_SWEEP_CRITERIA

    def __post_init__(self) -> None:
        _check_rules(self)
        _need(self, "spec", SweepCriteria, "a SweepCriteria")
        if not isinstance(self.parameters, (tuple, list)) or not all(
                isinstance(p, SweepParameter) for p in self.parameters):
            raise ScenarioError("parameters: must be a sequence of SweepParameter")
        object.__setattr__(self, "parameters", tuple(self.parameters))
        if not self.parameters:
            raise ScenarioError("parameters: must name at least one parameter ([[sweep.parameters]])")
        seen: dict[str, int] = {}
        for i, p in enumerate(self.parameters):
            if p.name in seen:
                raise _fail(f"parameters[{i}].name", p.name, f"repeats parameters[{seen[p.name]}].name")
            seen[p.name] = i
        if self.mode == "monte-carlo":
            if self.runs is None:
                raise ScenarioError('runs: missing (mode = "monte-carlo" needs the number of runs, an integer in '
                                    f"[1, {MAX_SWEEP_RUNS}])")
            for i, p in enumerate(self.parameters):
                if p.distribution is None:
                    raise ScenarioError(f'parameters[{i}].distribution: missing (mode = "monte-carlo" draws each '
                                        "parameter from one of " + ", ".join(f'"{d}"' for d in SWEEP_DISTRIBUTIONS)
                                        + ")")
        else:
            if self.runs is not None:
                raise _fail("runs", self.runs, 'not allowed for mode = "grid" (its runs are the product of the '
                            "parameters' value counts)")
            for i, p in enumerate(self.parameters):
                if p.distribution is not None:
                    raise _fail(f"parameters[{i}].distribution", p.distribution, 'not allowed for mode = "grid" '
                                "(a grid axis takes values = [...], or low, high and count)")
            counts = [len(p.grid_values()) for p in self.parameters]
            if math.prod(counts) > MAX_SWEEP_RUNS:
                raise _fail("parameters", [p.name for p in self.parameters],
                            f"the grid has {' x '.join(map(str, counts))} = {math.prod(counts)} runs; at most "
                            f"{MAX_SWEEP_RUNS}")

    @property
    def size(self) -> int:
        """Number of runs: ``runs``, or the grid's product of value counts."""
        if self.mode == "monte-carlo":
            return int(self.runs)
        return math.prod(len(p.grid_values()) for p in self.parameters)


def sweep_parameter_names(preset_name: str) -> list[str]:
    """Return every name a sweep of a scenario on ``preset_name`` may vary: plant parameters, then sensor fields."""
    plant = [name for name, *_ in iter_parameters(PRESETS[preset_name])]
    sensors = [f"sensors.{s}.{k}" for s, base in _SENSOR_BASES.items() for k in _param_fields(base)]
    return plant + sensors


def _sweep_field(preset_name: str, name: str) -> dataclasses.Field | None:
    """Return the parameter field a sweep name refers to, or None if it names none."""
    group, _, rest = name.partition(".")
    if group == "sensors":
        sensor, _, key = rest.partition(".")
        base = _SENSOR_BASES.get(sensor)
        return None if base is None else _param_fields(base).get(key)
    sub = getattr(PRESETS[preset_name], group, None) if group in {f.name for f in dataclasses.fields(ValveParams)} \
        else None
    return None if sub is None or not dataclasses.is_dataclass(sub) else _param_fields(sub).get(rest)


# --- the scenario ----------------------------------------------------------------------------------------------

_PRESET = _Rule("preset", kind="choice", options=tuple(sorted(PRESETS)))
_MODEL_FILE = _Rule("file", kind="name")


@dataclass(frozen=True)
class Scenario:
    """A checked scenario, all SI; see the module docstring for the file's keys.

    ``params`` is ``preset`` with ``overrides`` (display names and units, as in ``plant.set``) applied;
    ``model_path`` is absolute. Validation messages start with ``path``.
    """

    path: Path
    name: str = _spec(_Rule("name", kind="name"), with_default=False)
    description: str = _spec(_Rule("description", kind="string", default=""), with_default=False)
    duration: float = _spec(_Rule("duration_s", unit="s", low=0.0, low_open=True, high=600.0), with_default=False)
    seed: int = _spec(_Rule("seed", kind="integer", default=0, low=0), with_default=False)
    preset: str
    overrides: dict[str, float]
    params: ValveParams
    model_path: Path
    controller: ControllerSpec
    estimator: EstimatorSpec
    flow_sensor: FlowSensorParams
    pressure_sensor: PressureSensorParams
    reference: Reference
    disturbances: tuple[Disturbance, ...]
    sweep: SweepSpec | None = None  # what pwmctl.closedloop.sweep varies; a single run (run_scenario) ignores it

    def __post_init__(self) -> None:
        if not isinstance(self.path, Path):
            object.__setattr__(self, "path", Path(self.path))
        if isinstance(self.overrides, Mapping):  # a copy: the caller's dict cannot change the scenario
            object.__setattr__(self, "overrides", dict(self.overrides))
        try:
            self._validate()
        except ParameterError as e:
            raise ScenarioError(f"{self.path}: {e}") from None

    def _validate(self) -> None:
        _check_rules(self)
        _check(_PRESET, self.preset, "plant.preset")
        _need(self, "overrides", Mapping, "a table of parameter overrides")
        for name, kind in (("params", ValveParams), ("controller", ControllerSpec), ("estimator", EstimatorSpec),
                           ("flow_sensor", FlowSensorParams), ("pressure_sensor", PressureSensorParams),
                           ("reference", Reference)):
            _need(self, name, kind, f"a {kind.__name__}")
        if not isinstance(self.disturbances, (tuple, list)) or not all(
                isinstance(d, Disturbance) for d in self.disturbances):
            raise ScenarioError("disturbances: must be a sequence of Disturbance")
        object.__setattr__(self, "disturbances", tuple(self.disturbances))
        if self.sweep is not None and not isinstance(self.sweep, SweepSpec):
            raise ScenarioError(f"sweep = {self.sweep!r}: must be a SweepSpec or None")
        if self.params != with_overrides(PRESETS[self.preset], self.overrides):
            raise ScenarioError(f"params: must be plant.preset = {_value(self.preset)} with plant.set applied")
        if not isinstance(self.model_path, Path) or not self.model_path.is_file():
            raise _fail("model.file", _model_file(self.model_path, self.path),
                        f"no such file {self.model_path} (a model file, relative to the scenario's folder)")
        self._check_controller()
        self._check_disturbances()
        self._check_reference()
        self._check_sweep()

    def _check_controller(self) -> None:
        c = self.controller
        if c.feedback == "estimate" and not self.estimator.enabled:
            raise _fail("controller.feedback", c.feedback,
                        'needs estimator.enabled = true (with the estimator off: "measurement")')
        full = self.params.full_stroke
        rule = _rule(ControllerSpec, "stroke_max").within(high=full / MM, note="the plant's full stroke")
        if c.stroke_max is not None:
            _check(rule, c.stroke_max, "controller.stroke_max_mm")
        top = full if c.stroke_max is None else c.stroke_max
        note = "below the plant's full stroke" if c.stroke_max is None else "below stroke_max_mm"
        if c.stroke_min is not None:
            rule = _rule(ControllerSpec, "stroke_min").within(high=top / MM, high_open=True, note=note)
            _check(rule, c.stroke_min, "controller.stroke_min_mm")
        if c.sample_time is not None:
            rule = _rule(ControllerSpec, "sample_time").within(high=self.duration, note="at most duration_s")
            _check(rule, c.sample_time, "controller.sample_time_s")
            # The design model is per PWM cycle: a whole number of cycles, exactly lifted (see README, Sampling).
            cycles = c.sample_time / self.params.cycle_period
            if abs(cycles - round(cycles)) > 1e-6 or round(cycles) < 1:
                raise _fail("controller.sample_time_s", c.sample_time / 1.0,
                            f"must be a whole number of PWM cycles ({self.params.cycle_period:.6g} s at this "
                            "plant's valve speed): the valve acts once per cycle, and the design model is per cycle")
        ts = self.params.cycle_period if c.sample_time is None else c.sample_time
        samples = self.duration / ts
        if abs(samples - round(samples)) > 1e-6 * max(samples, 1.0):
            raise _fail("duration_s", self.duration, f"must be a whole number of sample times ({ts:.6g} s)")
        e = self.estimator
        if e.enabled and "flow" not in e.sensors:
            raise _fail("estimator.sensors", list(e.sensors), 'must include "flow": the pump-pressure channel '
                        "carries no flow level (its transducer's offset drifts), only fast changes")

    def _check_disturbances(self) -> None:
        p = self.params
        needs = {"needle": ("load", "a load line"), "pump_speed": ("drive", "a pump drive")}
        possible = [k for k in DISTURBANCE_KINDS if k not in needs or getattr(p, needs[k][0]) is not None]
        for i, d in enumerate(self.disturbances):
            where = f"disturbances[{i}]"
            if d.kind in needs and getattr(p, needs[d.kind][0]) is None:
                group, what = needs[d.kind]
                raise _fail(f"{where}.kind", d.kind, f"needs {what}, which plant.preset = {_value(self.preset)} "
                            f"has not (no {group} extension); allowed here: " + ", ".join(f'"{k}"' for k in possible))
            if d.kind == "valve_speed" and p.drive is not None and p.drive.valve_on_pump_shaft:
                raise _fail(f"{where}.kind", d.kind, "the valve shaft turns with the pump "
                            '(drive.valve_on_pump_shaft = 1); use kind = "pump_speed"')
            rules = _disturbance_rules(d.kind, d.sensor)
            for name, rule in rules.items():
                if name in ("start", "end"):
                    within = rule.within(high=self.duration, note="within duration_s")
                    _check(within, getattr(d, name), f"{where}.{rule.key}")

    def _check_sweep(self) -> None:
        sw = self.sweep
        if sw is None:
            return
        for i, p in enumerate(sw.parameters):
            where = f"sweep.parameters[{i}]"
            fld = _sweep_field(self.preset, p.name)
            if fld is None:
                close = difflib.get_close_matches(p.name, sweep_parameter_names(self.preset), n=3, cutoff=0.6)
                hint = "did you mean " + ", ".join(f'"{c}"' for c in close) + "? " if close else ""
                raise _fail(f"{where}.name", p.name, f"no such parameter ({hint}allowed: the names "
                            f"`pwmctl params --preset {self.preset}` lists, or sensors.flow.<name> / "
                            "sensors.pressure.<name> with the names of [sensors.flow] / [sensors.pressure])")
            if fld.metadata["integer"] and p.distribution is not None:
                raise _fail(f"{where}.name", p.name, 'is an integer parameter: sweep it on a grid (mode = "grid")')
            for key, value in p.checked_values():
                si, problem = _param_problem(value, fld.metadata)
                if problem:
                    raise _fail(f"{where}.{key}", value, f"{problem} (the range of {p.name})")
                try:
                    if p.name.startswith("sensors."):
                        sensor = p.name.split(".")[1]
                        dataclasses.replace(getattr(self, f"{sensor}_sensor"), **{fld.name: si})
                        continue
                    params = with_overrides(self.params, {p.name: value})
                except ParameterError as e:
                    raise _fail(f"{where}.{key}", value, f"gives no valid {p.name.split('.')[0]} ({e})") from None
                if abs(params.cycle_period - self.params.cycle_period) > 1e-12 * self.params.cycle_period:
                    raise _fail(f"{where}.name", p.name, "changes the PWM cycle period "
                                f"({self.params.cycle_period * 1e3:.4g} ms -> {params.cycle_period * 1e3:.4g} ms at "
                                f"{key} = {_value(value)}); the design model and the loop sample once per cycle, "
                                "so this parameter cannot be swept (identify that plant instead)")
        if not self.reference.steps:
            for name in _STEP_CRITERIA:
                if getattr(sw.spec, name) not in (None, False):
                    raise _fail(f"sweep.spec.{name}", getattr(sw.spec, name),
                                "needs a reference step (reference.steps is empty)")

    def _pump_flow_limit(self) -> tuple[float, str]:
        """Lowest pump flow over the run [m^3/s] and a note saying where it comes from."""
        p = self.params
        flow, note = p.pump_flow, f"below the pump flow of plant.preset = {_value(self.preset)}"
        if p.drive is not None:
            for i, d in enumerate(self.disturbances):
                if d.kind == "pump_speed":
                    q = dataclasses.replace(p.drive, pump_speed=d.value).pump_flow(0.0)
                    if q < flow:
                        flow, note = q, f"below the pump flow at disturbances[{i}].pump_speed_rpm"
        return flow, note

    def _check_reference(self) -> None:
        r = self.reference
        flow, note = self._pump_flow_limit()
        level = _FLOW.within(high=flow / LPM, high_open=True, note=note)
        _check(level.within(key="initial_lpm"), r.initial, "reference.initial_lpm")
        times = _TIME.within(high=self.duration, note="within duration_s")
        for i, s in enumerate(r.steps):
            _check(times, s.at, f"reference.steps[{i}].at_s")
            _check(level, s.value, f"reference.steps[{i}].to_lpm")
        for i, ramp in enumerate(r.ramps):
            _check(times, ramp.end, f"reference.ramps[{i}].end_s")
            _check(level, ramp.value, f"reference.ramps[{i}].to_lpm")


def _model_file(model_path: Any, scenario_path: Path) -> str:
    """Write the model path as in the file: relative to the scenario's folder when it can be."""
    try:
        return os.path.relpath(model_path, scenario_path.parent.resolve())
    except (TypeError, ValueError):
        return str(model_path)


# --- reading ---------------------------------------------------------------------------------------------------


class _Table:
    """A TOML table being read, with its file and dotted key for messages."""

    def __init__(self, file: str, key: tuple[str | int, ...], data: Any) -> None:
        if not isinstance(data, Mapping):
            where = f"{_key(key)} = {_value(data)}: must be a table" if key else "must be a table of keys"
            raise ScenarioError(f"{file}: {where}")
        self.file, self.key, self.data = file, key, data

    def where(self, name: str | int) -> str:
        return _key((*self.key, name))

    def error(self, name: str, value: Any, problem: str) -> ScenarioError:
        return ScenarioError(f"{self.file}: {self.where(name)} = {_value(value)}: {problem}")

    def only(self, allowed: Sequence[str], context: str = "") -> None:
        """Refuse a key not in ``allowed``."""
        for k in self.data:
            if k not in allowed:
                raise ScenarioError(f"{self.file}: unknown key {self.where(k)} "
                                    f"(allowed{context}: {', '.join(allowed)})")

    def missing(self, name: str, allowed: str) -> ScenarioError:
        return ScenarioError(f"{self.file}: missing key {self.where(name)} (required: {allowed})")

    def table(self, name: str, required: bool = False, allowed: str = "a table") -> _Table:
        if name not in self.data:
            if required:
                raise self.missing(name, allowed)
            return _Table(self.file, (*self.key, name), {})
        return _Table(self.file, (*self.key, name), self.data[name])

    def tables(self, name: str) -> list[_Table]:
        items = self.data.get(name, [])
        if not isinstance(items, list):
            raise self.error(name, items, f"must be an array of tables ([[{self.where(name)}]] or [{{...}}, ...])")
        return [_Table(self.file, (*self.key, name, i), item) for i, item in enumerate(items)]

    def read(self, rule: _Rule) -> Any:
        """Return the SI value of ``rule.key``, or its default; refuse a missing required key or a bad value."""
        if rule.key not in self.data:
            if rule.default is _REQUIRED:
                raise self.missing(rule.key, rule.allowed())
            return rule.to_si(rule.default)
        raw = self.data[rule.key]
        problem = rule.problem(raw)
        if problem:
            raise self.error(rule.key, raw, problem)
        return rule.to_si(raw)

    def read_fields(self, cls: type) -> dict[str, Any]:
        return {name: self.read(rule) for name, rule in _rules(cls)}

    def build(self, cls: type, key: tuple[str | int, ...] | None = None, **kwargs: Any) -> Any:
        """``cls(**kwargs)``, its (relative) error messages prefixed with the file and this table's key."""
        try:
            return cls(**kwargs)
        except ParameterError as e:
            prefix = _key(self.key if key is None else key)
            raise ScenarioError(f"{self.file}: {prefix}.{e}" if prefix else f"{self.file}: {e}") from None


def _keys(cls: type, *extra: str) -> list[str]:
    return [rule.key for _, rule in _rules(cls)] + list(extra)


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


def _flatten(table: _Table, prefix: str = "") -> dict[str, Any]:
    """``{"load": {"x_cc": 1}}`` (unquoted dotted keys, sub-tables) as ``{"load.x_cc": 1}``."""
    out: dict[str, Any] = {}
    for k, v in table.data.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(_Table(table.file, table.key, v), f"{name}."))
        else:
            out[name] = v
    return out


def _read_plant(root: _Table) -> tuple[str, dict[str, float], ValveParams]:
    plant = root.table("plant", required=True, allowed="a table with preset and, optionally, set")
    plant.only(["preset", "set"])
    name = plant.read(_PRESET)
    base = PRESETS[name]
    settings = plant.table("set")
    groups = [f.name for f in dataclasses.fields(ValveParams)]
    present = [g for g in groups if getattr(base, g) is not None]
    overrides: dict[str, float] = {}
    for key, value in _flatten(settings).items():
        where = _key((*settings.key, key))
        group, _, param = key.partition(".")
        if group not in groups or getattr(base, group) is None:
            why = f"plant.preset = {_value(name)} has no {group} extension; " if group in groups else ""
            raise ScenarioError(f"{root.file}: unknown key {where} ({why}allowed: names in "
                                f"{', '.join(present)}, as `pwmctl params --preset {name}` lists them)")
        fields = _param_fields(getattr(base, group))
        if param not in fields:
            raise ScenarioError(f"{root.file}: unknown key {where} (allowed in {group}: {', '.join(fields)})")
        _, problem = _param_problem(value, fields[param].metadata)
        if problem:
            raise ScenarioError(f"{root.file}: {where} = {_value(value)}: {problem}")
        overrides[key] = _as_float(value)
    try:
        params = with_overrides(base, overrides)
    except ParameterError as e:
        raise ScenarioError(f"{root.file}: {_key(settings.key)}: {e}") from None
    return name, overrides, params


def _read_sensors(root: _Table) -> dict[str, Any]:
    sensors = root.table("sensors")
    sensors.only(list(SENSORS))
    out = {}
    for name, base in _SENSOR_BASES.items():
        table = sensors.table(name)
        fields = _param_fields(base)
        table.only(list(fields))
        changes = {}
        for key, value in table.data.items():
            si, problem = _param_problem(value, fields[key].metadata)
            if problem:
                raise table.error(key, value, problem)
            changes[fields[key].name] = si
        try:
            out[name] = dataclasses.replace(base, **changes)
        except ParameterError as e:
            raise ScenarioError(f"{root.file}: {_key(table.key)}: {e}") from None
    return out


def _read_controller(root: _Table) -> ControllerSpec:
    table = root.table("controller", required=True, allowed="a table with kind and, optionally, "
                       + ", ".join(_keys(ControllerSpec, "tuning", "mpc")[1:]))
    table.only(_keys(ControllerSpec, "tuning", "mpc"))
    kwargs = table.read_fields(ControllerSpec)
    for name, cls in (("tuning", TuningSpec), ("mpc", MPCSpec)):
        sub = table.table(name)
        sub.only(_keys(cls))
        kwargs[name] = sub.build(cls, **sub.read_fields(cls))
    return table.build(ControllerSpec, **kwargs)


def _read_estimator(root: _Table) -> EstimatorSpec:
    table = root.table("estimator")
    table.only(_keys(EstimatorSpec))
    return table.build(EstimatorSpec, **table.read_fields(EstimatorSpec))


def _read_reference(root: _Table) -> Reference:
    table = root.table("reference", required=True, allowed="a table with initial_lpm and, optionally, steps, ramps")
    table.only(_keys(Reference, "steps", "ramps"))
    initial = table.read(_rule(Reference, "initial"))
    parts: dict[str, list[Any]] = {}
    for name, cls in (("steps", ReferenceStep), ("ramps", ReferenceRamp)):
        parts[name] = []
        for item in table.tables(name):
            item.only(_keys(cls))
            parts[name].append(item.build(cls, **item.read_fields(cls)))
    return table.build(Reference, initial=initial, steps=tuple(parts["steps"]), ramps=tuple(parts["ramps"]))


def _read_disturbance(item: _Table) -> Disturbance:
    kind = item.read(_KIND)
    sensor = item.read(_SENSOR) if kind in _SENSOR_KINDS else None
    rules = _disturbance_rules(kind, sensor)
    allowed = ["kind"] + (["sensor"] if sensor else []) + [r.key for r in rules.values()]
    context = f' for kind = "{kind}"' + (f', sensor = "{sensor}"' if sensor else "")
    item.only(allowed, context)
    values = {name: item.read(rule) for name, rule in rules.items()}
    values.setdefault("end", values["start"])
    values.setdefault("value", 0.0)
    return item.build(Disturbance, kind=kind, sensor=sensor, **values)


def _read_sweep(root: _Table, has_steps: bool) -> SweepSpec | None:
    if "sweep" not in root.data:
        return None
    table = root.table("sweep")
    table.only(_keys(SweepSpec, "parameters", "spec"))
    kwargs = table.read_fields(SweepSpec)
    mode = kwargs["mode"]
    if "parameters" not in table.data:
        raise table.missing("parameters", "[[sweep.parameters]] tables, each with a name and "
                            + ("a distribution" if mode == "monte-carlo" else "values"))
    parameters = []
    for item in table.tables("parameters"):
        item.only(["name", "distribution", *_GRID_KEYS, "mean", "std", "median", "sigma"])
        distribution = item.read(_rule(SweepParameter, "distribution"))
        if mode == "monte-carlo" and distribution is None:
            raise item.missing("distribution", 'mode = "monte-carlo": one of '
                               + ", ".join(f'"{d}"' for d in SWEEP_DISTRIBUTIONS))
        if mode == "grid" and distribution is not None:
            raise item.error("distribution", distribution, 'not allowed for mode = "grid" (a grid axis takes '
                             "values = [...], or low, high and count)")
        if distribution is None:
            has_values = "values" in item.data
            allowed = ["name", "values"] if has_values else ["name", "low", "high", "count"]
            context = " for a grid axis with values" if has_values else " for a grid axis"
            required = allowed[1:]
            what = "values = [...], or low, high and count"
        else:
            required = list(_DISTRIBUTION_KEYS[distribution])
            allowed = ["name", "distribution", *required] + (["low", "high"] if distribution != "uniform" else [])
            context = f' for distribution = "{distribution}"'
            what = f'{", ".join(required)} for distribution = "{distribution}"'
        item.only(allowed, context)
        for key in ["name", *required]:
            if key not in item.data:
                raise item.missing(key, "a parameter name" if key == "name" else what)
        fields = item.read_fields(SweepParameter)
        values = None
        if distribution is None and "values" in item.data:
            raw = item.data["values"]
            if (not isinstance(raw, list) or not raw or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(_as_float(v))
                    for v in raw)):
                raise item.error("values", raw, "must be a non-empty array of finite numbers")
            values = tuple(_as_float(v) for v in raw)
        parameters.append(item.build(SweepParameter, **fields, values=values))
    if not parameters:
        raise table.error("parameters", table.data["parameters"], "must name at least one parameter")
    if "spec" in table.data:
        sub = table.table("spec")
        sub.only(_keys(SweepCriteria))
        criteria = sub.build(SweepCriteria, **sub.read_fields(SweepCriteria))
    else:
        criteria = DEFAULT_SWEEP_CRITERIA if has_steps else SweepCriteria(steady_state_error_pct=1.0)
    return table.build(SweepSpec, **kwargs, parameters=tuple(parameters), spec=criteria)


_TOP_KEYS = ["name", "description", "duration_s", "seed", "plant", "model", "controller", "estimator", "sensors",
             "reference", "disturbances", "sweep"]


def scenario_from_dict(data: Mapping[str, Any], path: str | Path) -> Scenario:
    """Check a scenario given as its TOML-shaped dict (display units) and convert it to SI.

    Parameters
    ----------
    data
        What ``tomllib`` reads from a scenario file.
    path
        The scenario's file: named in messages; the model file is relative to its folder; its stem is the
        default name.

    Returns
    -------
    Scenario
        The checked scenario, SI throughout.

    Raises
    ------
    ScenarioError
        For any problem, naming the file, the dotted key, the bad value and what is allowed.

    """
    path = Path(path)
    file = str(path)
    root = _Table(file, (), data)
    root.only(_TOP_KEYS)
    top = {name: root.read(rule if name != "name" else rule.within(default=path.stem)) for name, rule in
           _rules(Scenario)}
    preset_name, overrides, params = _read_plant(root)
    model = root.table("model", required=True, allowed="a table with file")
    model.only(["file"])
    model_path = (path.parent / model.read(_MODEL_FILE)).resolve()
    if not model_path.is_file():
        raise model.error("file", model.data["file"], f"no such file {model_path} (a model file, relative to "
                          "the scenario's folder)")
    controller = _read_controller(root)
    estimator = _read_estimator(root)
    sensors = _read_sensors(root)
    reference = _read_reference(root)
    disturbances = tuple(_read_disturbance(item) for item in root.tables("disturbances"))
    sweep = _read_sweep(root, has_steps=bool(reference.steps))
    return Scenario(path=path, **top, preset=preset_name, overrides=overrides, params=params, model_path=model_path,
                    controller=controller, estimator=estimator, flow_sensor=sensors["flow"],
                    pressure_sensor=sensors["pressure"], reference=reference, disturbances=disturbances,
                    sweep=sweep)


def _toml_error(file: str, text: str, err: Exception) -> ScenarioError:
    message = str(err)
    line = getattr(err, "lineno", None)
    match = re.search(r"\s*\(at line (\d+), column (\d+)\)$", message)
    if match:
        line = line or int(match.group(1))
        message = f"{message[:match.start()]}, column {match.group(2)}"
    elif message.endswith("(at end of document)"):
        line = line or text.count("\n") + 1
        message = message.removesuffix("(at end of document)").rstrip() + ", at end of document"
    where = f"line {line}: " if line else ""
    return ScenarioError(f"{file}: {where}invalid TOML ({message})")


def load_scenario(path: str | Path) -> Scenario:
    """Read, check and convert a scenario file.

    Parameters
    ----------
    path
        A TOML scenario file; see the module docstring for its keys.

    Returns
    -------
    Scenario
        The checked scenario, SI throughout.

    Raises
    ------
    ScenarioError
        For an unreadable file, invalid TOML or any invalid key, naming the file, the key, the value and
        what is allowed.

    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ScenarioError(f"{path}: cannot read the scenario ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise ScenarioError(f"{path}: line {line}: invalid TOML (not UTF-8: {e.reason})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise _toml_error(str(path), text, e) from None
    return scenario_from_dict(data, path)


# --- writing ---------------------------------------------------------------------------------------------------


def _dump(obj: Any) -> dict[str, Any]:
    return {rule.key: rule.shown(getattr(obj, name)) for name, rule in _rules(obj) if getattr(obj, name) is not None}


def _sensor_changes(sensor: Any, base: Any) -> dict[str, float]:
    out = {}
    for key, f in _param_fields(base).items():
        value = getattr(sensor, f.name)
        if value != getattr(base, f.name):
            out[key] = _shown(value, UNITS[f.metadata["unit"]][1])
    return out


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """Convert a scenario back to its TOML-shaped dict, in display units; ``scenario_from_dict`` of it equals ``s``.

    Parameters
    ----------
    s
        A scenario.

    Returns
    -------
    dict
        Keys as in a scenario file; defaults written out, None (unset) values and empty sections left out.

    """
    out: dict[str, Any] = _dump(s)
    out["plant"] = {"preset": s.preset, **({"set": dict(s.overrides)} if s.overrides else {})}
    out["model"] = {"file": _model_file(s.model_path, s.path)}
    out["controller"] = {**_dump(s.controller), "tuning": _dump(s.controller.tuning), "mpc": _dump(s.controller.mpc)}
    out["estimator"] = _dump(s.estimator)
    sensors = {name: _sensor_changes(getattr(s, f"{name}_sensor"), base) for name, base in _SENSOR_BASES.items()}
    sensors = {name: changes for name, changes in sensors.items() if changes}
    if sensors:
        out["sensors"] = sensors
    reference = _dump(s.reference)
    if s.reference.steps:
        reference["steps"] = [_dump(x) for x in s.reference.steps]
    if s.reference.ramps:
        reference["ramps"] = [_dump(x) for x in s.reference.ramps]
    out["reference"] = reference
    if s.disturbances:
        out["disturbances"] = [d.to_dict() for d in s.disturbances]
    if s.sweep is not None:
        out["sweep"] = {**_dump(s.sweep),
                        "parameters": [{**_dump(p), **({"values": list(p.values)} if p.values is not None else {})}
                                       for p in s.sweep.parameters],
                        "spec": _dump(s.sweep.spec)}
    return out
