"""The offset-free MPC in closed loop with the identified rig model (controllers/mpc.py)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from controllers.base import FALLBACK, HELD, RATE_LIMITED, SATURATED, ControllerError, block_from_dict
from controllers.model import INPUT_SCALE, OUTPUT_SCALE, load_linear_model
from controllers.mpc import MOVE_FLOOR, MPCController, default_fallback_gains, dominant_time_constant, moves_of

LPM = OUTPUT_SCALE
STROKE = (8.0e-3, 21.0e-3)
RATE = 0.1  # m/s: 1.67 mm a cycle
PRESSURE = 80e5  # a pump pressure; the MPC ignores it
TOL = 1e-12  # m, on the limits of the applied command


@pytest.fixture(scope="module")
def model():
    return load_linear_model(Path(__file__).parents[1] / "scenarios" / "models" / "omara-rig.json")


def make(model, **kwargs):
    kw = {"stroke_min": STROKE[0], "stroke_max": STROKE[1], "rate_limit": RATE}
    kw.update(kwargs)
    return MPCController(model, **kw)


def closed_loop(ctrl, model, reference, steps, *, gain=1.0, disturbance=None, drop=(), schedule=False):
    """The linear model as the plant, at rest at its operating point; y delivered one cycle late (its mean)."""
    x = np.zeros(model.order)
    command = model.command0
    flow = model.flow0
    ctrl.reset(command, [flow, PRESSURE])
    out = {"u": [], "y": [], "status": [], "info": []}
    for k in range(steps):
        measured = math.nan if k in drop else flow
        command = ctrl.step(reference(k), [measured, PRESSURE])
        du = (command - model.command0) / INPUT_SCALE
        g = gain * (model.gain_at(command) / model.dc_gain if schedule else 1.0)
        flow = model.flow0 + OUTPUT_SCALE * (model.C @ x + g * model.D * du)
        if disturbance is not None:
            flow += disturbance(k)
        x = model.A @ x + g * model.B * du
        out["u"].append(command)
        out["y"].append(flow)
        out["status"].append(ctrl.status)
        out["info"].append(dict(ctrl.info))
    out["u"] = np.array(out["u"])
    out["y"] = np.array(out["y"])
    out["status"] = np.array(out["status"])
    return out


def assert_limits(ctrl, model, u):
    """Stroke and rate limits on every applied command (the first move from the operating point)."""
    assert np.all(np.isfinite(u))
    assert np.all(u >= ctrl.stroke_min - TOL) and np.all(u <= ctrl.stroke_max + TOL)
    moves = np.diff(np.concatenate([[model.command0], u]))
    assert np.all(np.abs(moves) <= ctrl.rate_limit * ctrl.sample_time + TOL)


def settling(y, target, band, start=0):
    """Samples from ``start`` until ``y`` stays within ``band`` of ``target``."""
    outside = np.nonzero(np.abs(y[start:] - target) > band)[0]
    return 0 if outside.size == 0 else int(outside[-1]) + 1


R1 = 5.5 * LPM


@pytest.mark.parametrize("gain, disturbance, schedule", [
    (1.0, None, False),
    (1.2, None, False),
    (0.8, None, False),
    (1.0, 0.3, False),
    (1.2, 0.3, False),
    (1.0, None, True),
])
def test_step_settles_without_offset(model, gain, disturbance, schedule):
    ctrl = make(model, gain_schedule=schedule)
    fs = round(1.0 / ctrl.sample_time)
    n, k_dist = 12 * fs, 6 * fs
    dist = None if disturbance is None else (lambda k: disturbance * LPM if k >= k_dist else 0.0)
    run = closed_loop(ctrl, model, lambda k: R1, n, gain=gain, disturbance=dist, schedule=schedule)
    y = run["y"]
    step = R1 - model.flow0
    assert (y[:k_dist].max() - R1) / step < 0.10  # overshoot
    assert settling(y[:k_dist], R1, 0.02 * step) < 2 * fs  # open loop: tau = 1.2 s, 2 % in ~5 s
    if disturbance is not None:
        assert settling(y, R1, 0.02 * step, start=k_dist) < 2 * fs
    assert abs(np.mean(y[-fs:]) - R1) < 1e-4 * LPM  # offset-free
    assert_limits(ctrl, model, run["u"])
    assert not np.any(run["status"] & FALLBACK)
    if schedule:
        u_prev = run["u"][-2]
        assert run["info"][-1]["alpha"] == pytest.approx(model.gain_at(u_prev) / model.dc_gain)


def test_tight_rate_limit_is_active_and_met(model):
    rate = 0.005  # m/s: 0.083 mm a cycle, the step needs ~1.6 mm
    ctrl = make(model, rate_limit=rate)
    run = closed_loop(ctrl, model, lambda k: R1, 600)
    assert_limits(ctrl, model, run["u"])
    limited = (run["status"] & RATE_LIMITED) != 0
    assert limited[:10].all()
    moves = np.abs(np.diff(np.concatenate([[model.command0], run["u"]])))
    assert np.all(moves[limited] == pytest.approx(rate * ctrl.sample_time, abs=1e-9))
    assert abs(np.mean(run["y"][-60:]) - R1) < 1e-4 * LPM


def test_unreachable_reference_saturates_without_windup(model):
    ctrl = make(model)
    fs = 60
    high = 12.0 * LPM  # beyond the flow at stroke_min (~7.7 L/min)
    k_back = 5 * fs

    def ref(k):
        return high if k < k_back else R1

    run = closed_loop(ctrl, model, ref, k_back + 4 * fs)
    u, y, status = run["u"], run["y"], run["status"]
    assert_limits(ctrl, model, u)
    assert u[k_back - 1] == pytest.approx(STROKE[0], abs=1e-12)
    assert np.all(status[2 * fs:k_back] & SATURATED)
    assert u[k_back + 1] > u[k_back - 1] + 1e-5  # leaves the limit at once
    fresh = closed_loop(make(model), model, lambda k: R1, 4 * fs)
    t_fresh = settling(fresh["y"], R1, 0.02 * (R1 - model.flow0))
    t_back = settling(y[k_back:], R1, 0.02 * (R1 - model.flow0))
    assert t_back < 2 * fs and t_back < t_fresh + fs  # no windup: as quick as a fresh step (larger here)


def _failing(nu):
    def solve(*args, **kwargs):
        return {"x": np.zeros(nu), "lam_x": np.zeros(nu), "lam_a": np.zeros(nu), "success": False,
                "iterations": 0.0}
    return solve


def test_forced_failure_uses_the_plan_then_the_pi(model):
    ctrl = make(model)
    nu, fs = ctrl.control_horizon, 60
    k_fail, k_ok, n = 3, 12 * fs, 13 * fs
    solve = ctrl._solve_qp
    plan_at_fail = {}

    def ref(k):
        if k == k_fail:  # the controller is about to fail: keep the last plan (moves in m)
            plan_at_fail["moves"] = ctrl.state[list(ctrl.state_names).index("plan_0"):][:nu].copy()
            ctrl._solve_qp = _failing(nu)
        if k == k_ok:
            ctrl._solve_qp = solve
        return R1

    run = closed_loop(ctrl, model, ref, n)
    u, status, info = run["u"], run["status"], run["info"]
    assert_limits(ctrl, model, u)
    failed = slice(k_fail, k_ok)
    assert np.all(status[failed] & FALLBACK)
    assert all(i["fallback"] == 1.0 for i in info[failed])
    assert not np.any(status[:k_fail] & FALLBACK) and not np.any(status[k_ok:] & FALLBACK)
    # the shifted plan first: moves 1 .. Nu-1 of the last good plan, then the PI
    moves = np.diff(u)[k_fail - 1:k_fail - 1 + nu - 1]
    np.testing.assert_allclose(moves, plan_at_fail["moves"][1:], atol=1e-15)
    assert all("fallback_plan" in i for i in info[k_fail:k_fail + nu - 1])
    assert all("fallback_pi" in i for i in info[k_fail + nu - 1:k_ok])
    # the loop went on and the PI tracked: settled at the reference before the solver came back
    assert abs(np.mean(run["y"][k_ok - fs:k_ok]) - R1) < 0.01 * (R1 - model.flow0)
    assert abs(np.mean(run["y"][-30:]) - R1) < 0.01 * (R1 - model.flow0)


@pytest.mark.parametrize("bad", ["nan", "off_bounds", "nan_data", "ill_posed"])
def test_bad_solutions_are_rejected(model, bad):
    ctrl = make(model, stroke_min=13e-3, stroke_max=15e-3)
    nu = ctrl.control_horizon

    def solve(h, g, a, lbx, ubx, lba, uba, x0, lam_x0, lam_a0):
        if bad == "nan_data":  # qrqp would report success on it
            return MPCController._solve_qp(ctrl, h, g * np.nan, a, lbx, ubx, lba, uba, x0, lam_x0, lam_a0)
        if bad == "ill_posed":  # lbx > ubx: the solver raises, _solve_qp reports a failure
            return MPCController._solve_qp(ctrl, h, g, a, ubx + 1.0, lbx, lba, uba, x0, lam_x0, lam_a0)
        x = np.full(nu, np.nan) if bad == "nan" else np.full(nu, 50.0)  # 50 mm moves
        return {"x": x, "lam_x": np.zeros(nu), "lam_a": np.zeros(nu), "success": True, "iterations": 1.0}

    ctrl._solve_qp = solve
    run = closed_loop(ctrl, model, lambda k: 9.0 * LPM, 120)
    assert np.all(run["status"] & FALLBACK)
    assert_limits(ctrl, model, run["u"])
    assert np.any(run["status"] & SATURATED)  # the PI drove into the (narrow) stroke


def test_warm_start_is_the_shifted_solution(model):
    ctrl = make(model)
    solve = ctrl._solve_qp
    calls = []

    def recording(*args):
        sol = solve(*args)
        calls.append((args, sol))
        return sol

    ctrl._solve_qp = recording
    run = closed_loop(ctrl, model, lambda k: R1, 30)
    assert not np.any(run["status"] & FALLBACK)
    for (_, previous), (args, _) in zip(calls, calls[1:]):
        x0, lam_x0, lam_a0 = args[7:]
        shifted = np.append(moves_of(previous["x"])[1:], 0.0)  # the QP is in positions; the plan is moves
        shifted[np.abs(shifted) < MOVE_FLOOR] = 0.0  # moves of rounding size start at zero
        np.testing.assert_allclose(x0, np.cumsum(shifted), rtol=1e-12, atol=1e-15)  # via m
        # zero multipliers: a solve's length is bounded (see the module docstring)
        np.testing.assert_array_equal(lam_x0, np.zeros_like(lam_x0))
        np.testing.assert_array_equal(lam_a0, np.zeros_like(lam_a0))
    assert np.median([sol["iterations"] for _, sol in calls]) <= 2  # the shifted plan is nearly the answer


def test_missing_measurements_are_held(model):
    ctrl = make(model)
    drop = set(range(30, 45)) | {100}
    run = closed_loop(ctrl, model, lambda k: R1, 600, drop=drop)
    assert_limits(ctrl, model, run["u"])
    held = (run["status"] & HELD) != 0
    assert held[sorted(drop)].all() and held.sum() == len(drop)
    assert abs(np.mean(run["y"][-60:]) - R1) < 1e-4 * LPM


def test_non_finite_reference_holds_the_command(model):
    ctrl = make(model)
    run = closed_loop(ctrl, model, lambda k: math.nan if 20 <= k < 25 else R1, 40)
    u, status = run["u"], run["status"]
    assert np.all(status[20:25] & HELD)
    assert np.all(u[20:25] == u[19])
    assert_limits(ctrl, model, u)


def test_bumpless_reset(model):
    ctrl = make(model, gain_schedule=True)
    command, flow = 12.0e-3, 5.3 * LPM
    ctrl.reset(command, [flow, PRESSURE])
    assert ctrl.state[list(ctrl.state_names).index("u_prev")] == command
    for _ in range(5):  # at rest with r = y: no move
        assert ctrl.step(flow, [flow, PRESSURE]) == pytest.approx(command, abs=1e-12)
    ctrl.reset(command, [math.nan, PRESSURE])
    assert math.isfinite(ctrl.step(flow, [flow, PRESSURE]))


def test_round_trip_gives_identical_outputs(model):
    ctrl = make(model, gain_schedule=True, horizon=30, control_horizon=6, move_weight=0.1)
    rng = np.random.default_rng(3)
    run = closed_loop(ctrl, model, lambda k: R1, 45)
    data = json.loads(json.dumps(ctrl.to_dict()))
    assert data["kind"] == "mpc" and data["state_names"] == list(ctrl.state_names)
    try:
        copy = block_from_dict(data)
    except ImportError:  # another kind's module is missing: the MPC's own loader
        copy = MPCController.from_params(data["params"])
        copy.set_state(data["state"])
    assert isinstance(copy, MPCController)
    assert copy.params() == ctrl.params()
    np.testing.assert_array_equal(copy.state, ctrl.state)
    flow = run["y"][-1]
    for k in range(60):
        r = 4.0 * LPM if k >= 20 else R1
        y = [math.nan if k == 30 else flow + rng.normal(0.0, 0.02) * LPM, PRESSURE]
        a, b = ctrl.step(r, y), copy.step(r, y)
        assert a == b and ctrl.status == copy.status
        flow += (a - model.command0) * 1e-4  # any plant will do: both see the same inputs


def test_params_are_validated(model):
    good = make(model).params()
    with pytest.raises(ControllerError, match="horizon"):
        MPCController.from_params({**good, "control_horizon": 41})
    with pytest.raises(ControllerError, match="missing rate_limit"):
        MPCController.from_params({k: v for k, v in good.items() if k != "rate_limit"})
    with pytest.raises(ControllerError, match="unknown key.*horizn"):
        MPCController.from_params({**good, "horizn": 3})
    with pytest.raises(ControllerError, match="mpc.model"):
        MPCController.from_params({**good, "model": {"A": [[0.5]]}})
    with pytest.raises(ControllerError, match="gain_schedule"):
        MPCController.from_params({**good, "gain_schedule": "yes"})
    with pytest.raises(ControllerError, match="plan_age"):
        make(model).set_state(np.concatenate([make(model).state[:-2], [2.5, 0.0]]))


@pytest.mark.parametrize("kwargs, name", [
    ({"horizon": 0}, "horizon"),
    ({"horizon": 10.5}, "horizon"),
    ({"control_horizon": 0}, "control_horizon"),
    ({"horizon": 5, "control_horizon": 6}, "control_horizon"),
    ({"output_weight": 0.0}, "output_weight"),
    ({"move_weight": -1.0}, "move_weight"),
    ({"stroke_max": STROKE[0]}, "stroke_max"),
    ({"rate_limit": 0.0}, "rate_limit"),
    ({"max_iter": 0}, "max_iter"),
    ({"observer_disturbance_noise": 0.0}, "observer_disturbance_noise"),
    ({"observer_state_noise": -0.1}, "observer_state_noise"),
    ({"observer_measurement_noise": math.nan}, "observer_measurement_noise"),
    ({"fallback_kp": 10.0}, "fallback_kp"),  # the plant gain is negative
    ({"fallback_kp": 0.0, "fallback_ki": 0.0}, "fallback_kp"),
])
def test_constructor_rejects(model, kwargs, name):
    with pytest.raises(ControllerError, match=name):
        make(model, **kwargs)


def test_default_fallback_gains(model):
    kp, ki = default_fallback_gains(model)
    tau = dominant_time_constant(model)
    assert tau == pytest.approx(-model.sample_time / math.log(max(np.linalg.eigvals(model.A).real)), rel=1e-9)
    assert kp < 0 and ki < 0  # the plant's gain is negative
    assert kp * model.dc_gain == pytest.approx(tau / (tau + model.sample_time))
    assert kp / ki == pytest.approx(tau)


def test_solve_time_is_reported(model):
    ctrl = make(model)
    run = closed_loop(ctrl, model, lambda k: R1 if k < 150 else 4.5 * LPM, 300)
    times = np.array([i["solve_time_s"] for i in run["info"]])
    iterations = np.array([i["iterations"] for i in run["info"]])
    assert np.all(np.isfinite(times)) and np.all(times > 0)
    assert np.all(iterations >= 0) and iterations.max() <= ctrl.max_iter
    print(f"MPC N={ctrl.horizon} Nu={ctrl.control_horizon}: median solve {np.median(times) * 1e6:.0f} us, "
          f"max {times.max() * 1e6:.0f} us, max iterations {iterations.max():.0f}")


@pytest.mark.parametrize("kwargs", [{}, {"gain_schedule": True, "control_horizon": 5}, {"move_weight": 1e-3}])
def test_qp_cost_is_the_cost_of_simulating_the_model(model, kwargs):
    """Independent of the condensing: for random plans p, 1/2 p'Hp + g'p = J(p) - J(0), J the cost of running
    the model from the step's x_hat and d_hat, with the command u_prev + p[min(i, Nu-1)] at sample k+i."""
    ctrl = make(model, reference_time_constant=0.0, **kwargs)
    captured = []
    solve = ctrl._solve_qp

    def recording(*args):
        captured.append([np.array(a, copy=True) for a in args])
        return solve(*args)

    ctrl._solve_qp = recording
    run = closed_loop(ctrl, model, lambda k: R1 if k > 3 else model.flow0, 12)
    assert not np.any(run["status"] & FALLBACK)
    u_prev = ctrl.state[ctrl._i_u]
    r = 0.8 * R1
    captured.clear()
    ctrl.step(r, [R1, math.nan])
    h, g = captured[-1][0], captured[-1][1]
    x0, d = ctrl.state[:model.order].copy(), ctrl.state[ctrl._i_d] / OUTPUT_SCALE
    du_prev = (u_prev - model.command0) / INPUT_SCALE
    alpha = ctrl._alpha(u_prev)
    ref = (r - model.flow0) / OUTPUT_SCALE
    nu = ctrl.control_horizon

    def cost(p):
        x, total = x0.copy(), 0.0
        for i in range(ctrl.horizon):
            du = du_prev + p[min(i, nu - 1)]
            total += ctrl.output_weight * (model.C @ x + alpha * model.D * du + d - ref) ** 2
            x = model.A @ x + alpha * model.B * du
        moves = np.diff(np.concatenate([[0.0], p]))
        return total + ctrl.move_weight * float(moves @ moves)

    rng = np.random.default_rng(2)
    for _ in range(5):
        p = rng.normal(scale=2.0, size=nu)
        np.testing.assert_allclose(0.5 * p @ h @ p + g @ p, cost(p) - cost(np.zeros(nu)), rtol=1e-9, atol=1e-9)


def test_a_wild_flow_sample_does_not_wreck_the_observer(model):
    """1e300 and 1e308 are not flows: the observer predicts through them (HELD) and the loop goes on."""
    ctrl = make(model)
    ctrl.reset(model.command0, [model.flow0, PRESSURE])
    x, flow, statuses = np.zeros(model.order), model.flow0, []
    for k in range(60):
        measured = {10: 1e300, 11: 1e308, 12: -1e308}.get(k, flow)
        command = ctrl.step(R1, [measured, PRESSURE])
        statuses.append(ctrl.status)
        assert np.all(np.isfinite(ctrl.state)), k
        du = (command - model.command0) / INPUT_SCALE
        flow = model.flow0 + OUTPUT_SCALE * (model.C @ x + model.D * du)
        x = model.A @ x + model.B * du
    statuses = np.array(statuses)
    assert np.all(statuses[10:13] & HELD) and not np.any(statuses[13:] & (HELD | FALLBACK))
    assert abs(flow - R1) < 0.01 * R1


def test_a_state_off_the_stroke_is_refused_on_load(model):
    from controllers.base import block_from_dict

    data = make(model).to_dict()
    data["state"][data["state_names"].index("u_prev")] = STROKE[1] + 1e-3
    with pytest.raises(ControllerError, match=r"mpc.state.u_prev = .* must be within the stroke"):
        block_from_dict(data)


def test_the_composite_takes_the_mpc_laws_last_command(model):
    """The last command of an MPC law is u_prev, not its last state entry (the fallback PI's integral)."""
    from controllers.kalman import EstimatedController, KalmanFlowEstimator

    law = make(model)
    closed_loop(law, model, lambda k: R1, 10)
    law.state[law._i_int] += 5e-3  # an integral off the command, as after a fallback
    est = KalmanFlowEstimator(model, flow_time_constant=0.02, flow_variance=(1e-3 * OUTPUT_SCALE) ** 2)
    both = EstimatedController(law, est)
    assert both.state[-1] == law.state[law._i_u] != law.state[-1]


def test_a_move_weight_too_light_for_the_qp_is_refused(model):
    with pytest.raises(ControllerError, match="move_weight"):
        make(model, move_weight=1e-4)
