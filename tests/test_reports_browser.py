"""Both HTML reports in headless Chromium (selenium): every figure drawn, every table there, nothing failed to load.

Chromium is Debian's package (``/usr/bin/chromium`` with ``/usr/bin/chromedriver``); ``.ci/run`` installs it.
Without it these tests fail, they do not skip (the ``browser`` fixture is in ``conftest.py``). Screenshots go to
``tests/artifacts/`` (not committed).
"""

import json
from pathlib import Path

import pytest

from controllers.model import load_linear_model
from pwmctl.closedloop import loop_analysis as la
from pwmctl.reports import linear as lr
from pwmctl.reports import scenario as sr

ROOT = Path(__file__).parents[1]
MODEL_FILE = ROOT / "scenarios" / "models" / "omara-rig.json"
ARTIFACTS = Path(__file__).parent / "artifacts"

PAGE_STATE = """
const box = e => { const r = e.getBoundingClientRect(); return [r.width, r.height]; };
return {
  ready: document.readyState,
  figures: [...document.querySelectorAll('[data-figure]')].map(f => ({
    key: f.dataset.figure,
    svgs: [...f.querySelectorAll('svg')].map(s => ({box: box(s), paths: s.querySelectorAll('path').length})),
    images: [...f.querySelectorAll('img')].map(i => i.complete && i.naturalWidth > 0),
  })),
  images: [...document.querySelectorAll('img')].map(i => i.complete && i.naturalWidth > 0),
  tables: [...document.querySelectorAll('table[data-table]')].map(t => ({
    key: t.dataset.table, rows: t.rows.length, box: box(t)})),
  resources: performance.getEntriesByType('resource').map(r => r.name),
  height: document.documentElement.scrollHeight,
};
"""


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    from pwmctl.closedloop.runner import run_scenario
    from pwmctl.closedloop.scenario_file import load_scenario

    out = tmp_path_factory.mktemp("reports")
    result = run_scenario(load_scenario(ROOT / "scenarios" / "setpoint-step.toml"))
    sr.write_scenario_report(result, out / "scenario.html")
    analysis = la.analyze_loop(result.design.controller, load_linear_model(MODEL_FILE),
                               sensor_time_constant=result.scenario.flow_sensor.time_constant,
                               ac_sweep=la.load_ac_sweep(MODEL_FILE), run=la.run_step_from_loop(result.loop),
                               label=la.describe_controller(result.design.controller))
    lr.write_loop_report(analysis, out / "loop")
    # pwmctl compare's page: the run's folder, as pwmctl run writes it, against itself
    from pwmctl.output import readable
    from pwmctl.reports import compare as cr

    run = out / "run"
    run.mkdir()
    result.loop.write_csv(str(run / "timeseries.csv"))
    (run / "metrics.json").write_text(json.dumps(readable(result.metrics)))
    (run / "controller.json").write_text(json.dumps(result.controller_file))
    designs = cr.analyze_designs(cr.labelled([cr.load_run(run), cr.load_run(run)]), MODEL_FILE)
    (out / "compare.html").write_text(cr.compare_page(designs, cr.DEFAULT_SPEC))
    return {"scenario": out / "scenario.html", "loop": out / "loop" / "report.html", "compare": out / "compare.html"}


def open_page(driver, path):
    driver.get_log("browser")  # drop what an earlier page left
    driver.get(Path(path).resolve().as_uri())
    state = driver.execute_script(PAGE_STATE)
    return state, driver.get_log("browser")


def screenshot(driver, name, height):
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    driver.set_window_size(1200, min(max(height, 900), 16000))
    assert driver.save_screenshot(str(path))
    driver.set_window_size(1200, 900)
    print(f"screenshot: {path}")
    return path


@pytest.mark.parametrize("name, figures, tables", [
    ("scenario", sr.FIGURES, ("metrics", "metrics.steps", "metrics.status_counts", "metrics.tuning", "versions")),
    ("loop", lr.FIGURES, lr.TABLES),
    ("compare", ("flow", "sleeve", "pressure", "loop-bode", "nyquist"), ("comparison", "designs", "versions")),
])
def test_report_renders_completely(browser, reports, name, figures, tables):
    state, log = open_page(browser, reports[name])
    assert state["ready"] == "complete"
    assert sorted(f["key"] for f in state["figures"]) == sorted(figures)
    for fig in state["figures"]:
        assert fig["svgs"] or fig["images"], f"figure {fig['key']} has no SVG and no image"
        for svg in fig["svgs"]:
            assert svg["box"][0] > 100 and svg["box"][1] > 100, f"figure {fig['key']}: SVG box {svg['box']}"
            assert svg["paths"] > 10, f"figure {fig['key']}: an empty SVG"
        assert all(fig["images"]), f"figure {fig['key']}: an image did not load"
    assert all(state["images"])
    found = {t["key"]: t for t in state["tables"]}
    for key in tables:
        assert key in found, f"table {key} missing"
        assert found[key]["rows"] > 0 and found[key]["box"][0] > 0 and found[key]["box"][1] > 0, key
    assert state["resources"] == [], f"the page fetched {state['resources']}"
    severe = [e for e in log if e.get("level") == "SEVERE"]
    assert not severe, f"browser log: {severe}"
    assert screenshot(browser, f"{name}-report", state["height"]).stat().st_size > 10_000


def test_the_compare_page_shows_one_column_per_design(browser, reports):
    state, log = open_page(browser, reports["compare"])
    columns = browser.execute_script(
        "return [...document.querySelectorAll('#tab-comparison th[data-design]')].map(th => th.textContent);")
    assert columns == ["run", "run (2)"]
    best = browser.execute_script("return document.querySelectorAll('#tab-comparison td[data-best]').length;")
    assert best >= 20  # a run against itself: both cells of every ranked row
    assert not [e for e in log if e.get("level") == "SEVERE"]


def test_the_log_check_sees_a_failed_load(browser, tmp_path):
    """The harness itself: a page with a missing image leaves a SEVERE entry and an image that did not load."""
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><body><img src="missing.png" alt="x"></body></html>')
    state, log = open_page(browser, page)
    assert state["images"] == [False]
    assert any(e.get("level") == "SEVERE" for e in log)
