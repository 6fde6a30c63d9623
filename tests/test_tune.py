"""pwmctl tune without a browser: the model layer (control values in; a design, its views and margins out, or a
message), saving what pwmctl run and pwmctl export read, the TOML writer, and the command's refusals."""

import json
import socket

import numpy as np
import pytest

from controllers.base import load_controller
from pwmctl.cli import main
from pwmctl.closedloop.builtin import builtin_scenario, builtin_scenarios
from pwmctl.closedloop.scenario_file import load_scenario, scenario_from_text, scenario_to_dict, scenario_to_toml
from pwmctl.reports.tune import CONTROLS, CONTROLS_BY_NAME, Candidate, Refusal, Tuner, margins_rows


@pytest.fixture(scope="module")
def tuner():
    return Tuner(load_scenario(builtin_scenario("setpoint-step")))


@pytest.fixture(scope="module")
def first(tuner):
    candidate = tuner.evaluate(tuner.initial_values())
    assert isinstance(candidate, Candidate)
    return candidate


@pytest.mark.parametrize("name", builtin_scenarios())
def test_a_scenario_written_as_toml_reads_back_the_same(name):
    s = load_scenario(builtin_scenario(name))
    text = scenario_to_toml(s, "a header\nof two lines")
    assert text.startswith("# a header\n# of two lines\n")
    assert scenario_to_dict(scenario_from_text(text, s.path)) == scenario_to_dict(s)


def test_the_controls_start_at_the_scenarios_values(tuner):
    values = tuner.initial_values()
    assert set(values) == {c.name for c in CONTROLS}
    assert values["kind"] == "pi" and values["tuning.max_sensitivity"] == 1.4 and values["mpc.horizon"] == 40


def test_the_views_are_the_loops(first):
    v = first.views
    n = v.frequency_hz.size
    assert n > 100 and v.magnitude_db.shape == v.phase_deg.shape == v.nyquist.shape == (n,)
    assert np.all(np.isfinite(v.magnitude_db)) and len(v.locus) == v.open_poles.size == v.loop_poles.size
    assert v.step_t.shape == v.step_flow_lpm.shape and v.step_lpm == pytest.approx(1.0)
    assert abs(v.step_flow_lpm[-1] - 1.0) < 0.05  # integral action: the linear step settles on the reference
    assert first.margins["stable"] and 1.0 < first.margins["max_sensitivity"] < 1.4 + 1e-6
    assert dict(margins_rows(first.margins))["stable (closed-loop poles in the unit disk)"] == "yes"


def test_changing_ms_changes_the_design_and_its_margins(tuner, first):
    other = tuner.evaluate({**first.values, "tuning.max_sensitivity": 1.8})
    assert isinstance(other, Candidate)
    assert other.margins["max_sensitivity"] != pytest.approx(first.margins["max_sensitivity"], rel=1e-3)
    assert other.design.law.kp != first.design.law.kp
    assert not np.allclose(other.views.magnitude_db, first.views.magnitude_db)


def test_the_estimators_settled_state_reused_gives_the_settled_analysis_to_the_bit(tuner, first):
    """The page keeps a Kalman estimator's settled state while only the law changes: the margins and views are
    those of pwmctl.closedloop.loop_analysis.controller_view, which settles it afresh each time."""
    from pwmctl.closedloop.loop_analysis import analyze_loop

    for ms in (1.3, 1.9):
        c = tuner.evaluate({**first.values, "tuning.max_sensitivity": ms})
        fresh = analyze_loop(c.design.controller, tuner.model, sensor_time_constant=tuner.sensor_time_constant,
                             encirclements=False)
        assert c.analysis.margins == fresh.margins
        np.testing.assert_array_equal(c.analysis.loop_response(c.analysis.frequency),
                                      fresh.loop_response(fresh.frequency))
    assert len(tuner._settled) == 1  # one estimator, settled once


@pytest.mark.parametrize(("change", "words"), [
    ({"tuning.max_sensitivity": 0.5}, "controller.tuning.max_sensitivity = 0.5: must be a number in (1, 4]"),
    ({"tuning.max_sensitivity": "abc"}, "'abc' is not a number"),
    ({"tuning.max_sensitivity": None}, "no value"),
    ({"tuning.setpoint_weight": float("nan")}, "controller.tuning.setpoint_weight"),
    ({"mpc.horizon": 3.5, "kind": "mpc"}, "controller.mpc.horizon = 3.5: must be an integer"),
    ({"kind": "fuzzy"}, "controller.kind"),
    ({"tuning.method": "loop-shaping", "tuning.crossover_hz": 20.0}, "not reachable with a PI"),
])
def test_a_bad_value_is_a_one_line_message(tuner, first, change, words):
    result = tuner.evaluate({**first.values, **change})
    assert isinstance(result, Refusal)
    assert words in result.message and "\n" not in result.message
    assert not result.message.startswith("/")  # the scenario's path is not repeated on the page


def test_the_mpc_kind_is_designed_with_its_horizons(tuner, first):
    a = tuner.evaluate({**first.values, "kind": "mpc"})
    b = tuner.evaluate({**first.values, "kind": "mpc", "mpc.move_weight": 0.5})
    assert isinstance(a, Candidate) and isinstance(b, Candidate)
    assert a.scenario.controller.kind == "mpc" and a.design.law.kind == "mpc"
    assert a.margins["crossover_hz"] != pytest.approx(b.margins["crossover_hz"], rel=1e-3)


def test_a_scheduled_pi_is_tuned_by_the_pi_controls(tuner, first):
    """The scheduled PI is offered, and Ms moves its design: each knot is tuned with the same controls."""
    assert "scheduled-pi" in tuner.kinds() and "scheduled-pi" in CONTROLS_BY_NAME["tuning.max_sensitivity"].kinds
    a = tuner.evaluate({**first.values, "kind": "scheduled-pi"})
    b = tuner.evaluate({**first.values, "kind": "scheduled-pi", "tuning.max_sensitivity": 1.8})
    assert isinstance(a, Candidate) and isinstance(b, Candidate)
    assert a.design.law.kind == "scheduled-pi" and a.margins["stable"]
    assert b.margins["max_sensitivity"] > a.margins["max_sensitivity"] * 1.01


def test_an_nmpc_scenario_opens_with_its_own_kind_and_runs_on_the_switched_plant():
    """A kind the tuner does not design (NMPC) is offered as the scenario's own: analysed, run, and left for PI."""
    t = Tuner(load_scenario(builtin_scenario("setpoint-step-nmpc")))
    assert t.kinds()[-1] == "nmpc"
    c = t.evaluate(t.initial_values())
    assert isinstance(c, Candidate) and c.design.law.kind == "nmpc"
    assert np.all(np.isfinite(c.views.magnitude_db)) and c.margins["stable"]
    overlay = t.run(c)
    assert np.all(np.isfinite(overlay.flow_lpm)) and overlay.flow_lpm.size > 100
    assert abs(overlay.flow_lpm[-1] - 1.0) < 0.05  # the 1 L/min step reached on the switched plant
    pi = t.evaluate({**c.values, "kind": "pi"})
    assert isinstance(pi, Candidate) and pi.design.law.kind == "pi"


def test_a_run_and_a_save_are_what_pwmctl_run_and_export_read(tuner, first, tmp_path, capsys):
    candidate = tuner.evaluate({**first.values, "tuning.max_sensitivity": 1.6})
    overlay = tuner.run(candidate)
    assert overlay.t.size == overlay.flow_lpm.size > 100
    assert abs(np.mean(overlay.flow_lpm[-20:]) - 1.0) < 0.1  # the switched plant follows the 1 L/min step
    assert overlay.metrics["rise_time_s"] > 0
    out = tmp_path / "tuned"
    files = tuner.save(candidate, out)
    assert sorted(p.name for p in files) == ["controller.json", "scenario.toml"]
    saved = load_scenario(out / "scenario.toml")
    assert saved.controller.tuning.max_sensitivity == 1.6
    assert "tuning.max_sensitivity = 1.6" in (out / "scenario.toml").read_text().splitlines()[0]
    block = load_controller(out / "controller.json")
    assert block.to_dict()["kind"] == candidate.design.controller.to_dict()["kind"]
    assert main(["export", str(out / "controller.json"), "--out", str(tmp_path / "c")]) == 0
    assert (tmp_path / "c" / "pwmctl_ctrl.c").exists()
    capsys.readouterr()
    assert main(["run", str(out / "scenario.toml"), "--no-limit", "--quiet", "--json"]) in (0, None)
    ran = json.loads(capsys.readouterr().out)  # pwmctl run of the saved scenario is the page's run
    for key in ("rise_time_s", "overshoot_pct", "settling_time_s", "iae"):
        assert ran[key] == pytest.approx(overlay.metrics[key], rel=1e-3), key


def _busy_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s


def test_the_command_refuses_a_bad_port_a_taken_port_and_a_sweep_in_one_line(tmp_path, capsys):
    assert main(["tune", "setpoint-step", "--port", "80", "--out", str(tmp_path / "o")]) == 2
    assert "argument --port: 80 is outside the allowed range [1024, 65535]" in capsys.readouterr().err
    with _busy_port() as s:
        port = s.getsockname()[1]
        assert main(["tune", "setpoint-step", "--port", str(port), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"--port {port}: cannot listen" in err[0]
    with _busy_port() as s:
        port = s.getsockname()[1]  # free again below
    assert main(["tune", "monte-carlo-robustness", "--port", str(port), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "[sweep]" in err[0]
    assert not (tmp_path / "o").exists()


def test_the_page_is_built_without_a_browser(tuner, first, tmp_path):
    from bokeh.document import Document

    from pwmctl.reports.tune_app import make_document

    doc = Document()
    make_document(doc, tuner, first, tmp_path / "o")
    for name in ("margins", "message", "progress", "saved", "run", "save", "bode", "nyquist", "locus", "step",
                 "runs", *(c.name for c in CONTROLS)):
        assert doc.get_model_by_name(name) is not None, name
    assert len(doc.get_model_by_name("bode").data["mag"]) == first.views.frequency_hz.size
    model = doc.get_model_by_name
    assert model("mpc.horizon").disabled and not model("tuning.max_sensitivity").disabled
    assert "phase margin" in doc.get_model_by_name("margins").text


def test_a_saved_scenario_names_its_model_file_from_where_it_is_saved(tmp_path):
    from pwmctl.closedloop.builtin import builtin_model

    text = builtin_scenario("setpoint-step").read_text().replace('builtin = "omara-rig"',
                                                                 f'file = "{builtin_model("omara-rig")}"')
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "s.toml").write_text(text)
    scenario = load_scenario(tmp_path / "a" / "s.toml")
    assert scenario.model_builtin is None
    tuner = Tuner(scenario)
    candidate = tuner.evaluate(tuner.initial_values())
    tuner.save(candidate, tmp_path / "b" / "out")
    saved = load_scenario(tmp_path / "b" / "out" / "scenario.toml")
    assert saved.model_path.resolve() == builtin_model("omara-rig").resolve()
