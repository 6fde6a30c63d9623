"""A small dense strictly convex QP solver: Goldfarb and Idnani's dual active-set method.

    min 1/2 x'Hx + g'x   s.t.   lbx <= x <= ubx,   lba <= A x <= uba        (H positive definite)

It starts from the unconstrained minimum and adds the most violated constraint one at a time, dropping active
ones whose multipliers would turn negative (D. Goldfarb and A. Idnani, "A numerically stable dual method for
solving strictly convex quadratic programs", Math. Programming 27, 1983). Every iterate is dual feasible, so it
cannot cycle on degenerate active sets the way a primal method can, and its length is bounded by the number of
constraint changes. The MPC uses it when casadi's ``qrqp`` fails (see :mod:`controllers.mpc`).

Each step recomputes the projections from a Cholesky factor of H rather than updating factors: slower in theory,
simpler to make equal in C (the export writes the same algorithm, :mod:`pwmctl.export.c`). For the MPC's sizes
(8 variables, 32 one-sided constraints) a solve is a few microseconds in C.
"""

from __future__ import annotations

import numpy as np

#: A constraint counts as satisfied within this (absolute, in the QP's units).
FEASIBILITY_TOLERANCE = 1e-10
#: A primal direction shorter than this, relative to the unconstrained one, is zero (a dependent constraint).
DEPENDENCE_TOLERANCE = 1e-12


def _constraints(n: int, a: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, lba: np.ndarray,
                 uba: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the one-sided constraints c_j'x >= b_j as rows of C and entries of b, in the order the C uses."""
    eye = np.eye(n)
    rows, rhs = [], []
    for i in range(n):
        rows += [eye[i], -eye[i]]
        rhs += [lbx[i], -ubx[i]]
    for i in range(a.shape[0]):
        rows += [a[i], -a[i]]
        rhs += [lba[i], -uba[i]]
    return np.array(rows), np.array(rhs)


def solve_dense_qp(h: np.ndarray, g: np.ndarray, a: np.ndarray, lbx: np.ndarray, ubx: np.ndarray,
                   lba: np.ndarray, uba: np.ndarray, max_iter: int) -> dict:
    """Solve the QP; return ``{"x", "success", "iterations"}``.

    ``success`` is False when H is not positive definite, the constraints are infeasible, or ``max_iter``
    constraint changes did not reach the optimum.
    """
    n = g.size
    try:
        chol = np.linalg.cholesky(h)
    except np.linalg.LinAlgError:
        return {"x": np.full(n, np.nan), "success": False, "iterations": 0.0}

    def h_solve(v: np.ndarray) -> np.ndarray:
        return np.linalg.solve(chol.T, np.linalg.solve(chol, v))

    c, b = _constraints(n, a, lbx, ubx, lba, uba)
    x = -h_solve(g)
    active: list[int] = []
    u = np.zeros(0)
    iterations = 0
    while True:
        slack = c @ x - b
        slack[active] = np.inf
        p = int(np.argmin(slack))
        if slack[p] >= -FEASIBILITY_TOLERANCE:
            return {"x": x, "success": True, "iterations": float(iterations)}
        u_p = 0.0
        while True:  # add p, dropping active constraints on the way as their multipliers reach zero
            iterations += 1
            if iterations > max_iter:
                return {"x": x, "success": False, "iterations": float(iterations)}
            hinv_cp = h_solve(c[p])
            if active:
                n_act = c[active].T
                hinv_n = h_solve(n_act)
                r = np.linalg.solve(n_act.T @ hinv_n, n_act.T @ hinv_cp)
                z = hinv_cp - hinv_n @ r
            else:
                r = np.zeros(0)
                z = hinv_cp
            dependent = np.linalg.norm(z) <= DEPENDENCE_TOLERANCE * np.linalg.norm(hinv_cp)
            t_dual, k = np.inf, -1
            for j in range(len(active)):
                if r[j] > 0.0 and u[j] / r[j] < t_dual:
                    t_dual, k = u[j] / r[j], j
            t_primal = np.inf if dependent else -(c[p] @ x - b[p]) / (z @ c[p])
            t = min(t_dual, t_primal)
            if not np.isfinite(t):
                return {"x": x, "success": False, "iterations": float(iterations)}  # infeasible
            if not dependent:
                x = x + t * z
            u = u - t * r
            u_p += t
            if t_primal <= t_dual:  # full step: p joins the active set
                active.append(p)
                u = np.append(u, u_p)
                break
            del active[k]  # partial step: k leaves, and p is tried again
            u = np.delete(u, k)
