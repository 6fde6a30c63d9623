"""A small C program around the exported plant, and the Python kernel driven the same way, to compare them.

The program (:data:`PLANT_HARNESS_C`) reads, in the machine's doubles on stdin, the kernel's state vector, rtol,
atol, the fixed step (0: adaptive), a count K, the two sensors' settings (:data:`SENSOR_COLUMNS`), their
readings' (:data:`READING_COLUMNS`, the seeds as the bits of a uint64) and K rows (:data:`ROW_COLUMNS`), and
makes one
``pwmctl_plant_advance`` call per row, as :func:`pwmctl.rig.replay.replay_commands` makes one ``integrate_full``
call per held command. It writes first the statuses of calls with NULL pointers and with a spoiled state struct
(and whether they left the state as it was), of hostile ``pwmctl_plant_set_sensor_reading`` calls (and whether
they left it as it was), then per row the status, whether a refused call changed the state
struct (memcmp), the time, the state vector and the outputs, then the logged cycles, the nanoseconds the calls
took and the longest call's. It is a program, not a library loaded into Python, so that it runs under
AddressSanitizer too (whose runtime must come first).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.params import ValveParams
from pwmctl.rig import kernel
from pwmctl.rig.plant import plant_constants
from pwmctl.valve import integrator

from .harness import compile_flags
from .plant_c import CYCLE_FIELDS, OUTPUT_FIELDS, PLANT_FLAGS

N_NULL_CHECKS = 10
#: Hostile set_sensor_reading calls the harness makes (each BAD_INPUT), then whether the state was left as it was.
N_READING_CHECKS = 14
#: A row of a run: the call's end, its inputs (0: the preset's speed or needle) and its step budget.
ROW_COLUMNS = ("t_end", "sleeve_command", "max_steps", "valve_speed", "pump_speed", "needle_valve_area")
#: The sensors' settings the harness passes to ``pwmctl_plant_set_sensor`` (bandwidth 0: off, the default).
SENSOR_COLUMNS = ("flow_bandwidth", "flow_highpass_time_constant", "flow_sample_rate", "pressure_bandwidth",
                  "pressure_highpass_time_constant", "pressure_sample_rate")
#: The readings' settings it passes to ``pwmctl_plant_set_sensor_reading`` (default: init's, seeds 0 and 1).
READING_COLUMNS = ("flow_noise_std", "flow_quantization", "flow_range_min", "flow_range_max", "flow_seed",
                   "pressure_noise_std", "pressure_quantization", "pressure_range_min", "pressure_range_max",
                   "pressure_seed")
DEFAULT_READINGS = (0.0, 0.0, -1.7976931348623157e308, 1.7976931348623157e308, 0,
                    0.0, 0.0, -1.7976931348623157e308, 1.7976931348623157e308, 1)
PLANT_HARNESS_C = r'''/* pwmctl_plant_harness.c: a pwmctl_plant_advance per row read (pwmctl.export.plant_harness). */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "pwmctl_plant.h"

#define MAX_ROWS 100000
#define MAX_CYCLES 200000
static double rows[MAX_ROWS][6];
static pwmctl_plant_cycle cycle_log[MAX_CYCLES];

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

static void put(double v)
{
    fwrite(&v, sizeof v, 1, stdout);
}

int main(void)
{
    pwmctl_plant_state s, before, spoiled;
    pwmctl_plant_inputs in;
    pwmctl_plant_outputs out;
    double x0[PWMCTL_PLANT_N_STATE], head[20], vec[PWMCTL_PLANT_N_STATE], elapsed = 0.0, worst = 0.0;
    uint64_t seeds[2];
    long k, count, i;
    if (sizeof(pwmctl_plant_outputs) != PWMCTL_PLANT_N_OUT * sizeof(double)
        || sizeof(pwmctl_plant_cycle) != PWMCTL_PLANT_N_CYCLE * sizeof(double)) {
        fprintf(stderr, "pwmctl_plant_harness: the output structs are not arrays of doubles\n");
        return 2;
    }
    if (fread(x0, sizeof x0, 1, stdin) != 1 || fread(head, sizeof head, 1, stdin) != 1 || !(head[3] >= 0)
        || head[3] > MAX_ROWS) {
        fprintf(stderr, "pwmctl_plant_harness: bad header\n");
        return 2;
    }
    count = (long)head[3];
    if (count > 0 && fread(rows, sizeof rows[0], (size_t)count, stdin) != (size_t)count) {
        fprintf(stderr, "pwmctl_plant_harness: short input\n");
        return 2;
    }
    /* NULL pointers, and a state struct no call makes. */
    put((double)pwmctl_plant_init(NULL, x0));
    put((double)pwmctl_plant_init(&s, NULL));
    if (pwmctl_plant_init(&s, x0) != PWMCTL_PLANT_OK) {
        fprintf(stderr, "pwmctl_plant_harness: init refuses the state\n");
        return 3;
    }
    s.rtol = head[0];
    s.atol = head[1];
    s.fixed_step = head[2];
    if (pwmctl_plant_set_sensor(&s, PWMCTL_PLANT_FLOW_SENSOR, head[4], head[5], head[6]) != PWMCTL_PLANT_OK
        || pwmctl_plant_set_sensor(&s, PWMCTL_PLANT_PRESSURE_SENSOR, head[7], head[8], head[9])
               != PWMCTL_PLANT_OK) {
        fprintf(stderr, "pwmctl_plant_harness: set_sensor refuses the settings\n");
        return 3;
    }
    memcpy(&seeds[0], &head[14], sizeof seeds[0]);
    memcpy(&seeds[1], &head[19], sizeof seeds[1]);
    if (pwmctl_plant_set_sensor_reading(&s, PWMCTL_PLANT_FLOW_SENSOR, head[10], head[11], head[12], head[13],
                                        seeds[0]) != PWMCTL_PLANT_OK
        || pwmctl_plant_set_sensor_reading(&s, PWMCTL_PLANT_PRESSURE_SENSOR, head[15], head[16], head[17],
                                           head[18], seeds[1]) != PWMCTL_PLANT_OK) {
        fprintf(stderr, "pwmctl_plant_harness: set_sensor_reading refuses the settings\n");
        return 3;
    }
    s.cycle_log = cycle_log;
    s.cycle_log_capacity = MAX_CYCLES;
    memset(&in, 0, sizeof in);
    in.sleeve_command = rows[0][1];
    memcpy(&before, &s, sizeof s);
    put((double)pwmctl_plant_advance(NULL, &in, 0.01, &out));
    put((double)pwmctl_plant_advance(&s, NULL, 0.01, &out));
    put((double)pwmctl_plant_advance(&s, &in, 0.01, NULL));
    put((double)pwmctl_plant_get_state(NULL, vec));
    put((double)pwmctl_plant_get_state(&s, NULL));
    spoiled = s;
    spoiled.rtol = -1.0;
    put((double)pwmctl_plant_advance(&spoiled, &in, 0.01, &out));
    spoiled = s;
    spoiled.p = strtod("nan", NULL);
    put((double)pwmctl_plant_advance(&spoiled, &in, 0.01, &out));
    put(memcmp(&before, &s, sizeof s) == 0 ? 1.0 : 0.0);
    {
        const double nan = strtod("nan", NULL), inf = HUGE_VAL;
        const int f = PWMCTL_PLANT_FLOW_SENSOR;
        put((double)pwmctl_plant_set_sensor_reading(NULL, f, 0.0, 0.0, -1.0, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, 2, 0.0, 0.0, -1.0, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, nan, 0.0, -1.0, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, inf, 0.0, -1.0, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, -1e-9, 0.0, -1.0, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, 0.0, nan, -1.0, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, 0.0, inf, -1.0, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, 0.0, -1.0, -1.0, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, 0.0, 0.0, nan, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, 0.0, 0.0, -1.0, nan, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, 0.0, 0.0, 1.0, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, 0.0, 0.0, 2.0, 1.0, 0));
        put((double)pwmctl_plant_set_sensor_reading(&s, f, 0.0, 0.0, -inf, 1.0, 0));
        spoiled = s;
        spoiled.flow_sensor.started = 1; /* a sensor already started */
        put((double)pwmctl_plant_set_sensor_reading(&spoiled, f, 0.0, 0.0, -1.0, 1.0, 0));
        put(memcmp(&before, &s, sizeof s) == 0 ? 1.0 : 0.0);
    }
    for (k = 0; k < count; k++) {
        int status;
        double t0, took;
        in.sleeve_command = rows[k][1];
        in.valve_speed = rows[k][3];
        in.pump_speed = rows[k][4];
        in.needle_valve_area = rows[k][5];
        s.max_steps = (long long)rows[k][2];
        memcpy(&before, &s, sizeof s);
        memset(&out, 0, sizeof out);
        t0 = now_ns();
        status = pwmctl_plant_advance(&s, &in, rows[k][0], &out);
        took = now_ns() - t0;
        elapsed += took;
        if (took > worst) {
            worst = took;
        }
        put((double)status);
        put(status != PWMCTL_PLANT_OK && memcmp(&before, &s, sizeof s) != 0 ? 1.0 : 0.0);
        put(s.t);
        pwmctl_plant_get_state(&s, vec);
        fwrite(vec, sizeof vec, 1, stdout);
        fwrite(&out, sizeof out, 1, stdout);
    }
    put((double)s.cycle_log_count);
    for (i = 0; i < s.cycle_log_count; i++) {
        fwrite(&cycle_log[i], sizeof cycle_log[i], 1, stdout);
    }
    put(elapsed);
    put(worst);
    return 0;
}
'''


class PlantHarnessError(RuntimeError):
    """The compiler or the harness failed; the message carries what it printed."""


@dataclass(frozen=True)
class PlantRun:
    """What the harness (or :func:`kernel_replay`) gives for a run of rows.

    ``status`` (K,), ``t`` (K,), ``state`` (K, N_C_STATE), ``outputs`` (K, n_out) by :data:`OUTPUT_FIELDS` name,
    ``cycles`` (n, len(CYCLE_FIELDS)) the completed cycles, ``changed`` (K,) whether a refused call changed the
    state struct, ``null_checks`` the statuses of the harness's NULL-pointer calls, ``seconds`` the calls' time
    and ``worst_call_seconds`` the longest call's.
    """

    status: np.ndarray
    t: np.ndarray
    state: np.ndarray
    outputs: dict[str, np.ndarray]
    cycles: np.ndarray
    changed: np.ndarray
    null_checks: np.ndarray
    seconds: float
    worst_call_seconds: float = math.nan


@dataclass(frozen=True)
class PlantHarness:
    """A built harness program."""

    path: Path

    def run(self, initial_state: Sequence[float], rows: np.ndarray, *, rtol: float = 1e-2,
            atol: float = 1.0, fixed_step: float = 0.0, sensors: Sequence[float] = (0.0,) * 6,
            readings: Sequence[float] = DEFAULT_READINGS) -> PlantRun:
        """Run ``rows`` (K x :data:`ROW_COLUMNS`; the last three may be left out) from ``initial_state`` at t = 0.

        ``fixed_step`` [s]: the state's ``fixed_step`` (0: the kernel's adaptive steps). ``sensors``: the
        settings of :data:`SENSOR_COLUMNS` (SI, Hz; default both off). ``readings``: those of
        :data:`READING_COLUMNS` (SI; the seeds integers, taken modulo 2**64; default init's).
        """
        rows = full_rows(rows)
        x0 = np.asarray(initial_state, dtype=float).reshape(kernel.N_STATE)[:kernel.N_C_STATE]
        settings = np.asarray(sensors, dtype=float).reshape(len(SENSOR_COLUMNS))
        reading = np.asarray(readings, dtype=object).reshape(len(READING_COLUMNS))
        values = np.array([float(v) for v in reading])
        for i in (4, 9):  # the seeds: a uint64's bits
            values.view(np.uint64)[i] = int(reading[i]) % 2**64
        payload = np.concatenate([x0, [rtol, atol, fixed_step, rows.shape[0]], settings, values,
                                  rows.ravel()]).tobytes()
        done = subprocess.run([str(self.path)], input=payload, capture_output=True)
        if done.returncode != 0 or done.stderr:
            raise PlantHarnessError(f"{self.path.name} exited {done.returncode}: "
                                    f"{done.stderr.decode(errors='replace')}")
        data = np.frombuffer(done.stdout, dtype=float)
        n_checks = N_NULL_CHECKS + N_READING_CHECKS + 1
        null_checks, data = data[:n_checks], data[n_checks:]
        width = 3 + kernel.N_C_STATE + len(OUTPUT_FIELDS)
        table = data[:rows.shape[0] * width].reshape(rows.shape[0], width)
        rest = data[rows.shape[0] * width:]
        n_cyc = int(rest[0])
        cycles = rest[1:1 + n_cyc * len(CYCLE_FIELDS)].reshape(n_cyc, len(CYCLE_FIELDS))
        outputs = {name: table[:, 3 + kernel.N_C_STATE + i] for i, (name, _, _) in enumerate(OUTPUT_FIELDS)}
        return PlantRun(status=table[:, 0].astype(int), t=table[:, 2], state=table[:, 3:3 + kernel.N_C_STATE],
                        outputs=outputs, cycles=cycles, changed=table[:, 1].astype(bool), null_checks=null_checks,
                        seconds=float(rest[-2]) * 1e-9, worst_call_seconds=float(rest[-1]) * 1e-9)


def full_rows(rows: np.ndarray) -> np.ndarray:
    """Return ``rows`` with all of :data:`ROW_COLUMNS`: the speeds and needle left out are 0 (the preset's)."""
    rows = np.atleast_2d(np.asarray(rows, dtype=float))
    out = np.zeros((rows.shape[0], len(ROW_COLUMNS)))
    out[:, :rows.shape[1]] = rows
    return np.ascontiguousarray(out)


def build_plant_harness(sources: dict[str, str], directory: str | Path, *, sanitize: bool = False) -> PlantHarness:
    """Write ``sources`` (:func:`pwmctl.export.plant_c.plant_c_sources`) and the harness, and compile them strictly.

    The flags are :func:`pwmctl.export.harness.compile_flags` (the sanitizers when asked) and :data:`PLANT_FLAGS`.
    """
    gcc = shutil.which("gcc")
    if gcc is None:
        raise PlantHarnessError("gcc was not found on PATH; the harness needs it")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for name, text in sources.items():
        (directory / name).write_text(text)
    (directory / "pwmctl_plant_harness.c").write_text(PLANT_HARNESS_C)
    exe = directory / ("pwmctl_plant_harness_asan" if sanitize else "pwmctl_plant_harness")
    cmd = [gcc, *compile_flags(sanitize), *PLANT_FLAGS, "-o", str(exe), str(directory / "pwmctl_plant_harness.c"),
           str(directory / "pwmctl_plant.c"), "-lm"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise PlantHarnessError(f"gcc failed ({' '.join(cmd)}):\n{done.stderr}")
    return PlantHarness(exe)


def merged_cycles(tables: Sequence[np.ndarray], *, keep_last: bool = False) -> np.ndarray:
    """Merge the kernel's per-call statistics rows by cycle index (as FullTrajectory.cycles); drop the last.

    Returns rows of :data:`CYCLE_FIELDS`: the completed cycles, as the C logs them (with ``keep_last``, the open
    last one too).
    """
    merged: list[list[float]] = []
    sums = (kernel.F_DURATION, kernel.F_LOAD_VOLUME, kernel.F_INT_PLOAD, kernel.F_INT_P, kernel.F_INT_X,
            kernel.F_LOAD_ENERGY, kernel.F_PUMP_ENERGY)
    for table in tables:
        for row in table:
            if merged and merged[-1][0] == row[kernel.F_CYCLE]:
                for i, col in enumerate(sums):
                    merged[-1][1 + i] += row[col]
                merged[-1][-2] = max(merged[-1][-2], row[kernel.F_Q_MAX])
                merged[-1][-1] = min(merged[-1][-1], row[kernel.F_Q_MIN])
            else:
                merged.append([row[kernel.F_CYCLE], *(row[col] for col in sums), row[kernel.F_Q_MAX],
                               row[kernel.F_Q_MIN]])
    done = merged if keep_last else merged[:-1]
    out = [[c, d, lv / d, pl / d, p / d, x / d, lv, le, pe, qmax, qmin]
           for c, d, lv, pl, p, x, le, pe, qmax, qmin in done if d > 0.0]
    return np.array(out).reshape(-1, len(CYCLE_FIELDS))


def kernel_replay(params: ValveParams, initial_state: Sequence[float], rows: np.ndarray, *, rtol: float = 1e-2,
                  atol: float = 1.0) -> PlantRun:
    """Drive :func:`pwmctl.rig.kernel.integrate_full` over ``rows`` as the replay does, one call per row.

    Stops at the first status other than OK (its row's state is the kernel's partial one). The outputs are the
    kernel's last record of each call and its statistics summed as the C sums them.
    """
    st = np.asarray(initial_state, dtype=float).copy()
    first = st.copy()
    names = [name for name, _, _ in OUTPUT_FIELDS]
    out: dict[str, list[float]] = {name: [] for name in names}
    status, times, states, tables = [], [], [], []
    totals = dict.fromkeys(("pump", "leak", "valve", "load"), 0.0)
    a = 0.0
    for t_end, xc, max_steps, valve_speed, pump_speed, needle in full_rows(rows):
        p = params  # the row's plant and constants, as the replay's _regime makes them (0: the preset's)
        if needle != 0.0:
            p = dataclasses.replace(p, load=dataclasses.replace(p.load, needle_valve_area=needle))
        k = plant_constants(p, valve_speed=valve_speed or None, pump_speed=pump_speed or None)
        if not k[kernel.HAS_SLEEVE]:
            st[kernel.S_X] = xc  # an ideal sleeve follows its command (run_full)
        cycles = (t_end - a) * k[kernel.VALVE_SPEED] * k[kernel.CYCLES_PER_REV] / (2 * math.pi)
        capacity = int(600 * (cycles + 2))
        while True:
            code, end, table, rec, n = kernel.integrate_full(st, a, t_end, xc, k, rtol, atol, capacity,
                                                             int(max_steps))
            if code != integrator.RECORD_FULL:
                break
            capacity *= 2
        status.append(code)
        times.append(t_end)
        states.append(end.copy())
        if code != integrator.OK:
            break
        tables.append(table)
        last = rec[n - 1]
        totals["pump"] += table[:, kernel.F_PUMP_VOLUME].sum()
        totals["leak"] += table[:, kernel.F_LEAK_VOLUME].sum()
        totals["valve"] += table[:, kernel.F_VALVE_VOLUME].sum()
        totals["load"] += table[:, kernel.F_LOAD_VOLUME].sum()
        stored = params.circuit.compliance * (end[kernel.S_P] - first[kernel.S_P]) + \
            (end[kernel.S_VA] - first[kernel.S_VA]) + (end[kernel.S_VB] - first[kernel.S_VB])
        values = {"load_flow": last[kernel.R_Q], "load_pressure": last[kernel.R_PLOAD],
                  "pump_pressure": end[kernel.S_P], "check_outlet_pressure": last[kernel.R_PA],
                  "sleeve_position": end[kernel.S_X], "duration": table[:, kernel.F_DURATION].sum(),
                  "load_volume": table[:, kernel.F_LOAD_VOLUME].sum(),
                  "int_load_pressure": table[:, kernel.F_INT_PLOAD].sum(),
                  "int_pump_pressure": table[:, kernel.F_INT_P].sum(),
                  "int_sleeve_position": table[:, kernel.F_INT_X].sum(), "pumped_volume": totals["pump"],
                  "leaked_volume": totals["leak"], "valve_volume": totals["valve"],
                  "delivered_volume": totals["load"], "stored_volume": stored,
                  "steps": table[:, kernel.F_STEPS].sum(), "rejected": table[:, kernel.F_REJECTED].sum(),
                  "events": table[:, kernel.F_EVENTS].sum()}
        for name in names:
            out[name].append(values.get(name, math.nan))
        st = end
        a = t_end
    # the C's states: the lossless plant's and the one-segment line's friction states (N_C_STATE); the ports'
    # and segments' states, which the C refuses, are the kernel's alone
    return PlantRun(status=np.array(status), t=np.array(times),
                    state=np.array(states).reshape(len(states), -1)[:, :kernel.N_C_STATE],
                    outputs={name: np.array(v) for name, v in out.items()}, cycles=merged_cycles(tables),
                    changed=np.zeros(len(status), dtype=bool), null_checks=np.empty(0), seconds=math.nan)


def scenario_rows(scenario: Any, time: np.ndarray, sleeve_command: np.ndarray) -> np.ndarray:
    """Rows (:data:`ROW_COLUMNS`) of a closed-loop run's command history, with the scenario's plant disturbances.

    ``time`` [s] and ``sleeve_command`` [m] are a run's samples (``timeseries.csv``): each command held from its
    sample to the next, the last to the scenario's end. A needle, pump-speed or valve-speed disturbance starts a
    row at its time and holds its value from there (0 before it: the preset's).
    """
    steps = [d for d in scenario.disturbances if d.kind in ("needle", "pump_speed", "valve_speed")]
    column = {"valve_speed": 3, "pump_speed": 4, "needle": 5}
    edges = np.unique(np.r_[time[1:], [d.start for d in steps if 0.0 < d.start < scenario.duration],
                            scenario.duration])
    rows = np.zeros((edges.size, len(ROW_COLUMNS)))
    rows[:, 0] = edges
    rows[:, 2] = 1e8
    starts = np.r_[0.0, edges[:-1]]
    rows[:, 1] = sleeve_command[np.searchsorted(time, starts, side="right") - 1]
    for d in sorted(steps, key=lambda d: d.start):
        rows[starts >= d.start - 1e-12, column[d.kind]] = d.value
    return rows
