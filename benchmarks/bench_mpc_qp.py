"""The MPC's QP: how often each solver fails, and how many iterations it needs (issue 7). Runs in seconds.

    python benchmarks/bench_mpc_qp.py [--sequences 40]

The QPs are those the MPC of setpoint-step-mpc.toml poses on random input sequences (reference and flow drawn
uniformly within three times the operating flow), for the shipped tuning and for a slow-rate tuning (rate limit
0.05 m/s, N = 80, rw = 0.01, no reference path). Each QP is solved three ways:

* qrqp on the QP written in moves (the stroke limits on cumulative sums; how the MPC posed it before),
* qrqp on the QP in positions (the stroke limits as simple bounds; how it poses it now),
* the dense dual active-set solver of controllers/qp.py (the MPC's second attempt when qrqp fails).

A solve fails when the solver says so, or when its answer is off the constraints by more than 1e-6 (qrqp
sometimes claims success there).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import casadi as ca
import numpy as np

from controllers.base import block_from_dict
from controllers.mpc import QP_TOLERANCE, moves_of
from controllers.qp import solve_dense_qp
from pwmctl.closedloop.runner import run_scenario
from pwmctl.closedloop.scenario_file import load_scenario

SCENARIO = Path(__file__).parents[1] / "scenarios" / "setpoint-step-mpc.toml"
SLOW_RATE = {"rate_limit": 0.05, "horizon": 80, "move_weight": 0.01, "reference_time_constant": 0.0}


def instances(law_file: dict, sequences: int, steps: int = 60) -> list[list[np.ndarray]]:
    """The QPs the MPC poses on random input sequences: (h, g, a, lbx, ubx, lba, uba) in positions."""
    out: list[list[np.ndarray]] = []
    rng = np.random.default_rng(3)
    for _ in range(sequences):
        law = block_from_dict(law_file)
        solve = law._solve_qp

        def recording(*args, solve=solve):
            out.append([np.array(a, copy=True) for a in args[:7]])
            return solve(*args)

        law._solve_qp = recording
        f0 = law.model.flow0
        for _ in range(steps):
            law.step(f0 * rng.uniform(-3, 3), [f0 * rng.uniform(-3, 3), 8e6])
    return out


def feasible(x: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, lba: np.ndarray, uba: np.ndarray) -> bool:
    """Whether positions ``x`` are on their bounds and their moves on theirs, within the MPC's tolerance."""
    if not np.all(np.isfinite(x)):
        return False
    m = moves_of(x)
    return max(np.max(lbx - x), np.max(x - ubx), np.max(lba - m), np.max(m - uba)) <= QP_TOLERANCE


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=40)
    args = parser.parse_args()
    run = run_scenario(dataclasses.replace(load_scenario(SCENARIO), duration=0.5))
    shipped = run.controller_file["params"]["law"]
    slow = {"kind": "mpc", "params": {**shipped["params"], **SLOW_RATE}}
    print(f"MPC QPs on random input sequences ({args.sequences} x 60 steps); failures and iterations per solve")
    print(f"{'tuning':10s} {'QPs':>5s}   {'qrqp, moves':>22s}   {'qrqp, positions':>22s}   {'dense':>22s}")
    for name, law_file in (("shipped", shipped), ("slow rate", slow)):
        qps = instances(law_file, args.sequences)
        nu = qps[0][1].size
        T = np.tril(np.ones((nu, nu)))
        opts = {"max_iter": 100, "print_iter": False, "print_header": False, "print_info": False,
                "error_on_fail": False}
        qrqp = ca.conic("bench_qp", "qrqp", {"h": ca.Sparsity.dense(nu, nu), "a": ca.Sparsity.dense(nu, nu)}, opts)
        cells = []
        for form in ("moves", "positions", "dense"):
            fails, iterations, t0 = 0, [], time.perf_counter()
            for h, g, a, lbx, ubx, lba, uba in qps:
                if form == "dense":
                    sol = solve_dense_qp(h, g, a, lbx, ubx, lba, uba, 64)
                    x, ok, its = sol["x"], sol["success"], sol["iterations"]
                else:
                    if form == "moves":  # p = T m: the moves as variables, the stroke on their cumulative sums
                        r = qrqp(h=T.T @ h @ T, g=T.T @ g, a=T, lbx=lba, ubx=uba, lba=lbx, uba=ubx)
                        x = T @ np.array(r["x"]).ravel()
                    else:
                        r = qrqp(h=h, g=g, a=a, lbx=lbx, ubx=ubx, lba=lba, uba=uba)
                        x = np.array(r["x"]).ravel()
                    stats = qrqp.stats()
                    ok, its = bool(stats["success"]), stats["iter_count"]
                fails += not (ok and feasible(x, lbx, ubx, lba, uba))
                iterations.append(its)
            per = (time.perf_counter() - t0) / len(qps) * 1e6
            cells.append(f"{fails:4d} fail, {np.median(iterations):3.0f}/{max(iterations):3.0f} it, {per:4.0f}us")
        print(f"{name:10s} {len(qps):5d}   " + "   ".join(f"{c:>22s}" for c in cells))
    print("it = median/max iterations; us = Python time per solve (the C is several times faster)")


if __name__ == "__main__":
    main()
