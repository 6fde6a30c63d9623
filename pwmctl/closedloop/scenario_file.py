"""Scenario files: one closed-loop test case in TOML, checked and converted to SI once, on load.

A scenario names the plant (a preset and overrides), the identified model the controller is designed on, the
controller and the estimator, the sensors, the flow reference and the disturbances. Keys carry their display
unit (``duration_s``, ``initial_lpm``, ``needle_valve_area_mm2``); the dataclasses of
:mod:`pwmctl.closedloop.scenario` hold SI only.

Keys (defaults in brackets; ``*`` marks a required key)::

    name [file stem], description [""], duration_s* (0, 600], seed [0] integer >= 0
    [plant]       preset* (a name, or a preset file *.toml relative to the scenario's folder, as pwmctl calibrate
                  --data writes), set [{}] (dotted display names of `pwmctl params`, values in their unit; over
                  the preset file's)
    [model]       file (relative to the scenario's folder) | builtin (a shipped model: "omara-rig"), one of them*
    [controller]  kind* pi|pid|scheduled-pi|scheduled-pid|mpc|nmpc, feedback [estimate]|measurement,
                  sample_time_s [model's], stroke_min_mm [0], stroke_max_mm [full stroke], rate_limit_mm_per_s [400]
    [controller.tuning]  method [ms-constrained]|loop-shaping, max_sensitivity [1.4],
                  max_complementary_sensitivity [1], phase_margin_deg [60],
                  crossover_hz [1], setpoint_weight [1], derivative_weight [0], derivative_filter [10]
    [controller.mpc]     horizon [40], control_horizon [8], output_weight [1], move_weight [0.05],
                  gain_schedule [false], max_iter [100], reference_time_constant_s [0.3]
    [controller.nmpc]    horizon [20], output_weight [1], move_weight [0.002], conductance_rate_per_s [0.05],
                  disturbance_rate_lpm_per_s [0.2], reference_time_constant_s [0]
                  (needs a model file with a nonlinear_model: pwmctl identify writes one)
    [controller.schedule]  points [5], pressure_min_bar [0.4x the model's], pressure_max_bar [2.5x],
                  feedforward [true], reference_time_constant_s [1/(2 pi crossover)]   (scheduled-pi|pid;
                  tuned as [controller.tuning] at each knot; needs a nonlinear_model too)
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
import math
import re
import sys
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pwmctl.closedloop.builtin import builtin_model, builtin_models
from pwmctl.closedloop.rules import (
    _REQUIRED,
    _SENSOR_BASES,
    ScenarioError,
    _as_float,
    _key,
    _model_file,
    _param_fields,
    _param_problem,
    _Rule,
    _rule,
    _rules,
    _shown,
    _value,
)
from pwmctl.closedloop.scenario import (
    _KIND,
    _MODEL_FILE,
    _PRESET,
    _SENSOR,
    _SENSOR_KINDS,
    SENSORS,
    ControllerSpec,
    Disturbance,
    EstimatorSpec,
    MPCSpec,
    NMPCSpec,
    Reference,
    ReferenceRamp,
    ReferenceStep,
    Scenario,
    ScheduleSpec,
    TuningSpec,
    _disturbance_rules,
)
from pwmctl.closedloop.sweep_spec import (
    _DISTRIBUTION_KEYS,
    _GRID_KEYS,
    DEFAULT_SWEEP_CRITERIA,
    SWEEP_DISTRIBUTIONS,
    SweepCriteria,
    SweepParameter,
    SweepSpec,
)
from pwmctl.params import (
    PRESETS,
    UNITS,
    ParameterError,
    ValveParams,
    is_preset_file,
    read_preset_file,
    with_overrides,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - python 3.10
    import tomli as tomllib

#: The keys of a scenario file, as the module docstring lists them (``pwmctl scenario new`` writes them in).
KEYS_HELP = textwrap.dedent(__doc__.split("key)::\n", 1)[1].split("\n\nEvery problem")[0]).strip("\n")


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


def _read_plant(root: _Table, folder: Path) -> tuple[str, dict[str, float], ValveParams]:
    plant = root.table("plant", required=True, allowed="a table with preset and, optionally, set")
    plant.only(["preset", "set"])
    given = plant.data.get("preset")
    from_file: dict[str, float] = {}
    if isinstance(given, str) and is_preset_file(given):
        # A preset file (pwmctl calibrate --data writes them), relative to the scenario's folder: its base preset
        # and its values, under the scenario's own plant.set. The scenario then holds them, and writes them out.
        try:
            name, from_file = read_preset_file(str(folder / given))
        except ParameterError as e:
            raise ScenarioError(f"{root.file}: plant.preset = {_value(given)}: {e}") from None
        try:
            with_overrides(PRESETS[name], from_file)
        except ParameterError as e:
            raise ScenarioError(f"{root.file}: plant.preset = {_value(given)}: preset file {folder / given}: "
                                f"{e}") from None
    else:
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
    overrides = {**from_file, **overrides}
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
                       + ", ".join(_keys(ControllerSpec, "tuning", "mpc", "nmpc", "schedule")[1:]))
    table.only(_keys(ControllerSpec, "tuning", "mpc", "nmpc", "schedule"))
    kwargs = table.read_fields(ControllerSpec)
    for name, cls in (("tuning", TuningSpec), ("mpc", MPCSpec), ("nmpc", NMPCSpec), ("schedule", ScheduleSpec)):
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
    preset_name, overrides, params = _read_plant(root, path.parent)
    model = root.table("model", required=True, allowed="a table with file or builtin")
    model.only(["file", "builtin"])
    builtin = None
    if "builtin" in model.data:
        if "file" in model.data:
            raise model.error("builtin", model.data["builtin"], "give file or builtin, not both")
        builtin = model.read(_Rule("builtin", kind="choice", options=tuple(builtin_models())))
        model_path = builtin_model(builtin)
    else:
        if "file" not in model.data:
            raise model.missing("file", "a model file relative to the scenario's folder, or builtin = "
                                + " | ".join(f'"{m}"' for m in builtin_models()))
        model_path = (path.parent / model.read(_MODEL_FILE)).resolve()
        if not model_path.is_file():
            raise model.error("file", model.data["file"], f"no such file {model_path} (a model file, relative to "
                              "the scenario's folder; or builtin = "
                              + " | ".join(f'"{m}"' for m in builtin_models()) + ")")
    controller = _read_controller(root)
    estimator = _read_estimator(root)
    sensors = _read_sensors(root)
    reference = _read_reference(root)
    disturbances = tuple(_read_disturbance(item) for item in root.tables("disturbances"))
    sweep = _read_sweep(root, has_steps=bool(reference.steps))
    return Scenario(path=path, **top, preset=preset_name, overrides=overrides, params=params, model_path=model_path,
                    controller=controller, estimator=estimator, flow_sensor=sensors["flow"],
                    pressure_sensor=sensors["pressure"], reference=reference, disturbances=disturbances,
                    sweep=sweep, model_builtin=builtin)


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
    return scenario_from_text(text, path)


def scenario_from_text(text: str, path: str | Path) -> Scenario:
    """Check a scenario given as TOML text; ``path`` is where it is (or will be), for messages and model files."""
    path = Path(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise _toml_error(str(path), text, e) from None
    except RecursionError:  # the one TOML reader: a crafted file of nested arrays is refused here
        raise ScenarioError(f"{path}: invalid TOML (nested too deeply to be a scenario)") from None
    try:
        return scenario_from_dict(data, path)
    except RecursionError:
        raise ScenarioError(f"{path}: nested too deeply to be a scenario") from None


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
    out["model"] = {"builtin": s.model_builtin} if s.model_builtin else {"file": _model_file(s.model_path, s.path)}
    out["controller"] = {**_dump(s.controller), "tuning": _dump(s.controller.tuning), "mpc": _dump(s.controller.mpc),
                         "nmpc": _dump(s.controller.nmpc), "schedule": _dump(s.controller.schedule)}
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


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not math.isfinite(value):
            raise ScenarioError(f"cannot write {value!r} in a scenario file")
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ScenarioError(f"cannot write a {type(value).__name__} in a scenario file")


def _toml_table(data: Mapping[str, Any], name: str, lines: list[str]) -> None:
    scalars = {k: v for k, v in data.items() if not isinstance(v, Mapping)
               and not (isinstance(v, list) and v and all(isinstance(x, Mapping) for x in v) and name == ""
                        and k == "disturbances")}
    if name and (scalars or not data):
        lines += ["", f"[{name}]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
    for k, v in data.items():
        if isinstance(v, Mapping):
            _toml_table(v, f"{name}.{k}" if name else k, lines)
    for item in data.get("disturbances", []) if name == "" else []:
        lines += ["", "[[disturbances]]"] + [f"{k} = {_toml_value(v)}" for k, v in item.items()]


def scenario_to_toml(s: Scenario, header: str = "") -> str:
    """Write a scenario as the TOML text :func:`load_scenario` reads (:func:`scenario_to_dict`'s keys).

    Parameters
    ----------
    s
        A scenario; its ``path`` should be where the text will be written, so that a model file is named
        relative to it.
    header
        A comment for the top of the file (each line is prefixed with ``#``).

    Returns
    -------
    str
        The file's text; ``scenario_from_text`` of it equals ``s``.

    """
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    _toml_table(scenario_to_dict(s), "", lines)
    return "\n".join(lines).lstrip("\n") + "\n"
