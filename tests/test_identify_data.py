"""Identification from a logged record (``pwmctl identify --data``; issue 16, items 4 and 6).

The records are made as a rig operator would make them: ``pwmctl experiment`` plans the command files,
``pwmctl simulate --command`` replays them on the switched plant through the sensors. The settings are ones the
identification was not tuned on: a 100 Hz logger asynchronous to the 60 Hz PWM, the meter's noise doubled, 5 %
of the flow samples missing, a drifting pressure offset, and 6 L/min rather than the rig's 4.77 L/min point.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from pwmctl.cli import main
from pwmctl.identify.empirical import cycle_series
from pwmctl.identify.experiments import ac_sweep, settle_point
from pwmctl.identify.fitting import nrmse_fit
from pwmctl.identify.from_record import (
    DataSettings,
    identify_record,
    interpolation_noise_factor,
    interpolation_response,
    operating_segments,
)
from pwmctl.identify.record import read_record
from pwmctl.params import LPM, MM, preset

OFF_TUNING = ["--set", "sensors.flow.sample_rate_hz=100", "--set", "sensors.flow.noise_std_lpm=0.2"]
SWEEP_HZ = [0.05, 0.2, 0.5, 1.0, 2.0, 3.0, 5.0, 7.0, 10.0]


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def _concatenate(paths, out):
    """Write one command file that runs the files one after another (each row's time shifted)."""
    rows, shift = [], 0.0
    for path in paths:
        body = _rows(path)[1:]
        rows += [[repr(float(t) + shift), x] for t, x in body[:-1]]
        shift += float(body[-1][0])
    rows.append([repr(shift), rows[-1][1]])
    with open(out, "w", newline="") as fh:
        csv.writer(fh).writerows([["time_s", "sleeve_command_mm"], *rows])


def _spoil(measured, out, seed, dropouts=()):
    """Spoil a record as a rig's logger would: 5 % of the flow samples blanked (and 1.5 s dropouts from each time
    of ``dropouts``); an offset of 0.3 L/min drifting by 0.003 L/min/s on the meter, 0.05 bar/s on the pressure
    transducer."""
    rng = np.random.default_rng(seed)
    with open(measured, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        t = float(r["time_s"])
        if r["load_flow_measured_lpm"]:
            dropout = any(a <= t < a + 1.5 for a in dropouts)
            if dropout or rng.random() < 0.05:
                r["load_flow_measured_lpm"] = ""
            else:
                r["load_flow_measured_lpm"] = repr(float(r["load_flow_measured_lpm"]) + 0.3 + 0.003 * t)
        if r["pump_pressure_measured_bar"]:
            r["pump_pressure_measured_bar"] = repr(float(r["pump_pressure_measured_bar"]) + 0.05 * t)
    with open(out, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


@pytest.fixture(scope="module")
def rig_record(tmp_path_factory):
    """A planned PRBS then multisine at 6 L/min, replayed through the off-tuning logger and spoiled."""
    d = tmp_path_factory.mktemp("rigdata")
    assert main(["experiment", "--preset", "omara-rig", "--flows-lpm", "6", "--amplitude-mm", "1.5",
                 "--prbs-seconds", "60", "--quiet", "--out", str(d / "plan")]) == 0
    _concatenate([d / "plan" / "prbs-6lpm.csv", d / "plan" / "multisine-6lpm.csv"], d / "cmd.csv")
    assert main(["simulate", "--preset", "omara-rig", "--command", str(d / "cmd.csv"), *OFF_TUNING, "--seed", "7",
                 "--out", str(d / "rec")]) == 0
    _spoil(d / "rec" / "measured.csv", d / "record.csv", seed=5)
    return {"dir": d, "record": d / "record.csv", "measured": d / "rec" / "measured.csv"}


@pytest.fixture(scope="module")
def identified(rig_record):
    record = read_record(rig_record["record"])
    given = identify_record(preset("omara-rig"), record, DataSettings(meter_bandwidth=8.0))
    estimated = identify_record(preset("omara-rig"), record, DataSettings())
    point = settle_point(preset("omara-rig"), given.main.command_mean)
    sweep = ac_sweep(point, SWEEP_HZ, 0.1 * MM)
    return {"record": record, "given": given, "estimated": estimated, "sweep": sweep}


def _sweep_error(model, sweep, frequencies):
    """Return the model's magnitude [dB] and phase [deg] errors against the switched plant's AC sweep."""
    ratio = model.discrete_response(np.array(frequencies)) / np.array([p["response"] for p in sweep])
    return 20 * np.log10(np.abs(ratio)), np.degrees(np.angle(ratio))


@pytest.mark.parametrize(("which", "top_hz"), [("given", 10.0), ("estimated", 10.0)])
def test_the_model_from_a_record_matches_the_switched_plants_ac_sweep(identified, which, top_hz):
    """Within 1 dB and 5 deg from 0.05 Hz to 10 Hz, the meter's lag given or estimated (issue 16, item 6).

    Through the logger's missing samples, offset and drift. Above about 1.5 Hz the record's own estimate is
    noise: the match there rests on the model's form, and on the preset's sleeve loop and PWM edge being the
    rig's (the README says so, with the spread over other noise seeds: 7 of 10 identifications hold 10 Hz).
    """
    result = identified[which]
    err_db, err_deg = _sweep_error(result.main.model, identified["sweep"], SWEEP_HZ)
    band = np.array(SWEEP_HZ) <= top_hz
    assert np.all(np.abs(err_db[band]) <= 1.0), dict(zip(SWEEP_HZ, err_db.round(2)))
    assert np.all(np.abs(err_deg[band]) <= 5.0), dict(zip(SWEEP_HZ, err_deg.round(1)))
    if which == "estimated":  # the turbine meter's 8 Hz within two of the estimate's standard errors: honest ones
        assert result.main.meter_estimated and abs(result.main.meter_bandwidth - 8.0) <= 2 * result.main.meter_std


def test_dropouts_of_the_meter_leave_the_model_within_1_db_and_5_deg_to_10_hz(identified, rig_record, tmp_path):
    """Three 1.5 s dropouts besides: the gapless stretches' spectra pool, and the model still holds to 10 Hz."""
    _spoil(rig_record["measured"], tmp_path / "gaps.csv", seed=5, dropouts=(20.0, 45.0, 80.0))
    result = identify_record(preset("omara-rig"), read_record(tmp_path / "gaps.csv"), DataSettings(meter_bandwidth=8.0))
    err_db, err_deg = _sweep_error(result.main.model, identified["sweep"], SWEEP_HZ)
    assert np.all(np.abs(err_db) <= 1.0) and np.all(np.abs(err_deg) <= 5.0), (err_db, err_deg)


def test_the_held_out_fit_reaches_what_the_meters_noise_allows_and_the_truth_within_90_percent(identified):
    """Against the measured flow the held-out fit is the noise's ceiling; against the noise-free flow >= 90 %.

    The ceiling is checked too: the switched plant's own noise-free cycle means, through the meter, reach it.
    """
    from pwmctl.identify.experiments import respond
    from pwmctl.identify.from_record import _meter_filter, _trend

    result = identified["given"]
    v = result.main.validation
    # The noise the record shows (successive differences) is the meter's 0.2 L/min.
    assert result.noise_std / LPM == pytest.approx(0.2, rel=0.1)
    # The truth: the switched plant's own cycle means under the record's command, from its periodic start.
    u = np.asarray(v["u"])
    command = u + (result.main.command_mean - np.mean(u))
    start = settle_point(preset("omara-rig"), float(identified["record"].command[0]))
    true_flow = respond(start, command)
    t, y, split = np.asarray(v["t"]), np.asarray(v["y"]), v["split"]
    ok = np.isfinite(y)
    est, val = ok.copy(), ok.copy()
    est[split:], val[:split] = False, False
    truth_metered = _meter_filter(true_flow, 8.0, result.period)
    detrended = y - _trend(t, y - truth_metered, est)
    perfect = nrmse_fit(detrended[val], truth_metered[val])
    assert v["noise_limited_fit_percent"] == pytest.approx(perfect, abs=3.0)
    assert v["fit_percent"] >= perfect - 3.0
    plant = np.asarray(v["y_plant"])
    basis = np.vstack([np.ones(t.size), t - t.mean()]).T  # the measured offset and drift are not the truth's
    coef, *_ = np.linalg.lstsq(basis, true_flow - plant, rcond=None)
    fit = nrmse_fit(true_flow[split:], (plant + basis @ coef)[split:])
    assert fit >= 90.0, fit


def test_the_model_file_is_one_a_scenario_designs_on(identified, tmp_path):
    from controllers.model import linear_model_from_dict
    from pwmctl.identify.pipeline import load_model

    result = identified["given"]
    files = result.write(tmp_path / "model")
    names = {p.name for p in files}
    assert {"model.json", "frequency_response.csv", "gain_schedule.csv", "bode.png", "validation.png"} <= names
    data = json.loads((tmp_path / "model" / "model.json").read_text())
    # The operating point's flow is the meter's: 6 L/min, plus its offset and drift at the record's middle.
    assert data["operating_point"]["load_flow_lpm"] == pytest.approx(6.0 + 0.3 + 0.003 * 50.5, rel=0.02)
    assert data["validation"]["fit_percent"] == pytest.approx(result.main.validation["fit_percent"])
    loaded = load_model(tmp_path / "model" / "model.json")
    model = linear_model_from_dict(data, "model.json")
    # The discrete model in the file is the fitted one: its DC gain is the model's.
    dc = float(np.real(loaded["discrete"](1.0)))
    assert dc == pytest.approx(result.main.model.dc_gain, rel=1e-6)
    assert model.command0 == pytest.approx(result.main.command_mean)
    # And a scenario designs on it and runs: the PI closes the loop on the plant the record came from.
    scenario = (tmp_path / "scenario.toml")
    text = (Path(__file__).resolve().parent.parent / "scenarios" / "setpoint-step.toml").read_text()
    text = text.replace('builtin = "omara-rig"', f'file = "{tmp_path / "model" / "model.json"}"')
    scenario.write_text(text.replace("initial_lpm = 4.5", "initial_lpm = 5.5").replace("to_lpm = 5.5", "to_lpm = 6.5"))
    assert main(["run", str(scenario), "--no-limit", "--out", str(tmp_path / "run")]) == 0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["steady_state_error_pct"] < 1.0
    # The two-sigma bounds cover the model where the estimate is trusted (a right model and right bounds: ~95 %).
    rows = list(csv.DictReader(open(tmp_path / "model" / "frequency_response.csv")))
    top = data["quality"]["trusted_band_hz"][1]
    inside = [float(r["magnitude_low"]) <= float(r["model_magnitude"]) <= float(r["magnitude_high"])
              for r in rows if float(r["frequency_hz"]) <= top]
    assert len(inside) >= 5 and np.mean(inside) >= 0.8, inside
    assert [r["frequency_hz"] for r in data["ac_sweep"]] == [float(r["frequency_hz"]) for r in rows
                                                              if float(r["frequency_hz"]) <= top]


def test_a_record_of_two_operating_points_gives_a_gain_schedule(rig_record, tmp_path):
    """Two PRBS levels in one record: two models, each with its point's gain (the averaged model's, 10 %)."""
    d = rig_record["dir"]
    # At 4 L/min the slow pole is near 0.07 Hz: the PRBS there runs 90 s (the plan keeps its amplitude to 1 mm).
    assert main(["experiment", "--preset", "omara-rig", "--flows-lpm", "4", "--amplitude-mm", "1.0",
                 "--prbs-seconds", "90", "--quiet", "--out", str(tmp_path / "plan4")]) == 0
    _concatenate([d / "plan" / "prbs-6lpm.csv", tmp_path / "plan4" / "prbs-4lpm.csv"], tmp_path / "cmd.csv")
    assert main(["simulate", "--preset", "omara-rig", "--command", str(tmp_path / "cmd.csv"), *OFF_TUNING,
                 "--seed", "3", "--out", str(tmp_path / "rec")]) == 0
    assert main(["identify", "--data", str(tmp_path / "rec" / "measured.csv"), "--meter-bandwidth-hz", "8",
                 "--quiet", "--out", str(tmp_path / "id")]) == 0
    data = json.loads((tmp_path / "id" / "model.json").read_text())
    schedule = data["gain_schedule"]
    assert len(schedule) == 2
    from pwmctl.identify.averaged import averaged_model

    for row in schedule:
        point = settle_point(preset("omara-rig"), row["sleeve_position_mm"] * MM)
        expected = averaged_model(point).dc_gain * MM / LPM
        assert row["dc_gain_lpm_per_mm"] == pytest.approx(expected, rel=0.1)
    low, high = sorted(schedule, key=lambda r: r["load_flow_lpm"])
    assert low["load_flow_lpm"] == pytest.approx(4.0, rel=0.05)
    assert high["load_flow_lpm"] == pytest.approx(6.0, rel=0.05)


def test_interpolating_an_asynchronous_logger_attenuates_as_sinc_squared():
    """Samples at 100 Hz read anywhere between them: the mean factor is sinc^2(f/100), and 1 on the samples.

    (A 60 Hz grid's fractions take five values only, 100:60 being 5:3; the factor is computed for the record's own.)
    """
    samples = np.arange(0, 60, 0.01)
    grid = np.sort(np.random.default_rng(1).uniform(1.0, 59.0, 200_000))
    f = np.array([1.0, 5.0, 10.0, 20.0])
    factor = interpolation_response(samples, grid, f)
    assert np.allclose(factor, np.sinc(f * 0.01) ** 2, atol=2e-3)
    assert np.allclose(interpolation_response(samples, samples[10:-10], f), 1.0)
    # The noise on the interpolated series: (1 - a)^2 + a^2 averaged, 2/3 for a uniform a.
    assert interpolation_noise_factor(samples, grid) == pytest.approx(math.sqrt(2 / 3), rel=0.01)


def test_operating_segments_split_where_the_level_moves_and_drop_short_parts():
    T = 1 / 60
    rng = np.random.default_rng(0)
    level = np.r_[np.full(int(30 / T), 11e-3), np.full(int(5 / T), 12e-3), np.full(int(40 / T), 13e-3)]
    command = level + 0.5e-3 * np.sign(rng.standard_normal(level.size))
    parts = operating_segments(command, T)
    assert len(parts) == 2
    assert parts[0][0] == 0 and parts[-1][1] == command.size
    means = [np.mean(level[a:b]) for a, b in parts]
    assert means[0] == pytest.approx(11e-3, rel=0.01) and means[1] == pytest.approx(13e-3, rel=0.01)


def test_the_flow_is_read_at_the_cycle_midpoint():
    """A 10 Hz sine sampled at 1 kHz, on the 60 Hz grid: its value half a cycle after each cycle's start."""
    from pwmctl.identify.record import Record

    ts = np.arange(0, 5, 1e-3)
    record = Record(source="sine", time=ts, command=np.full(ts.size, 0.01), flow=np.sin(2 * math.pi * 10 * ts))
    grid, _, mid = cycle_series(record, 1 / 60, flow_phase=0.5)
    inner = slice(2, -2)
    assert np.allclose(mid[inner], np.sin(2 * math.pi * 10 * (grid[inner] + 0.5 / 60)), atol=2e-3)


def test_bad_input_to_identify_from_data_gets_one_line(tmp_path, capsys):
    short = tmp_path / "short.csv"
    short.write_text("time_s,sleeve_command_mm,load_flow_measured_lpm\n" +
                     "".join(f"{k * 0.01},{11 + (k // 50) % 2},{5 + 0.01 * (k % 7)}\n" for k in range(1000)))
    ramp = tmp_path / "ramp.csv"
    ramp.write_text("time_s,sleeve_command_mm,load_flow_measured_lpm\n" +
                    "".join(f"{k * 0.01},{8 + 0.002 * k},{5 + 0.01 * (k % 7)}\n" for k in range(4000)))
    def record(name, command, flow, seconds=60.0, speed=None):
        path = tmp_path / name
        t = np.arange(0, seconds, 0.01)
        columns = "time_s,sleeve_command_mm,load_flow_measured_lpm" + (",valve_speed_rpm" if speed else "")
        lines = [columns] + [f"{ti:.2f},{command(ti)},{flow(ti)}" + (f",{speed(ti)}" if speed else "") for ti in t]
        path.write_text("\n".join(lines) + "\n")
        return path

    prbs = np.random.default_rng(2).choice([-1.0, 1.0], 200)
    moving = lambda ti: 11.7 + 1.0 * prbs[int(ti / 0.5) % 200]  # noqa: E731
    noisy = np.random.default_rng(3).normal(5.0, 0.1, 200_000)
    flow = lambda ti: f"{noisy[int(round(ti * 100))]:.3f}"  # noqa: E731
    two_levels = record("levels.csv", lambda ti: 11.0 if ti < 30 else 13.0, flow)
    stuck = record("stuck.csv", moving, lambda ti: "5.0")
    held_out_missing = record("gone.csv", moving, lambda ti: flow(ti) if ti < 40 else "")
    speed_change = record("speed.csv", moving, flow, speed=lambda ti: 1800 if ti < 30 else 1500)
    cases = [
        (["identify", "--meter-bandwidth-hz", "8", "--out", str(tmp_path / "x")], "only with --data"),
        (["identify", "--validation-fraction", "0.2", "--out", str(tmp_path / "x")], "only with --data"),
        (["identify", "--data", str(stuck), "--sleeve-factor", "3", "--out", str(tmp_path / "x")], "not with --data"),
        (["identify", "--data", str(two_levels), "--out", str(tmp_path / "x")], "the command moves by only 0 mm"),
        (["identify", "--data", str(stuck), "--out", str(tmp_path / "x")], "within 1 dB at no frequency"),
        (["identify", "--data", str(held_out_missing), "--out", str(tmp_path / "x")], "validation needs 100"),
        (["identify", "--data", str(speed_change), "--out", str(tmp_path / "x")], "moves from 1500 to 1800 rpm"),
        (["identify", "--columns", "time_s=t", "--out", str(tmp_path / "x")], "only with --data"),
        (["identify", "--data", str(short), "--out", str(tmp_path / "x")], "identification needs at least 20 s"),
        (["identify", "--data", str(ramp), "--out", str(tmp_path / "x")], "no operating point holds"),
        (["identify", "--data", str(tmp_path / "none.csv"), "--out", str(tmp_path / "x")], "cannot read it"),
        (["identify", "--data", str(short), "--preset", "omara1992", "--out", str(tmp_path / "x")],
         "needs the full plant"),
    ]
    for argv, message in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x").exists()
