"""Closed loops against the full switched plant: every shipped scenario, the quality targets, the loop itself."""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from controllers.base import FALLBACK, Block, load_controller
from pwmctl.cli import main
from pwmctl.closedloop.loop import run_loop
from pwmctl.closedloop.runner import run_scenario
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.params import LPM, MM
from pwmctl.rig import kernel
from pwmctl.rig.plant import periodic_full, plant_constants
from pwmctl.rig.sensors import PUMP_PRESSURE_TRANSDUCER, TURBINE_FLOW_METER

SCENARIOS = sorted((Path(__file__).parents[1] / "scenarios").glob("*.toml"))
RUNS: dict = {}


def run(name, **controller):
    key = (name, tuple(sorted(controller.items())))
    if key not in RUNS:
        s = load_scenario(Path(__file__).parents[1] / "scenarios" / f"{name}.toml")
        if controller:
            s = dataclasses.replace(s, controller=dataclasses.replace(s.controller, **controller))
        RUNS[key] = run_scenario(s)
    return RUNS[key]


def test_the_four_required_scenarios_ship():
    names = {p.stem for p in SCENARIOS}
    assert {"setpoint-step", "load-disturbance", "shaft-speed-change", "sensor-dropout"} <= names


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_every_shipped_scenario_runs_within_its_constraints(path):
    r = run(path.stem)
    m = r.metrics
    for key in ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_pct", "iae",
                "load_flow_ripple_lpm", "efficiency"):
        assert key in m
    assert m["constraint_violations"] == 0
    assert m["status_counts"]["fallback"] == 0
    assert 0.5 < m["efficiency"] < 1.0
    assert m["steady_state_error_pct"] < 2.0  # back at the reference by the run's end
    s = r.loop.samples
    assert np.all(np.isfinite(s["command"])) and np.all(np.isfinite(s["flow_true"]))
    lo, hi = r.design.stroke
    assert np.all((s["command"] >= lo) & (s["command"] <= hi))
    for d in m["disturbances"]:
        assert d["peak_error_lpm"] > 0.0


def test_setpoint_step_quality_pi_and_mpc():
    for kind in ("pi", "mpc"):
        m = run("setpoint-step", kind=kind).metrics
        assert m["settling_time_s"] is not None, kind  # inside the 2 % band at the end, and stays there
        assert m["overshoot_pct"] < 10.0, kind
        assert m["steady_state_error_pct"] < 1.0, kind
    m = run("setpoint-step", kind="mpc").metrics
    assert m["solve_time_median_ms"] > 0 and m["solve_time_max_ms"] >= m["solve_time_median_ms"]
    assert m["constraint_violations"] == 0


def test_dropout_and_outlier_are_seen_and_ridden_through():
    r = run("sensor-dropout")
    counts = r.metrics["status_counts"]
    s = r.scenario
    drop = next(d for d in s.disturbances if d.kind == "dropout")
    t = r.loop.samples["t"]
    inside = (t > drop.start + 0.02) & (t < drop.end)
    assert np.all(np.isnan(r.loop.samples["flow_measured"][inside]))
    assert counts["estimator_only"] >= inside.sum() - 1
    assert counts["outlier"] >= 1
    est = r.loop.samples["flow_estimated"][inside]
    true = r.loop.samples["flow_true"][inside]
    assert np.all(np.isfinite(est)) and np.max(np.abs(est - true)) < 0.5 * LPM


@pytest.mark.parametrize("kind", ["pi", "scheduled-pi"])
def test_a_law_on_the_raw_meter_rides_through_the_dropout(kind):
    """The meter drops out 0.3 s into the step: the law commands its integral's steady output, not the rise's
    last command held (44 % overshoot before); the outlier after it is one sample."""
    r = run("sensor-dropout", kind=kind, feedback="measurement")
    m = r.metrics
    assert m["overshoot_pct"] < 10.0
    assert m["settling_time_s"] is not None
    assert m["steady_state_error_pct"] < 1.0
    assert m["status_counts"]["held"] >= 25  # the dropout's 30 samples, less the meter's own lag


def test_estimator_beats_the_raw_meter_in_the_loop():
    s = run("setpoint-step").loop.samples
    sel = s["t"] > 0.1
    err_est = np.std((s["flow_estimated"] - s["flow_true"])[sel])
    err_raw = np.std((s["flow_measured"] - s["flow_true"])[sel])
    assert err_est < 0.6 * err_raw


class HoldCommand(Block):
    """A block that holds one command: the open loop through the closed-loop machinery."""

    kind = "hold-test"

    def __init__(self, command, sample_time):
        super().__init__(sample_time)
        self.command = command

    def reset(self, command, y):
        self.command = command

    def step(self, u, y):
        return self.command

    def params(self):
        return {}

    @classmethod
    def from_params(cls, params):
        raise NotImplementedError


def test_loop_reproduces_the_plant_run_of_the_same_commands():
    from pwmctl.params import preset

    p = preset("omara-rig")
    sol = periodic_full(p, with_state=True, rtol=1e-5, tol=1e-6)
    T = p.cycle_period
    block = HoldCommand(p.sleeve_position, T)
    r = run_loop(sol["params"], block, lambda t: 0.0, 40 * T, state=sol["state"], command=p.sleeve_position,
                 flow_sensor=TURBINE_FLOW_METER, pressure_sensor=PUMP_PRESSURE_TRANSDUCER)
    k = plant_constants(sol["params"])
    status, _, means = kernel.run_cycles(sol["state"], np.full(40, p.sleeve_position), k, 1e-2, 1.0, 10**8)
    assert status == 0
    np.testing.assert_allclose(r.samples["flow_true"][1:], means[:, 0], rtol=1e-12)
    np.testing.assert_allclose(r.samples["load_pressure"][1:], means[:, 1], rtol=1e-12)
    # The periodic state (found at rtol 1e-5) stays periodic through the loop (at the default rtol 1e-2, whose
    # cycle means are good to about 1e-5 relative).
    assert np.ptp(r.samples["flow_true"][1:]) < 1e-4 * sol["mean_load_flow_lpm"] * LPM


def test_a_slower_loop_runs_and_reports_its_rate():
    s = load_scenario(SCENARIOS[0].parent / "setpoint-step.toml")
    T = s.params.cycle_period
    s = dataclasses.replace(s, duration=1.5, controller=dataclasses.replace(s.controller, sample_time=2 * T))
    r = run_scenario(s)
    assert r.metrics["sample_time_s"] == pytest.approx(2 * T)
    assert len(r.loop.samples["t"]) == round(1.5 / (2 * T)) + 1
    assert r.metrics["constraint_violations"] == 0


def test_mpc_fallback_is_flagged_and_the_loop_goes_on(monkeypatch):
    from controllers.mpc import MPCController

    calls = {"n": 0}
    real = MPCController._solve_qp

    def flaky(self, *args):
        calls["n"] += 1
        out = real(self, *args)
        if 40 <= calls["n"] < 80:
            out = {**out, "success": False}
        return out

    monkeypatch.setattr(MPCController, "_solve_qp", flaky)
    s = load_scenario(SCENARIOS[0].parent / "setpoint-step.toml")
    s = dataclasses.replace(s, duration=2.0, controller=dataclasses.replace(s.controller, kind="mpc"))
    r = run_scenario(s)
    status = r.loop.samples["status"].astype(int)
    assert np.any(status & FALLBACK)
    assert r.metrics["status_counts"]["fallback"] > 0
    assert r.metrics["constraint_violations"] == 0
    assert r.metrics["steady_state_error_pct"] < 1.0


def test_cli_run_writes_its_files_and_the_controller_loads_back(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", str(SCENARIOS[0].parent / "setpoint-step.toml"), "--out", str(out), "--quiet"]) == 0
    figures = [f"{k}.{ext}" for k in ("flow", "pressure", "sleeve") for ext in ("png", "svg")]
    names = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert names == sorted(["controller.json", "metrics.json", "report.html", "timeseries.csv",
                            "limit_timeseries.csv", *figures])
    assert sorted(json.loads((out / ".pwmctl-outputs.json").read_text())["files"]) == names  # the set, named
    html = (out / "report.html").read_text()
    assert html.count("data-figure=") >= 3 and 'data-table="metrics"' in html
    m = json.loads((out / "metrics.json").read_text())
    assert m["overshoot_pct"] == pytest.approx(run("setpoint-step").metrics["overshoot_pct"], rel=1e-12)
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    for col in ("time_s", "reference_lpm", "load_flow_true_lpm", "load_flow_measured_lpm",
                "load_flow_estimated_lpm", "sleeve_command_mm", "sleeve_position_mm", "pump_pressure_bar",
                "load_pressure_bar"):
        assert col in header
    ctrl = load_controller(out / "controller.json")
    twin = run("setpoint-step").design.controller
    assert ctrl.kind == "estimated" and ctrl.estimator.kind == "kalman"
    y = [4.6 * LPM, math.nan]
    ctrl.reset(14 * MM, y)
    twin_copy = load_controller(out / "controller.json")
    twin_copy.reset(14 * MM, y)
    assert ctrl.step(5 * LPM, y) == twin_copy.step(5 * LPM, y)
    assert twin.kind == ctrl.kind


def test_cli_run_refuses_a_bad_scenario_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENARIOS[0].parent / "setpoint-step.toml").read_text().replace(
        "max_sensitivity = 1.4", "max_sensitivity = 9"))
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "omara-rig.json").write_text(
        (SCENARIOS[0].parent / "models" / "omara-rig.json").read_text())
    out = tmp_path / "out"
    assert main(["run", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "controller.tuning.max_sensitivity = 9" in err and "(1, 4]" in err
    assert "\n" == err[-1] and err.count("\n") == 1
    assert not out.exists()


def scenario_file(tmp_path, name, edit):
    """A copy of a shipped scenario, edited, next to a copy of its model."""
    (tmp_path / "models").mkdir(exist_ok=True)
    model = SCENARIOS[0].parent / "models" / "omara-rig.json"
    (tmp_path / "models" / "omara-rig.json").write_text(model.read_text())
    path = tmp_path / f"{name}-edited.toml"
    path.write_text(edit((SCENARIOS[0].parent / f"{name}.toml").read_text()))
    return path


def test_controller_file_reissues_the_runs_commands():
    """controller.json is the controller at the start: fed the run's references and samples, it is the run."""
    from controllers.base import block_from_dict

    r = run("setpoint-step")
    ctrl = block_from_dict(json.loads(json.dumps(r.controller_file)))
    s = r.loop.samples
    for i in range(1, len(s["t"])):
        u = ctrl.step(s["reference"][i], [s["flow_measured"][i], s["pressure_measured"][i]])
        assert u == s["command"][i], i


def test_dc_coupled_pressure_transducer_is_handled(tmp_path):
    path = scenario_file(tmp_path, "sensor-dropout",
                         lambda t: t + "\n[sensors.pressure]\nhighpass_time_constant = 0.0\n")
    m = run_scenario(load_scenario(path)).metrics
    assert m["steady_state_error_pct"] < 1.0
    # Isolated gating only (the injected outlier, the dropout's end), not a stream of pressure samples (48 of 180
    # before the channel's model error was in R).
    from controllers.kalman import OUTLIER_PERSISTENCE

    assert m["status_counts"]["outlier"] <= 2 * OUTLIER_PERSISTENCE


@pytest.mark.parametrize(("name", "edit", "message"), [
    ("setpoint-step", lambda t: t.replace('sensors = ["flow"]', 'sensors = ["pressure"]'),
     'estimator.sensors = ["pressure"]: must include "flow"'),
    ("setpoint-step", lambda t: t.replace('preset = "omara-rig"',
                                          'preset = "omara-rig"\nset = { "operating.shaft_speed_rpm" = 1500 }'),
     "was identified at a PWM cycle of 16.67 ms; this plant's is 20 ms"),
    ("setpoint-step", lambda t: t.replace("rate_limit_mm_per_s = 400.0", "rate_limit_mm_per_s = 400.0\n"
                                          "stroke_min_mm = 20.0"),
     "outside the controller's stroke [20, 23.2774] mm"),
])
def test_run_refuses_what_it_cannot_do_honestly(tmp_path, capsys, name, edit, message):
    out = tmp_path / "out"
    assert main(["run", str(scenario_file(tmp_path, name, edit)), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()


def test_a_disturbance_at_the_end_is_reported_not_crashed(tmp_path, capsys):
    path = scenario_file(tmp_path, "setpoint-step", lambda t: t + '\n[[disturbances]]\nkind = "needle"\nat_s = 3.0\n'
                         "needle_valve_area_mm2 = 1.0\n")
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "needle at 3 s: peak error - L/min, recovery - s" in out
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["disturbances"][0]["peak_error_lpm"] is None


def test_mpc_state_is_its_whole_memory_under_the_estimator():
    """The wrapper steps as the parts composed by hand, and a law rebuilt from its saved state each step
    (as a HIL rig restarting, or the C export) issues the same commands: nothing lives outside the state."""
    from controllers.base import block_from_dict
    from controllers.kalman import EstimatedController

    r = run("setpoint-step", kind="mpc")
    wrapped = block_from_dict(json.loads(json.dumps(r.controller_file)))
    by_hand = block_from_dict(json.loads(json.dumps(r.controller_file)))
    assert isinstance(wrapped, EstimatedController)
    law, est = by_hand.law, by_hand.estimator
    s = r.loop.samples
    its_wrapped, its_hand, u_prev = [], [], by_hand.state[-1]
    for i in range(1, len(s["t"])):
        y = [s["flow_measured"][i], s["pressure_measured"][i]]
        u1 = wrapped.step(s["reference"][i], y)
        its_wrapped.append(wrapped.info["iterations"])
        flow = est.step(u_prev, y)
        law = block_from_dict(json.loads(json.dumps(law.to_dict())))
        u2 = law.step(s["reference"][i], [flow, y[1]])
        its_hand.append(law.info["iterations"])
        u_prev = u2
        assert u1 == u2
    assert its_wrapped == its_hand
    assert np.median(its_hand) <= 2  # the shifted plan carries over in the state


def test_sweep_flags_on_a_scenario_without_a_sweep_are_refused(capsys):
    assert main(["run", str(SCENARIOS[0].parent / "setpoint-step.toml"), "--workers", "3"]) == 2
    assert "has no [sweep] table; --workers is for sweeps" in capsys.readouterr().err
