"""Speed of identification from a 60 s record (issue 16, item 6: target 30 s). Prints wall times and ratios.

    python benchmarks/bench_identify_data.py

Makes the record first (not timed): a 60 s PRBS of 1.5 mm at 6 L/min, replayed through a 100 Hz meter with
0.2 L/min of noise. Then times ``identify_record`` in-process, and ``pwmctl identify --data`` as a whole process,
the way a user runs it (start-up, the settle of the plant for the averaged model, the files).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_S = 30.0


def _make_record(folder: Path) -> Path:
    from pwmctl.cli import main as cli

    if cli(["experiment", "--preset", "omara-rig", "--flows-lpm", "6", "--amplitude-mm", "1.5", "--prbs-seconds",
            "60", "--quiet", "--out", str(folder / "plan")]) != 0:
        raise SystemExit("planning failed")
    if cli(["simulate", "--preset", "omara-rig", "--command", str(folder / "plan" / "prbs-6lpm.csv"), "--set",
            "sensors.flow.sample_rate_hz=100", "--set", "sensors.flow.noise_std_lpm=0.2", "--seed", "7", "--out",
            str(folder / "rec")]) != 0:
        raise SystemExit("replay failed")
    return folder / "rec" / "measured.csv"


def main() -> None:
    from pwmctl.identify.from_record import DataSettings, identify_record
    from pwmctl.identify.record import read_record
    from pwmctl.params import preset

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        path = _make_record(folder)
        record = read_record(path)
        walls = []
        start = time.perf_counter()
        identify_record(preset("omara-rig"), record, DataSettings(meter_bandwidth=8.0))
        print(f"in-process, first call (loads the compiled plant kernels): {time.perf_counter() - start:5.1f} s")
        for settings in (DataSettings(meter_bandwidth=8.0), DataSettings()):
            start = time.perf_counter()
            result = identify_record(preset("omara-rig"), record, settings)
            walls.append(time.perf_counter() - start)
            label = "meter given" if settings.meter_bandwidth else "meter estimated"
            v = result.main.validation
            print(f"in-process, {label:<15}: {walls[-1]:5.1f} s ({TARGET_S / walls[-1]:.1f}x inside the target); "
                  f"{result.main.model.name}, held-out fit {v['fit_percent']:.1f} % (the noise allows "
                  f"{v['noise_limited_fit_percent']:.1f} %)")
        processes = []
        for k in range(2):
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "pwmctl", "identify", "--data", str(path), "--quiet", "--out",
                            str(folder / f"id{k}")], check=True, stdout=subprocess.DEVNULL)
            processes.append(time.perf_counter() - start)
        print(f"pwmctl identify --data ({record.duration:.0f} s record), whole process: "
              f"{np.median(processes):.1f} s (runs {', '.join(f'{p:.1f}' for p in processes)}); target {TARGET_S:g} s, "
              f"{TARGET_S / max(processes):.1f}x inside at the slowest")


if __name__ == "__main__":
    main()
