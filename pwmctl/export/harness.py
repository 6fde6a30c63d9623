"""A small C program around an exported step: replays recorded inputs, and times each step.

It is how the tests prove the export equal to the Python block (the same inputs, step by step), how they run it
under AddressSanitizer (whose runtime must come first in a process, which rules out loading it into Python), and
how the benchmark times the compiled step. The protocol is binary, on stdin and stdout, in the machine's
doubles: a count K, then K rows of ``PWMCTL_CTRL_N_IN`` inputs; back come K rows of the outputs and the status.
With ``--time R`` the program runs the K rows R times from the initial state and writes the time of every
step [ns] instead (clock_gettime, CLOCK_MONOTONIC: about 20 ns of the figure is the clock's own).
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .c import CExport

#: The flags the export is proven under.
STRICT_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-O2")
SANITIZE_FLAGS = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer")

HARNESS_C = r'''/* pwmctl_harness.c: replays recorded inputs through pwmctl_ctrl_step (checking every state it reaches
   with pwmctl_ctrl_valid), or times it. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "pwmctl_ctrl.h"

#define MAX_ROWS 200000
static double inputs[MAX_ROWS][PWMCTL_CTRL_N_IN];

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

int main(int argc, char **argv)
{
    pwmctl_ctrl_state s;
    double count_d, out[PWMCTL_CTRL_N_OUT], row[PWMCTL_CTRL_N_OUT + 1];
    long k, count, passes = 0, r;
    if (argc == 3 && strcmp(argv[1], "--time") == 0) {
        passes = atol(argv[2]);
    }
    if (fread(&count_d, sizeof count_d, 1, stdin) != 1 || count_d < 0 || count_d > MAX_ROWS) {
        fprintf(stderr, "pwmctl_harness: bad row count\n");
        return 2;
    }
    count = (long)count_d;
    if (count > 0 && fread(inputs, sizeof inputs[0], (size_t)count, stdin) != (size_t)count) {
        fprintf(stderr, "pwmctl_harness: short input\n");
        return 2;
    }
    if (passes <= 0) {
        pwmctl_ctrl_init(&s);
        if (!pwmctl_ctrl_valid(&s)) {
            fprintf(stderr, "pwmctl_harness: pwmctl_ctrl_valid refuses the initial state\n");
            return 3;
        }
        for (k = 0; k < count; k++) {
            int status = pwmctl_ctrl_step(&s, inputs[k], out);
            if (!pwmctl_ctrl_valid(&s)) { /* every state a step reaches is one the check accepts */
                fprintf(stderr, "pwmctl_harness: pwmctl_ctrl_valid refuses the state after step %ld\n", k + 1);
                return 3;
            }
            memcpy(row, out, sizeof out);
            row[PWMCTL_CTRL_N_OUT] = (double)status;
            fwrite(row, sizeof row, 1, stdout);
        }
        return 0;
    }
    {
        volatile double sink = 0.0;
        for (r = 0; r < passes; r++) {
            pwmctl_ctrl_init(&s);
            for (k = 0; k < count; k++) {
                const double t0 = now_ns();
                pwmctl_ctrl_step(&s, inputs[k], out);
                row[0] = now_ns() - t0;
                sink += out[0];
                fwrite(row, sizeof(double), 1, stdout);
            }
        }
        (void)sink;
    }
    return 0;
}
'''


class HarnessError(RuntimeError):
    """The compiler or the harness failed; the message carries what it printed."""


@dataclass(frozen=True)
class Harness:
    """A built harness: the executable and the numbers of inputs and outputs of its step."""

    path: Path
    n_in: int
    n_out: int

    def replay(self, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run ``inputs`` (K x n_in) from the initial state; return the outputs (K x n_out) and the statuses."""
        data = self._run(inputs, [])
        table = data.reshape(-1, self.n_out + 1)
        return table[:, :self.n_out], table[:, self.n_out].astype(int)

    def time_steps(self, inputs: np.ndarray, passes: int) -> np.ndarray:
        """Time every step of ``passes`` replays from the initial state [s]: an array (passes, K)."""
        rows = np.asarray(inputs).reshape(-1, self.n_in).shape[0]
        return self._run(inputs, ["--time", str(int(passes))]).reshape(int(passes), rows) * 1e-9

    def _run(self, inputs: np.ndarray, args: list[str]) -> np.ndarray:
        rows = np.ascontiguousarray(inputs, dtype=float).reshape(-1, self.n_in)
        payload = np.concatenate([[float(rows.shape[0])], rows.ravel()]).tobytes()
        run = subprocess.run([str(self.path), *args], input=payload, capture_output=True)
        if run.returncode != 0 or run.stderr:
            raise HarnessError(f"{self.path.name} exited {run.returncode}: {run.stderr.decode(errors='replace')}")
        return np.frombuffer(run.stdout, dtype=float)


def compile_flags(sanitize: bool = False) -> list[str]:
    """Return the gcc flags of a strict build, with the sanitizers when asked."""
    return [*STRICT_FLAGS, *(SANITIZE_FLAGS if sanitize else ())]


def write_sources(export: CExport, directory: str | Path) -> Path:
    """Write the exported files into ``directory``; return it."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for name, text in export.files.items():
        (directory / name).write_text(text)
    return directory


def build_harness(export: CExport, directory: str | Path, *, sanitize: bool = False,
                  extra_flags: Sequence[str] = ()) -> Harness:
    """Compile the export and the harness with gcc (:data:`STRICT_FLAGS`, plus the sanitizers when asked)."""
    gcc = shutil.which("gcc")
    if gcc is None:
        raise HarnessError("gcc was not found on PATH; the harness needs it")
    directory = write_sources(export, directory)
    (directory / "pwmctl_harness.c").write_text(HARNESS_C)
    exe = directory / ("pwmctl_harness_asan" if sanitize else "pwmctl_harness")
    cmd = [gcc, *compile_flags(sanitize), *extra_flags, "-o", str(exe), str(directory / "pwmctl_harness.c"),
           str(directory / "pwmctl_ctrl.c"), "-lm"]
    run = subprocess.run(cmd, capture_output=True, text=True)
    if run.returncode != 0:
        raise HarnessError(f"gcc failed ({' '.join(cmd)}):\n{run.stderr}")
    return Harness(exe, len(export.inputs), len(export.outputs))
