"""pwmctl tune in headless Chromium: the command's page, a control moved, a bad value refused, a switched-plant run
overlaid, the design saved and loaded back. The ``browser`` fixture is in ``conftest.py``."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from controllers.base import load_controller
from pwmctl.closedloop.scenario_file import load_scenario

ROOT = Path(__file__).parents[1]
ARTIFACTS = Path(__file__).parent / "artifacts"

# Bokeh draws its widgets inside shadow roots: find a button by its label through them, and click it.
CLICK = """
const find = (root, text) => {
  for (const el of root.querySelectorAll('*')) {
    if (el.tagName === 'BUTTON' && el.textContent.includes(text)) return el;
    if (el.shadowRoot) { const f = find(el.shadowRoot, text); if (f) return f; }
  }
  return null;
};
const b = find(document, arguments[0]);
if (b) b.click();
return b !== null;
"""
READY = ("const d = window.Bokeh && Bokeh.documents[0]; "
         "return Boolean(d && d.get_model_by_name('margins') && d.get_model_by_name('bode').data.mag);")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def served(tmp_path):
    port = _free_port()
    out = tmp_path / "tuned"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "pwmctl", "tune", "setpoint-step", "--port", str(port), "--out",
                             str(out)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()  # the URL, once it listens
        assert f"http://127.0.0.1:{port}/" in line, (line, proc.poll())
        yield f"http://127.0.0.1:{port}/", out, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _wait(driver, script, *args, timeout=30.0, what=""):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = driver.execute_script(script, *args)
        if value:
            return value
        time.sleep(0.1)
    pytest.fail(f"timed out after {timeout:g} s waiting for {what or script}")


def _text(driver, name):
    return driver.execute_script("const d = Bokeh.documents[0]; return d.get_model_by_name(arguments[0]).text;",
                                 name)


def _first_magnitude(driver):
    return driver.execute_script("return Bokeh.documents[0].get_model_by_name('bode').data.mag[20];")


def test_tune_moves_a_control_runs_and_saves(browser, served):
    url, out, proc = served
    browser.get(url)
    _wait(browser, READY, what="the page's document")
    _wait(browser, "return Bokeh.documents[0].get_model_by_name('bode').data.mag.length > 100;", what="the Bode")
    for name in ("nyquist", "locus", "step"):
        n = browser.execute_script(f"return Object.values(Bokeh.documents[0].get_model_by_name('{name}').data)[0]"
                                   ".length;")
        assert n > 0, name
    margins, magnitude = _text(browser, "margins"), _first_magnitude(browser)
    assert "phase margin" in margins and "Ms = max |S|" in margins

    set_value = "Bokeh.documents[0].get_model_by_name(arguments[0]).value = arguments[1];"
    browser.execute_script(set_value, "tuning.max_sensitivity", 1.8)
    _wait(browser, "return Bokeh.documents[0].get_model_by_name('margins').text !== arguments[0];", margins,
          what="the margins to change")
    assert _first_magnitude(browser) != magnitude  # the Bode redrawn with the new design
    changed = _text(browser, "margins")

    browser.execute_script(set_value, "tuning.max_sensitivity", 0.5)  # refused: a message, the design kept
    _wait(browser, "return Bokeh.documents[0].get_model_by_name('message').text.includes('must be a number');",
          what="the refusal")
    assert "(1, 4]" in _text(browser, "message") and _text(browser, "margins") == changed
    browser.execute_script(set_value, "tuning.max_sensitivity", 1.8)
    _wait(browser, "return Bokeh.documents[0].get_model_by_name('message').text === '';", what="the message cleared")

    assert browser.execute_script(CLICK, "Run on the switched plant")
    _wait(browser, "return Bokeh.documents[0].get_model_by_name('runs').data.xs.length === 1;", timeout=60,
          what="the run's overlay")
    assert "done" in _text(browser, "progress") and "overshoot" in _text(browser, "run_info")
    n = browser.execute_script("return Bokeh.documents[0].get_model_by_name('runs').data.ys[0].length;")
    assert n > 100

    assert browser.execute_script(CLICK, "Save controller.json")
    _wait(browser, "return Bokeh.documents[0].get_model_by_name('saved').text.includes('data-saved');", what="the save")
    block = load_controller(out / "controller.json")
    assert block.sample_time > 0
    assert load_scenario(out / "scenario.toml").controller.tuning.max_sensitivity == 1.8

    # the MPC: its weights are controls too, and the PI's are greyed
    before = _text(browser, "margins")
    browser.execute_script(set_value, "kind", "mpc")
    _wait(browser, "return Bokeh.documents[0].get_model_by_name('margins').text.includes('(mpc');", what="the MPC")
    assert browser.execute_script("return Bokeh.documents[0].get_model_by_name('tuning.max_sensitivity').disabled;")
    mpc = _text(browser, "margins")
    assert mpc != before
    browser.execute_script(set_value, "mpc.move_weight", 0.5)
    _wait(browser, "return Bokeh.documents[0].get_model_by_name('margins').text !== arguments[0];", mpc,
          what="the MPC's margins to change with its move weight")

    ARTIFACTS.mkdir(exist_ok=True)
    browser.save_screenshot(str(ARTIFACTS / "tune.png"))
    severe = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not severe, severe
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=20) == 130
    assert "Traceback" not in proc.stderr.read()
