import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pwmctl.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cycle_json_is_one_object_with_the_stable_names(capsys):
    code, out, _ = run(capsys, "cycle", "--sleeve-factor", "3.5", "--load-pressure-bar", "65", "--shaft-rpm",
                       "1800", "--json")
    assert code == 0
    data = json.loads(out)  # exactly one object: json.loads rejects trailing text
    assert abs(100 * data["load_flow_ratio"] - 36.23) <= 0.1
    assert 0 < data["efficiency"] < 1 and data["mean_pump_pressure_bar"] > 0


def test_cycle_options_change_the_plant(capsys):
    base = json.loads(run(capsys, "cycle", "--json")[1])
    # §3.2: more compliance and a faster shaft lower the efficiency; a larger shaft raises it.
    for option, value, sign in (("--compliance-scale", "2", -1), ("--shaft-diameter-mm", "38.1", 1),
                                ("--shaft-rpm", "3600", -1)):
        other = json.loads(run(capsys, "cycle", option, value, "--json")[1])
        assert sign * (other["efficiency"] - base["efficiency"]) > 0.005, option
    # Time scaling: twice the compliance is the same experiment as twice the speed (within solver accuracy).
    c2 = json.loads(run(capsys, "cycle", "--compliance-scale", "2", "--json")[1])
    n2 = json.loads(run(capsys, "cycle", "--shaft-rpm", "3600", "--json")[1])
    assert abs(c2["load_flow_ratio"] - n2["load_flow_ratio"]) <= 2e-5
    assert json.loads(run(capsys, "cycle", "--shaft-rpm", "3600", "--json")[1])["pump_flow_lpm"] == 12.0


def test_cycle_human_summary(capsys):
    code, out, _ = run(capsys, "cycle")
    assert code == 0 and "QL/QP = 36.2" in out


@pytest.mark.parametrize("argv, names", [
    (["cycle", "--sleeve-factor", "9"], "operating.sleeve_factor = 9"),
    (["cycle", "--load-pressure-bar", "-1"],
     "argument --load-pressure-bar: -1 is outside the allowed range [0, 10000] bar"),
    (["cycle", "--compliance-scale", "0"],
     "argument --compliance-scale: 0 is outside the allowed range (0.001, 1000]"),
    (["cycle", "--set", "circuit.nope=1"], "circuit.nope"),
    (["cycle", "--preset", "x"], "preset = 'x'"),
    (["cycle", "--set", "geometry.cycles_per_revolution=inf"], "geometry.cycles_per_revolution = 'inf' is infinite"),
    (["cycle", "--set", "geometry.cycles_per_revolution=nan"],
     "geometry.cycles_per_revolution = 'nan' is not a number"),
    (["simulate", "--duration", "1e20", "--json"],
     "argument --duration: 1e20 is outside the allowed range (0, 3600] s"),
    (["calibrate", "--sleeve-factor", "0", "--load-flow-ratio", "0.3"], "operating.sleeve_factor = 0"),
])
def test_bad_input_is_one_line_naming_it(capsys, argv, names):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert names in err and len(err.strip().splitlines()) == 1


def test_simulate_writes_series_and_plot(tmp_path, capsys):
    code, out, _ = run(capsys, "simulate", "--duration", "0.05", "--out", str(tmp_path / "run"))
    assert code == 0
    lines = (tmp_path / "run" / "timeseries.csv").read_text().splitlines()
    assert lines[0] == "t_s,porting_area_mm2,pump_pressure_bar,valve_flow_lpm,load_flow_lpm"
    assert float(lines[-1].split(",")[0]) == pytest.approx(0.05)
    assert (tmp_path / "run" / "timeseries.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list((tmp_path / "run").glob(".*partial"))


def test_simulate_json_writes_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, _ = run(capsys, "simulate", "--duration", "0.05", "--json")
    data = json.loads(out)
    assert code == 0 and list(tmp_path.iterdir()) == []
    assert data["averaged_cycles"] == [2, 3] and abs(data["volume_balance_error"]) < 1e-9
    assert {"mean_load_flow_lpm", "mean_valve_flow_lpm", "mean_pump_pressure_bar", "efficiency"} <= set(data)


def test_bad_input_leaves_no_output(tmp_path, capsys):
    code, _, err = run(capsys, "simulate", "--duration", "-1", "--out", str(tmp_path / "run"))
    assert code == 2 and "duration" in err and not (tmp_path / "run").exists()
    code, _, err = run(capsys, "map", "--out", str(tmp_path / "m"), "--positions", "1")
    assert code == 2 and "positions" in err and not (tmp_path / "m").exists()


def test_map_writes_every_study(tmp_path, capsys):
    code, _, err = run(capsys, "map", "--out", str(tmp_path), "--positions", "5", "--load-pressures-bar", "20,65",
                       "--shaft-speeds-rpm", "1800,3600")
    assert code == 0 and "10/10" not in err  # progress counted points, not files
    names = sorted(p.name for p in tmp_path.iterdir())
    for fig in ("fig3_4_load_flow", "fig3_5_efficiency", "fig3_6_compliance", "fig3_9_shaft_speed",
                "fig3_10_shaft_diameter"):
        assert f"{fig}.csv" in names and f"{fig}.png" in names
    assert "points" in err


def test_calibrate_recovers_the_preset(capsys):
    code, out, _ = run(capsys, "calibrate", "--sleeve-factor", "3.5", "--load-pressure-bar", "65", "--shaft-rpm",
                       "1800", "--load-flow-ratio", "0.3623", "--json")
    data = json.loads(out)
    assert code == 0 and data["porting_travel_factor"] == pytest.approx(1.555788, rel=1e-6)
    assert data["porting_travel_per_cycle_mm"] == pytest.approx(data["literal_travel_per_cycle_mm"] * 1.555788,
                                                                rel=1e-6)


def test_params_lists_names_with_units(capsys):
    code, out, _ = run(capsys, "params", "--preset", "omara1992", "--set", "circuit.pump_flow_lpm=13.32")
    assert code == 0 and "geometry.shaft_diameter_mm" in out and "13.32" in out


def test_console_script_runs_as_a_process():
    proc = subprocess.run([sys.executable, "-m", "pwmctl", "cycle", "--json"], capture_output=True, text=True,
                          check=False)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["converged"] is True


def test_a_cold_numba_cache_is_detected_and_announced(tmp_path, monkeypatch, capsys):
    from pwmctl.rig import kernel

    probe = "from pwmctl.rig.kernel import kernels_compiled; print(kernels_compiled(), kernels_compiled(False))"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty-cache")}
    cold = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, check=True)
    assert cold.stdout.split() == ["False", "False"]  # a fresh install: nothing compiled yet
    assert main(["cycle", "--json"]) == 0  # this process compiles (or loads) the valve's kernels
    assert kernel.kernels_compiled(full_plant=False)
    assert "compiling" not in capsys.readouterr().err
    monkeypatch.setattr(kernel, "kernels_compiled", lambda full_plant=True: False)
    assert main(["cycle", "--json"]) == 0
    err = capsys.readouterr().err
    assert "first run after install: compiling the simulator's kernels" in err and "about 10 s" in err


def test_a_closed_pipe_is_not_an_error():
    """``pwmctl params --json | head``: the reader went away; no message, no error code."""
    proc = subprocess.Popen([sys.executable, "-m", "pwmctl", "params", "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # before the command writes: its first write meets a closed pipe
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0
    assert err == ""


def test_help_lists_presets_defaults_and_examples(capsys):
    for command in ("cycle", "identify", "run", "export"):
        assert main([command, "--help"]) == 0
        text = capsys.readouterr().out
        assert "examples:\n  pwmctl " + command in text
    assert main(["identify", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "preset: omara-rig, omara1992 (default: omara-rig)" in text and "3.5 in omara-rig" in text
    assert main(["--version"]) == 0 and capsys.readouterr().out.startswith("pwmctl ")


def test_rtol_is_offered_only_where_it_is_used_and_checked(capsys):
    for command in (["params"], ["study", "accumulator", "--json"], ["identify", "--out", "x"],
                    ["calibrate", "--load-flow-ratio", "0.3"]):
        assert main([*command, "--rtol", "1e-3"]) == 2
        assert "unrecognized arguments: --rtol" in capsys.readouterr().err
    for bad, why in (("nan", "'nan' is not a number; allowed: [1e-13, 0.1]"),
                     ("-1", "-1 is outside the allowed range [1e-13, 0.1]"),
                     ("1", "1 is outside the allowed range [1e-13, 0.1]")):
        assert main(["cycle", "--rtol", bad]) == 2
        assert f"argument --rtol: {why}" in capsys.readouterr().err


def test_a_mistyped_parameter_name_gets_the_close_matches(capsys):
    assert main(["params", "--set", "circuit.pump_flow_lpn=3"]) == 2
    assert "did you mean circuit.pump_flow_lpm" in capsys.readouterr().err


def test_identify_and_study_default_to_the_rig():
    from pwmctl.cli import build_parser

    for argv in (["identify", "--out", "x"], ["study", "accumulator"]):
        assert build_parser().parse_args(argv).preset == "omara-rig"


def test_run_shows_every_stage_in_a_log(tmp_path, capsys):
    """Not on a terminal (a log): one line per stage with its time, the design and settle stages included."""
    root = Path(__file__).resolve().parents[1] / "scenarios"
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "omara-rig.json").write_text((root / "models" / "omara-rig.json").read_text())
    short = tmp_path / "short.toml"
    short.write_text((root / "setpoint-step.toml").read_text().replace("duration_s = 3.0", "duration_s = 0.5"))
    assert main(["run", str(short), "--out", str(tmp_path / "out")]) == 0
    lines = capsys.readouterr().err.splitlines()
    for stage in ("design", "settle", "closed loop", "report"):
        assert any(line.startswith(f"run setpoint-step: {stage} ") and line.endswith(" s") for line in lines), stage


def test_numbers_are_written_as_a_person_reads_them(capsys, tmp_path):
    from pwmctl.output import readable

    assert readable({"v": 49.99999999999999, "z": -0.0, "n": [float("nan"), 1e-300]}) == {"v": 50.0, "z": 0.0,
                                                                                           "n": [None, 1e-300]}
    assert str(readable(-0.0)) == "0.0"
    assert main(["study", "accumulator", "--volumes-cc", "50,250", "--json", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert '"accumulator_volume_cc": 50.0' in text and "49.99999" not in text


def test_progress_in_a_log_gives_tenths_and_the_time_left(capsys):
    from pwmctl.cli.common import _Progress

    clock = iter(range(0, 10_000, 1))  # one second a run: a 200 s job
    bar = _Progress("sweep x", clock=lambda: float(next(clock)))
    bar.tty = False
    for done in range(0, 201):
        bar(done, 200)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 10 and lines[-1].startswith("sweep x 200/200 points")  # 20, 40, ..., 200
    assert all("s left" in line for line in lines[:-1]) and "left" not in lines[-1]
    quick = _Progress("stage")
    quick.tty = False
    for done in range(0, 181):
        quick(done, 180)
    assert len(capsys.readouterr().err.splitlines()) == 1  # a stage of a fraction of a second: one line
