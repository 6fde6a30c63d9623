"""Speed of ``pwmctl tune`` (issue 18, item 4). Prints its figures against the goals; runs in about half a minute.

    python benchmarks/bench_tune.py

In-process, the page's model layer (:class:`pwmctl.reports.tune.Tuner`), no browser:

* a control change: re-tune the PI on the identified model, analyse its loop and compute every figure's data
  (Bode, Nyquist, root locus, linear step, margins), the median over 20 changes of Ms; goal 0.3 s. Split into
  the design (``design_controller``) and the analysis with the views, so that a miss says where the time goes.
* a switched-plant check of setpoint-step's 3 s (the Run button: the full plant with the scenario's
  disturbances, from the settled initial point that the page finds once), the median of 3 after one warm-up run
  (which compiles nothing when numba's cache is warm, and finds the initial point); goal 3 s.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from pwmctl.closedloop.builtin import builtin_scenario
from pwmctl.closedloop.loop_analysis import analyze_loop
from pwmctl.closedloop.runner import design_controller
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.reports.tune import Candidate, Tuner

CHANGE_GOAL_S = 0.3
RUN_GOAL_S = 3.0


def main() -> None:
    tuner = Tuner(load_scenario(builtin_scenario("setpoint-step")))
    values = tuner.initial_values()
    first = tuner.evaluate(values)
    assert isinstance(first, Candidate), first
    totals, designs, analyses = [], [], []
    for ms in np.linspace(1.2, 2.2, 20):
        t0 = time.perf_counter()
        c = tuner.evaluate({**values, "tuning.max_sensitivity": round(float(ms), 3)})
        totals.append(time.perf_counter() - t0)
        assert isinstance(c, Candidate), c
        t0 = time.perf_counter()
        d = design_controller(c.scenario, model=tuner.model)
        t1 = time.perf_counter()
        a = analyze_loop(d.controller, tuner.model, sensor_time_constant=tuner.sensor_time_constant,
                         encirclements=False)
        tuner.views(a)
        t2 = time.perf_counter()
        designs.append(t1 - t0)
        analyses.append(t2 - t1)
    med = statistics.median(totals)
    print(f"control change (re-tune + analysis + figures' data), median of 20: {med:.3f} s "
          f"(goal {CHANGE_GOAL_S:g} s: {'met' if med <= CHANGE_GOAL_S else 'MISSED'}); "
          f"of it the design {statistics.median(designs):.3f} s, the analysis and views "
          f"{statistics.median(analyses):.3f} s; min {min(totals):.3f} s, max {max(totals):.3f} s")

    t0 = time.perf_counter()
    tuner.run(first)
    warm = time.perf_counter() - t0
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        overlay = tuner.run(first)
        runs.append(time.perf_counter() - t0)
    med = statistics.median(runs)
    print(f"switched-plant check of setpoint-step ({tuner.scenario.duration:g} s simulated), median of 3: "
          f"{med:.3f} s (goal {RUN_GOAL_S:g} s: {'met' if med <= RUN_GOAL_S else 'MISSED'}); the first run, which "
          f"also finds the initial point: {warm:.3f} s; overshoot {overlay.metrics['overshoot_pct']:.1f} %")


if __name__ == "__main__":
    main()
