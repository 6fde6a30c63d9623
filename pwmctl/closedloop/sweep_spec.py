"""A scenario's ``[sweep]`` table as data: what a study varies, and what each of its runs is held to.

The parameters varied (a grid or Monte Carlo draws), the step specification of each run, and how the study designs
and seeds its runs.
:mod:`pwmctl.closedloop.sweep` runs it; a single run (``run_scenario``) ignores it.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pwmctl.closedloop.rules import (
    _SENSOR_BASES,
    ScenarioError,
    _check_rules,
    _fail,
    _need,
    _param_fields,
    _Rule,
    _rules,
    _spec,
    _value,
)
from pwmctl.params import (
    PRESETS,
    ValveParams,
    iter_parameters,
)

if sys.version_info >= (3, 11):
    pass
else:  # pragma: no cover - python 3.10
    pass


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
