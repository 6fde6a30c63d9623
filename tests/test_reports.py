"""The exact linear view of the blocks, the loop analysis and its margins, and the two HTML reports."""

import html
import json
import math
import re
import warnings
from pathlib import Path

import control
import numpy as np
import pytest

from controllers.base import block_from_dict, save_controller
from controllers.kalman import EstimatedController, kalman_from_sensors
from controllers.linear import LinearizationError, linearize, settle, signal_state_mask, structural_reduction
from controllers.model import load_linear_model
from controllers.mpc import MPCController
from controllers.pid import PIDController
from controllers.tuning import tune_pid
from pwmctl.cli import main
from pwmctl.closedloop import loop_analysis as la
from pwmctl.closedloop.metrics import cycle_ripple
from pwmctl.params import LPM, MM
from pwmctl.reports import linear as lr
from pwmctl.reports.scenario import ripple_band, scenario_report_html, write_scenario_report
from pwmctl.rig import kernel
from pwmctl.rig.sensors import PUMP_PRESSURE_TRANSDUCER, TURBINE_FLOW_METER

ROOT = Path(__file__).parents[1]
MODEL_FILE = ROOT / "scenarios" / "models" / "omara-rig.json"
LIMITS = {"stroke_min": 0.0, "stroke_max": 23.0 * MM, "rate_limit": 0.4}


@pytest.fixture(scope="module")
def model():
    return load_linear_model(MODEL_FILE)


@pytest.fixture(scope="module")
def pi(model):
    return tune_pid(model, **LIMITS).controller


@pytest.fixture(scope="module")
def analysis(model, pi):
    return la.analyze_loop(pi, model, ac_sweep=la.load_ac_sweep(MODEL_FILE))


@pytest.fixture(scope="module")
def run_result():
    from pwmctl.closedloop.runner import run_scenario
    from pwmctl.closedloop.scenario_file import load_scenario

    return run_scenario(load_scenario(ROOT / "scenarios" / "setpoint-step.toml"))


def at_rest(block, model):
    y = [model.flow0, 0.0]
    block.reset(model.command0, y)
    return y


def small_inputs(model, n=240, seed=3):
    """A reference step of 0.2 % and measurement noise of 0.1 %: no limit is reached."""
    rng = np.random.default_rng(seed)
    u = model.flow0 * (1.0 + 2e-3 * (np.arange(n) >= 40))
    y = np.column_stack([model.flow0 * (1.0 + 1e-3 * rng.standard_normal(n)), np.zeros(n)])
    return u, y


# --- the linear view ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("kd", [0.0, 0.05])
def test_pid_view_is_its_transfer_function(model, pi, kd):
    ctrl = PIDController(model.sample_time, pi.kp, pi.ki, kd * pi.kp, setpoint_weight=0.7, derivative_weight=0.3,
                         **LIMITS)
    y = at_rest(ctrl, model)
    view = linearize(ctrl, model.flow0, y)
    C = view.feedback_controller()
    ref = ctrl.to_tf()
    # coefficients of the error path, to 1e-9
    tf = control.ss2tf(C)
    num, den = np.squeeze(tf.num[0][0]), np.squeeze(tf.den[0][0])
    rnum, rden = np.squeeze(ref.num[0][0]), np.squeeze(ref.den[0][0])
    while len(den) > len(rden) and abs(num[-1]) < 1e-12 * np.max(np.abs(num)) and abs(den[-1]) < 1e-12:
        num, den = num[:-1], den[:-1]  # the derivative's realization keeps the last error: a pole-zero pair at 0
    np.testing.assert_allclose(num / den[0], rnum / rden[0], rtol=1e-9, atol=1e-9 * np.max(np.abs(rnum)))
    np.testing.assert_allclose(den / den[0], rden / rden[0], rtol=0, atol=1e-9)
    f = np.geomspace(0.01, 29.9, 200)
    z = np.exp(2j * np.pi * f * model.sample_time)
    np.testing.assert_allclose(la.frequency_response_hz(C, f), ctrl.error_response(z), rtol=1e-9)
    # the reference path: kp b + ki Ts/(z - 1) + kd c (z - 1)/((Tf + Ts) z - Tf)
    Ts, Tf = model.sample_time, ctrl.filter_time
    expected = ctrl.kp * 0.7 + ctrl.ki * Ts / (z - 1)
    if kd:
        expected = expected + ctrl.kd * 0.3 * (z - 1) / ((Tf + Ts) * z - Tf)
    np.testing.assert_allclose(la.frequency_response_hz(view.reference_to_command(), f), expected, rtol=1e-9)
    assert view.nonlinearity < 1e-6 and np.max(np.abs(view.drift)) < 1e-12 * LIMITS["stroke_max"]  # at rest


def test_dead_states_are_dropped(model, pi):
    y = at_rest(pi, model)
    view = linearize(pi, model.flow0, y)
    assert view.state_names == ("integral", "derivative", "derivative_input", "command")
    assert view.feedback_controller().nstates == 1  # the integral; the rest is constant or never read
    assert view.feedback_controller(minimal=False).nstates == 4
    A = np.diag([0.5, 0.9, 1.0])
    keep = structural_reduction(A, np.array([[1.0], [0.0], [1.0]]), np.array([[1.0, 1.0, 0.0]]))
    assert list(keep) == [0]  # state 1 unreached, state 2 unseen


def test_signal_states_are_declared(model, pi):
    est = kalman_from_sensors(model, TURBINE_FLOW_METER, PUMP_PRESSURE_TRANSDUCER)
    names = np.array(est.state_names)
    kept = set(names[signal_state_mask(est)])
    assert kept == {f"x{i}" for i in range(model.order)} | {"disturbance", "flow", "meter", "offset"}
    mpc = MPCController(model, **LIMITS)
    kept = set(np.array(mpc.state_names)[signal_state_mask(mpc)])
    assert kept == {f"x_hat_{i}" for i in range(model.order)} | {"d_hat", "u_prev"}
    ec = EstimatedController(pi, est)
    mask = signal_state_mask(ec)
    kept = set(np.array(ec.state_names)[mask])
    assert {"law.integral", "estimator.x0", "estimator.meter", "command"} <= kept
    assert not any(n.startswith("estimator.P") or "rejected" in n for n in kept)


def _check_view_reproduces_steps(block, model):
    y0 = at_rest(block, model)
    settle(block, model.flow0, y0)
    view = linearize(block, model.flow0, y0)
    u, y = small_inputs(model)
    own = np.array([block.step(u[k], y[k]) for k in range(len(u))])
    assert block.status == 0
    lin = view.simulate(u, y)
    deviation = np.max(np.abs(own - view.operating_output))
    assert deviation > 1e-6  # the inputs do move the command (by micrometres)
    assert np.max(np.abs(own - lin)) <= 1e-9 * deviation
    return view


@pytest.mark.parametrize("reference_time_constant", [0.0, 0.3])
def test_mpc_view_reproduces_its_steps(model, reference_time_constant):
    mpc = MPCController(model, reference_time_constant=reference_time_constant, **LIMITS)
    view = _check_view_reproduces_steps(mpc, model)
    assert view.order == model.order + 2


@pytest.mark.parametrize("law", ["pi", "mpc"])
@pytest.mark.parametrize("sensors", [("flow",), ("flow", "pressure")])
def test_estimated_controller_view_reproduces_its_steps(model, pi, law, sensors):
    est = kalman_from_sensors(model, TURBINE_FLOW_METER, PUMP_PRESSURE_TRANSDUCER, sensors=sensors)
    inner = block_from_dict(pi.to_dict()) if law == "pi" else MPCController(model, **LIMITS)
    _check_view_reproduces_steps(EstimatedController(inner, est), model)


def test_no_view_at_a_limit(model, pi):
    ctrl = block_from_dict(pi.to_dict())
    ctrl.reset(LIMITS["stroke_max"], [model.flow0, math.nan])
    with pytest.raises(LinearizationError, match="limit"):
        linearize(ctrl, 0.5 * model.flow0, [model.flow0, math.nan])  # the command goes to the stroke's end
    state = ctrl.state.copy()
    with pytest.raises(LinearizationError, match="finite"):
        linearize(ctrl, model.flow0, [math.nan, math.nan])
    np.testing.assert_array_equal(ctrl.state, state)  # the block is left as it was


# --- the loop: margins ----------------------------------------------------------------------------------------

def test_margins_agree_with_python_control(analysis, pi, model):
    m = analysis.margins
    frd = control.frd(analysis.loop, 2 * np.pi * analysis.frequency)
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(frd, returnall=True)
    np.testing.assert_allclose([p["gain_margin"] for p in m["phase_crossovers"]], gm, rtol=1e-5)
    np.testing.assert_allclose([p["frequency_hz"] for p in m["phase_crossovers"]], wpc / (2 * np.pi), rtol=1e-5)
    np.testing.assert_allclose([c["phase_margin_deg"] for c in m["gain_crossovers"]], pm, rtol=1e-7)
    np.testing.assert_allclose([c["frequency_hz"] for c in m["gain_crossovers"]], wgc / (2 * np.pi), rtol=1e-7)
    assert m["stability_margin"] == pytest.approx(np.min(sm), rel=1e-6)
    # python-control's polynomial method on the state-space loop: the gain margins, to round-off
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm_poly, _, _, wpc_poly, *_ = control.stability_margins(analysis.loop, returnall=True, method="poly")
    # where round-off leaves the numerator a root at z = 1, the integrator's pole on the unit circle, the poly
    # method reports a "crossover" at w = 0 with a gain margin of ~1e-9 (seen on an AMD EPYC): the loop has no
    # phase there, so it is not a crossover
    at_dc = wpc_poly == 0
    assert np.all(gm_poly[at_dc] < 1e-6)
    np.testing.assert_allclose([p["gain_margin"] for p in m["phase_crossovers"]], gm_poly[~at_dc], rtol=1e-7)
    # and the tuner's own report of the same loop
    achieved = tune_pid(model, **LIMITS).achieved
    assert m["phase_margin_deg"] == pytest.approx(achieved["phase_margin_deg"], rel=1e-6)
    assert m["gain_margin_db"] == pytest.approx(achieved["gain_margin_db"], rel=1e-6)
    assert m["max_sensitivity"] == pytest.approx(achieved["max_sensitivity"], rel=1e-3)
    assert m["max_sensitivity"] >= achieved["max_sensitivity"] * (1 - 1e-9)  # refined: never below the grid's
    assert m["stable"] and m["nyquist_encirclements"] == 0


def _with_delay(L, n):
    if n == 0:
        return L
    A = np.eye(n, k=-1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = np.zeros((1, n))
    C[0, -1] = 1.0
    return L * control.ss(A, B, C, [[0.0]], L.dt)


@pytest.mark.parametrize("lag", [0.0, 0.02])
def test_delay_margin_brings_the_loop_to_the_edge(model, pi, lag):
    a = la.analyze_loop(pi, model, sensor_time_constant=lag)
    m = a.margins
    fc, dm = m["delay_margin_crossover_hz"], m["delay_margin_s"]
    assert m["delay_margin_samples"] == pytest.approx(dm / model.sample_time, rel=1e-12)
    assert dm == pytest.approx(math.radians(m["phase_margin_deg"]) / (2 * math.pi * m["crossover_hz"]), rel=1e-9)
    # the fractional delay, as a frequency response: L e^{-j w DM} = -1 at the crossover, a pole on the unit circle
    Ld = a.loop_response([fc])[0] * np.exp(-2j * math.pi * fc * dm)
    assert abs(Ld) == pytest.approx(1.0, abs=1e-9)
    assert abs(np.angle(-Ld)) < 1e-8
    # whole samples: one fewer than the margin is stable, one more is not
    n = m["delay_margin_samples"]
    inside = np.abs(control.feedback(_with_delay(a.loop, math.floor(n)), 1).poles()).max()
    outside = np.abs(control.feedback(_with_delay(a.loop, math.ceil(n)), 1).poles()).max()
    assert inside < 1.0 < outside


def test_root_locus_at_one_is_the_closed_loop(analysis):
    expected = np.sort_complex(control.feedback(analysis.loop, 1).poles())
    np.testing.assert_allclose(np.sort_complex(analysis.root_locus([1.0])[0]), expected, atol=1e-10)
    np.testing.assert_allclose(np.sort_complex(analysis.poles), expected, atol=1e-10)
    rl = control.root_locus_map(analysis.loop, gains=[1.0])
    np.testing.assert_allclose(np.sort_complex(rl.loci[0]), expected, atol=1e-6)
    # at the gain margin a branch is on the unit circle
    k = analysis.margins["gain_margin"]
    assert np.abs(analysis.root_locus([k])[0]).max() == pytest.approx(1.0, abs=1e-6)
    branches = lr.root_locus_branches(analysis.root_locus(lr.root_locus_gains(analysis)))
    assert np.all(np.abs(np.diff(branches, axis=0)) < 0.2)  # continuous branches


def test_linear_step_matches_the_model_loop(analysis, model, pi):
    """The closed loop's step, simulated by hand on the model with the PI's own step."""
    ctrl = block_from_dict(pi.to_dict())
    ctrl.reset(model.command0, [model.flow0, math.nan])
    x = np.zeros(model.order)
    q_prev = model.flow0
    flows = []
    step = 0.01 * LPM
    for _ in range(120):
        flows.append(q_prev - model.flow0)
        u = ctrl.step(model.flow0 + step, [q_prev, math.nan])
        du = (u - model.command0) / MM
        q_prev = model.flow0 + LPM * float(model.C @ x + model.D * du)
        x = model.A @ x + model.B * du
    t, y = analysis.step_response(duration=119 * model.sample_time, step=step)
    np.testing.assert_allclose(y, flows, atol=1e-9 * step)


# --- the loop report ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def loop_report(tmp_path_factory, model, run_result):
    a = la.analyze_loop(run_result.design.controller, model, sensor_time_constant=0.02,
                        ac_sweep=la.load_ac_sweep(MODEL_FILE), run=la.run_step_from_loop(run_result.loop),
                        label=la.describe_controller(run_result.design.controller))
    out = tmp_path_factory.mktemp("loop-report")
    files = lr.write_loop_report(a, out)
    return a, out, files


def _external_references(page):
    return re.findall(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:)?//""", page, flags=re.I) + \
        re.findall(r"""<link\b|<script\b|@import|url\(\s*["']?(?:https?:)?//""", page, flags=re.I)


def test_loop_report_files_and_html(loop_report):
    a, out, files = loop_report
    names = {f.name for f in files}
    assert {"report.html", "loop.json"} <= names
    for key in lr.FIGURES:
        assert {f"{key}.png", f"{key}.svg"} <= names
        assert (out / f"{key}.png").read_bytes().startswith(b"\x89PNG")
    page = (out / "report.html").read_text()
    assert not _external_references(page)
    assert "http://" not in page and "https://" not in page
    assert sorted(re.findall(r'data-figure="([^"]+)"', page)) == sorted(lr.FIGURES)
    assert page.count("<svg") == len(lr.FIGURES)
    tables = set(re.findall(r'data-table="([^"]+)"', page))
    assert set(lr.TABLES) <= tables
    ids = re.findall(r'\bid="([^"]+)"', page)
    assert len(ids) == len(set(ids))  # the inline SVGs' ids are prefixed: none collides
    summary = json.loads((out / "loop.json").read_text())
    assert summary["stable"] is True and summary["kind"] == "estimated"
    assert summary["delay_margin_samples"] == pytest.approx(a.margins["delay_margin_samples"])


@pytest.fixture(scope="module")
def rendered(analysis):
    return lr.loop_figures(analysis)


def test_loop_report_is_all_or_nothing(analysis, rendered, tmp_path, monkeypatch):
    monkeypatch.setattr(lr, "loop_figures", lambda a: rendered)  # drawn once for the module
    out = tmp_path / "report"

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(lr.json, "dump", broken)  # loop.json is written after report.html
    with pytest.raises(RuntimeError, match="disk full"):
        lr.write_loop_report(analysis, out)
    assert not out.exists()
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(OSError, match="keep.txt"):  # a folder with someone else's files is refused, untouched
        lr.write_loop_report(analysis, out)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_run_step_from_a_folder_equals_the_loop_result(run_result, tmp_path):
    run_result.loop.write_csv(str(tmp_path / "timeseries.csv"))
    a, b = la.load_run_step(tmp_path), la.run_step_from_loop(run_result.loop)
    assert a.at == pytest.approx(0.5) and a.step == pytest.approx(1.0 * LPM, rel=1e-9)
    np.testing.assert_allclose(a.flow, b.flow, rtol=1e-8, atol=1e-9 * LPM)
    np.testing.assert_allclose(a.t, b.t, atol=1e-9)
    assert la.run_step([0, 1, 2], [1, 1, 1], [1, 1, 1]) is None


def test_cli_report(run_result, rendered, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(lr, "loop_figures", lambda a: rendered)  # the wiring is tested here, not the drawing
    save_controller(run_result.design.controller, tmp_path / "controller.json")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    run_result.loop.write_csv(str(run_dir / "timeseries.csv"))
    out = tmp_path / "out"
    code = main(["report", "--model", str(MODEL_FILE), "--controller", str(tmp_path / "controller.json"),
                 "--run", str(run_dir), "--out", str(out)])
    assert code == 0
    assert "phase margin" in capsys.readouterr().out
    assert (out / "report.html").exists() and (out / "loop-bode.svg").exists()
    assert main(["report", "--model", str(MODEL_FILE), "--controller", str(tmp_path / "none.json"),
                 "--out", str(tmp_path / "bad")]) == 2
    assert main(["report", "--model", str(MODEL_FILE), "--controller", str(tmp_path / "controller.json"),
                 "--meter-lag-ms", "-1", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "none.json" in err[0] and "--meter-lag-ms" in err[1]
    assert not (tmp_path / "bad").exists()


def test_cli_report_straight_from_a_scenario(rendered, tmp_path, capsys, monkeypatch):
    """--scenario alone: its model, the controller it designs, and its switched-plant run beside the linear step."""
    monkeypatch.setattr(lr, "loop_figures", lambda a: rendered)
    scenarios = Path(__file__).parents[1] / "scenarios"
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "omara-rig.json").write_text((scenarios / "models" / "omara-rig.json").read_text())
    short = tmp_path / "short.toml"
    short.write_text((scenarios / "setpoint-step.toml").read_text().replace("duration_s = 3.0", "duration_s = 1.5"))
    out = tmp_path / "out"
    assert main(["report", "--scenario", str(short), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "pi on the estimate" in printed and "phase margin" in printed
    loop = json.loads((out / "loop.json").read_text())
    assert loop["max_sensitivity"] > 1.0 and loop["phase_margin_deg"] > 30.0
    assert main(["report", "--out", str(tmp_path / "bad")]) == 2
    assert "give --model and --controller, or --scenario" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


# --- the scenario report ------------------------------------------------------------------------------------

def test_ripple_band_is_the_cycle_table(run_result):
    start, stop, low, high = ripple_band(run_result.loop.cycle_table)
    table = run_result.loop.cycle_table
    assert stop[-1] == pytest.approx(table[:, kernel.F_DURATION].sum())
    assert np.all(stop > start) and np.all(high >= low)
    np.testing.assert_allclose(stop - start, run_result.loop.sample_time, rtol=1e-6)  # one PWM cycle each
    assert len(start) == len(run_result.loop.samples["t"]) - 1
    np.testing.assert_array_equal((high - low)[1:-1], cycle_ripple(table))  # the metric leaves out the ends
    assert np.mean((high - low)[1:-1]) / LPM == pytest.approx(run_result.metrics["load_flow_ripple_lpm"], rel=1e-9)


def test_scenario_report_html(run_result, tmp_path):
    path = tmp_path / "report.html"
    write_scenario_report(run_result, path)
    page = path.read_text()
    assert page == scenario_report_html(run_result)  # the file is the page, and the page is deterministic
    assert page.count("<svg") == 3 and page.count("data-figure=") == 3
    assert not _external_references(page)
    assert "http://" not in page and "https://" not in page
    assert sorted(re.findall(r'data-figure="([^"]+)"', page)) == ["flow", "pressure", "sleeve"]
    tables = set(re.findall(r'data-table="([^"]+)"', page))
    assert {"metrics", "metrics.steps", "metrics.status_counts", "metrics.tuning", "versions"} <= tables
    text = (ROOT / "scenarios" / "setpoint-step.toml").read_text()
    assert html.escape(text, quote=True) in page
    for name in ("pwmctl", "python", "numpy", "scipy", "control", "casadi", "filterpy", "numba", "matplotlib"):
        assert f"<td>{name}</td>" in page
    ids = re.findall(r'\bid="([^"]+)"', page)
    assert len(ids) == len(set(ids))


def test_cli_report_takes_the_meter_lag_the_controller_file_records(run_result, rendered, tmp_path, capsys,
                                                                    monkeypatch):
    """A controller on the estimate reads the raw meter: its loop has the meter's lag, which the file records."""
    monkeypatch.setattr(lr, "loop_figures", lambda a: rendered)
    save_controller(run_result.design.controller, tmp_path / "controller.json")
    out = tmp_path / "out"
    assert main(["report", "--model", str(MODEL_FILE), "--controller", str(tmp_path / "controller.json"),
                 "--out", str(out)]) == 0
    loop = json.loads((out / "loop.json").read_text())
    assert loop["sensor_time_constant_s"] == pytest.approx(run_result.design.estimator.flow_time_constant)
    capsys.readouterr()
    # The same loop with a run's step beside it: the run is only drawn, the lag and the margins are the same.
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    run_result.loop.write_csv(str(run_dir / "timeseries.csv"))
    assert main(["report", "--model", str(MODEL_FILE), "--controller", str(tmp_path / "controller.json"),
                 "--run", str(run_dir), "--out", str(tmp_path / "with-run")]) == 0
    with_run = json.loads((tmp_path / "with-run" / "loop.json").read_text())
    for key in ("sensor_time_constant_s", "gain_margin_db", "phase_margin_deg", "delay_margin_s", "max_sensitivity"):
        assert with_run[key] == loop[key], key
    # And straight from the scenario that designed it (its design, its meter): the same loop again.
    scenarios = ROOT / "scenarios"
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "omara-rig.json").write_text((scenarios / "models" / "omara-rig.json").read_text())
    short = tmp_path / "short.toml"
    short.write_text((scenarios / "setpoint-step.toml").read_text().replace("duration_s = 3.0", "duration_s = 0.5"))
    assert main(["report", "--scenario", str(short), "--out", str(tmp_path / "from-scenario")]) == 0
    from_scenario = json.loads((tmp_path / "from-scenario" / "loop.json").read_text())
    for key in ("sensor_time_constant_s", "gain_margin_db", "phase_margin_deg", "delay_margin_s", "max_sensitivity"):
        assert from_scenario[key] == pytest.approx(loop[key], rel=1e-9), key
    capsys.readouterr()
    kalman = {"kind": "kalman", "params": run_result.design.estimator.params()}
    (tmp_path / "kalman.json").write_text(json.dumps(kalman))
    assert main(["report", "--model", str(MODEL_FILE), "--controller", str(tmp_path / "kalman.json"),
                 "--out", str(tmp_path / "bad")]) == 2
    assert "is an estimator, not a controller" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_linear_report_figures_read_as_an_engineer_expects(analysis):
    """Plant Bode in dB with phase of -G from 0 deg (G(0) < 0), phase ticks every 90 deg, a readable root locus."""
    import matplotlib

    matplotlib.use("Agg")
    fig = lr.plant_bode_figure(analysis)
    ax_m, ax_p = fig.axes[:2]
    assert "dB" in ax_m.get_ylabel() and "−G" in ax_p.get_ylabel()
    phase = ax_p.get_lines()[0].get_ydata()
    assert abs(phase[0]) < 5.0  # -G at DC: 0 deg, lags below it
    ticks = [t for t in ax_p.get_yticks() if ax_p.get_ylim()[0] <= t <= ax_p.get_ylim()[1]]
    assert ticks and all(abs(t % 90.0) < 1e-9 for t in ticks)
    loop = lr.loop_bode_figure(analysis)
    assert all(abs(t % 90.0) < 1e-9 for t in loop.axes[1].get_yticks())
    rl = lr.root_locus_figure(analysis)
    main_ax = rl.axes[0]
    poles = analysis.root_locus([1.0])[0]
    (x0, x1), (y0, y1) = main_ax.get_xlim(), main_ax.get_ylim()
    inside = [p for p in poles if abs(p) <= 1.5]
    assert all(x0 <= p.real <= x1 and y0 <= p.imag <= y1 for p in inside)
    assert main_ax.get_position().width > 1.5 * rl.axes[1].get_position().width  # the loop's panel is the big one
    for f in (fig, loop, rl):
        assert f.get_size_inches()[0] == lr.FIGURE_WIDTH
        matplotlib.pyplot.close(f)
