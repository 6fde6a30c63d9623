"""Identification of the cycle-averaged plant (issue 4, in progress): the parts that are done."""

import json
import math
from pathlib import Path

import control
import numpy as np
import pytest

from pwmctl.cli import main
from pwmctl.identify.experiments import BelowPrechargeError, prbs, settle_point
from pwmctl.identify.models import discretize_cycle_mean, discretize_pwm_edge
from pwmctl.identify.pipeline import identify, load_model
from pwmctl.params import LPM, MM, ParameterError, preset

T = 1 / 60


@pytest.mark.parametrize("delay", [0.004, T, 1.8 * T])  # on the reference's fine grid: no quantization
def test_discretization_is_exact_for_held_input_and_cycle_mean_output(delay):
    G = control.ss(control.tf([3.0], [0.02**2, 2 * 0.3 * 0.02, 1]))
    u = np.random.default_rng(0).normal(size=30)
    yd = np.asarray(control.forced_response(discretize_cycle_mean(G, delay, T), U=u).outputs).ravel()
    m = 1200
    t = np.arange(30 * m) * (T / m)
    shift = round(delay / (T / m))
    ud = np.r_[np.zeros(shift), np.repeat(u, m)][: 30 * m]
    yc = np.asarray(control.forced_response(G, T=t, U=ud).outputs).ravel()
    y_mean = yc.reshape(30, m).mean(axis=1)
    assert np.max(np.abs(yd - y_mean)) <= 1e-9 * np.max(np.abs(y_mean))


@pytest.mark.parametrize("phase", [0.0, 0.3, 0.62])
def test_edge_modulator_is_an_impulse_at_the_closing_edge(phase):
    G = control.ss(control.tf([3.0], [0.02**2, 2 * 0.3 * 0.02, 1]))
    u = np.random.default_rng(1).normal(size=30)
    yd = np.asarray(control.forced_response(discretize_pwm_edge(G, phase, T), U=u).outputs).ravel()
    A, B, C = np.asarray(G.A), np.asarray(G.B), np.asarray(G.C)
    # Reference: apply each kick to the state by hand, integrate the output exactly between kicks.
    from scipy.integrate import quad_vec
    from scipy.linalg import expm

    x = np.zeros(A.shape[0])
    means = []
    for k in range(30):
        def y(t, x0=x):
            return (C @ expm(A * t) @ x0)[0]
        first = quad_vec(y, 0, phase * T)[0]
        x_kick = expm(A * phase * T) @ x + B[:, 0] * T * u[k]
        second = quad_vec(lambda t, x0=x_kick: (C @ expm(A * t) @ x0)[0], 0, (1 - phase) * T)[0]
        means.append((first + second) / T)
        x = expm(A * (1 - phase) * T) @ x_kick
    assert np.max(np.abs(yd - np.array(means))) <= 1e-9 * np.max(np.abs(means))


def test_sampled_servo_reads_the_loop_at_the_edge():
    from pwmctl.identify.models import sampled_servo

    f_n, zeta, phase = 40.0, 0.7, 0.6
    servo = sampled_servo(f_n, zeta, phase, T)
    assert float(np.real(servo(1.0))) == pytest.approx(1.0, rel=1e-12)  # unit static gain
    # A step commanded at k = 0 is read at phase*T, (1 + phase)*T, ...: the analytic step response there.
    y = np.asarray(control.forced_response(servo, U=np.ones(4)).outputs).ravel()
    w = 2 * math.pi * f_n
    wd = w * math.sqrt(1 - zeta**2)
    t = (np.arange(4) + phase) * T
    exact = 1 - np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    assert np.allclose(y, exact, atol=1e-12)


def test_identify_rejects_bad_settings():
    rig = preset("omara-rig")
    with pytest.raises(ParameterError, match="frequencies"):
        identify(rig, frequencies=(0.1, 45.0, 50.0))
    with pytest.raises(ParameterError, match="frequencies"):
        identify(rig, frequencies=(1.0,))
    with pytest.raises(ParameterError, match="needle_valve_area"):
        from pwmctl.rig.plant import steady_load_pressure, with_group

        steady_load_pressure(with_group(rig, "load", needle_valve_area=1e-4))


def test_prbs_switches_only_on_its_clock():
    s = prbs(300, 30, seed=1)
    assert set(np.unique(s)) == {-1.0, 1.0}
    changes = np.nonzero(np.diff(s))[0] + 1
    assert np.all(changes % 30 == 0)


def test_points_below_the_precharge_are_refused():
    rig = preset("omara-rig")
    with pytest.raises(BelowPrechargeError, match="precharge"):
        settle_point(rig, 5.6 * rig.geometry.diamond_diagonal / 2)


@pytest.fixture(scope="module")
def result():
    return identify(preset("omara-rig"))


def test_validation_fit_on_an_unseen_run(result):
    assert result.validation["fit_percent"] >= 90.0


def test_fitted_model_matches_the_sweep_within_2_db_and_10_degrees(result):
    q = result.quality
    assert q["band_hz"][0] <= 0.05 and q["band_hz"][1] >= 10.0 - 1e-9
    assert q["max_magnitude_error_db"] <= 2.0 and q["max_phase_error_deg"] <= 10.0


def test_data_locate_the_pwm_modulator_at_the_closing_edge(result):
    # The fit is free to put the edge anywhere in the cycle; the geometry says the window closes at s = 2x.
    # (With a zero as well, the zero and the edge trade against each other, so the check uses the fit without.)
    geometry = 2 * result.point.command / result.point.params.geometry.porting_travel_per_cycle
    assert result.candidate_models[(3, True)].edge_phase == pytest.approx(geometry, abs=0.05)


def test_selected_model_recovers_the_sleeve_actuator(result):
    # The sleeve loop's frequency and damping are free in the fit; the plant's actuator is 40 Hz, 0.7.
    sleeve = result.point.params.sleeve
    assert result.model.actuator is not None
    f_fit, zeta_fit = result.model.actuator
    assert f_fit == pytest.approx(sleeve.servo_frequency, rel=0.15)
    assert zeta_fit == pytest.approx(sleeve.servo_damping, abs=0.3)
    for cand in result.candidates:
        assert {"aic", "bic", "rss", "validation_fit_percent"} <= set(cand)


def test_averaged_model_agrees_with_the_static_sweep_and_the_sweep_at_low_frequency(result):
    nominal = [r for r in result.static if r["needle_area_mm2"] == pytest.approx(0.8)
               and not math.isnan(r["load_flow_lpm"])]
    x = np.array([r["sleeve_position_mm"] for r in nominal])
    q = np.array([r["load_flow_lpm"] for r in nominal])
    slope = np.interp(result.point.command / MM, (x[1:] + x[:-1]) / 2, np.diff(q) / np.diff(x))
    assert result.averaged.dc_gain * MM / LPM == pytest.approx(slope, rel=0.1)
    low = [p for p in result.sweep if p["frequency_hz"] <= 1.0]
    for p in low:
        for model in (result.model, result.averaged):
            h = model.discrete_response(np.array([p["frequency_hz"]]))[0]
            assert abs(20 * math.log10(abs(h / p["response"]))) <= 1.0
            assert abs(math.degrees(np.angle(h / p["response"]))) <= 5.0


def test_written_model_loads_back_into_python_control(result, tmp_path):
    files = {f.name for f in result.write(tmp_path)}
    assert {"model.json", "frequency_response.csv", "bode.png", "validation.png"} <= files
    data = json.loads((tmp_path / "model.json").read_text())
    assert data["validation"]["fit_percent"] == pytest.approx(result.validation["fit_percent"])
    loaded = load_model(tmp_path / "model.json")
    assert isinstance(loaded["continuous"], control.TransferFunction)
    assert loaded["discrete"].dt == pytest.approx(result.point.period)
    assert float(np.real(loaded["continuous"](0))) == pytest.approx(result.model.dc_gain, rel=1e-9)
    f = np.array([0.05, 1.0, 5.5, 20.0])
    z = np.exp(2j * np.pi * f * result.point.period)
    for key, model in (("discrete", result.model), ("averaged_discrete", result.averaged)):
        exported = np.array([complex(loaded[key](zi)) for zi in z])
        assert np.allclose(exported, model.discrete_response(f), rtol=1e-6), key
    header = (tmp_path / "frequency_response.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["frequency_hz", "magnitude", "phase_deg", "coherence"]
    with pytest.raises(ParameterError, match="not a pwmctl model"):
        (tmp_path / "bad.json").write_text("{}")
        load_model(tmp_path / "bad.json")


def test_identify_command_writes_its_files(result, tmp_path, capsys, monkeypatch):
    # The command's own identification is the module's (same preset, same defaults): the CLI is tested on it
    # rather than identifying the rig a second time (18 s).
    from pwmctl.identify import pipeline

    assert main(["identify", "--preset", "omara1992", "--out", str(tmp_path / "x")]) == 2
    assert "load line" in capsys.readouterr().err and not (tmp_path / "x").exists()
    calls = []

    def identified(params, progress=None):
        calls.append(params)
        return result

    monkeypatch.setattr(pipeline, "identify", identified)
    assert main(["identify", "--out", str(tmp_path), "--quiet"]) == 0  # the default preset is the rig
    assert calls == [preset("omara-rig")]
    assert "validation fit" in capsys.readouterr().out
    assert load_model(tmp_path / "model.json")["validation"]["fit_percent"] >= 90


def test_report_names_where_the_plant_is_not_linear(result):
    text = " ".join(result.nonlinearity)
    assert "precharge" in text and "DC gain spans" in text


def test_the_shipped_rig_model_is_what_identification_gives_now(result):
    """scenarios/models/omara-rig.json, which the shipped scenarios design on, must not go stale."""
    shipped = json.loads((Path(__file__).parents[1] / "scenarios" / "models" / "omara-rig.json").read_text())
    fresh = json.loads(json.dumps(result.to_json()))
    assert shipped["operating_point"] == pytest.approx(fresh["operating_point"], rel=1e-9)
    for key in ("num", "den"):
        assert shipped["model"]["discrete"][key] == pytest.approx(fresh["model"]["discrete"][key], rel=1e-6)
    assert [r["magnitude"] for r in shipped["ac_sweep"]] == pytest.approx(
        [r["magnitude"] for r in fresh["ac_sweep"]], rel=1e-9)
    assert np.array(shipped["nonlinear_model"]["delivered_flow_lpm"]) == pytest.approx(
        np.array(fresh["nonlinear_model"]["delivered_flow_lpm"]), rel=1e-9, abs=1e-12)


def test_the_nonlinear_model_fits_where_the_linear_one_does_not(result):
    """Large steps across the envelope and a step after the load has changed (issue 15, item 2)."""
    records = result.nonlinear_validation
    assert len(records) == 7
    for r in records:
        assert r["fit_nonlinear_percent"] >= 85.0, r["name"]
        assert r["fit_nonlinear_percent"] > r["fit_linear_percent"] + 5.0, r["name"]
        assert abs(r["final_error_nonlinear_lpm"]) < 0.03, r["name"]
    far = [r for r in records if r["load_pressure_bar"] < 40]  # X = 4.5: 27 bar, far from the 80-bar point
    assert far and all(r["fit_linear_percent"] < 0 for r in far)
    assert result.nonlinear_table_check["max_interpolation_error_lpm"] < 0.03


def test_the_identification_raises_no_warning_about_its_own_numbers():
    """scipy's BadCoefficients came from normalizing a numerator to find poles: not a real problem, so none."""
    import warnings

    from scipy.signal import BadCoefficients

    with warnings.catch_warnings():
        warnings.simplefilter("error", BadCoefficients)
        small = identify(preset("omara-rig"), frequencies=(0.5, 1.0, 2.0), static_factors=(3.5,),
                         needle_areas=(0.8e-6,), schedule_factors=(3.5,), step_factors=(3.5,),
                         step_amplitudes=(1e-4,), prbs_seconds=1.0)
        poles = np.roots(np.asarray(small.model.continuous.den[0][0], dtype=float))
        assert small.model.dominant_pole == pytest.approx(max(poles.real))
        assert small.model.dominant_pole < 0
