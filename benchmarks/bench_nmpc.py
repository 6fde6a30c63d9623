"""The NMPC's sample budget and the physical limit's solve (issue 15). Prints figures and ratios; runs in seconds.

    python benchmarks/bench_nmpc.py

1. One NMPC step (EKF, target, the real-time iteration's QP, line search), timed inside the closed loop of
   setpoint-step-nmpc.toml and load-disturbance-nmpc.toml against the full switched plant, three runs each: the
   best run's median, and the largest step and 99th percentile of all three, against the 2 ms / 10 ms budget at
   the 16.7 ms sample. Once with the compiled casadi functions (the default),
   once in casadi's virtual machine (PWMCTL_COMPILE=0, in a child process), and the ratio.
2. Building the controller with an empty compile cache (the first run on a machine: generate and compile) and
   with a warm one (load the library).
3. The physical limit of setpoint-step and load-disturbance: the IPOPT solve and the whole computation
   (periodic searches for the target commands, optimization, replay on the switched plant).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCENARIOS = Path(__file__).parents[1] / "scenarios"
BUDGET_MEDIAN_MS, BUDGET_MAX_MS = 2.0, 10.0


def step_times(compile_: str) -> dict[str, tuple[float, float]]:
    """Median and max step time [ms] of each NMPC scenario, in a child process (its own compile switch)."""
    code = (
        "import json, numpy as np\n"
        "from pwmctl.closedloop.runner import run_scenario\n"
        "from pwmctl.closedloop.scenario_file import load_scenario\n"
        "out = {}\n"
        "for name in ('setpoint-step-nmpc', 'load-disturbance-nmpc'):\n"
        "    runs = []\n"
        "    for _ in range(3):\n"
        f"        r = run_scenario(load_scenario({str(SCENARIOS)!r} + '/' + name + '.toml'))\n"
        "        t = r.loop.samples['solve_time']\n"
        "        runs.append(t[np.isfinite(t)] * 1e3)\n"
        "    out[name] = [min(float(np.median(t)) for t in runs), max(float(np.max(t)) for t in runs),\n"
        "                 max(float(np.percentile(t, 99)) for t in runs)]\n"
        "print(json.dumps(out))\n")
    env = {**os.environ, "PWMCTL_COMPILE": compile_}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return json.loads(run.stdout.splitlines()[-1])


def build_seconds(cache: str) -> float:
    code = ("import time, math\n"
            "t = time.perf_counter()\n"
            "from controllers.nonlinear_model import load_nonlinear_model\n"
            "from controllers.nmpc import NMPCController\n"
            f"m = load_nonlinear_model({str(SCENARIOS / 'models' / 'omara-rig.json')!r})\n"
            "c = NMPCController(m, stroke_min=0.0, stroke_max=m.stroke, rate_limit=0.4, flow_time_constant=0.02,"
            " flow_variance=1e-12)\n"
            "c.reset(m.command0, [m.flow0, math.nan])\n"
            "print(time.perf_counter() - t)\n")
    env = {**os.environ, "PWMCTL_CACHE_DIR": cache}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return float(run.stdout.splitlines()[-1])


def main() -> None:
    print("NMPC step time inside the closed loop (EKF + target + Gauss-Newton + QP), ms; budget median "
          f"{BUDGET_MEDIAN_MS:g}, max {BUDGET_MAX_MS:g}")
    fast, slow = step_times("1"), step_times("0")
    for name in fast:
        f, s = fast[name], slow[name]
        print(f"  {name:24s} compiled: median {f[0]:.2f}, p99 {f[2]:.2f}, max {f[1]:.2f}   "
              f"virtual machine: median {s[0]:.2f}, max {s[1]:.2f}   ratio {s[0] / f[0]:.1f}x   "
              f"{'within' if f[0] <= BUDGET_MEDIAN_MS and f[1] <= BUDGET_MAX_MS else 'OVER'} budget")
    with tempfile.TemporaryDirectory() as cache:
        cold = build_seconds(cache)
        warm = build_seconds(cache)
    print(f"building the NMPC (process start to reset): cold cache {cold:.1f} s (generate + compile), warm "
          f"{warm:.1f} s, ratio {cold / warm:.1f}x")
    from pwmctl.closedloop.limit import compute_limit
    from pwmctl.closedloop.scenario_file import load_scenario

    for name in ("setpoint-step", "load-disturbance"):
        t = time.perf_counter()
        limit = compute_limit(load_scenario(SCENARIOS / f"{name}.toml"))
        whole = time.perf_counter() - t
        e = limit.events[0]
        print(f"physical limit of {name}: IPOPT {e['solve_time_s']:.2f} s ({e['iterations']} iterations, "
              f"{e['solver']}), whole computation {whole:.1f} s")


if __name__ == "__main__":
    main()
