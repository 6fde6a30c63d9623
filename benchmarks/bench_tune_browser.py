"""What a user of ``pwmctl tune`` feels: a control moved in the browser until the page shows the new design.

    python benchmarks/bench_tune_browser.py [--changes 15]

Starts ``pwmctl tune setpoint-step`` as its own process, opens the page in headless Chromium (Debian's
``/usr/bin/chromium`` and ``chromedriver``, as the browser tests), and sets Ms to a new value each time: the time
from the value set in the page to the new margins and Bode data arriving in the page's document (the websocket
both ways, the server's re-tune, analysis and figure data), measured in the browser (``performance.now``), and
the next animation frame after it (BokehJS has drawn). Goal: 0.3 s (issue 18, item 4). Runs in about 20 s.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).parents[1]
GOAL_S = 0.3
MEASURE = """
const [value, done] = [arguments[0], arguments[arguments.length - 1]];
const d = Bokeh.documents[0];
const before = d.get_model_by_name('margins').text;
const t0 = performance.now();
d.get_model_by_name('tuning.max_sensitivity').value = value;
const poll = () => {
  if (d.get_model_by_name('margins').text !== before) {
    const arrived = performance.now();
    requestAnimationFrame(() => done([arrived - t0, performance.now() - t0]));
  } else if (performance.now() - t0 > 20000) {
    done([NaN, NaN]);
  } else {
    setTimeout(poll, 2);
  }
};
poll();
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--changes", type=int, default=15)
    args = parser.parse_args()
    from selenium import webdriver

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tempfile.mkdtemp(prefix="pwmctl-bench-tune-")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "pwmctl", "tune", "setpoint-step", "--port", str(port), "--out",
                             out], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    options = webdriver.ChromeOptions()
    options.binary_location = "/usr/bin/chromium"
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 f"--user-data-dir={tempfile.mkdtemp(prefix='pwmctl-chromium-')}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=webdriver.ChromeService(executable_path="/usr/bin/chromedriver"),
                              options=options)
    try:
        proc.stdout.readline()  # the URL, once it listens
        driver.get(f"http://127.0.0.1:{port}/")
        end = time.monotonic() + 60
        while not driver.execute_script("const d = window.Bokeh && Bokeh.documents[0]; "
                                        "return Boolean(d && d.get_model_by_name('margins') && "
                                        "d.get_model_by_name('margins').text);"):
            if time.monotonic() > end:
                raise SystemExit("the page did not come up within 60 s")
            time.sleep(0.1)
        driver.set_script_timeout(30)
        arrived, drawn = [], []
        for k in range(args.changes + 1):
            a, b = driver.execute_async_script(MEASURE, round(1.3 + 0.05 * (k % 12), 3))
            if k:  # the first change warms the server's caches
                arrived.append(a / 1e3)
                drawn.append(b / 1e3)
        med_a, med_b = statistics.median(arrived), statistics.median(drawn)
        print(f"control change to new margins in the page, median of {len(arrived)}: {med_a:.3f} s "
              f"(max {max(arrived):.3f} s); drawn by the next frame: {med_b:.3f} s; goal {GOAL_S} s: "
              f"{'met' if med_b <= GOAL_S else 'not met'} ({med_b / GOAL_S:.2f}x the goal)")
    finally:
        driver.quit()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)


if __name__ == "__main__":
    main()
