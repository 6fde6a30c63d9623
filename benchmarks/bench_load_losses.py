"""Speed of the full plant with the load line's losses (issue 19, item 6). Runs in about ten seconds.

    python benchmarks/bench_load_losses.py

The full rig (omara-rig) from its preset start, 2 s simulated at the preset command, wall time per simulated
second: the median of 5 runs after a warm-up (numba's cache warm), for the lossless line (today's model), line
friction steady and frequency-dependent (the goal's case), the segmented line, accumulator ports, and friction
with ports. Goal: the plant with friction within 1.5x of the lossless line. The steps taken per simulated second
say where the time goes.
"""

from __future__ import annotations

import statistics
import time

from pwmctl.params import preset
from pwmctl.rig import plant

GOAL = 1.5
DURATION_S = 2.0
CASES = (
    ("lossless (today)", {}),
    ("line friction, steady", {"line_friction": 1}),
    ("line friction, + frequency-dependent", {"line_friction": 2}),
    ("friction, 4 segments", {"line_friction": 2, "line_segments": 4}),
    ("friction, 8 segments", {"line_friction": 2, "line_segments": 8}),
    ("accumulator ports", {"accumulator_ports": 1}),
    ("friction and ports", {"line_friction": 2, "accumulator_ports": 1}),
)


def main() -> None:
    rig = preset("omara-rig")
    base = None
    for label, changes in CASES:
        params = plant.with_group(rig, "load", **changes) if changes else rig
        plant.simulate_full(params, 0.05)  # warm-up
        times, steps = [], 0
        for _ in range(5):
            t0 = time.perf_counter()
            tr = plant.simulate_full(params, DURATION_S)
            times.append(time.perf_counter() - t0)
            steps = len(tr.t)
        per_second = statistics.median(times) / DURATION_S
        base = per_second if base is None else base
        ratio = per_second / base
        verdict = "" if not changes else f"; {ratio:.2f}x the lossless ({'met' if ratio <= GOAL else 'MISSED'})"
        print(f"{label:38s} {per_second * 1e3:7.1f} ms per simulated second, {steps / DURATION_S:8.0f} steps/s, "
              f"ripple {tr.summary()['load_flow_ripple_lpm']:.4f} L/min{verdict}")
    print(f"goal: within {GOAL:g}x of the lossless line's wall time per simulated second")


if __name__ == "__main__":
    main()
