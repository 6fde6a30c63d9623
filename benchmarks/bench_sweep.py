"""Speed of sweeps (issue 6): the setpoint-step Monte Carlo, in this process, on local processes, on Dask.

    python benchmarks/bench_sweep.py              # quick: the first 24 runs on each executor (about a minute)
    python benchmarks/bench_sweep.py --runs 200   # the full 200-run Monte Carlo: within 2 minutes?

Runs ``scenarios/monte-carlo-robustness.toml`` (PI on the estimate, one nominal design, 3 s closed loops on the
full switched plant) serially (the baseline, measured in the same run), on a pool of local processes and on a
local Dask cluster on the loopback interface, and prints runs per second and the ratios. The serial baseline
takes at most ``--serial-runs`` runs (default 24): the runs/s of the other executors are over all ``--runs``.
A run's time is mostly the periodic initial state (Newton shooting on the full plant), which varies from 0.3 s
to 15 s between drawn plants, so runs/s depends on which runs are in the set.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from pwmctl.closedloop.executors import run_sweep
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.closedloop.sweep import TIMING_METRICS
from pwmctl.closedloop.sweep_result import SweepResult

SCENARIO = Path(__file__).parents[1] / "scenarios" / "monte-carlo-robustness.toml"
LIMIT_S = 120.0


def with_runs(scenario, runs: int):
    return dataclasses.replace(scenario, sweep=dataclasses.replace(scenario.sweep, runs=runs))


def line(label: str, r: SweepResult) -> float:
    rate = r.completed / r.wall_time_s
    times = np.array(r.run_wall_times_s)
    print(f"  {label:<28s} {r.completed:4d} runs ({r.failed} failed) in {r.wall_time_s:6.1f} s = {rate:5.2f} runs/s"
          f"  (per run: median {np.median(times):.2f} s, max {times.max():.1f} s; design before: "
          f"{r.design_time_s:.2f} s)")
    return rate


def comparable(rows):
    return [{**row, "metrics": {k: v for k, v in row["metrics"].items() if k not in TIMING_METRICS}} for row in rows]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=24, help="runs on local processes and on Dask (default 24)")
    parser.add_argument("--serial-runs", type=int, default=24, help="runs of the serial baseline (default 24)")
    parser.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)),
                        help="local processes and Dask workers (default: the cores)")
    args = parser.parse_args()
    base = load_scenario(SCENARIO)
    n_serial = min(args.serial_runs, args.runs)
    print(f"sweep: {SCENARIO.name}, Monte Carlo, {args.runs} runs ({n_serial} serial), {args.workers} workers, "
          f"{os.cpu_count()} cores")

    serial = run_sweep(with_runs(base, n_serial), workers=1)
    r_serial = line("serial (this process)", serial)

    local = run_sweep(with_runs(base, args.runs), workers=args.workers)
    r_local = line(f"local processes ({args.workers})", local)

    r_dask = None
    try:
        from distributed import LocalCluster
    except ImportError:
        print("  dask: not installed (pip install 'pwmctl[dask]')")
    else:
        t0 = time.perf_counter()
        with LocalCluster(host="127.0.0.1", n_workers=args.workers, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster:
            t_cluster = time.perf_counter() - t0
            dask = run_sweep(with_runs(base, args.runs), scheduler=cluster.scheduler_address)
        r_dask = line(f"dask, loopback ({args.workers})", dask)
        print(f"  (the Dask cluster took {t_cluster:.1f} s to start, not counted)")
        same = comparable(dask.rows) == comparable(local.rows)
        print(f"  Dask rows == local rows, run for run: {'yes' if same else 'NO'}")
    same = comparable(local.rows[:n_serial]) == comparable(serial.rows)
    print(f"  local rows == serial rows, run for run: {'yes' if same else 'NO'}")

    note = "" if n_serial == args.runs else f" (serial over its {n_serial} runs: not the same set)"
    print(f"ratios, runs/s: local processes / serial {r_local / r_serial:.2f}x" +
          (f", Dask / local processes {r_dask / r_local:.2f}x, Dask / serial {r_dask / r_serial:.2f}x"
           if r_dask else "") + note)
    speedups = [f"local processes {sum(local.run_wall_times_s) / local.wall_time_s:.2f}x"]
    if r_dask:
        speedups.append(f"Dask {sum(dask.run_wall_times_s) / dask.wall_time_s:.2f}x")
    print("parallel speed-up on the same runs (the runs' own times, summed, over the wall time): "
          + ", ".join(speedups) + f" on {args.workers} workers")
    if args.runs >= 200:
        for label, r in (("local processes", local),) + ((("Dask", dask),) if r_dask else ()):
            total = r.design_time_s + r.wall_time_s
            verdict = "yes" if total <= LIMIT_S and r.completed == r.requested else "NO"
            print(f"{args.runs}-run Monte Carlo on {label}: {total:.1f} s (design {r.design_time_s:.1f} s + runs "
                  f"{r.wall_time_s:.1f} s); within {LIMIT_S / 60:g} minutes: {verdict}")


if __name__ == "__main__":  # workers start from a fresh interpreter (forkserver): guard the script's code
    main()
