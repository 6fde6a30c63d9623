"""Speed of one calibration to a record (issue 16, item 6: four parameters within 5 minutes on this machine).

    python benchmarks/bench_calibrate.py [--record-s 40] [--params a,b,c,d] [--prbs-mm 0.5] [--workers 2] [--progress]

The record: omara-rig with each parameter 12 % off, a PRBS of 0.5 mm about 8 L/min (at 1 mm the load line rings:
see :func:`pwmctl.identify.calibration.load_line_ringing`), a 100 Hz meter with its noise
doubled and 5 % of its samples missing. Prints the wall time, the simulations, the time per simulation and what
the fit found. The four: the precharge, the needle, the bulk modulus and the end accumulator's precharge (at
8 L/min their standard errors at omara-rig are 3.2, 0.23, 0.44 and 1.5 %, |correlation| at most 0.92; the sleeve
servo's frequency, the issue's fourth, moves the meter's flow by 0.1 mL/min per 1 % and is flagged).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from pwmctl.identify.calibration import calibrate_to_record
from pwmctl.params import LPM, iter_parameters, preset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from study_calibration import perturbed_record, prbs_history  # noqa: E402

FOUR = "load.precharge_pressure_bar,load.needle_valve_area_mm2,circuit.bulk_modulus_bar,load.end_precharge_pressure_bar"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--record-s", type=float, default=40.0)
    parser.add_argument("--params", default=FOUR)
    parser.add_argument("--prbs-mm", type=float, default=0.5)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--progress", action="store_true")
    args = parser.parse_args()
    names = args.params.split(",")
    nominal = {n: v for n, v, *_ in iter_parameters(preset("omara-rig"))}
    truth = {n: nominal[n] * (1.12 if i % 2 else 0.88) for i, n in enumerate(names)}
    record, meter = perturbed_record(truth, prbs_history(8.0, args.record_s, args.prbs_mm), seed=1)
    start = time.perf_counter()
    result = calibrate_to_record(preset("omara-rig"), record, names, flow_sensor=meter, workers=args.workers,
                                 progress=print if args.progress else None)
    wall = time.perf_counter() - start
    for i, n in enumerate(names):
        z = (result.fitted[i] - truth[n]) / result.standard_errors[i]
        print(f"{n:<32} truth {truth[n]:<10.5g} fitted {result.fitted[i]:<10.5g} +- {result.standard_errors[i]:.3g} "
              f"({z:+.2f} SE){'  unidentifiable: ' + result.unidentifiable[n] if n in result.unidentifiable else ''}")
    print(f"{len(names)} parameters on a {record.duration:.0f} s record ({int(np.isfinite(record.flow).sum())} flow "
          f"samples): {wall:.0f} s of wall time ({300 / wall:.1f}x inside the 5 minutes), {result.evaluations} "
          f"evaluations, {result.simulations} simulations ({wall / result.simulations:.2f} s each, {args.workers} "
          f"workers); residual {result.residual_rms / LPM:.4f} L/min against the meter's "
          f"{result.meter_noise / LPM:.4f}; the load line rings over {result.ringing_seconds:.1f} s (ripple up to "
          f"{result.ringing_ratio:.1f}x the periodic state's)")


if __name__ == "__main__":
    main()
