"""Speed of the plant's C (issue 17, item 3): wall per simulated second, and the longest one-cycle advance.

    python benchmarks/bench_plant_c.py [--seconds 10] [--repeats 3]

For the thesis model (omara1992) and the rig (omara-rig), a PRBS of 1 mm about the preset's sleeve position is
run from the periodic state, one ``pwmctl_plant_advance`` per PWM cycle (what a real-time target's frame would
do), through the generated C built with the strict flags at -O2 (``pwmctl.export.plant_harness``), and through
the numba kernel driven the same way (:func:`pwmctl.export.plant_harness.kernel_replay`; its Python loop per
call included). Prints the wall time per simulated second (best of the repeats), the real-time factor against
the issue's goal (2000x, under 0.5 ms per simulated second, for the rig on one core), and the longest single
one-cycle call: the budget a real-time target must guarantee.

Then the fixed-step option (the state's ``fixed_step``: steps of T/N without error control, ended early only at
the porting breakpoints and the events), for N = 20, 50 and 100, against the adaptive steps at rtol 1e-6 over
the first 3 s: the largest error of a cycle-mean load flow (relative to the mean flow) and of a cycle-mean load
pressure, the most steps in one cycle, and the wall time; the replay's adaptive rtol 1e-2 beside them.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from pwmctl.export.plant_c import periodic_start, plant_c_sources
from pwmctl.export.plant_harness import build_plant_harness, kernel_replay
from pwmctl.params import MM, preset

#: The issue's goal for the rig on one core [s of wall per simulated second].
GOAL_WALL_PER_SECOND = 0.5e-3


def cycle_rows(params, seconds: float, seed: int = 1) -> np.ndarray:
    """Rows of one PWM cycle each: a PRBS of 1 mm about the preset's sleeve position, switching every 10 cycles."""
    period = params.cycle_period
    n = int(round(seconds / period))
    rng = np.random.default_rng(seed)
    levels = np.repeat(np.where(rng.random(n // 10 + 1) < 0.5, -1.0, 1.0), 10)[:n]
    stroke = params.full_stroke
    command = np.clip(params.sleeve_position + 1.0 * MM * levels, 0.0, stroke)
    t_end = period * np.arange(1, n + 1)
    return np.column_stack([t_end, command, np.full(n, 1e8)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    for name in ("omara1992", "omara-rig"):
        params = preset(name)
        rows = cycle_rows(params, args.seconds)
        x0 = periodic_start(params, float(rows[0, 1]))
        with tempfile.TemporaryDirectory() as tmp:
            harness = build_plant_harness(plant_c_sources(params), tmp)
            runs = [harness.run(x0, rows) for _ in range(args.repeats)]
        c_wall = min(r.seconds for r in runs)
        worst = max(r.worst_call_seconds for r in runs)
        kernel_replay(params, x0, rows[:20])  # compiled before it is timed
        walls = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            kernel_replay(params, x0, rows)
            walls.append(time.perf_counter() - started)
        k_wall = min(walls)
        simulated = float(rows[-1, 0])
        steps = float(runs[0].outputs["steps"].sum())
        per_s = c_wall / simulated
        print(f"{name}: {simulated:g} s simulated in {rows.shape[0]} one-cycle calls, {steps / simulated:.0f} steps "
              f"per simulated second; C {1e3 * per_s:.2f} ms per simulated second ({1 / per_s:.0f}x real time), "
              f"numba kernel {1e3 * k_wall / simulated:.2f} ms ({k_wall / c_wall:.2f}x the C); longest one-cycle "
              f"call {1e6 * worst:.0f} us of a {1e6 * params.cycle_period:.0f} us cycle")
        if name == "omara-rig":
            print(f"  goal: {1e3 * GOAL_WALL_PER_SECOND:g} ms per simulated second (2000x real time): "
                  f"{'met' if per_s <= GOAL_WALL_PER_SECOND else f'not met, {per_s / GOAL_WALL_PER_SECOND:.0f}x over'}")
        with tempfile.TemporaryDirectory() as tmp:
            harness = build_plant_harness(plant_c_sources(params), tmp)
            short = rows[rows[:, 0] <= 3.0 + 1e-9]
            reference = harness.run(x0, short, rtol=1e-6, atol=1e-3)
            flow, pressure = reference.cycles[:, 2], reference.cycles[:, 3]
            settings = [("adaptive, rtol 1e-2", {})] + [(f"fixed T/{n}", {"fixed_step": params.cycle_period / n})
                                                         for n in (20, 50, 100)]
            for label, options in settings:
                run = min((harness.run(x0, short, **options) for _ in range(args.repeats)), key=lambda r: r.seconds)
                m = min(run.cycles.shape[0], flow.size)
                flow_error = np.max(np.abs(run.cycles[:m, 2] - flow[:m])) / np.mean(np.abs(flow))
                pressure_error = np.max(np.abs(run.cycles[:m, 3] - pressure[:m]))
                per = run.seconds / float(short[-1, 0])
                print(f"  {label:<20} cycle-mean flow within {100 * flow_error:.3f} %, load pressure within "
                      f"{pressure_error / 1e5:.3f} bar of rtol 1e-6; at most {run.outputs['steps'].max():.0f} steps "
                      f"in a cycle; {1e3 * per:.2f} ms per simulated second ({1 / per:.0f}x real time), longest "
                      f"call {1e6 * run.worst_call_seconds:.0f} us")


if __name__ == "__main__":
    main()
