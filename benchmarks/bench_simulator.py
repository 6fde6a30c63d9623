"""Speed of the switched simulator (issue 2). Prints its figures and ratios; runs in well under a minute.

    python benchmarks/bench_simulator.py

1. One simulated second of Eq. 3.22 (60 cycles at 1800 rpm, Fig. 3.3 conditions) with the compiled integrator
   at its default tolerance, on one core: wall time and real-time factor.
2. scipy ``solve_ivp`` (Radau) on the same equations, split at the same breakpoints and check-valve events, at
   the loosest tolerance whose cycle-mean QL/QP is within 0.01 percentage point of the reference; speed-up.
3. A Fig. 3.4 map (21 sleeve positions x 5 load pressures, periodic steady states) on one core and on all.
4. ``pwmctl cycle ... --json`` as a whole process, caches warm.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

import numba
import numpy as np

from pwmctl.params import BAR, preset
from pwmctl.valve.radau import reference_cycle
from pwmctl.valve.simulate import SolverOptions, periodic_steady_state, periodic_sweep, simulate


def best_of(fn, repeats: int) -> tuple[float, float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def main() -> None:
    params = preset("omara1992")
    numba.set_num_threads(1)
    simulate(params, 0.02)  # load compiled code
    periodic_sweep([params])

    # 1. One simulated second.
    fastest, median = best_of(lambda: simulate(params, 1.0), 20)
    print(f"[1] compiled SDIRK, 1 simulated s (60 cycles), default rtol {SolverOptions().rtol:g}: "
          f"median {median * 1e3:.2f} ms, best {fastest * 1e3:.2f} ms -> {1.0 / median:.0f}x real time "
          f"(target 200x = 5 ms, goal 1000x = 1 ms)")

    # 2. Radau at matched accuracy.
    reference = periodic_steady_state(params, SolverOptions(rtol=1e-10, atol=1e-6))
    ours = periodic_steady_state(params)
    print(f"    accuracy: QL/QP {100 * ours.load_flow_ratio:.5f} % vs reference {100 * reference.load_flow_ratio:.5f} "
          f"% (error {100 * abs(ours.load_flow_ratio - reference.load_flow_ratio):.1e} pp)")
    start = reference.pressure_start
    qp = params.circuit.pump_flow
    chosen = None
    for rtol in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7):
        cyc = reference_cycle(params, start, rtol=rtol, atol=1.0)
        error_pp = 100 * abs(cyc.load_flow_ratio(qp) - reference.load_flow_ratio)
        if error_pp <= 0.01:
            chosen = (rtol, error_pp)
            break
    if chosen is None:
        print("[2] Radau did not reach 0.01 pp at rtol >= 1e-7")
        return
    rtol, error_pp = chosen
    cycles = 3
    radau_fastest, radau_median = best_of(
        lambda: [reference_cycle(params, start, rtol=rtol, atol=1.0) for _ in range(cycles)], 3)
    radau_second = radau_median / cycles * 60
    print(f"[2] solve_ivp Radau, split at breakpoints and events, rtol {rtol:g} (QL/QP error {error_pp:.1e} pp): "
          f"{radau_median / cycles * 1e3:.1f} ms per cycle -> {radau_second:.2f} s per simulated second; "
          f"compiled is {radau_second / median:.0f}x faster")

    # 3. Fig. 3.4 map.
    grid = [params.with_operating(sleeve_factor=z * params.geometry.max_sleeve_factor, load_pressure=pl * BAR)
            for pl in (5, 20, 65, 100, 140) for z in np.linspace(0, 1, 21)]
    one, _ = best_of(lambda: periodic_sweep(grid), 5)
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    periodic_sweep(grid)
    every, _ = best_of(lambda: periodic_sweep(grid), 5)
    print(f"[3] Fig. 3.4 map, {len(grid)} periodic steady states: {one * 1e3:.1f} ms on 1 core, {every * 1e3:.1f} ms "
          f"on {numba.config.NUMBA_NUM_THREADS} (target 2 s; {2.0 / one:.0f}x inside it on one core)")

    # 4. Whole process.
    cmd = [sys.executable, "-m", "pwmctl", "cycle", "--sleeve-factor", "3.5", "--load-pressure-bar", "65",
           "--shaft-rpm", "1800", "--json"]
    subprocess.run(cmd, check=True, capture_output=True)
    fastest, median = best_of(lambda: subprocess.run(cmd, check=True, capture_output=True), 5)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import pwmctl.valve.simulate"], check=True)
    imports = time.perf_counter() - t0
    print(f"[4] pwmctl cycle --json, whole process: median {median:.2f} s, best {fastest:.2f} s (target 1.5 s; "
          f"python + imports alone {imports:.2f} s)")


if __name__ == "__main__":
    main()
