"""Planning identification experiments (issue 16, item 3): the operating point, the amplitude's linearity check
on the switched plant, the three signals, the files a rig runs, and the command line."""

import json

import numpy as np
import pytest

from pwmctl.cli import main
from pwmctl.identify.experiments import respond
from pwmctl.identify.plan import (
    LINEARITY_TOLERANCE,
    command_for_flow,
    plan_experiments,
    schroeder_multisine,
)
from pwmctl.params import LPM, MM, ParameterError, preset
from pwmctl.rig.replay import read_command_history

RIG = preset("omara-rig")


@pytest.fixture(scope="module")
def plan():
    return plan_experiments(RIG, [4.0 * LPM, 5.0 * LPM], amplitude=0.5 * MM)


def test_the_point_delivers_the_flow_asked_for(plan):
    for pp, flow in zip(plan.points, (4.0, 5.0), strict=True):
        assert pp.point.load_flow / LPM == pytest.approx(flow, rel=0.01)
        steady = respond(pp.point, np.full(120, pp.point.command))  # held: it stays (the point is settled)
        assert np.ptp(steady) / LPM < 0.01


def test_the_amplitude_keeps_to_the_linear_range_measured_on_the_plant(plan):
    """At 4 L/min 0.5 mm is linear (the up and down steps' gains agree); near 5 L/min, where the load line's
    resonance with the PWM bends the static map, it is not, and the plan halves it until they agree."""
    four, five = plan.points
    assert four.amplitude == 0.5 * MM and len(four.tried) == 1
    assert five.amplitude < 0.5 * MM and five.tried[0]["asymmetry"] > LINEARITY_TOLERANCE
    data = plan.to_dict()["points"]
    for pp, d in zip(plan.points, data, strict=True):
        # the swing the steps experiment is predicted to give, read off its own response (not the gains)
        steps = pp.experiments[0]
        lead, n = round(1.0 / steps.period), round(5.0 / steps.period)
        up = steps.predicted_flow[lead + n - 30:lead + n].mean() - steps.predicted_flow[:lead].mean()
        assert d["flow_swing_lpm"] == pytest.approx(abs(up) / LPM, rel=0.25)
        assert (d["warning"] is None) == (abs(up) / LPM >= 0.1)  # said where it is below the meter's noise
    for pp in plan.points:
        assert pp.asymmetry <= LINEARITY_TOLERANCE
        g_up, g_down = pp.gains
        assert g_up < 0 and g_down < 0  # the flow falls as the sleeve rises
        for e in pp.experiments:
            assert e.commands.min() >= pp.point.command - pp.amplitude * (1 + 1e-12)
            assert e.commands.max() <= pp.point.command + pp.amplitude * (1 + 1e-12)
            assert 0.0 <= e.commands.min() and e.commands.max() <= RIG.full_stroke


def test_the_multisine_excites_its_harmonics_only_with_a_low_crest_factor():
    n, harmonics = 1200, list(range(1, 200))
    x = schroeder_multisine(n, harmonics)
    spectrum = np.abs(np.fft.rfft(x)) / n
    excited = spectrum[1:200]
    assert np.max(np.abs(x)) == pytest.approx(1.0)
    assert excited.min() > 0.5 * excited.max()  # flat
    assert spectrum[200:].max() < 1e-9 * excited.max() and spectrum[0] < 1e-9 * excited.max()
    assert np.max(np.abs(x)) / np.sqrt(np.mean(x ** 2)) < 2.0  # Schroeder: a crest factor near sqrt(2)


def test_the_files_are_command_histories_the_replay_reads(plan, tmp_path):
    for e in plan.points[0].experiments:
        cols = e.command_columns()
        path = tmp_path / f"{e.name}.csv"
        path.write_text("time_s,sleeve_command_mm\n" + "".join(f"{float(t)!r},{float(x)!r}\n" for t, x in
                                                               zip(cols["time_s"], cols["sleeve_command_mm"],
                                                                   strict=True)))
        history = read_command_history(path, RIG)
        assert history.duration == pytest.approx(e.duration)
        held = history.sleeve_command[np.searchsorted(history.time, np.arange(e.commands.size) * e.period,
                                                      side="right") - 1]
        np.testing.assert_allclose(held, e.commands, rtol=1e-15)  # the file holds the cycle-by-cycle command


def test_the_prediction_is_the_switched_plants_response(plan):
    e = plan.points[0].experiments[0]  # the steps
    lead0 = round(1.0 / e.period)
    assert e.predicted_flow[:lead0].mean() / LPM == pytest.approx(4.0, rel=0.01)  # it starts at the point
    lead = round(1.0 / e.period)
    n = round(5.0 / e.period)
    up = e.predicted_flow[lead + n - 30:lead + n].mean() - plan.points[0].point.load_flow
    assert up / (0.5 * MM) == pytest.approx(plan.points[0].gains[0], rel=0.1)


def test_bad_plans_are_refused(tmp_path, capsys):
    with pytest.raises(ParameterError, match="delivers 0 to 13.3 L/min"):
        command_for_flow(RIG, 50 * LPM)
    with pytest.raises(ParameterError, match="load flow 0 L/min: must be > 0"):
        command_for_flow(RIG, 0.0)
    with pytest.raises(ParameterError, match="give each operating point once"):
        plan_experiments(RIG, [5 * LPM, 5.0000001 * LPM])
    with pytest.raises(ParameterError, match="give 1 to 10 operating points"):
        plan_experiments(RIG, [1 * LPM] * 11)
    with pytest.raises(ParameterError, match="needs the full plant"):
        plan_experiments(preset("omara1992"), [5 * LPM])
    with pytest.raises(ParameterError, match=r"multisine_band_hz = 40: must be in \(0, 30\]"):
        plan_experiments(RIG, [5 * LPM], multisine_band_hz=40.0)
    assert main(["experiment", "--flows-lpm", "50", "--out", str(tmp_path / "no")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "50 L/min" in err
    assert not (tmp_path / "no").exists()


def test_the_command_line_writes_the_plan(tmp_path, capsys):
    out = tmp_path / "plan"
    assert main(["experiment", "--flows-lpm", "6", "--prbs-seconds", "10", "--quiet", "--out", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    for kind in ("steps", "prbs", "multisine"):
        assert {f"{kind}-6lpm.csv", f"{kind}-6lpm-predicted.csv"} <= names
    assert {"plan.json", "plan.png"} <= names
    data = json.loads((out / "plan.json").read_text())
    point = data["points"][0]
    assert point["load_flow_settled_lpm"] == pytest.approx(6.0, rel=0.01)
    assert [e["kind"] for e in point["experiments"]] == ["steps", "prbs", "multisine"]
    assert point["experiments"][1]["duration_s"] == pytest.approx(11.0)
    assert "6 L/min: command" in capsys.readouterr().out


def test_the_predicted_identifiable_band_is_what_a_replayed_record_shows(tmp_path):
    """The plan says up to which frequency a record of its PRBS identifies the plant within 1 dB through the
    meter's noise. Replayed through the sensors and estimated from the record, the estimates inside that band
    keep to 1 dB (two standard deviations) and most outside it do not."""
    from pwmctl.identify.empirical import cycle_series, empirical_response
    from pwmctl.identify.plan import IDENTIFICATION_SEGMENT_S
    from pwmctl.identify.record import read_record
    from pwmctl.output import write_columns_csv
    from pwmctl.rig.replay import replay_commands
    from pwmctl.rig.sensors import FlowSensorParams, PressureSensorParams

    one = plan_experiments(RIG, [6.0 * LPM], prbs_seconds=90.0)
    e = one.points[0].experiments[1]
    assert e.kind == "prbs" and 0.2 < e.identifiable["band_hz"] < 3.0
    assert e.identifiable["seconds_for_band"] > 1e4  # 10 Hz through the meter's 0.1 L/min: not with 0.25 mm
    path = tmp_path / "prbs.csv"
    write_columns_csv(path, e.command_columns(), exact=True)
    replayed = replay_commands(RIG, read_command_history(path, RIG), flow_sensor=FlowSensorParams(),
                               pressure_sensor=PressureSensorParams(), seed=5)
    replayed.write_measured(tmp_path / "rec.csv")
    _, u, y = cycle_series(read_record(tmp_path / "rec.csv"), e.period)
    n = e.commands.size
    kw = {"segment_s": IDENTIFICATION_SEGMENT_S, "band_hz": 10.0}
    est = empirical_response(u[:n], y[:n], e.period, meter_bandwidth_hz=8.0, **kw)
    truth = empirical_response(e.commands, e.predicted_flow, e.period, **kw)
    f = np.array([r["frequency_hz"] for r in est])
    error = np.array([abs(a["magnitude"] / b["magnitude"] - 1) for a, b in zip(est, truth, strict=True)])
    inside = f <= e.identifiable["band_hz"]
    two_sigma = 2 * (10 ** (1 / 20) - 1)
    assert np.mean(error[inside] < two_sigma) >= 0.75
    assert np.mean(error[~inside] < two_sigma) <= 0.5


def test_the_plan_says_where_its_steps_ring_the_load_line(tmp_path, capsys):
    """At 8 L/min a 1 mm step sweeps the frictionless line's mode through the PWM frequency: the steps and the PRBS
    ring (ripple above 6x the periodic state's) and the plan says so; the default 0.25 mm does not ring."""
    out = tmp_path / "plan"
    assert main(["experiment", "--flows-lpm", "8", "--amplitude-mm", "1", "--prbs-seconds", "20", "--quiet",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    experiments = {e["kind"]: e for e in json.loads((out / "plan.json").read_text())["points"][0]["experiments"]}
    for kind in ("steps", "prbs"):
        ringing = experiments[kind]["load_line_ringing"]
        assert ringing["seconds"] > 0 and ringing["largest_ripple_ratio"] > ringing["factor"], ringing
        assert f"warning: {kind}-8lpm rings the load line" in printed
    assert experiments["multisine"]["load_line_ringing"]["seconds"] == 0  # its steps are small
    quiet = plan_experiments(RIG, [8.0 * LPM], amplitude=0.25 * MM, prbs_seconds=20.0)
    for e in quiet.points[0].experiments:
        assert e.ringing["seconds"] == 0 and e.ringing["largest_ripple_ratio"] < 3, (e.name, e.ringing)
        assert quiet.ringing_warning(e) is None
