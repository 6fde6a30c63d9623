"""The physical limit (issue 15, item 1): optimal commands on the averaged model, replayed on the switched plant."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from pwmctl.cli import main
from pwmctl.closedloop.builtin import builtin_scenario
from pwmctl.closedloop.limit import compute_limit
from pwmctl.closedloop.runner import run_scenario
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.params import LPM, MM


@pytest.fixture(scope="module")
def step_limit():
    return compute_limit(load_scenario(builtin_scenario("setpoint-step")))


def test_the_limit_step_is_what_the_valve_permits(step_limit):
    """About 0.12 s rise with no overshoot by hand (design.md); the optimum must be at least as good."""
    m = step_limit.metrics
    assert m["rise_time_s"] <= 0.15
    assert m["overshoot_pct"] < 5.0
    assert m["settling_time_s"] <= 0.4
    assert m["steady_state_error_pct"] < 0.1
    assert step_limit.events[0]["solver"] == "solved"


def test_the_model_predicts_the_switched_replay(step_limit):
    """Two implementations of the same commands: the averaged model and the switched plant, within 2 % of the step."""
    y = step_limit.replay.samples["flow_true"]
    assert np.max(np.abs(step_limit.flow_model - y)) < 0.02 * 1.0 * LPM


def test_the_optimal_commands_keep_to_the_actuator(step_limit):
    """Within the stroke and the rate limit on every sample; the optimum uses the stroke's end (it binds)."""
    sc = step_limit.scenario
    u = step_limit.commands
    assert np.all(u >= -1e-12) and np.all(u <= sc.params.full_stroke + 1e-12)
    assert np.max(np.abs(np.diff(u))) <= sc.controller.rate_limit * sc.params.cycle_period * (1 + 1e-6)
    events = [e for e in step_limit.replay.events if e["event"] == "constraint check"]
    assert events[0]["violations"] == 0
    assert step_limit.events[0]["binding"]["at_stroke_limit"] > 0


def test_a_slower_actuator_gives_a_slower_limit(step_limit):
    sc = step_limit.scenario
    slow = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, rate_limit=50 * MM))
    limit = compute_limit(slow)
    assert limit.metrics["rise_time_s"] > 1.3 * step_limit.metrics["rise_time_s"]
    assert limit.events[0]["binding"]["at_rate_limit"] > 0.1
    assert np.max(np.abs(np.diff(limit.commands))) <= 50 * MM * sc.params.cycle_period * (1 + 1e-6)


def test_the_load_disturbance_limit_drains_the_accumulator():
    """Needle 0.8 -> 1.0 mm^2: the flow jumps before any command can act; the optimum opens the bleed fully."""
    limit = compute_limit(load_scenario(builtin_scenario("load-disturbance")))
    d = limit.metrics["disturbances"][0]
    assert d["peak_error_lpm"] > 1.0  # the accumulator's pressure is there the instant the needle opens
    assert d["recovery_time_s"] < 1.5
    assert limit.events[0]["binding"]["at_stroke_limit"] > 0.1
    assert limit.metrics["steady_state_error_pct"] < 0.5


def test_a_run_reports_its_times_against_the_limit(step_limit):
    sc = step_limit.scenario
    result = run_scenario(sc, limit=True)
    m = result.metrics
    assert m["rise_time_vs_limit"] == pytest.approx(m["rise_time_s"] / m["limit"]["rise_time_s"])
    assert m["rise_time_vs_limit"] > 1.0  # no controller beats the limit
    assert m["limit"]["rise_time_s"] == pytest.approx(step_limit.metrics["rise_time_s"])


def test_the_limit_command_writes_its_files(tmp_path, capsys):
    out = tmp_path / "lim"
    assert main(["limit", "setpoint-step", "--out", str(out), "--quiet"]) == 0
    assert {p.name for p in out.iterdir() if not p.name.startswith(".")} == {
        "limit.json", "limit_timeseries.csv", "limit.png"}
    data = json.loads((out / "limit.json").read_text())
    assert data["metrics"]["rise_time_s"] < 0.15
    assert "rise 0.1" in capsys.readouterr().out


def test_a_model_without_the_nonlinear_model_is_named(tmp_path, capsys):
    """An older model file: pwmctl limit refuses in one line; pwmctl run says why it has no ratios."""
    shipped = json.loads((Path(__file__).parents[1] / "scenarios" / "models" / "omara-rig.json").read_text())
    del shipped["nonlinear_model"]
    (tmp_path / "old.json").write_text(json.dumps(shipped))
    text = builtin_scenario("setpoint-step").read_text().replace('builtin = "omara-rig"', 'file = "old.json"')
    (tmp_path / "s.toml").write_text(text)
    assert main(["limit", str(tmp_path / "s.toml"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "old.json" in err and "no nonlinear_model" in err and "Traceback" not in err
    assert main(["run", str(tmp_path / "s.toml"), "--quiet"]) == 0
    assert "no physical limit: old.json has no nonlinear model" in capsys.readouterr().out


def test_ctrl_c_inside_ipopt_is_noted_though_casadi_swallows_it():
    """casadi ends IPOPT's solve as failed on Ctrl-C; the limit sees that one came (and pwmctl exits 130)."""
    import os
    import signal

    import casadi as ca

    from pwmctl.closedloop.limit import _interrupts_kept

    opti = ca.Opti()
    x = opti.variable(4000)
    opti.minimize(ca.sumsqr(ca.sin(x) - ca.cos(ca.cumsum(x)) / 4000))
    opti.solver("ipopt", {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": 3000,
                          "ipopt.hessian_approximation": "limited-memory", "ipopt.tol": 1e-14})
    # Ctrl-C as Python sets it up for a command (the test runner's process may have it ignored).
    before = signal.signal(signal.SIGINT, signal.default_int_handler)

    def at_iteration(k: int) -> None:  # Ctrl-C while IPOPT iterates (sent at its third iteration, so always there)
        if k == 3:
            os.kill(os.getpid(), signal.SIGINT)

    opti.callback(at_iteration)
    try:
        with _interrupts_kept() as seen:
            with pytest.raises(RuntimeError, match="Solver failed"):  # swallowed: a failed solve, not the interrupt
                opti.solve()
        assert seen == [signal.SIGINT]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler there is back
    finally:
        signal.signal(signal.SIGINT, before)
