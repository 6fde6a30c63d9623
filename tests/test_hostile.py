"""Hostile input, one class at a time: each is refused in one line that names the file or key."""

from pathlib import Path

import pytest

from pwmctl.cli import main
from pwmctl.closedloop.executors import _connect
from pwmctl.params import ParameterError


def test_files_nested_beyond_any_parser_are_refused_in_one_line(tmp_path, capsys):
    deep_toml = tmp_path / "deep.toml"
    deep_toml.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    deep_json = tmp_path / "deep.json"
    deep_json.write_text("[" * 100000 + "]" * 100000)
    for argv, expected in ((["scenario", "check", str(deep_toml)], "nested too deeply to be a scenario"),
                           (["export", str(deep_json), "--out", str(tmp_path / "o")], "cannot read a controller"),
                           (["report", "--model", str(deep_json), "--controller", str(deep_json), "--out",
                             str(tmp_path / "r")], "cannot read a model (nested too deeply")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0] and "deep." in err[0], err
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists()


@pytest.mark.parametrize("address", ["not a url", "http://host:8786", "tcp://", "host", ""])
def test_a_scheduler_address_that_is_not_one_is_refused_at_once(address):
    import distributed  # noqa: F401 - the test extra installs it: without it this fails, as the Dask tests do
    with pytest.raises(ParameterError, match="must be a Dask scheduler's address"):
        _connect(address, 30.0)


HOSTILE_NUMBERS = (10**400, -(10**400), 1e308, -1e308, 5e-324, float("nan"), float("inf"), -float("inf"), 1e-300)


def _every_field():
    import dataclasses

    from pwmctl.params import preset
    from pwmctl.rig.sensors import FlowSensorParams, PressureSensorParams

    rig = preset("omara-rig")
    for group in ("geometry", "circuit", "operating", "sleeve", "load", "drive"):
        for f in dataclasses.fields(getattr(rig, group)):
            yield type(getattr(rig, group)), f
    for kind in (FlowSensorParams, PressureSensorParams):
        for f in dataclasses.fields(kind):
            yield kind, f


def test_every_parameter_has_a_finite_range_that_holds_its_default():
    import math

    for kind, f in _every_field():
        meta = f.metadata
        assert math.isfinite(meta["low"]) and math.isfinite(meta["high"]), (kind.__name__, f.name)
        assert meta["low"] <= f.default <= meta["high"], (kind.__name__, f.name)


def test_hostile_values_in_any_parameter_are_refused_naming_it():
    """Every field, every hostile number (beyond a float, overflowing, denormal, NaN): a ParameterError, naming it."""
    import dataclasses

    from pwmctl.params import display_name, preset, with_overrides

    rig = preset("omara-rig")
    for kind, f in _every_field():
        group = next((g for g in ("geometry", "circuit", "operating", "sleeve", "load", "drive")
                      if type(getattr(rig, g)) is kind), None)
        name = display_name(f.name, f.metadata["unit"])
        for value in HOSTILE_NUMBERS:
            if 0 < value < 1e-200 and f.metadata["low"] <= 0:
                continue  # a field that may be 0 holds the smallest denormals too
            if group is not None:
                with pytest.raises(ParameterError, match=rf"{group}\.{name} = "):
                    with_overrides(rig, {f"{group}.{name}": value})
            with pytest.raises(ParameterError, match=rf"\.{name} = "):
                dataclasses.replace(kind(), **{f.name: value})


def _numeric_flags():
    """Every option of every command whose value is a number: (command, flag, its type)."""
    import argparse

    from pwmctl.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for command, p in sub.choices.items():
        writes = any("--out" in a.option_strings for a in p._actions)
        for action in p._actions:
            if action.option_strings and action.type is not None:
                yield command, action.option_strings[0], action.type, writes


def test_no_option_takes_a_bare_float_or_int():
    """A bare ``type=float`` takes 'nan', 'inf' and 1e999 silently: every numeric flag goes through one check."""
    flags = list(_numeric_flags())
    assert len(flags) > 20
    for command, flag, kind, _ in flags:
        assert kind not in (float, int), f"pwmctl {command} {flag} takes a bare {kind.__name__}"


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "1e999", "1" + "0" * 400, "1e-400x", ""])
def test_a_hostile_number_on_any_flag_is_one_line_naming_the_flag(text, capsys, tmp_path, monkeypatch):
    from pwmctl.cli import main

    monkeypatch.chdir(tmp_path)  # a command that wrongly runs writes here, not into the checkout
    seen = set()
    for command, flag, _, writes in _numeric_flags():
        if flag == "--set":
            continue
        if (command, flag) in seen:
            continue
        seen.add((command, flag))
        argv = [command] + (["accumulator"] if command == "study" else []) + [flag, text]
        if writes and command != "run":  # a command that writes gets a folder (run reads its scenario first)
            argv += ["--out", "never-written"]
        if command == "calibrate" and flag != "--load-flow-ratio":
            argv += ["--load-flow-ratio", "0.3"]  # required
        try:
            code = main(argv)
        except BaseException as exc:  # a traceback, in the user's terms
            raise AssertionError(f"pwmctl {' '.join(argv)} raised {exc!r}") from None
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, (argv, err)
        # The sleeve factor's range is the plant's porting range: params names it with that range.
        named = "operating.sleeve_factor = " if flag == "--sleeve-factor" and "argument" not in err[0] else flag
        assert len(err) == 1 and named in err[0], (argv, err)
    assert not (tmp_path / "never-written").exists()


def test_paths_no_filesystem_can_hold_are_refused_before_any_work(tmp_path, capsys):
    from pwmctl.cli import main

    base = (Path(__file__).resolve().parents[1] / "scenarios" / "setpoint-step.toml").read_text()
    for bad, why in (('"a\\u0000b"', "a path cannot hold a NUL character"),
                     ('"' + "m" * 300 + '"', "a name in it is 300 bytes long")):
        path = tmp_path / "s.toml"
        path.write_text(base.replace('builtin = "omara-rig"  #', f"file = {bad} #"))
        assert main(["scenario", "check", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "model.file = " in err[0] and why in err[0], err
    long_name = "n" * 300
    for argv, flag in ((["simulate", "--out", str(tmp_path / long_name)], "--out"),
                       (["report", "--model", long_name, "--controller", "c.json", "--out", str(tmp_path / "r")],
                        "--model"),
                       (["export", "c" * 5000, "--out", str(tmp_path / "e")], "controller"),
                       (["simulate", "--out", "/proc/pwmctl-out"], "--out")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"error: {flag} " in err[0] and len(err[0]) < 300, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]
