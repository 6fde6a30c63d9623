"""The rig record format (issue 16, item 2): what a replay writes reads back, CSV and .mat alike, and a bad
record is told what is wrong in one line."""

import json

import numpy as np
import pytest
import scipy.io

from pwmctl.cli import main
from pwmctl.identify.record import RecordError, check_excitation, parse_columns, read_record
from pwmctl.params import BAR, LPM, MM, RPM, preset
from pwmctl.rig.replay import read_command_history, replay_commands, sensor_overrides

RIG = preset("omara-rig")
HEADER = "time_s,sleeve_command_mm,load_flow_measured_lpm\n"


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    """A 3 s replay with the meter at 100 Hz and the transducer at 60 Hz, written as a logger would."""
    folder = tmp_path_factory.mktemp("rec")
    cmd = folder / "cmd.csv"
    cmd.write_text("time_s,sleeve_command_mm\n0,13.4\n1,11.0\n2,13.4\n3,13.4\n")
    _, flow, pressure = sensor_overrides([("sensors.flow.sample_rate_hz", 100.0)])
    result = replay_commands(RIG, read_command_history(cmd, RIG), flow_sensor=flow, pressure_sensor=pressure, seed=2)
    result.write_measured(folder / "measured.csv")
    return result, folder


def write(tmp_path, text, name="rec.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_replays_record_reads_back_exactly(replayed):
    result, folder = replayed
    record = read_record(folder / "measured.csv")
    m = result.measured
    np.testing.assert_array_equal(record.time, m["time_s"])
    np.testing.assert_array_equal(record.command, m["sleeve_command_mm"] * MM)  # the same doubles
    np.testing.assert_array_equal(record.flow, m["load_flow_measured_lpm"] * LPM)  # NaN where NaN
    np.testing.assert_array_equal(record.pressure, m["pump_pressure_measured_bar"] * BAR)
    np.testing.assert_array_equal(record.valve_speed, m["valve_speed_rpm"] * RPM)
    s = record.summary()
    assert s["load_flow_measured_lpm"]["samples"] == 301 and s["pump_pressure_measured_bar"]["samples"] == 181
    assert not s["uniform"]  # two clocks
    check_excitation(record, stroke=RIG.full_stroke)


def test_a_mat_file_with_a_loggers_own_names_reads_the_same(replayed, tmp_path):
    result, folder = replayed
    m = result.measured
    mat = tmp_path / "rig.mat"
    scipy.io.savemat(mat, {"t": m["time_s"], "x_cmd": m["sleeve_command_mm"], "Q1": m["load_flow_measured_lpm"],
                           "p_pump": m["pump_pressure_measured_bar"], "note": "logger v2"})
    mapped = read_record(mat, parse_columns("time_s=t, sleeve_command_mm=x_cmd,load_flow_measured_lpm=Q1,"
                                            "pump_pressure_measured_bar=p_pump"))
    csv_record = read_record(folder / "measured.csv")
    for name in ("time", "command", "flow", "pressure"):
        np.testing.assert_array_equal(getattr(mapped, name), getattr(csv_record, name))
    assert mapped.valve_speed is None


def test_a_spreadsheets_csv_a_loggers_notes_and_a_mat_files_metadata_are_read_past(tmp_path):
    path = tmp_path / "excel.csv"
    path.write_bytes(b"\xef\xbb\xbftime_s,sleeve_command_mm,load_flow_measured_lpm,note\r\n0,13,5,ok\r\n"
                     b"0.01,13,5.1,valve warm\r\n")
    record = read_record(path)
    np.testing.assert_array_equal(record.flow / LPM, [5.0, 5.1])
    mat = tmp_path / "fs.mat"
    t = np.arange(200) / 60
    scipy.io.savemat(mat, {"time_s": t, "sleeve_command_mm": 13 + 0 * t, "load_flow_measured_lpm": 5 + 0 * t,
                           "fs": 60, "gains": np.ones(3)})
    assert read_record(mat).time.size == 200


def test_a_missing_command_holds_the_one_before(tmp_path):
    record = read_record(write(tmp_path, HEADER + "0,13,5\n0.01,,5.1\n0.02,12,\n"))
    np.testing.assert_allclose(record.command / MM, [13, 13, 12])
    assert np.isnan(record.flow[2])


@pytest.mark.parametrize("text, names", [
    (HEADER + "0,13,5\n0.02,13,5\n0.01,13,5\n", ["line 4", "time_s = 0.01", "must be after 0.02"]),
    (HEADER + "0,13,5\n", ["1 sample(s)", "at least two"]),
    (HEADER + "0,13,8e-5\n0.01,13,8e-5\n", ["median of 8e-05", "m^3/s or L/s"]),
    (HEADER + "0,0.013,5\n0.01,0.013,5\n", ["median of 0.013", "looks like m"]),
    ("time_s,sleeve_command_mm,load_flow_measured_lpm,pump_pressure_measured_bar\n0,13,5,8e6\n0.01,13,5,8e6\n",
     ["median of 8e+06", "kPa or Pa"]),
    (HEADER + "0,13,5\n16.7,13,5\n33.3,13,5\n", ["median of 16.65", "milliseconds"]),
    (HEADER + "0,13,5\n,13,5\n", ["line 3", "every sample needs its time"]),
    (HEADER + "0,,5\n0.01,13,5\n", ["line 2", "first sample needs the command"]),
    (HEADER + "0,13,inf\n0.01,13,5\n", ["line 2", "must be finite"]),
    (HEADER + "0,13,five\n0.01,13,5\n", ["line 2", "'five'", "must be a number"]),
    (HEADER + "0,-1,5\n0.01,13,5\n", ["line 2", "sleeve_command_mm = -1", ">= 0 mm"]),
    ("time_s,sleeve_command_mm\n0,13\n0.01,13\n", ["no load_flow_measured_lpm column", "--columns"]),
    (HEADER + "0,13\n", ["line 2 has 2 fields"]),
    (HEADER + "0,13,1e308\n0.01,13,5\n", ["holds 1e+308", "that large"]),
    ("", ["empty"]),
])
def test_a_bad_record_says_where_and_what(tmp_path, capsys, text, names):
    path = write(tmp_path, text, "bad.csv")
    with pytest.raises(RecordError) as info:
        read_record(path)
    for name in names:
        assert name in str(info.value), (name, str(info.value))
    assert main(["record", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bad.csv" in err


def test_bad_mat_files_and_mappings_are_refused(tmp_path):
    mat = tmp_path / "a.mat"
    scipy.io.savemat(mat, {"t": np.arange(5.0) / 60, "x": np.full(4, 13.0), "q": np.full(5, 5.0)})
    with pytest.raises(RecordError, match=r"differ in length \(t \(5\), x \(4\), q \(5\)\)"):
        read_record(mat, parse_columns("time_s=t,sleeve_command_mm=x,load_flow_measured_lpm=q"))
    with pytest.raises(RecordError, match=r"no time_s column \(it has t, x, q;"):
        read_record(mat)
    (tmp_path / "b.mat").write_bytes(b"not a mat file at all")
    with pytest.raises(RecordError, match="not a MATLAB v5 .mat file"):
        read_record(tmp_path / "b.mat")
    with pytest.raises(RecordError, match="no column 'Q9' .mapped to load_flow_measured_lpm."):
        read_record(write(tmp_path, HEADER + "0,13,5\n0.01,13,5\n"), {"load_flow_measured_lpm": "Q9"})
    for text, match in (("time_s", "must be NAME=SOURCE"), ("flow=Q", "'flow' is not a record column"),
                        ("time_s=a,time_s=b", "mapped twice")):
        with pytest.raises(RecordError, match=match):
            parse_columns(text)


def test_identification_refuses_a_record_it_cannot_use(tmp_path):
    t = np.arange(0, 3, 1 / 60)
    rows = "".join(f"{float(a)!r},13.0,5.0\n" for a in t)
    record = read_record(write(tmp_path, HEADER + rows))
    with pytest.raises(RecordError, match="no excitation: sleeve_command_mm moves by only 0 mm"):
        check_excitation(record, stroke=RIG.full_stroke)
    short = read_record(write(tmp_path, HEADER + "".join(f"{float(a)!r},{13 + (a > 0.5)},5.0\n" for a in t[:60])))
    with pytest.raises(RecordError, match="0.983333 s long; identification needs at least 2 s"):
        check_excitation(short, stroke=RIG.full_stroke)
    beyond = read_record(write(tmp_path, HEADER + "".join(f"{float(a)!r},{13 + 20 * (a > 1)},5.0\n" for a in t)))
    with pytest.raises(RecordError, match="reaches 33 mm, beyond the plant's stroke"):
        check_excitation(beyond, stroke=RIG.full_stroke)


def test_the_record_command_summarizes_and_judges(replayed, capsys):
    _, folder = replayed
    assert main(["record", str(folder / "measured.csv")]) == 0
    out = capsys.readouterr().out
    assert "421 samples over 3 s" in out and "identification can use it" in out
    assert main(["record", str(folder / "measured.csv"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["identifiable"] and summary["load_flow_measured_lpm"]["missing_fraction"] == pytest.approx(
        120 / 421)
    assert main(["record", str(folder / "measured.csv"), "--preset", "nope"]) == 2
    assert "--preset 'nope'" in capsys.readouterr().err
