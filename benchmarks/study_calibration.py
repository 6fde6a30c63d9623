"""Calibration's coverage over perturbed plants (issue 16, item 6). Takes many minutes: 20 plants of 2 parameters
on 20 s records at 8 L/min took 11 minutes on 2 shared cores (about 32 s a plant); run it in the background.

    nice python benchmarks/study_calibration.py [--plants 20] [--record-s 20] [--params a,b] [--flow-lpm 8]
        [--prbs-mm 0.25]

Each plant draws the parameters (seeded, uniform within +-10-20 % of omara-rig's, either sign) and the sleeve
servo's frequency (perturbed too, not fitted: its effect on the meter's flow is below the noise). Its record is
replayed through the settings calibration was not tuned on: a 100 Hz logger whose first sample is not on a PWM
cycle's start, the meter's noise doubled (0.2 L/min), 5 % of the flow samples missing, the pressure channel with a
drifting offset (not used by calibration), and an operating point of 8 L/min (a PRBS of 0.25 mm about it,
``pwmctl experiment``'s default amplitude, from its planner; the tests use 6 L/min). Calibration starts from
omara-rig itself. Prints, per plant, each parameter's error in standard errors and how long the fitted model's
load line rings, then the fraction of plants whose every parameter is within 2 standard errors, the misses per
parameter, the wall time per calibration, and the fraction among the plants that do not ring. (A PRBS of 1 mm
rings the frictionless line on many plants, and there calibration fails: ``--prbs-mm 1 --flow-lpm 6``.)
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from pwmctl.identify.calibration import calibrate_to_record
from pwmctl.identify.plan import plan_experiments
from pwmctl.identify.record import Record
from pwmctl.params import LPM, MM, preset, with_overrides
from pwmctl.rig.replay import CommandHistory, replay_commands
from pwmctl.rig.sensors import FlowSensorParams, PressureSensorParams

#: What the flow tells (see pwmctl.identify.calibration): the bulk modulus is held at the truth, since with the
#: needle it is one parameter at 6 L/min (|correlation| 1.000), and, on a PRBS small enough not to ring, nearly so
#: at 8 (benchmarks/bench_calibrate.py).
DEFAULT_PARAMS = "load.needle_valve_area_mm2,load.precharge_pressure_bar"


def prbs_history(flow_lpm: float, seconds: float, amplitude_mm: float = 1.0) -> CommandHistory:
    """Return the planner's PRBS command history about ``flow_lpm``, ``amplitude_mm`` either way, cut to ``seconds``."""
    base = preset("omara-rig")
    plan = plan_experiments(base, [flow_lpm * LPM], amplitude=amplitude_mm * MM, step_seconds=5.0, prbs_seconds=seconds,
                            multisine_band_hz=2.0, seed=11)
    prbs = next(e for e in plan.points[0].experiments if e.kind == "prbs")
    columns = prbs.command_columns()
    return CommandHistory(source=prbs.name, time=columns["time_s"], sleeve_command=columns["sleeve_command_mm"] * MM)


def perturbed_record(truth: dict[str, float], history: CommandHistory, seed: int) -> tuple[Record, FlowSensorParams]:
    """Return the record of the plant ``truth`` through the off-tuning settings, and the meter as it is known."""
    params = with_overrides(preset("omara-rig"), truth)
    meter = FlowSensorParams(sample_rate=100.0, noise_std=0.2 * LPM)
    result = replay_commands(params, history, flow_sensor=meter, pressure_sensor=PressureSensorParams(
        sample_rate=100.0), seed=seed)
    m = result.measured
    rng = np.random.default_rng(seed + 1000)
    skip = int(rng.integers(1, 6))  # the logger's first sample is 10-50 ms after a PWM cycle starts
    t = m["time_s"][skip:]
    flow = m["load_flow_measured_lpm"][skip:] * LPM
    flow[rng.random(flow.size) < 0.05] = math.nan
    pressure = m["pump_pressure_measured_bar"][skip:] * 1e5 + 2e5 * (t - t[0]) / (t[-1] - t[0])  # drifting offset
    return Record(source=f"plant {seed}", time=t, command=m["sleeve_command_mm"][skip:] * MM, flow=flow,
                  pressure=pressure), meter


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", type=int, default=20)
    parser.add_argument("--record-s", type=float, default=20.0)
    parser.add_argument("--params", default=DEFAULT_PARAMS)
    parser.add_argument("--flow-lpm", type=float, default=8.0)
    parser.add_argument("--prbs-mm", type=float, default=0.25)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    names = args.params.split(",")
    nominal = {n: v for n, v, *_ in __import__("pwmctl.params", fromlist=["iter_parameters"]).iter_parameters(
        preset("omara-rig"))}
    history = prbs_history(args.flow_lpm, args.record_s, args.prbs_mm)
    inside, started = 0, time.perf_counter()
    misses = dict.fromkeys(names, 0)
    walls = []
    quiet: list[bool] = []  # within 2 SE, for each plant whose fitted model's load line does not ring
    for plant in range(args.plants):
        rng = np.random.default_rng(plant)
        truth = {n: nominal[n] * (1 + rng.choice([-1, 1]) * rng.uniform(0.10, 0.20)) for n in names}
        truth["sleeve.servo_frequency_hz"] = nominal["sleeve.servo_frequency_hz"] * (1 + rng.uniform(-0.2, 0.2))
        record, meter = perturbed_record(truth, history, plant)
        result = calibrate_to_record(preset("omara-rig"), record, names, flow_sensor=meter, workers=args.workers)
        z = (result.fitted - np.array([truth[n] for n in names])) / result.standard_errors
        z_white = (result.fitted - np.array([truth[n] for n in names])) / result.standard_errors_white
        ok = bool(np.all(np.abs(z) <= 2.0))
        inside += ok
        if not result.ringing:
            quiet.append(ok)
        walls.append(result.wall_time)
        for n, zi in zip(names, z, strict=True):
            misses[n] += bool(abs(zi) > 2.0)
        print(f"plant {plant:2d}: " + ", ".join(f"{n.split('.')[-1]} {truth[n]:.4g} -> {v:.4g} ({zi:+.2f} SE, "
                                               f"{zw:+.2f} white)" for n, v, zi, zw in
                                               zip(names, result.fitted, z, z_white, strict=True))
              + f"; residual {result.residual_rms / LPM:.4f} L/min, rings {result.ringing_seconds:.1f} s "
              f"({result.ringing_ratio:.1f}x), {result.simulations} simulations, "
              f"{result.wall_time:.0f} s, unidentifiable {sorted(result.unidentifiable) or 'none'}"
              f"{'' if ok else '  OUTSIDE'}", flush=True)
    print(f"{inside}/{args.plants} plants ({100 * inside / args.plants:.0f} %) have every fitted parameter within 2 "
          f"standard errors of the truth (goal: >= 90 %); {time.perf_counter() - started:.0f} s in all, "
          f"{np.mean(walls):.0f} s per calibration (at most {np.max(walls):.0f} s); misses per parameter: "
          + ", ".join(f"{n.split('.')[-1]} {k}" for n, k in misses.items())
          + f"; of the {len(quiet)} plants whose load line does not ring, {sum(quiet)} within 2 SE")


if __name__ == "__main__":
    main()
