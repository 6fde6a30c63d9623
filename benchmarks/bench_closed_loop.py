"""Speed of the closed loop (issue 5). Prints its figures and ratios; runs in a few seconds.

    python benchmarks/bench_closed_loop.py

A 2 s closed-loop run of setpoint-step.toml against the full switched plant, for each controller on the
estimate, beside the plant alone driven by the same commands (the baseline, measured in the same run). The
design (tuning) and the periodic initial state are timed apart: they happen once per run, before t = 0.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from pwmctl.closedloop.loop import run_loop
from pwmctl.closedloop.runner import design_controller, initial_point
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.rig import kernel
from pwmctl.rig.plant import plant_constants

SCENARIO = Path(__file__).parents[1] / "scenarios" / "setpoint-step.toml"
DURATION = 2.0


def best_of(fn, repeats: int = 5) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> None:
    base = load_scenario(SCENARIO)
    base = dataclasses.replace(base, duration=DURATION)
    print(f"closed loop, {DURATION:g} s simulated, {SCENARIO.name}, full switched plant, one core (best of 5)")
    for kind in ("pi", "pid", "mpc"):
        s = dataclasses.replace(base, controller=dataclasses.replace(base.controller, kind=kind))
        t_design, design = best_of(lambda s=s: design_controller(s), 1)
        t_init, point = best_of(lambda d=design, s=s: initial_point(s, d.model), 1)

        def loop(design=design, point=point, s=s):
            design.controller.reset(point.command, [point.load_flow, float("nan")])
            return run_loop(point.params, design.controller, s.reference.value, s.duration, state=point.state,
                            command=point.command, flow_sensor=s.flow_sensor, pressure_sensor=s.pressure_sensor,
                            seed=s.seed)

        loop()  # compile and warm
        t_loop, result = best_of(loop)
        commands = result.samples["command"][:-1]
        k = plant_constants(point.params)
        held = np.ascontiguousarray(commands)
        t_plant, _ = best_of(lambda st=point.state, u=held, k=k: kernel.run_cycles(st, u, k, 1e-2, 1.0, 10**8))
        solve = result.samples["solve_time"]
        solve = solve[np.isfinite(solve)]
        line = (f"  {kind:4s} on the estimate: {t_loop * 1e3:6.1f} ms = {DURATION / t_loop:5.1f}x real time "
                f"(goal 10x); plant alone {t_plant * 1e3:5.1f} ms ({DURATION / t_plant:5.0f}x), loop overhead "
                f"{(t_loop - t_plant) / len(commands) * 1e6:5.0f} us per sample; design {t_design:.2f} s, "
                f"initial state {t_init:.2f} s")
        print(line)
        if solve.size:
            print(f"       MPC solve per step: median {np.median(solve) * 1e6:.1f} us (goal < 1000 us), "
                  f"max {solve.max() * 1e6:.1f} us over {solve.size} steps")


if __name__ == "__main__":
    main()
