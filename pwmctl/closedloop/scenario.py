"""The scenario schema: one closed-loop test case as frozen dataclasses in SI, each checking its own values.

The file format (TOML keys with display units, defaults, reading and writing) is :mod:`pwmctl.closedloop.scenario_file`.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.closedloop.builtin import builtin_model
from pwmctl.closedloop.loop import PLANT_DISTURBANCES, SENSOR_DISTURBANCES
from pwmctl.closedloop.rules import (
    ScenarioError,
    _check,
    _check_rules,
    _fail,
    _model_file,
    _need,
    _param_problem,
    _Rule,
    _rule,
    _spec,
    _value,
)
from pwmctl.closedloop.sweep_spec import _STEP_CRITERIA, SweepSpec, _sweep_field, sweep_parameter_names
from pwmctl.params import (
    BAR,
    LPM,
    MM,
    PRESETS,
    RPM,
    UNITS,
    ParameterError,
    ValveParams,
    with_overrides,
)
from pwmctl.rig.sensors import FlowSensorParams, PressureSensorParams

if sys.version_info >= (3, 11):
    pass
else:  # pragma: no cover - python 3.10
    pass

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
    "SweepSpec",
    "TuningSpec",
    "sweep_parameter_names",
]

DEG = math.pi / 180.0  # rad per degree
SENSORS = ("flow", "pressure")
DISTURBANCE_KINDS = PLANT_DISTURBANCES + SENSOR_DISTURBANCES
_STEP_KINDS = ("needle", "pump_speed", "valve_speed", "outlier")  # end == start
_SENSOR_KINDS = SENSOR_DISTURBANCES
# Without sample_time_s the controller runs once per PWM cycle, 60 Hz on the rig at 1800 rpm.
_DEFAULT_NYQUIST_HZ = 30.0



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

    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return the reference as segments from each knot on: knot [s], base value, change, its duration.

        Built once (the reference is frozen): a step is a knot with no change after it, a ramp a knot with its
        change over its duration and a knot at its end. A later knot at the same time wins, as a later event did.
        """
        cached = self.__dict__.get("_segments_cache")
        if cached is not None:
            return cached
        knots, base, delta, span = [-math.inf], [self.initial], [0.0], [1.0]
        current = self.initial
        events = [(s.at, 0, s) for s in self.steps] + [(r.start, 1, r) for r in self.ramps]
        for _, _, ev in sorted(events, key=lambda e: (e[0], e[1])):
            if isinstance(ev, ReferenceStep):
                knots.append(ev.at), base.append(ev.value), delta.append(0.0), span.append(1.0)
            else:
                knots.append(ev.start), base.append(current), delta.append(ev.value - current)
                span.append(ev.end - ev.start)
                knots.append(ev.end), base.append(ev.value), delta.append(0.0), span.append(1.0)
            current = ev.value
        table = tuple(np.array(a, dtype=float) for a in (knots, base, delta, span))
        object.__setattr__(self, "_segments_cache", table)
        return table

    def values(self, t: np.ndarray) -> np.ndarray:
        """Evaluate the reference [m^3/s] at the times ``t`` [s] (any shape); before 0 it is the initial value.

        O(log n) per time in the number of steps and ramps (a binary search on the knots).
        """
        t = np.asarray(t, dtype=float)
        knots, base, delta, span = self._segments()
        i = np.searchsorted(knots, t, side="right") - 1
        i = np.clip(i, 0, len(knots) - 1)  # NaN times land on the first segment; the value stays NaN-free
        frac = np.clip((t - knots[i]) / span[i], 0.0, 1.0)
        return np.where(delta[i] == 0.0, base[i], base[i] + delta[i] * frac)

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
    # Bounded far beyond any rig (the needle is 0.8 mm^2, the pipe's bore 79 mm^2; shafts turn at 1800 rpm): beyond
    # that a value is a typo, and 1e308 would only end in an integrator failure that names no key.
    ("needle", None): _Rule("needle_valve_area_mm2", scale=UNITS["mm2"][1], unit="mm^2", low=0.0, low_open=True,
                            high=1000.0),
    ("pump_speed", None): _Rule("pump_speed_rpm", scale=RPM, unit="rpm", low=0.0, low_open=True, high=100000.0),
    ("valve_speed", None): _Rule("valve_speed_rpm", scale=RPM, unit="rpm", low=0.0, low_open=True, high=100000.0),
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


#: The controller kinds a scenario can name.
CONTROLLER_KINDS = ("pi", "pid", "scheduled-pi", "scheduled-pid", "mpc", "nmpc")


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
class NMPCSpec:
    """Horizon, weights and the EKF's disturbance rates of the nonlinear MPC (controllers/nmpc.py)."""

    horizon: int = _spec(_Rule("horizon", kind="integer", default=20, low=4, high=200))
    output_weight: float = _spec(_Rule("output_weight", default=1.0, low=0.0, low_open=True))
    move_weight: float = _spec(_Rule("move_weight", default=0.002, low=1e-6))
    conductance_rate: float = _spec(_Rule("conductance_rate_per_s", default=0.05, unit="1/s", low=0.0,
                                          low_open=True, high=100.0))
    disturbance_rate: float = _spec(_Rule("disturbance_rate_lpm_per_s", default=0.2, scale=LPM, unit="(L/min)/s",
                                          low=0.0, low_open=True, high=1000.0))
    reference_time_constant: float = _spec(_Rule("reference_time_constant_s", default=0.0, unit="s", low=0.0,
                                                 high=100.0))

    def __post_init__(self) -> None:
        _check_rules(self)


@dataclass(frozen=True)
class ScheduleSpec:
    """The gain schedule of a scheduled PI/PID (controllers/scheduled.py): knots [Pa] and the feedforward."""

    points: int = _spec(_Rule("points", kind="integer", default=5, low=1, high=20))
    # None: 0.4x and 2.5x the identified load pressure (controllers.scheduled.schedule_knots)
    pressure_min: float | None = _spec(_Rule("pressure_min_bar", default=None, scale=BAR, unit="bar", low=0.0,
                                             low_open=True))
    pressure_max: float | None = _spec(_Rule("pressure_max_bar", default=None, scale=BAR, unit="bar", low=0.0,
                                             low_open=True))
    feedforward: bool = _spec(_Rule("feedforward", kind="bool", default=True))
    # None: 1/(2 pi f_c), f_c the nominal tuning's crossover (the closed loop's own time constant)
    reference_time_constant: float | None = _spec(_Rule("reference_time_constant_s", default=None, unit="s",
                                                        low=0.0, high=100.0))

    def __post_init__(self) -> None:
        _check_rules(self)
        if self.pressure_min is not None and self.pressure_max is not None:
            _check(_rule(self, "pressure_min").within(high=self.pressure_max / BAR, high_open=True,
                                                      note="below pressure_max_bar"), self.pressure_min)


@dataclass(frozen=True)
class ControllerSpec:
    """The controller: kind, feedback signal, sample time [s], stroke limits [m] and rate limit [m/s].

    ``sample_time`` None is the model's sample time (one PWM cycle); ``stroke_min`` None is 0 and
    ``stroke_max`` None the plant's full stroke.
    """

    kind: str = _spec(_Rule("kind", kind="choice", options=CONTROLLER_KINDS))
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
    nmpc: NMPCSpec = field(default_factory=NMPCSpec)
    schedule: ScheduleSpec = field(default_factory=ScheduleSpec)

    def __post_init__(self) -> None:
        _check_rules(self)
        _need(self, "schedule", ScheduleSpec, "a ScheduleSpec")
        _need(self, "tuning", TuningSpec, "a TuningSpec")
        _need(self, "mpc", MPCSpec, "an MPCSpec")
        _need(self, "nmpc", NMPCSpec, "an NMPCSpec")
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




# --- the scenario ----------------------------------------------------------------------------------------------

_PRESET = _Rule("preset", kind="choice", options=tuple(sorted(PRESETS)))
_MODEL_FILE = _Rule("file", kind="path")
#: Most plant time a sweep may simulate (runs x duration_s): about a day of wall time on two cores.
MAX_SWEEP_SIMULATED_S = 2.0e5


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
    model_builtin: str | None = None  # [model] builtin: the shipped model's name (model_path is its file)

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
        if self.model_builtin is not None:
            try:
                expected = builtin_model(self.model_builtin)
            except ParameterError as exc:
                raise _fail("model.builtin", self.model_builtin, str(exc).split("; ", 1)[-1]) from None
            if Path(self.model_path).resolve() != expected:
                raise ScenarioError(f"model_path: must be the built-in model {self.model_builtin!r}'s file")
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
        if c.kind == "nmpc" and c.sample_time is not None and abs(c.sample_time / self.params.cycle_period - 1) > 1e-6:
            raise _fail("controller.sample_time_s", c.sample_time,
                        f"the NMPC samples once per PWM cycle ({self.params.cycle_period:.6g} s at this plant's valve "
                        "speed), as its averaged model does: leave the key out, or give that")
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
        simulated = sw.size * self.duration
        if simulated > MAX_SWEEP_SIMULATED_S:
            raise _fail("sweep", f"{sw.size} runs", f"of duration_s = {_value(self.duration)} simulate "
                        f"{simulated:.3g} s of plant time; a sweep may simulate at most {MAX_SWEEP_SIMULATED_S:g} s "
                        "(fewer runs or a shorter duration; about a day on two cores)")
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
