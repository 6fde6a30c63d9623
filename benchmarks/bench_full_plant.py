"""Speed of the full plant (issue 3) beside the thesis model. Prints its figures; runs in a few seconds.

    python benchmarks/bench_full_plant.py

One simulated second on one core, at the default tolerance, for the thesis model (omara1992), then the
omara-rig plant with each extension alone and with all of them (sleeve servo, accumulator and needle-valve
load line with inertance, pump drive).
"""

from __future__ import annotations

import dataclasses
import time

import numba

from pwmctl.params import preset
from pwmctl.rig.plant import Hold, run_full
from pwmctl.valve.simulate import simulate


def best(fn, repeats: int = 7) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    numba.set_num_threads(1)
    thesis = preset("omara1992")
    simulate(thesis, 0.05)
    t_thesis = best(lambda: simulate(thesis, 1.0))
    print(f"thesis model (omara1992), 1 simulated s: {t_thesis * 1e3:.2f} ms -> {1 / t_thesis:.0f}x real time")
    rig = preset("omara-rig")
    variants = {
        "rig, thesis parts only": dataclasses.replace(rig, sleeve=None, load=None, drive=None),
        "rig + pump drive": dataclasses.replace(rig, sleeve=None, load=None),
        "rig + sleeve servo": dataclasses.replace(rig, load=None, drive=None),
        "rig + load line": dataclasses.replace(rig, sleeve=None, drive=None),
        "rig, every extension": rig,
    }
    for name, params in variants.items():
        run_full(params, [Hold(0.05)])
        t = best(lambda p=params: run_full(p, [Hold(1.0)]))
        note = " (target 100x, goal 500x)" if params is rig else ""
        print(f"{name:<24} 1 simulated s: {t * 1e3:6.2f} ms -> {1 / t:5.0f}x real time, "
              f"{t / t_thesis:.1f}x the thesis model's time{note}")


if __name__ == "__main__":
    main()
