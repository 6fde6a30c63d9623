"""The dense dual active-set QP solver: optimal (KKT), exact against an independent solver, robust where qrqp fails."""

import numpy as np
import pytest
from scipy.optimize import minimize

from controllers.qp import solve_dense_qp

NU = 8
DIFF = np.eye(NU) - np.eye(NU, k=-1)


def random_qp(rng, condition=1.0):
    m = rng.normal(size=(40, NU))
    h = m.T @ m + condition * np.eye(NU) * rng.uniform(0.01, 10)
    g = rng.normal(scale=50, size=NU)
    lo, hi = -rng.uniform(0, 25), rng.uniform(0, 25)
    move = rng.uniform(0.5, 7)
    return h, g, np.full(NU, lo), np.full(NU, hi), np.full(NU, -move), np.full(NU, move)


def kkt_residual(h, g, x, lbx, ubx, lba, uba):
    """Largest violation of the KKT conditions, with the multipliers found by non-negative least squares."""
    from scipy.optimize import nnls

    tol = 1e-7
    rows, viol = [], 0.0
    for i in range(NU):
        for c, b in ((np.eye(NU)[i], lbx[i]), (-np.eye(NU)[i], -ubx[i]), (DIFF[i], lba[i]), (-DIFF[i], -uba[i])):
            slack = c @ x - b
            viol = max(viol, -slack)
            if slack < tol:
                rows.append(c)
    grad = h @ x + g
    if not rows:
        return max(viol, float(np.max(np.abs(grad))))
    lam, residual = nnls(np.array(rows).T, grad)
    return max(viol, residual / (1 + np.linalg.norm(grad)))


def test_random_qps_are_solved_to_their_kkt_conditions():
    rng = np.random.default_rng(0)
    iterations = []
    for _ in range(500):
        h, g, lbx, ubx, lba, uba = random_qp(rng)
        sol = solve_dense_qp(h, g, DIFF, lbx, ubx, lba, uba, 64)
        assert sol["success"]
        assert kkt_residual(h, g, sol["x"], lbx, ubx, lba, uba) < 1e-8
        iterations.append(sol["iterations"])
    assert max(iterations) <= 16


def slsqp(h, g, lbx, ubx, lba, uba):
    """The same QP by scipy's SLSQP, to a tight tolerance: its cost."""
    cons = [{"type": "ineq", "fun": lambda x, i=i: DIFF[i] @ x - lba[i]} for i in range(NU)]
    cons += [{"type": "ineq", "fun": lambda x, i=i: uba[i] - DIFF[i] @ x} for i in range(NU)]
    ref = minimize(lambda x: 0.5 * x @ h @ x + g @ x, np.clip(np.zeros(NU), lbx, ubx), jac=lambda x: h @ x + g,
                   bounds=list(zip(lbx, ubx)), constraints=cons, method="SLSQP",
                   options={"ftol": 1e-14, "maxiter": 500})
    return float(ref.fun)


def test_agrees_with_scipy_on_ill_conditioned_qps():
    """A light move weight makes H nearly singular, where qrqp fails; SLSQP, run to a tight tolerance, agrees."""
    rng = np.random.default_rng(1)
    for _ in range(30):
        h, g, lbx, ubx, lba, uba = random_qp(rng, condition=1e-6)
        sol = solve_dense_qp(h, g, DIFF, lbx, ubx, lba, uba, 64)
        assert sol["success"]
        reference = slsqp(h, g, lbx, ubx, lba, uba)
        cost = 0.5 * sol["x"] @ h @ sol["x"] + g @ sol["x"]
        assert cost <= reference + 1e-7 * (1 + abs(reference))


def test_dependent_and_equal_bounds_are_handled():
    """lba = uba (an equality, two dependent one-sided constraints) and bounds that pin x: no cycling."""
    rng = np.random.default_rng(2)
    h, g, lbx, ubx, lba, uba = random_qp(rng)
    lba[3] = uba[3] = 0.5
    lbx[5] = ubx[5] = 1.0
    sol = solve_dense_qp(h, g, DIFF, lbx, ubx, lba, uba, 64)
    assert sol["success"]
    assert abs(DIFF[3] @ sol["x"] - 0.5) < 1e-10 and abs(sol["x"][5] - 1.0) < 1e-10
    assert kkt_residual(h, g, sol["x"], lbx, ubx, lba, uba) < 1e-8


@pytest.mark.parametrize("case", ["infeasible", "not-positive-definite", "iteration-limit"])
def test_failures_are_reported(case):
    rng = np.random.default_rng(3)
    h, g, lbx, ubx, lba, uba = random_qp(rng)
    limit = 64
    if case == "infeasible":  # every move at least 2, positions at most 1: impossible
        lba[:] = 2.0
        ubx[:] = 1.0
        lbx[:] = -1.0
    elif case == "not-positive-definite":
        h = -h
    else:
        g = 1e3 * np.ones(NU)  # far outside: many constraints must join
        limit = 1
    sol = solve_dense_qp(h, g, DIFF, lbx, ubx, lba, uba, limit)
    assert not sol["success"]
