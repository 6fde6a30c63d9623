"""Speed of the whole identification of the default rig preset (issue 4). Prints the wall time per stage.

    python benchmarks/bench_identify.py
"""

from __future__ import annotations

import time

import numba

from pwmctl.identify.pipeline import identify
from pwmctl.params import preset


def main() -> None:
    numba.set_num_threads(1)
    identify(preset("omara-rig"), frequencies=(0.5, 1.0, 2.0), static_factors=(3.5,), needle_areas=(0.8e-6,),
             schedule_factors=(3.5,), step_factors=(3.5,), step_amplitudes=(1e-4,), prbs_seconds=1.0)  # warm up
    marks: dict[str, float] = {}
    start = time.perf_counter()

    def progress(stage: str, done: int, total: int) -> None:
        marks[stage] = time.perf_counter() - start

    result = identify(preset("omara-rig"), progress=progress)
    total = time.perf_counter() - start
    previous = 0.0
    for stage, t in marks.items():
        print(f"{stage:<14} ends at {t:6.2f} s ({t - previous:5.2f} s)")
        previous = t
    print(f"whole identification: {total:.1f} s of wall time on one core (target 30 s, {30 / total:.1f}x inside); "
          f"validation fit {result.validation['fit_percent']:.1f} %")


if __name__ == "__main__":
    main()
