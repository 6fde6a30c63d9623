"""Proof that an export equals its Python block: the inputs a block saw in a run, and the difference measure.

:func:`replayed_parts` takes a closed-loop run (:class:`pwmctl.closedloop.runner.ScenarioResult`) and returns, for the
controller and, when it runs on the estimator, for the estimator alone and the law alone, the inputs each part
saw, and its outputs and statuses as the Python blocks produce them. Fed to the compiled step (through
:mod:`pwmctl.export.harness`), the same inputs must give the same outputs: to 1e-9 relative for PI/PID and the
estimator, 1e-6 for the MPC and the NMPC (:data:`TOLERANCE`).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from controllers.base import Block, block_from_dict

#: The largest relative difference allowed between the C and the Python output, by the kind that sets it.
TOLERANCE = {"pi": 1e-9, "pid": 1e-9, "scheduled-pi": 1e-9, "scheduled-pid": 1e-9, "kalman": 1e-9, "mpc": 1e-6,
             "nmpc": 1e-6}


def tolerance_kind(block: Block) -> str:
    """Return the kind whose tolerance applies: the law's for a law on the estimator."""
    if block.kind == "estimated":
        return block.law.kind
    return block.kind


def output_scale(block: Block) -> float:
    """Return the output's full scale: the stroke for a controller, the operating flow for the estimator."""
    if block.kind == "kalman":
        return float(block.model.flow0)
    law = block.law if block.kind == "estimated" else block
    return float(law.stroke_max - law.stroke_min)


def largest_relative_difference(c_out: np.ndarray, py_out: np.ndarray, scale: float) -> float:
    """Return max |c - py| / |py|, the denominator floored at 1e-9 of ``scale`` (a command at 0 is exactly 0)."""
    c_out, py_out = np.asarray(c_out, dtype=float), np.asarray(py_out, dtype=float)
    return float(np.max(np.abs(c_out - py_out) / np.maximum(np.abs(py_out), 1e-9 * scale)))


def blocks_of(controller_file: dict[str, Any]) -> dict[str, Block]:
    """Return the controller of a controller file and, for a law on the estimator, its two parts."""
    blocks = {"controller": block_from_dict(controller_file)}
    if controller_file["kind"] == "estimated":
        blocks["estimator"] = block_from_dict(controller_file["params"]["estimator"])
        blocks["law"] = block_from_dict(controller_file["params"]["law"])
    return blocks


def replay(block: Block, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step ``block`` (modified) through ``rows`` of [u, flow, pressure]; return its outputs and statuses."""
    out, status = [], []
    for u, flow, pressure in np.asarray(rows, dtype=float):
        out.append(block.step(u, [flow, pressure]))
        status.append(block.status)
    return np.array(out), np.array(status, dtype=int)


def replayed_parts(result: Any) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Return ``{part: (inputs, outputs, statuses)}`` of a run, for its controller and its parts.

    The controller's inputs are the run's samples from the second on (the first is the operating point); its
    outputs are the run's commands. The estimator's input is the command of the step before, as the composite
    gives it; the law's flow is the estimate.
    """
    s = result.loop.samples
    file = result.controller_file
    rows = np.column_stack([s["reference"], s["flow_measured"], s["pressure_measured"]])[1:]
    out = {"controller": (rows, np.asarray(s["command"][1:], dtype=float), np.asarray(s["status"][1:], dtype=int))}
    if file["kind"] != "estimated":
        return out
    parts = blocks_of(file)
    est, law = parts["estimator"], parts["law"]
    command = float(file["state"][-1])
    est_rows, est_out, est_status, law_rows, law_out, law_status = [], [], [], [], [], []
    for r, flow, pressure in rows:
        est_rows.append((command, flow, pressure))
        estimate = est.step(command, [flow, pressure])
        est_out.append(estimate)
        est_status.append(est.status)
        law_rows.append((r, estimate, pressure))
        command = law.step(r, [estimate, pressure])
        law_out.append(command)
        law_status.append(law.status)
    if not np.array_equal(law_out, out["controller"][1]):
        raise RuntimeError("the parts, replayed apart, do not reproduce the run's commands")
    out["estimator"] = (np.array(est_rows), np.array(est_out), np.array(est_status, dtype=int))
    out["law"] = (np.array(law_rows), np.array(law_out), np.array(law_status, dtype=int))
    return out


def stress_inputs(flow0: float, pressure0: float, count: int = 300, seed: int = 5) -> np.ndarray:
    """Return open-loop inputs that drive every path: big reference steps, missing samples, outliers."""
    rng = np.random.default_rng(seed)
    rows = np.empty((count, 3))
    level = flow0
    for k in range(count):
        if k % 40 == 0:
            level = flow0 * rng.choice([0.2, 0.6, 1.0, 1.6, 3.0])
        rows[k] = (level, flow0 * (1 + 0.3 * np.sin(k / 9.0)) + 2e-6 * rng.normal(), pressure0)
    rows[rng.random(count) < 0.05, 0] = math.nan
    rows[rng.random(count) < 0.08, 1] = math.nan
    rows[rng.random(count) < 0.03, 1] = flow0 * 5
    return rows


def pid_of(pi_file: dict[str, Any], derivative_ratio: float = 0.02) -> dict[str, Any]:
    """Return a PID controller file made from a PI's: kd = derivative_ratio * kp, its own tracking time.

    On this plant the tuned kd is 0 (the PID equals the PI), so the export's derivative path is exercised on
    this variant instead.
    """
    data = json.loads(json.dumps(pi_file))
    data["kind"] = "pid"
    data["params"]["kd"] = data["params"]["kp"] * derivative_ratio
    data["params"].pop("tracking_time", None)
    return data
