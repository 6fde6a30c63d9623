"""``pwmctl cosim``: the exported controller FMU against the exported plant FMU, against ``pwmctl run``'s loop.

The co-simulation's controller FMU has no direct feedthrough, so it acts on the samples one step late. With that
delay put into ``pwmctl run``'s own loop (``run_scenario(..., delay_samples=1)``) the two are the same
computation in two implementations: the plant's C (bit-identical to the kernel, tests/test_export_plant_c.py)
over the same spans, the transducers' filters in C on the kernel's steps, the noise from the same seeds, the
controller's C (equal to the Python controller to its last bits, tests/test_export_c.py).

Driven by the Python controller's commands, the co-simulated plant is the loop bit for bit. Driven by the
controller FMU's, whose commands differ from Python's by an ulp now and then (5e-18 m), the adaptive integrator
(rtol 1e-2) turns those ulps at its step-size decisions into differences that grow to about 1e-7 of the
pressures over a run, 1e-5 on the MPC's setpoint step: the tolerances below are that, with a margin of about 10.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from pwmctl.cli import main
from pwmctl.closedloop.builtin import builtin_scenario
from pwmctl.closedloop.metrics import cycle_ripple
from pwmctl.closedloop.runner import run_scenario
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.export.cosim import compare_runs, cosim_scenario
from pwmctl.reports.scenario import ripple_band
from pwmctl.rig import kernel

#: Every shipped scenario that runs one plant (monte-carlo-robustness is a study of 200).
SCENARIOS = ("setpoint-step", "setpoint-step-mpc", "setpoint-step-nmpc", "load-disturbance",
             "load-disturbance-nmpc", "sensor-dropout", "shaft-speed-change")
#: Timeseries agreement with the FMU's commands (SI), about 10 times the largest difference measured on the seven
#: scenarios: flows 3e-11 m^3/s, sleeve 2.7e-10 m, pressures 7.6 Pa, commands 5e-17 m (the NMPC's). The samples the
#: controllers read are the same bits (their quantization steps, 0.01 L/min and 0.1 bar, were never straddled).
TOLERANCE = {"flow_true": 3e-10, "flow_estimated": 1e-15, "command": 5e-16, "sleeve_position": 3e-9,
             "pump_pressure": 100.0, "load_pressure": 100.0, "flow_measured": 0.0, "pressure_measured": 0.0}
#: Metrics: times (rise, settling, recovery) are whole samples and equal; the rest within 5e-5 relative, ten times
#: the largest measured (the MPC's IAE and efficiencies, below 5e-6), except the steady-state errors (below).
METRIC_RELATIVE = 5e-5


def metric_bound(key: str, reference: float | None, flow_difference: float, smallest_reference: float) -> float:
    """How far a metric may move with the plant's last bits: 0 for times, else relative.

    A steady-state error [%] is 100 |mean(y - r)| / |r| over a tail, a small difference of two flows (0.05-0.08 %
    on the NMPC's scenarios): relative to itself it moves 1e3 times more than the flows do. It moves at most as
    far as the true flows it averages do, 100 max|dy| / min|r|, with dy the run's largest measured difference
    (itself bounded by TOLERANCE["flow_true"]). Seen: 5.3e-6 % against 1e-4 % on load-disturbance-nmpc, on a
    machine whose last bits put it at 6.6e-5 of itself (the 5e-5 relative bound failed there).
    """
    if reference is None or (key.endswith("_s") and key != "sample_time_s"):
        return 0.0
    if key.endswith("steady_state_error_pct"):
        return 100.0 * flow_difference / smallest_reference
    return METRIC_RELATIVE * max(abs(reference), 1e-12)


@pytest.fixture(scope="module", params=SCENARIOS)
def pair(request):
    scenario = load_scenario(builtin_scenario(request.param))
    return scenario, cosim_scenario(scenario), run_scenario(scenario, delay_samples=1)


def test_the_cosimulation_meets_the_delayed_loop(pair):
    scenario, cosim, delayed = pair
    c = compare_runs(cosim, delayed)
    for name, bound in TOLERANCE.items():
        assert c["timeseries"][name] <= bound, (scenario.name, name, c["timeseries"][name])
    smallest_reference = float(np.nanmin(np.abs(delayed.loop.samples["reference"])))
    for key, row in c["metrics"].items():
        bound = metric_bound(key, row["run"], c["timeseries"]["flow_true"], smallest_reference)
        assert row["difference"] <= bound, (scenario.name, key, row, bound)
    assert any(key.startswith(("steps[", "disturbances[")) for key in c["metrics"]), "the nested metrics compared"
    # the controller FMU against its Python twin, fed the same samples: a few ulps (the NMPC: 5e-17 m)
    assert cosim.metrics["cosim"]["command_vs_python_max_mm"] <= 5e-13
    assert cosim.metrics["feedback_delay_samples"] == 1 and delayed.metrics["feedback_delay_samples"] == 1


@pytest.mark.parametrize("name", ["sensor-dropout", "shaft-speed-change", "load-disturbance"])
def test_driven_by_the_python_controller_the_cosimulated_plant_is_the_loop_bit_for_bit(name):
    """Dropouts and an outlier, both sensors, a pump-speed step and a needle step (the plant's steps split there)."""
    scenario = load_scenario(builtin_scenario(name))
    cosim = cosim_scenario(scenario, commands_from="python")
    delayed = run_scenario(scenario, delay_samples=1)
    for column in ("flow_true", "flow_measured", "pressure_measured", "flow_estimated", "command",
                   "sleeve_position", "pump_pressure", "load_pressure"):
        np.testing.assert_array_equal(cosim.loop.samples[column], delayed.loop.samples[column], err_msg=column)
    c = compare_runs(cosim, delayed)
    assert c["max_relative_metric_difference"] <= 1e-12
    # the cycle table, rebuilt from the FMU's cycle outputs: the loop's fragments, to the round-off of a difference
    table, reference = cosim.loop.cycle_table, delayed.loop.cycle_table
    assert table.shape == reference.shape
    for column in (kernel.F_DURATION, kernel.F_LOAD_VOLUME, kernel.F_LOAD_ENERGY, kernel.F_PUMP_ENERGY):
        np.testing.assert_allclose(table[:, column], reference[:, column], rtol=1e-12, atol=0)
    np.testing.assert_array_equal(table[:, kernel.F_CYCLE], reference[:, kernel.F_CYCLE])
    # a fragment's extremes are its cycle's so far (the FMU reports a cycle's): merged per cycle they are the same
    for mine, theirs in zip(ripple_band(table), ripple_band(reference), strict=True):
        np.testing.assert_allclose(mine, theirs, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(cycle_ripple(table), cycle_ripple(reference))


def test_the_cosimulation_conserves_time_and_volume(pair):
    scenario, cosim, delayed = pair
    table = cosim.loop.cycle_table
    assert table.shape[0] == delayed.loop.cycle_table.shape[0]
    assert table[:, kernel.F_DURATION].sum() == pytest.approx(scenario.duration, rel=1e-12)
    # the volume delivered: the cycles' sum is the samples' sum (each interval's mean times its length)
    s = cosim.loop.samples
    volume = np.sum(s["flow_true"][1:] * np.diff(s["t"]))
    assert table[:, kernel.F_LOAD_VOLUME].sum() == pytest.approx(volume, rel=1e-12)


def test_what_one_sample_of_delay_costs_is_what_separates_it_from_pwmctl_run():
    scenario = load_scenario(builtin_scenario("setpoint-step"))
    cosim = cosim_scenario(scenario)
    direct = run_scenario(scenario)
    c = compare_runs(cosim, direct)
    # the delay changes the run (it is a different loop) but not the plant: the same step, the same start
    assert c["timeseries"]["command"] > 1e-6
    assert cosim.metrics["initial_flow_lpm"] == direct.metrics["initial_flow_lpm"]
    assert cosim.loop.samples["command"][0] == direct.loop.samples["command"][0]
    # and it stays a good run: within 1.5 points of overshoot and 10 % of IAE of the undelayed loop
    assert abs(cosim.metrics["overshoot_pct"] - direct.metrics["overshoot_pct"]) < 1.5
    assert cosim.metrics["iae"] == pytest.approx(direct.metrics["iae"], rel=0.1)


def test_an_asynchronous_logger_and_a_leaking_transducer_are_cosimulated_as_the_loop_samples_them():
    base = load_scenario(builtin_scenario("setpoint-step"))
    flow = dataclasses.replace(base.flow_sensor, sample_rate=100.0)
    pressure = dataclasses.replace(base.pressure_sensor, sample_rate=250.0, highpass_time_constant=0.5)
    scenario = dataclasses.replace(base, flow_sensor=flow, pressure_sensor=pressure, duration=1.5)
    cosim, delayed = cosim_scenario(scenario), run_scenario(scenario, delay_samples=1)
    c = compare_runs(cosim, delayed)
    assert c["timeseries"]["flow_measured"] <= 1e-13
    assert c["timeseries"]["command"] <= 1e-12
    p1, p2 = cosim.loop.samples["pressure_measured"], delayed.loop.samples["pressure_measured"]
    np.testing.assert_allclose(p1, p2, rtol=0, atol=1e-3)


def test_pwmctl_cosim_writes_one_runs_complete_set(tmp_path, capsys):
    out = tmp_path / "cosim"
    assert main(["cosim", "setpoint-step", "--out", str(out), "--compare", "--quiet"]) == 0
    line = capsys.readouterr().out
    assert "co-simulation" in line and "against the same loop in Python" in line
    names = {p.name for p in out.iterdir()}
    assert {"timeseries.csv", "metrics.json", "controller.json", "report.html", "controller.fmu", "plant.fmu",
            "comparison.json"} <= names
    comparison = json.loads((out / "comparison.json").read_text())["against_the_delayed_loop"]
    # as close as the in-process comparison: the controller FMU's commands may differ from Python's by an ulp or
    # two (on an AMD EPYC the PI's do, by 9e-18 m; on earlier machines they were the same bits), which moves the
    # overshoot by 3e-6 of itself
    for name, bound in TOLERANCE.items():
        assert comparison["timeseries"][name] <= bound, name
    assert comparison["max_relative_metric_difference"] <= METRIC_RELATIVE
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["feedback_delay_samples"] == 1
    # the FMUs written are the ones that ran: FMPy validates both
    from fmpy.validation import validate_fmu

    for name in ("controller.fmu", "plant.fmu"):
        assert validate_fmu(str(out / name)) == [], name
    # the columns pwmctl run writes, in its units
    reference = tmp_path / "run.csv"
    run_scenario(load_scenario(builtin_scenario("setpoint-step"))).loop.write_csv(str(reference))
    header = (out / "timeseries.csv").read_text().splitlines()[0]
    assert header == reference.read_text().splitlines()[0]
    assert header.startswith("time_s,reference_lpm,load_flow_true_lpm,")


@pytest.mark.parametrize("argv, expected", [
    (["cosim", "monte-carlo-robustness"], "has a [sweep] table"),
    (["cosim", "no-such-scenario.toml"], "no-such-scenario.toml"),
])
def test_pwmctl_cosim_refuses_in_one_line(argv, expected, capsys, tmp_path):
    assert main([*argv, "--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert expected in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def scenario_file(tmp_path, text_edit):
    """A copy of setpoint-step.toml changed by ``text_edit`` (its model is the built-in one, found anywhere)."""
    text = text_edit(builtin_scenario("setpoint-step").read_text())
    path = tmp_path / "edited.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("edit, expected", [
    (lambda t: t.replace("[controller]\n", "[controller]\nsample_time_s = 0.03333333333333333\n"),
     "controller.sample_time_s = 0.0333333 is longer than the PWM cycle (0.0166667 s) at the plant's valve speed"),
    (lambda t: t + '\n[[disturbances]]\nkind = "valve_speed"\nat_s = 1.0\nvalve_speed_rpm = 2050.0\n',
     "disturbances[0].valve_speed_rpm = 2050"),
])
def test_what_the_master_cannot_log_is_refused_before_the_fmus_are_built(edit, expected, tmp_path, capsys,
                                                                        monkeypatch):
    import pwmctl.export.cosim as cosim

    def no_build(*args, **kwargs):
        raise AssertionError("built an FMU for a run that is refused")

    monkeypatch.setattr(cosim, "build_fmu", no_build)
    path = scenario_file(tmp_path, edit)
    assert main(["run", str(path), "--no-limit", "--quiet", "--json"]) == 0  # pwmctl run has no such limit
    capsys.readouterr()
    assert main(["cosim", str(path), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert expected in err and "at most one cycle" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("missing", ["gcc", "fmpy"])
def test_without_its_tools_pwmctl_cosim_says_so_at_once_in_one_line(missing, tmp_path, monkeypatch, capsys):
    import pwmctl.export.cosim as cosim
    import pwmctl.export.fmu as fmu

    if missing == "gcc":
        monkeypatch.setattr(fmu.shutil, "which", lambda name: None)
    else:
        monkeypatch.setattr(fmu, "find_spec", lambda name: None)
    monkeypatch.setattr(cosim, "design_controller", lambda s: pytest.fail("designed before checking the tools"))
    assert main(["cosim", "setpoint-step", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "pwmctl cosim" in err and missing.replace("fmpy", "pip install 'pwmctl[fmu]'") in err
    assert len(err.splitlines()) == 1 and "--target" not in err
    assert not (tmp_path / "x").exists()


def test_pwmctl_cosim_json_and_an_out_that_is_a_file(tmp_path, capsys):
    assert main(["cosim", "setpoint-step", "--json", "--quiet"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["feedback_delay_samples"] == 1 and data["cosim"]["plant_steps"] == 180
    assert 3.0 < data["overshoot_pct"] < 6.0
    (tmp_path / "file").write_text("x")
    assert main(["cosim", "setpoint-step", "--out", str(tmp_path / "file"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "file" in err and len(err.splitlines()) == 1
    assert (tmp_path / "file").read_text() == "x"


def test_on_the_measurement_the_estimator_watches_as_in_the_loop():
    """A PI on the meter with the estimator beside it (no shipped scenario runs so): the monitor's path."""
    base = load_scenario(builtin_scenario("setpoint-step"))
    scenario = dataclasses.replace(base, controller=dataclasses.replace(base.controller, feedback="measurement"),
                                   duration=1.5)
    cosim = cosim_scenario(scenario, commands_from="python")
    delayed = run_scenario(scenario, delay_samples=1)
    estimate = cosim.loop.samples["flow_estimated"]
    assert np.isfinite(estimate[1:]).all()
    np.testing.assert_array_equal(estimate, delayed.loop.samples["flow_estimated"])
    np.testing.assert_array_equal(cosim.loop.samples["command"], delayed.loop.samples["command"])


def test_a_metric_one_run_has_and_the_other_has_not_differs_by_infinity():
    scenario = load_scenario(builtin_scenario("setpoint-step"))
    cosim = cosim_scenario(scenario)
    other = dataclasses.replace(cosim, metrics={**cosim.metrics, "settling_time_s": None})
    c = compare_runs(cosim, other)
    assert c["metrics"]["settling_time_s"]["difference"] == math.inf
    assert c["max_relative_metric_difference"] == math.inf
    assert c["metrics"]["steps[0].rise_time_s"]["difference"] == 0.0
    # the columns the plant FMU does not report are NaN, not zeros that look like numbers
    table = cosim.loop.cycle_table
    assert np.isnan(table[:, kernel.F_STEPS]).all() and np.isfinite(table[:, kernel.F_LOAD_ENERGY]).all()
    assert cosim.loop.samples["command"][0] == cosim.initial.command
