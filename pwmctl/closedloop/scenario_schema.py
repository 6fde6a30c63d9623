"""A JSON Schema of the scenario format, made from the same rules that check a scenario when it is read.

``pwmctl scenario schema > pwmctl-scenario.schema.json`` gives editors (VS Code with a TOML extension such as Even
Better TOML, via a ``#:schema`` line or its settings) the keys, their units, ranges, defaults and choices. The
schema describes what the reader accepts key by key; checks across keys (a ramp inside the run, a stroke inside
the porting range, a step criterion without a step) stay with ``pwmctl scenario check``.
"""

from __future__ import annotations

import math
from typing import Any

from pwmctl.closedloop.builtin import builtin_models
from pwmctl.closedloop.rules import _REQUIRED, _SENSOR_BASES, _param_fields, _Rule, _rules
from pwmctl.closedloop.scenario import (
    _DISTURBANCE_VALUES,
    _END,
    _KIND,
    _MODEL_FILE,
    _PRESET,
    _SENSOR,
    _START,
    _TIME,
    ControllerSpec,
    EstimatorSpec,
    MPCSpec,
    NMPCSpec,
    Reference,
    ReferenceRamp,
    ReferenceStep,
    Scenario,
    ScheduleSpec,
    TuningSpec,
)
from pwmctl.closedloop.sweep_spec import _DISTRIBUTION_KEYS, SweepCriteria, SweepParameter, SweepSpec
from pwmctl.params import PRESETS, iter_parameters

SCHEMA_ID = "https://pwmctl.invalid/scenario.schema.json"  # an identifier, not an address: nothing is fetched


def rule_schema(rule: _Rule) -> dict[str, Any]:
    """JSON Schema of one key, from its rule (display units, as in the file)."""
    out: dict[str, Any]
    if rule.kind in ("number", "integer"):
        out = {"type": rule.kind}
        if math.isfinite(rule.low):
            out["exclusiveMinimum" if rule.low_open else "minimum"] = rule.low
        if math.isfinite(rule.high):
            out["exclusiveMaximum" if rule.high_open else "maximum"] = rule.high
        if rule.nonzero:
            out["not"] = {"const": 0}
    elif rule.kind == "bool":
        out = {"type": "boolean"}
    elif rule.kind == "choice":
        out = {"enum": list(rule.options)}
    elif rule.kind == "subset":
        out = {"type": "array", "items": {"enum": list(rule.options)}, "uniqueItems": True, "minItems": 1}
    elif rule.kind in ("name", "path"):
        out = {"type": "string", "minLength": 1}
    else:
        out = {"type": "string"}
    out["description"] = rule.allowed()
    if rule.default is not _REQUIRED and rule.default is not None:
        out["default"] = list(rule.default) if isinstance(rule.default, tuple) else rule.default
    return out


def _table(cls: Any, extra: dict[str, Any] | None = None, required: tuple[str, ...] = ()) -> dict[str, Any]:
    props = {rule.key: rule_schema(rule) for _, rule in _rules(cls)}
    props.update(extra or {})
    need = [rule.key for _, rule in _rules(cls) if rule.default is _REQUIRED] + list(required)
    out: dict[str, Any] = {"type": "object", "properties": props, "additionalProperties": False}
    if need:
        out["required"] = sorted(set(need))
    return out


def _parameter_table(base: Any) -> dict[str, Any]:
    props = {}
    for name, f in _param_fields(base).items():
        meta = f.metadata
        entry: dict[str, Any] = {"type": "integer" if meta["integer"] else "number",
                                 "description": f"{meta.get('doc', '')} [{meta['unit']}]".strip()}
        props[name] = entry
    return {"type": "object", "properties": props, "additionalProperties": False}


def _plant_set() -> dict[str, Any]:
    """``plant.set``: dotted names (quoted keys) or nested tables, the names of every preset's groups."""
    flat: dict[str, Any] = {}
    for params in PRESETS.values():
        for name, _, unit, doc in iter_parameters(params):
            flat.setdefault(name, {"type": "number", "description": f"{doc} [{unit}]"})
    groups: dict[str, dict[str, Any]] = {}
    for name, entry in flat.items():
        group, _, key = name.partition(".")
        groups.setdefault(group, {"type": "object", "properties": {}, "additionalProperties": False})
        groups[group]["properties"][key] = entry
    return {"type": "object", "properties": {**flat, **groups}, "additionalProperties": False,
            "description": "overrides by the names `pwmctl params --preset NAME` lists, in their units"}


def _disturbance() -> dict[str, Any]:
    props: dict[str, Any] = {"kind": rule_schema(_KIND), "sensor": rule_schema(_SENSOR)}
    for rule in (_TIME, _START, _END, *_DISTURBANCE_VALUES.values()):
        props.setdefault(rule.key, rule_schema(rule))
    return {"type": "object", "properties": props, "required": ["kind"], "additionalProperties": False,
            "description": "needle {at_s, needle_valve_area_mm2} | pump_speed {at_s, pump_speed_rpm} | valve_speed "
                           "{at_s, valve_speed_rpm} | dropout {sensor, start_s, end_s} | outlier {sensor, at_s, "
                           "offset_lpm | offset_bar} | noise {sensor, start_s, end_s, noise_std_lpm | noise_std_bar}"}


def _sweep() -> dict[str, Any]:
    keys = {"values": {"type": "array", "items": {"type": "number"}, "minItems": 1},
            "count": {"type": "integer", "minimum": 1}}
    for names in _DISTRIBUTION_KEYS.values():
        for k in names:
            keys.setdefault(k, {"type": "number"})
    for k in ("low", "high"):
        keys[k] = {"type": "number"}
    parameter = _table(SweepParameter, keys, required=("name",))
    return _table(SweepSpec, {"parameters": {"type": "array", "items": parameter, "minItems": 1},
                              "spec": _table(SweepCriteria)})


def scenario_schema() -> dict[str, Any]:
    """Return the JSON Schema (draft 2020-12) of a scenario file."""
    top = {rule.key: rule_schema(rule) for _, rule in _rules(Scenario)}
    model = {"type": "object", "additionalProperties": False,
             "properties": {"file": {**rule_schema(_MODEL_FILE),
                                     "description": "a model file (model.json of pwmctl identify), relative to the "
                                                    "scenario's folder"},
                            "builtin": {"enum": builtin_models(), "description": "a model shipped with pwmctl"}},
             "oneOf": [{"required": ["file"]}, {"required": ["builtin"]}]}
    reference = _table(Reference, {"steps": {"type": "array", "items": _table(ReferenceStep)},
                                   "ramps": {"type": "array", "items": _table(ReferenceRamp)}})
    controller = _table(ControllerSpec, {"tuning": _table(TuningSpec), "mpc": _table(MPCSpec),
                                         "nmpc": _table(NMPCSpec), "schedule": _table(ScheduleSpec)})
    sensors = {"type": "object", "additionalProperties": False,
               "properties": {name: _parameter_table(base) for name, base in _SENSOR_BASES.items()}}
    properties = {
        **top,
        "plant": {"type": "object", "additionalProperties": False, "required": ["preset"],
                  "properties": {"preset": {"anyOf": [rule_schema(_PRESET), {
                      "type": "string", "pattern": r"\.[Tt][Oo][Mm][Ll]$",
                      "description": "a preset file (pwmctl calibrate --data writes them), relative to the "
                                     "scenario's folder"}]}, "set": _plant_set()}},
        "model": model,
        "controller": controller,
        "estimator": _table(EstimatorSpec),
        "sensors": sensors,
        "reference": reference,
        "disturbances": {"type": "array", "items": _disturbance()},
        "sweep": _sweep(),
    }
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": SCHEMA_ID,
            "title": "pwmctl scenario", "description": "One closed-loop test case of pwmctl (TOML); SI is not used "
            "in the file: every key carries its unit in its name.", "type": "object", "properties": properties,
            "required": ["duration_s", "plant", "model", "controller", "reference"], "additionalProperties": False}
