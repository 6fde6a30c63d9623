"""What a user waits for: pwmctl commands as whole processes (start-up, imports, compilation cache, the work),
on an idle machine and with every core busy with another process.

    python benchmarks/bench_cli.py            # cycle and the README's run: about 30 s
    python benchmarks/bench_cli.py --identify # and pwmctl identify, idle and loaded: about 2 minutes more

Each command runs once first so that numba's cache is warm (the cold first run is in the README); the figures
are the median of the repeats. "loaded" starts one busy process per core beside the command, as a shared machine
or a sweep's other workers would.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PWMCTL = [sys.executable, "-m", "pwmctl"]


def _time(argv: list[str], repeats: int) -> float:
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run(PWMCTL + argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls)


class _Load:
    """One busy process per core while the block runs."""

    def __enter__(self) -> _Load:
        n = len(os.sched_getaffinity(0))
        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--identify", action="store_true", help="also time pwmctl identify (about 25 s a run)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    out = Path(tempfile.mkdtemp(prefix="pwmctl-bench-"))
    commands = {
        "pwmctl cycle --json": (["cycle", "--json"], args.repeats),
        "pwmctl run setpoint-step": (["run", "scenarios/setpoint-step.toml", "--quiet", "--out", str(out / "run")],
                                     args.repeats),
    }
    if args.identify:
        commands["pwmctl identify"] = (["identify", "--quiet", "--out", str(out / "model")], 1)
    for argv, _ in commands.values():  # warm numba's cache and the OS's file cache
        subprocess.run(PWMCTL + argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    print(f"{'command (whole process, warm cache)':<36} {'idle':>8} {'loaded':>8} {'loaded/idle':>12}")
    for label, (argv, repeats) in commands.items():
        idle = _time(argv, repeats)
        with _Load():
            loaded = _time(argv, repeats)
        print(f"{label:<36} {idle:7.2f}s {loaded:7.2f}s {loaded / idle:11.2f}x")
    print(f"({len(os.sched_getaffinity(0))} cores; loaded = one busy process per core beside the command)")


if __name__ == "__main__":
    main()
