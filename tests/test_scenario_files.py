"""Scenario files wherever they are: built-in scenarios and models, `pwmctl scenario new | check | schema | list`."""

import json
import shutil
from pathlib import Path

import jsonschema
import pytest

from pwmctl.cli import main
from pwmctl.closedloop.builtin import DATA, builtin_model, builtin_models, builtin_scenario, builtin_scenarios
from pwmctl.closedloop.scenario_file import load_scenario, scenario_from_dict, scenario_to_dict, tomllib
from pwmctl.closedloop.scenario_schema import scenario_schema
from pwmctl.params import ParameterError

ROOT = Path(__file__).resolve().parents[1]


def test_the_shipped_scenarios_are_the_builtins_and_work_copied_anywhere(tmp_path):
    names = builtin_scenarios()
    assert set(names) == {p.stem for p in (ROOT / "scenarios").glob("*.toml")} and "setpoint-step" in names
    assert builtin_models() == ["omara-rig", "omara-rig-friction"]
    for name in names:
        copy = tmp_path / f"{name}.toml"
        shutil.copy(builtin_scenario(name), copy)  # alone in a folder without models/
        s = load_scenario(copy)
        assert s.model_builtin == "omara-rig" and s.model_path == builtin_model("omara-rig")
        again = scenario_from_dict(scenario_to_dict(s), copy)
        assert again == s  # the built-in model survives the round trip as a name
    with pytest.raises(ParameterError, match="built-in: load-disturbance"):
        builtin_scenario("nope")


def test_a_model_is_a_file_or_a_builtin_and_the_error_says_which(tmp_path, capsys):
    text = builtin_scenario("setpoint-step").read_text()
    cases = {
        'builtin = "omara-rig"  #': ('builtin = "other"  #', 'model.builtin = "other"', '"omara-rig"'),
        'builtin = "omara-rig"  # the shipped': ('file = "models/none.json"  # the shipped', "no such file",
                                               'builtin = "omara-rig"'),
    }
    for old, (new, *expected) in cases.items():
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace(old, new))
        assert main(["scenario", "check", str(bad)]) == 2
        err = capsys.readouterr().err
        assert all(e in err for e in expected), err
        assert len(err.strip().splitlines()) == 1
    both = tmp_path / "both.toml"
    both.write_text(text.replace('builtin = "omara-rig"', 'builtin = "omara-rig"\nfile = "x.json"'))
    assert main(["scenario", "check", str(both)]) == 2
    assert "give file or builtin, not both" in capsys.readouterr().err


def test_run_takes_a_builtin_scenario_by_name(capsys):
    from pwmctl.cli.common import _scenario_file

    assert _scenario_file("setpoint-step") == DATA / "setpoint-step.toml"
    assert _scenario_file("scenarios/setpoint-step.toml") == Path("scenarios/setpoint-step.toml")
    assert main(["run", "no-such-scenario", "--quiet"]) == 2
    assert "not a file or a built-in scenario" in capsys.readouterr().err


def test_scenario_new_writes_a_checked_commented_copy_and_never_overwrites(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["scenario", "new", "my-step", "--from", "load-disturbance"]) == 0
    capsys.readouterr()
    path = tmp_path / "my-step.toml"
    text = path.read_text()
    assert text.startswith("# my-step: made by `pwmctl scenario new my-step --from load-disturbance`")
    assert "[controller.mpc]" in text and 'name = "my-step"' in text  # every key listed, commented out
    s = load_scenario(path)
    assert s.name == "my-step" and s.disturbances == load_scenario(builtin_scenario("load-disturbance")).disturbances
    assert main(["scenario", "check", "my-step.toml"]) == 0
    assert "my-step.toml: ok: my-step, 4 s, pi on the estimate" in capsys.readouterr().out
    before = path.read_text()
    assert main(["scenario", "new", "my-step"]) == 2
    assert "exists; scenario new does not overwrite" in capsys.readouterr().err and path.read_text() == before
    for bad in ("", "../up", "a b"):
        assert main(["scenario", "new", bad]) == 2
        assert "NAME = " in capsys.readouterr().err
    assert main(["scenario", "new", "x", "--from", "nope"]) == 2
    assert "built-in: " in capsys.readouterr().err and not (tmp_path / "x.toml").exists()


def test_the_schema_accepts_every_shipped_scenario_and_refuses_what_the_reader_refuses(capsys):
    assert main(["scenario", "schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert schema == scenario_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    for name in builtin_scenarios():
        data = tomllib.loads(builtin_scenario(name).read_text())
        errors = list(validator.iter_errors(data))
        assert not errors, (name, [e.message for e in errors])
    data = tomllib.loads(builtin_scenario("setpoint-step").read_text())
    for path, value in ((("controller", "kind"), "pd"), (("duration_s",), -1.0), (("controller", "nope"), 1),
                        (("plant", "set", "circuit.pump_flow_lpn"), 3.0), (("estimator", "sensors"), ["flux"])):
        bad = json.loads(json.dumps(data))
        node = bad
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = value
        assert list(validator.iter_errors(bad)), path
        with pytest.raises(ParameterError):
            scenario_from_dict(bad, builtin_scenario("setpoint-step"))  # the reader refuses it too


def test_scenario_list_names_every_builtin(capsys):
    assert main(["scenario", "list"]) == 0
    out = capsys.readouterr().out
    for name in builtin_scenarios():
        assert out.count(f"{name} ") >= 1


def test_a_disturbance_beyond_any_rig_is_refused_naming_its_key(tmp_path, capsys):
    text = builtin_scenario("load-disturbance").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("needle_valve_area_mm2 = 1.0", "needle_valve_area_mm2 = 1e308"))
    assert main(["scenario", "check", str(bad)]) == 2
    assert "disturbances[0].needle_valve_area_mm2 = 1e+308: must be a number in (0, 1000] mm^2" in \
        capsys.readouterr().err


def test_a_scenario_takes_a_preset_file_under_its_own_set(tmp_path, capsys):
    """plant.preset may be a preset file (pwmctl calibrate --data writes them), relative to the scenario's folder."""
    from pwmctl.params import preset, with_overrides

    (tmp_path / "cal").mkdir()
    (tmp_path / "cal" / "preset.toml").write_text(
        'preset = "omara-rig"\n[set]\n"load.needle_valve_area_mm2" = 0.85\n"load.precharge_pressure_bar" = 9.5\n')
    text = (ROOT / "scenarios" / "setpoint-step.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text.replace('preset = "omara-rig"', 'preset = "cal/preset.toml"\nset = { '
                                 '"load.precharge_pressure_bar" = 9.0 }'))
    scenario = load_scenario(path)
    # The file's values, the scenario's own set over them; and the scenario holds them, written out whole.
    assert scenario.params == with_overrides(preset("omara-rig"), {"load.needle_valve_area_mm2": 0.85,
                                                                    "load.precharge_pressure_bar": 9.0})
    assert scenario_to_dict(scenario)["plant"] == {"preset": "omara-rig", "set": {
        "load.needle_valve_area_mm2": 0.85, "load.precharge_pressure_bar": 9.0}}
    (tmp_path / "cal" / "preset.toml").write_text('preset = "omara-rig"\n[set]\n"load.needle_valve_area_mm2" = -1\n')
    with pytest.raises(ParameterError, match=r"plant.preset = \"cal/preset.toml\": preset file .*needle_valve_area"):
        load_scenario(path)
    path.write_text(text.replace('preset = "omara-rig"', 'preset = "none.toml"'))
    assert main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "none.toml" in err and "cannot read it" in err and len(err.strip().splitlines()) == 1
