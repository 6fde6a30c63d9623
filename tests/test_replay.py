"""Replaying a command history on the full plant (issue 16, item 1): conservation, agreement with the plant's
own hold runner and the offline sensor model, the file's checks, and the command line."""

import csv
import math

import numpy as np
import pytest

from pwmctl.cli import main
from pwmctl.params import BAR, LPM, MM, ParameterError, preset
from pwmctl.rig import kernel
from pwmctl.rig.plant import Hold, periodic_full, run_full
from pwmctl.rig.replay import (
    RECORD_COLUMNS,
    CommandFileError,
    read_command_history,
    replay_commands,
    sensor_overrides,
)
from pwmctl.rig.sensors import FlowSensorParams, PressureSensorParams, measure

RIG = preset("omara-rig")
STEP = "time_s,sleeve_command_mm\n0,13.4\n0.5,11.0\n1.0,11.0\n"


def command_file(tmp_path, text, name="cmd.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def replay(tmp_path, text, **kwargs):
    history = read_command_history(command_file(tmp_path, text), RIG)
    return replay_commands(RIG, history, flow_sensor=kwargs.pop("flow_sensor", FlowSensorParams()),
                           pressure_sensor=kwargs.pop("pressure_sensor", PressureSensorParams()), **kwargs)


def test_a_replay_conserves_volume_and_equals_the_plants_hold_runner(tmp_path):
    """The same holds through run_full, and the same sensor through the offline measure: the same numbers."""
    result = replay(tmp_path, STEP, seed=4)
    assert abs(result.volume_balance_error) < 1e-9
    x0 = 13.4 * MM
    start = periodic_full(RIG.with_operating(sleeve_factor=2 * x0 / RIG.geometry.diamond_diagonal),
                          with_state=True)["state"]
    traj = run_full(RIG, [Hold(until=0.5, sleeve_position=x0), Hold(until=1.0, sleeve_position=11.0 * MM)],
                    state=start)
    t = traj.t
    keep = np.concatenate([[True], np.diff(t) > 0])
    flow = np.interp(result.true["time_s"], t[keep], traj.column(kernel.R_Q)[keep])
    np.testing.assert_allclose(result.true["load_flow_lpm"], flow / LPM, rtol=1e-12)
    meter = measure(FlowSensorParams(), t[keep], traj.column(kernel.R_Q)[keep], seed=4, t_start=0.0)
    np.testing.assert_allclose(result.measured["load_flow_measured_lpm"], meter.value / LPM, rtol=1e-9, atol=1e-12)
    assert abs(traj.volume_balance_error()) < 1e-9


def test_a_constant_command_from_the_periodic_state_stays_there(tmp_path):
    """At 60 Hz the samples fall on the cycle's start: a periodic run repeats there, sample after sample (at the
    periodic search's own tolerance; at the replay's default 1e-2 the orbit differs by a few hundredths of a bar,
    and the load pressure wanders that much)."""
    result = replay(tmp_path, "time_s,sleeve_command_mm\n0,13.4\n1.0,13.4\n", rtol=1e-6)
    assert result.true["time_s"].size == 61
    assert np.ptp(result.true["load_flow_lpm"]) < 0.01
    assert np.ptp(result.true["load_pressure_bar"]) < 0.05
    assert np.ptp(result.true["sleeve_position_mm"]) < 1e-6


def test_a_needle_change_lowers_the_load_pressure_as_the_orifice_law_says(tmp_path):
    """0.8 -> 1.0 mm^2 at nearly the same flow: P falls toward (0.8/1.0)^2 of its value (the valve delivers a
    little more at the lower pressure, so a little less than that)."""
    result = replay(tmp_path, "time_s,sleeve_command_mm,needle_valve_area_mm2\n0,13.4,0.8\n0.5,13.4,1.0\n3.0,13.4,\n")
    t, p = result.true["time_s"], result.true["load_pressure_bar"]
    before, after = p[t < 0.5].mean(), p[t > 2.5].mean()
    assert 0.55 < after / before < 0.75
    assert abs(result.volume_balance_error) < 1e-9


def test_the_loggers_clocks_are_the_sensors_and_a_missing_sample_is_an_empty_field(tmp_path):
    plant, flow, pressure = sensor_overrides([("sensors.flow.sample_rate_hz", 100.0),
                                              ("sensors.pressure.sample_rate_hz", 60.0)])
    assert plant == [] and flow.sample_rate == 100.0
    result = replay(tmp_path, STEP, flow_sensor=flow, pressure_sensor=pressure)
    t = result.measured["time_s"]
    has_flow = np.isfinite(result.measured["load_flow_measured_lpm"])
    has_pressure = np.isfinite(result.measured["pump_pressure_measured_bar"])
    np.testing.assert_allclose(t[has_flow] * 100, np.round(t[has_flow] * 100), atol=1e-6)
    np.testing.assert_allclose(t[has_pressure] * 60, np.round(t[has_pressure] * 60), atol=1e-6)
    assert has_flow.sum() == 101 and has_pressure.sum() == 61 and np.all(has_flow | has_pressure)
    path = tmp_path / "measured.csv"
    result.write_measured(path)
    rows = list(csv.DictReader(open(path)))
    assert list(rows[0]) == list(RECORD_COLUMNS)
    assert sum(r["load_flow_measured_lpm"] == "" for r in rows) == len(rows) - 101
    commanded = {float(r["time_s"]): float(r["sleeve_command_mm"]) for r in rows}
    assert commanded[0.49] == 13.4 and commanded[0.5] == 11.0  # the command in force at each instant


def test_the_record_keeps_the_files_own_time_base(tmp_path):
    result = replay(tmp_path, "time_s,sleeve_command_mm\n5.0,13.4\n5.5,13.4\n")
    assert result.measured["time_s"][0] == 5.0 and result.measured["time_s"][-1] == pytest.approx(5.5)


@pytest.mark.parametrize("text, names", [
    ("time_s,sleeve_command_mm\n0,13\n0.5,30\n1,13\n", ["line 3", "sleeve_command_mm = 30", "[0, 23.2"]),
    ("time_s,sleeve_command_mm\n0,13\n0.5,12\n0.4,13\n", ["line 4", "time_s = 0.4", "must be after"]),
    ("time_s,sleeve\n0,13\n1,13\n", ["column 'sleeve'", "allowed: time_s, sleeve_command_mm"]),
    ("time_s,sleeve_command_mm\n0,13\n0.5,abc\n", ["line 3", "'abc'", "must be a number"]),
    ("time_s,sleeve_command_mm\n0,13\n", ["1 row(s)", "at least two"]),
    ("time_s,sleeve_command_mm\n0,13,4\n1,13\n", ["line 2 has 3 fields"]),
    ("time_s,sleeve_command_mm\n0,13\n1,\n", ["line 3", "sleeve_command_mm is empty"]),
    ("time_s,sleeve_command_mm,valve_speed_rpm\n0,13,-5\n1,13,\n", ["line 2", "valve_speed_rpm = -5", "[1, 100000]"]),
    ("time_s,sleeve_command_mm,valve_speed_rpm\n0,13,1800\n1,13,0.001\n2,13,\n", ["line 3", "= 0.001"]),
    ("time_s,sleeve_command_mm,needle_valve_area_mm2\n0,13,0.8\n1,13,1e-9\n2,13,\n", ["line 3", "[1e-06, 1000]"]),
    ("time_s,sleeve_command_mm\n0,13\n700,13\n", ["span 700 s", "at most 600 s"]),
    ("sleeve_command_mm\n13\n13\n", ["no time_s column"]),
    ("time_s,sleeve_command_mm\n0,inf\n1,13\n", ["line 2", "finite"]),
    ("", ["empty"]),
])
def test_a_bad_command_file_is_one_line_naming_the_file_and_writes_nothing(tmp_path, capsys, text, names):
    path = command_file(tmp_path, text, "bad.csv")
    with pytest.raises(CommandFileError) as info:
        read_command_history(path, RIG)
    for name in names:
        assert name in str(info.value), (name, str(info.value))
    assert main(["simulate", "--preset", "omara-rig", "--command", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bad.csv" in err
    assert not (tmp_path / "o").exists()


def test_the_command_line_writes_the_record_and_the_true_signals(tmp_path, capsys):
    path = command_file(tmp_path, "# a step\n" + STEP)
    out = tmp_path / "rec"
    assert main(["simulate", "--preset", "omara-rig", "--command", str(path), "--set",
                 "sensors.flow.noise_std_lpm=0.2", "--seed", "3", "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} >= {"measured.csv", "timeseries.csv", "timeseries.png", "summary.json"}
    measured = list(csv.DictReader(open(out / "measured.csv")))
    true = list(csv.DictReader(open(out / "timeseries.csv")))
    assert len(measured) == len(true) == 61
    error = np.array([float(m["load_flow_measured_lpm"]) - float(t["load_flow_lpm"]) for m, t in
                      zip(measured, true, strict=True)])
    assert 0.1 < np.std(error[5:]) < 0.35  # the meter's noise as set (0.2 L/min), and its 20 ms lag
    for bad, name in ((["--duration", "2"], "--duration"), (["--set", "sensors.flow.rate=1"], "sensors.flow"),
                      (["--set", "sensors.flow.sample_rate_hz=0"], "sample_rate_hz")):
        assert main(["simulate", "--preset", "omara-rig", "--command", str(path), *bad, "--out",
                     str(tmp_path / "no")]) == 2
        assert name in capsys.readouterr().err
    assert not (tmp_path / "no").exists()
    assert main(["simulate", "--command", str(path), "--out", str(tmp_path / "no")]) == 2
    assert "omara-rig" in capsys.readouterr().err
    assert math.isfinite(float(true[-1]["load_pressure_bar"])) and float(true[-1]["load_pressure_bar"]) * BAR > 0


def test_the_last_rows_instant_is_sampled(tmp_path):
    """The kernel's last step can end an ulp short of the row's time: the sample there is still taken."""
    result = replay(tmp_path, "time_s,sleeve_command_mm\n0,13.4\n0.2,11.0\n")
    assert result.measured["time_s"].size == 13 and result.measured["time_s"][-1] == pytest.approx(0.2)


def test_an_ac_coupled_transducer_on_a_running_rig_reads_steadily(tmp_path):
    """From the periodic state the transducer has run for many of its 5 s high-pass constants: its reading is
    the sample less the cycle's mean from the first sample on (it climbed from 0 over 15 s before)."""
    quiet = PressureSensorParams(noise_std=0.0, quantization=0.0)
    result = replay(tmp_path, "time_s,sleeve_command_mm\n0,13.4\n3,13.4\n", pressure_sensor=quiet, rtol=1e-6)
    reading = result.measured["pump_pressure_measured_bar"]
    assert np.ptp(reading) < 0.05
    true = result.true["pump_pressure_bar"]
    assert 0.3 * true[0] < reading[0] < true[0]  # the sample at the cycle's start lies above the cycle's mean
    rest = replay(tmp_path, "time_s,sleeve_command_mm\n0,13.4\n3,13.4\n", pressure_sensor=quiet, start="rest")
    assert rest.measured["pump_pressure_measured_bar"][0] == 0.0  # switched on with the rig: from 0


def test_the_records_valve_speed_is_the_one_the_plant_ran(tmp_path):
    """A valve on the pump shaft turns with the pump: a pump-speed change shows in valve_speed_rpm."""
    import dataclasses

    rig = dataclasses.replace(RIG, drive=dataclasses.replace(RIG.drive, valve_on_pump_shaft=1))
    history = read_command_history(command_file(tmp_path, "time_s,sleeve_command_mm,pump_speed_rpm\n"
                                                "0,13.4,1800\n0.5,13.4,1500\n1.0,13.4,\n"), rig)
    result = replay_commands(rig, history, flow_sensor=FlowSensorParams(), pressure_sensor=PressureSensorParams())
    t, speed = result.measured["time_s"], result.measured["valve_speed_rpm"]
    assert np.all(speed[t < 0.5] == pytest.approx(1800.0)) and np.all(speed[t >= 0.5] == pytest.approx(1500.0))


def test_a_spreadsheets_csv_and_too_many_samples(tmp_path):
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbftime_s,sleeve_command_mm\r\n0,13.4\r\n0.5,13.4\r\n")
    assert read_command_history(bom, RIG).duration == 0.5
    history = read_command_history(command_file(tmp_path, "time_s,sleeve_command_mm\n0,13.4\n100,13.4\n"), RIG)
    fast = FlowSensorParams(sample_rate=1e5)
    with pytest.raises(ParameterError, match=r"sensors.flow.sample_rate_hz = 100000 .* take 1e\+07 samples"):
        replay_commands(RIG, history, flow_sensor=fast, pressure_sensor=PressureSensorParams())
