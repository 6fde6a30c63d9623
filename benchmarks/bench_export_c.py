"""Speed of the exported C step, per controller kind (issue 7). Prints its figures and ratios; runs in seconds.

    python benchmarks/bench_export_c.py [--passes 200]

Each kind is compiled as the tests prove it (gcc -std=c99 -Wall -Wextra -Werror -O2) into the replay harness, which
times every call of ``pwmctl_ctrl_step`` with clock_gettime on the inputs that the Python controller saw in a
closed-loop run against the switched plant (sensor-dropout.toml: a PI on an estimator with both channels, with a
dropout and outliers, and the gain-scheduled PI on the raw meter through the same run; setpoint-step-mpc.toml: the
MPC on a flow-only estimator). The MPC is also timed on open-loop inputs that keep its constraints active (ten
stress sequences of pwmctl.export.verify, one after the other), and so is a slow-rate tuning (0.05 m/s, N = 80) on
which qrqp often fails and the dense solver of controllers/qp.py takes the step. The NMPC (setpoint-step-nmpc.toml,
on the flow meter with its own EKF) is timed on its closed-loop inputs and on the ten stress sequences, and beside
it the Python step on the same inputs (in-process, one pass): the ratio is what the export buys. Each sequence is
replayed ``--passes`` times from the initial state. The median is over all calls; the slowest step is the step of
the sequence whose median over the passes is largest (the code's own worst case, repeatable from run to run); p99.9
and the worst single call include the machine's interruptions, which land on random passes and steps. About 20 ns
of each figure is the clock's own.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from controllers.base import block_from_dict
from pwmctl.closedloop.runner import run_scenario
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.export.c import generate_c
from pwmctl.export.harness import build_harness
from pwmctl.export.verify import pid_of, replayed_parts, stress_inputs

SCENARIOS = Path(__file__).parents[1] / "scenarios"
#: Per-step goals [s]; the NMPC's is issue 15's Python budget (median 2 ms of the 16.7 ms sample).
GOALS = {"pi": 1e-6, "pid": 1e-6, "scheduled": 2e-6, "kalman": 5e-6, "mpc": 100e-6, "nmpc": 2e-3}


def cases() -> list[tuple[str, str, object, np.ndarray]]:
    """(label, goal kind, block, input rows) for every kind."""
    out = []
    dropout = run_scenario(load_scenario(SCENARIOS / "sensor-dropout.toml"))
    py = replayed_parts(dropout)
    f = dropout.controller_file
    law = block_from_dict(f["params"]["law"])
    out.append(("PI (law alone)", "pi", law, py["law"][0]))
    out.append(("PID (law alone)", "pid", block_from_dict(pid_of(f["params"]["law"])), py["law"][0]))
    scheduled = dataclasses.replace(dropout.scenario, controller=dataclasses.replace(
        dropout.scenario.controller, kind="scheduled-pi", feedback="measurement"))
    run = run_scenario(scheduled)
    out.append(("scheduled PI, raw meter", "scheduled", block_from_dict(run.controller_file),
                replayed_parts(run)["controller"][0]))
    out.append(("Kalman, flow + pressure", "kalman", block_from_dict(f["params"]["estimator"]), py["estimator"][0]))
    out.append(("PI on the estimator", "kalman", block_from_dict(f), py["controller"][0]))
    mpc_run = run_scenario(load_scenario(SCENARIOS / "setpoint-step-mpc.toml"))
    py = replayed_parts(mpc_run)
    f = mpc_run.controller_file
    mpc = block_from_dict(f["params"]["law"])
    out.append(("Kalman, flow only", "kalman", block_from_dict(f["params"]["estimator"]), py["estimator"][0]))
    out.append(("MPC (law alone), closed loop", "mpc", mpc, py["law"][0]))
    stress = np.concatenate([stress_inputs(mpc.model.flow0, 8e6, seed=seed) for seed in range(10)])
    out.append(("MPC, constraints active", "mpc", mpc, stress))
    slow = {"kind": "mpc", "params": {**f["params"]["law"]["params"], "rate_limit": 0.05, "horizon": 80,
                                      "move_weight": 0.01, "reference_time_constant": 0.0}}
    out.append(("MPC slow rate (dense QP), stress", "mpc", block_from_dict(slow), stress))
    out.append(("MPC on the estimator", "mpc", block_from_dict(f), py["controller"][0]))
    nmpc_run = run_scenario(load_scenario(SCENARIOS / "setpoint-step-nmpc.toml"))
    nmpc = block_from_dict(nmpc_run.controller_file)
    out.append(("NMPC, closed loop", "nmpc", nmpc, replayed_parts(nmpc_run)["controller"][0]))
    out.append(("NMPC, stress", "nmpc", nmpc, np.concatenate(
        [stress_inputs(nmpc.model.flow0, 8e6, seed=seed) for seed in range(10)])))
    return out


def python_median(block: object, inputs: np.ndarray) -> float:
    """Median time [s] of the Python step on ``inputs`` (a fresh twin of ``block``, one pass)."""
    twin = block_from_dict(block.to_dict())
    times = []
    for u, flow, pressure in inputs:
        t = time.perf_counter()
        twin.step(u, [flow, pressure])
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--passes", type=int, default=100)
    args = parser.parse_args()
    t0 = time.perf_counter()
    rows = cases()
    print(f"compiled C step, gcc -std=c99 -O2, {args.passes} passes of each sequence, one core "
          f"(runs and designs took {time.perf_counter() - t0:.1f} s)")
    print(f"{'kind':32s} {'steps':>6s} {'median':>9s} {'slowest':>9s} {'p99.9':>9s} {'worst':>9s} {'goal':>7s} "
          f"{'slowest/goal':>12s}")
    with tempfile.TemporaryDirectory() as tmp:
        for i, (label, goal_kind, block, inputs) in enumerate(rows):
            harness = build_harness(generate_c(block), Path(tmp) / str(i))
            times = harness.time_steps(inputs, args.passes)
            median, p999, worst = np.median(times), np.quantile(times, 0.999), times.max()
            slowest = np.median(times, axis=0).max()  # the slowest step, each step's median over the passes
            goal = GOALS[goal_kind]
            print(f"{label:32s} {inputs.shape[0]:6d} {median * 1e6:7.3f}us {slowest * 1e6:7.3f}us "
                  f"{p999 * 1e6:7.3f}us {worst * 1e6:7.2f}us {goal * 1e6:5.0f}us {slowest / goal:12.3f}")
            if goal_kind == "nmpc":
                py = python_median(block, inputs)
                print(f"{'':32s} the Python step on the same inputs: median {py * 1e6:7.1f}us, "
                      f"{py / median:.0f}x the C's")
    print("median: of all calls; slowest: the slowest step of the sequence (its median over the passes: the "
          "worst case of the code,\nrepeatable); p99.9 and worst: of all calls, the machine's interruptions "
          "included (scattered over passes and steps)")


if __name__ == "__main__":
    main()
