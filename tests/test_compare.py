"""``pwmctl compare``: designs of one scenario on one page, the best of each row marked, refusals in one line."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pwmctl.cli import main
from pwmctl.reports import compare as cr

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "setpoint-step.toml"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A PI run with its physical limit and an MPC run without, of scenarios/setpoint-step.toml, by pwmctl run."""
    base = tmp_path_factory.mktemp("compare")
    assert main(["run", str(SCENARIO), "--quiet", "--out", str(base / "pi")]) == 0
    assert main(["run", str(SCENARIO), "--controller", "mpc", "--no-limit", "--quiet", "--out", str(base / "mpc")]) == 0
    assert main(["compare", str(base / "pi"), str(base / "mpc"), "--out", str(base / "cmp")]) == 0
    return base


def _table(page):
    """The comparison table: design labels, and per row its key, better, cells' texts and which cells are best."""
    table = re.search(r'<table id="tab-comparison".*?</table>', page, re.S).group(0)
    labels = re.findall(r'<th data-design="([^"]*)">', table)
    rows = {}
    for key, better, body in re.findall(r'<tr data-metric="([^"]*)"(?: data-better="(\w+)")?>(.*?)</tr>', table):
        cells = re.findall(r"<td([^>]*)>(.*?)</td>", body)
        rows[key] = {"better": better or None, "cells": [text for _, text in cells],
                     "best": [i for i, (attrs, _) in enumerate(cells) if 'data-best="true"' in attrs]}
    return labels, rows, table


def _metrics(folder):
    return json.loads((folder / "metrics.json").read_text())


def test_the_page_holds_one_metrics_column_per_design(runs):
    page = (runs / "cmp" / "report.html").read_text()
    labels, rows, table = _table(page)
    assert labels == ["pi", "mpc"]
    assert '<th data-limit="true">' in table  # the PI's run computed the limit: one more, unranked, column
    for key, row in rows.items():
        assert len(row["cells"]) == 3, key
    assert rows["controller"]["cells"][:2] == ["pi", "mpc"]
    assert sorted(p.name for p in (runs / "cmp").iterdir() if not p.name.startswith(".")) == sorted(
        ["report.html", "compare.json", *(f"{k}.{e}" for k in ("flow", "sleeve", "pressure", "loop-bode", "nyquist")
                                          for e in ("png", "svg"))])
    assert "<script" not in page and "http" not in page.split("<style>")[0]


def test_the_best_of_each_row_is_marked_and_is_the_right_one(runs):
    _, rows, _ = _table((runs / "cmp" / "report.html").read_text())
    pi, mpc = _metrics(runs / "pi"), _metrics(runs / "mpc")
    checked = 0
    for key, better in cr.ROWS:
        if better is None or key not in rows:
            continue
        a, b = pi.get(key), mpc.get(key)
        if key in cr.ONLY_WHERE_GIVEN and (a is None or b is None):
            assert rows[key]["best"] == [], key  # the PI has no solver: nothing to rank
            continue
        if a is None or b is None:
            expected = [0] if b is None and a is not None else [1] if a is None and b is not None else []
        elif a == b:
            expected = [0, 1]
        else:
            expected = [0] if (a < b) == (better == cr.LOWER) else [1]
        assert rows[key]["best"] == expected, (key, a, b, rows[key])
        checked += 1
    assert checked >= 8
    # the efficiency is higher-is-better, the overshoot lower-is-better: both directions are exercised
    assert rows["efficiency"]["better"] == "higher" and rows["overshoot_pct"]["better"] == "lower"
    for key in ("controller", "feedback", "spec.all"):
        assert rows[key]["best"] == [] and rows[key]["better"] is None
    # the loop's margins: one best each, and the phase margin's is the larger
    data = json.loads((runs / "cmp" / "compare.json").read_text())
    pm = next(r for r in data["rows"] if r["key"] == "loop.phase_margin_deg")
    assert pm["best"] == [max(pm["values"], key=pm["values"].get)]


def test_a_run_with_a_physical_limit_shows_it(runs):
    page = (runs / "cmp" / "report.html").read_text()
    _, rows, _ = _table(page)
    limit = _metrics(runs / "pi")["limit"]
    assert rows["rise_time_s"]["cells"][2] == f"{limit['rise_time_s']:.4g}"
    assert rows["settling_time_s"]["cells"][2] == f"{limit['settling_time_s']:.4g}"
    assert rows["rise_time_vs_limit"]["cells"][1] == "–"  # the MPC ran with --no-limit
    designs = [cr.load_run(runs / "pi"), cr.load_run(runs / "mpc")]
    fig = cr.flow_compare_figure(designs)
    labels = [line.get_label() for line in fig.axes[0].lines]
    assert any(lab.startswith("physical limit settled") for lab in labels)
    # and its trajectory, from the limit_timeseries.csv pwmctl run wrote beside the run
    assert any(lab.startswith("physical limit (its commands") for lab in labels)
    assert json.loads((runs / "cmp" / "compare.json").read_text())["physical_limit_trajectory_from"] == "pi"
    assert "limit_series" not in cr.load_run(runs / "mpc").extra  # --no-limit: none written


def test_the_time_plots_are_on_common_axes(runs):
    designs = [cr.load_run(runs / "pi"), cr.load_run(runs / "mpc")]
    for fig in (cr.flow_compare_figure(designs), cr._series_figure(designs, "sleeve_command_mm", "mm", "sleeve")):
        assert len(fig.axes) == 1
        ax = fig.axes[0]
        labels = [line.get_label() for line in ax.lines]
        assert any(lab.startswith("pi") for lab in labels) and any(lab.startswith("mpc") for lab in labels)
        assert ax.get_xlim() == pytest.approx((0.0, designs[0].series["time_s"][-1]))
    page = (runs / "cmp" / "report.html").read_text()
    assert page.count('data-figure="flow"') == 1 and page.count('data-figure="sleeve"') == 1


def test_a_run_compared_with_itself_ties_on_every_row(runs, tmp_path):
    out = tmp_path / "self"
    assert main(["compare", str(runs / "pi"), str(runs / "pi"), "--out", str(out)]) == 0
    labels, rows, _ = _table((out / "report.html").read_text())
    assert labels == ["pi", "pi (2)"]
    ranked = [key for key, row in rows.items() if row["better"]]
    assert len(ranked) >= 10
    for key in ranked:
        if key in cr.ONLY_WHERE_GIVEN:
            continue
        assert rows[key]["best"] == [0, 1], key


def test_labels_name_the_columns(runs, tmp_path):
    out = tmp_path / "labelled"
    assert main(["compare", str(runs / "pi"), str(runs / "mpc"), "--label", "PI <tuned>", "--label", "MPC",
                 "--out", str(out)]) == 0
    labels, _, _ = _table((out / "report.html").read_text())
    assert labels == ["PI &lt;tuned&gt;", "MPC"]


def _refused(argv, capsys, expected):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    return err[0]


def test_refusals_are_one_line_and_write_nothing(runs, tmp_path, capsys):
    other = tmp_path / "other"
    shutil.copytree(runs / "mpc", other)
    m = _metrics(other)
    m["steps"][0]["to_lpm"] = 6.0
    (other / "metrics.json").write_text(json.dumps(m))
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "never"
    pi, mpc = str(runs / "pi"), str(runs / "mpc")
    line = _refused(["compare", pi, str(other), "--out", str(out)], capsys, "not a run of")
    assert "reference steps" in line and "6.0" in line and str(other) in line
    plant = tmp_path / "plant"  # the same reference on another plant: the runs record which plant ran
    shutil.copytree(runs / "mpc", plant)
    assert _metrics(plant)["plant"] == {"preset": "omara-rig", "overrides": {}}
    (plant / "metrics.json").write_text(json.dumps({**_metrics(plant), "plant": {
        "preset": "omara-rig", "overrides": {"load.needle_valve_area_mm2": 1.2}}}))
    line = _refused(["compare", pi, str(plant), "--out", str(out)], capsys, "not a run of")
    assert "its plant is" in line and "needle_valve_area_mm2" in line
    older = tmp_path / "older"  # a run folder from before pwmctl recorded the plant: not refused for that
    shutil.copytree(runs / "mpc", older)
    (older / "metrics.json").write_text(json.dumps({k: v for k, v in _metrics(older).items() if k != "plant"}))
    assert main(["compare", pi, str(older), "--out", str(tmp_path / "fine")]) == 0
    capsys.readouterr()
    _refused(["compare", pi, "--out", str(out)], capsys, "at least two designs")
    _refused(["compare", pi, str(empty), "--out", str(out)], capsys, "no metrics.json")
    _refused(["compare", pi, str(runs / "pi" / "controller.json"), "--out", str(out)], capsys, "needs --scenario")
    _refused(["compare", pi, mpc, "--label", "one", "--out", str(out)], capsys, "--label: 1 labels for 2 designs")
    _refused(["compare", pi, str(tmp_path / "missing"), "--out", str(out)], capsys, "missing")
    _refused(["compare", pi, mpc, "--model", str(tmp_path / "nope.json"), "--out", str(out)], capsys, "nope.json")
    broken = tmp_path / "broken"
    shutil.copytree(runs / "mpc", broken)
    (broken / "metrics.json").write_text(json.dumps({**m, "steps": ["x"]}))
    _refused(["compare", pi, str(broken), "--out", str(out)], capsys, "steps = ['x']: must be a list of objects")
    (broken / "metrics.json").write_text(json.dumps(m))
    (broken / "timeseries.csv").write_text("time_s,reference_lpm\n0,4.5\n")
    _refused(["compare", pi, str(broken), "--out", str(out)], capsys, "no column 'load_flow_true_lpm'")
    assert not out.exists()
    before = sorted(p.name for p in (runs / "mpc").iterdir())
    _refused(["compare", pi, mpc, "--out", mpc], capsys, "would replace the run it reads")
    assert sorted(p.name for p in (runs / "mpc").iterdir()) == before


def test_controller_files_on_a_scenario_are_run_on_its_plant(runs, tmp_path):
    """--scenario with controller files: each is run on the switched plant, as pwmctl run ran it."""
    out = tmp_path / "files"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "pwmctl", "compare", "--scenario", str(SCENARIO),
                           str(runs / "pi" / "controller.json"), str(runs / "mpc" / "controller.json"),
                           "--label", "pi", "--label", "mpc", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "compared 2 designs" in proc.stdout
    data = json.loads((out / "compare.json").read_text())
    rise = next(r for r in data["rows"] if r["key"] == "rise_time_s")["values"]
    for label in ("pi", "mpc"):
        # the controller file is the design pwmctl run ran: the same switched-plant step, to a sample
        assert rise[label] == pytest.approx(_metrics(runs / label)["rise_time_s"], abs=0.02), label
