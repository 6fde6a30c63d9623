"""PI/PID, tuning and the Kalman estimator, on the identified rig model (closed loops against the linear model)."""

import json
import math
from pathlib import Path

import control
import numpy as np
import pytest

from controllers.base import HELD, OUTLIER, RATE_LIMITED, SATURATED, ControllerError, block_from_dict
from controllers.kalman import EstimatedController, KalmanFlowEstimator, kalman_from_sensors
from controllers.model import INPUT_SCALE, OUTPUT_SCALE, load_linear_model
from controllers.pid import PIController, PIDController
from controllers.tuning import TuningError, loop_response, tune_pid
from pwmctl.params import LPM, MM
from pwmctl.rig.sensors import PUMP_PRESSURE_TRANSDUCER, TURBINE_FLOW_METER

MODEL_FILE = Path(__file__).parents[1] / "scenarios" / "models" / "omara-rig.json"
LIMITS = {"stroke_min": 0.0, "stroke_max": 23.0 * MM, "rate_limit": 0.4}
NAN2 = [math.nan, math.nan]


@pytest.fixture(scope="module")
def model():
    return load_linear_model(MODEL_FILE)


def linear_loop(model, controller, reference, n, *, disturbance=None, gain=1.0, noise=0.0, seed=0):
    """The controller on the linear model; y passed at k is the mean flow of interval k-1."""
    rng = np.random.default_rng(seed)
    x = np.linalg.solve(np.eye(model.order) - model.A, model.B * 0.0)
    controller.reset(model.command0, [model.flow0, math.nan])
    y_last = model.flow0
    ys, us = [], []
    for k in range(n):
        u = controller.step(reference(k), [y_last + noise * LPM * rng.standard_normal(), math.nan])
        du = gain * (u - model.command0) / INPUT_SCALE
        d = disturbance(k) if disturbance else 0.0
        y_last = model.flow0 + OUTPUT_SCALE * float(model.C @ x + model.D * du) + d
        x = model.A @ x + model.B * du
        ys.append(y_last)
        us.append(u)
    return np.array(ys), np.array(us)


# --- model ------------------------------------------------------------------------------------------------------

def test_model_realization_matches_the_identified_transfer_function(model):
    from pwmctl.identify.pipeline import load_model

    tf = load_model(MODEL_FILE)["discrete"]
    f = np.array([0.01, 0.1, 1.0, 5.47, 20.0])
    z = np.exp(2j * np.pi * f * model.sample_time)
    np.testing.assert_allclose(model.frequency_response(f), tf(z), rtol=1e-9)
    assert model.dc_gain == pytest.approx(control.dcgain(tf), rel=1e-9)


def test_resampled_model_is_the_exact_lifting(model):
    lifted = model.resampled(3)
    du = 0.4  # mm, held
    x = np.zeros(model.order)
    means = []
    for _ in range(10):
        ys = []
        for _ in range(3):
            ys.append(model.C @ x + model.D * du)
            x = model.A @ x + model.B * du
        means.append(np.mean(ys))
    xl = np.zeros(model.order)
    for k in range(10):
        assert lifted.C @ xl + lifted.D * du == pytest.approx(means[k], rel=1e-12, abs=1e-15)
        xl = lifted.A @ xl + lifted.B * du
    assert lifted.dc_gain == pytest.approx(model.dc_gain, rel=1e-12)


# --- PID --------------------------------------------------------------------------------------------------------

def pi(model, **kw):
    return PIController(model.sample_time, -6.8 * MM / LPM, -36.0 * MM / LPM, **{**LIMITS, **kw})


def test_bumpless_start(model):
    for b in (0.0, 0.5, 1.0):
        c = PIDController(model.sample_time, -6.8 * MM / LPM, -36 * MM / LPM, -0.05 * MM / LPM, setpoint_weight=b,
                          derivative_weight=0.5, **LIMITS)
        c.reset(14.0 * MM, [4.6 * LPM, math.nan])
        assert c.step(4.6 * LPM, [4.6 * LPM, math.nan]) == pytest.approx(14.0 * MM, rel=1e-12)


def test_rate_and_stroke_limits_hold_and_are_flagged(model):
    c = pi(model, rate_limit=0.05)
    c.reset(model.command0, [model.flow0, math.nan])
    u_prev = model.command0
    flags = 0
    for k in range(300):
        u = c.step(model.flow0 + (8.0 if k < 150 else -6.0) * LPM, [model.flow0, math.nan])
        assert 0.0 <= u <= 23.0 * MM
        assert abs(u - u_prev) <= 0.05 * model.sample_time * (1 + 1e-12)
        flags |= c.status
        u_prev = u
    assert flags & RATE_LIMITED and flags & SATURATED


def test_back_calculation_anti_windup_recovers_faster_than_windup(model):
    """An unreachable reference (16.8 L/min > the pump's 13.3) for 2 s, then back to the operating point."""
    def run(tracking_time):
        c = pi(model, tracking_time=tracking_time)
        integral = []

        def reference(k):
            integral.append(c.state[0])
            return model.flow0 + (12.0 if k < 120 else 0.0) * LPM

        ys, us = linear_loop(model, c, reference, 400)
        err = np.abs(ys[120:] - model.flow0) / LPM
        return int(np.nonzero(err > 0.05)[0][-1]), min(integral), us

    rec_aw, low_aw, us = run(None)
    rec_windup, low_windup, _ = run(1e6)
    assert us[100:120].max() == 0.0  # saturated at the stroke's end
    assert low_aw > -1e-3  # back-calculation keeps the integral at the stroke's end
    assert low_windup == pytest.approx(-23.0 * MM)  # without it, only the last-resort clamp (a stroke beyond) holds it
    assert rec_aw + 20 < rec_windup  # sooner back within 0.05 L/min


def test_a_missing_flow_sample_commands_the_integral_and_a_missing_reference_holds(model):
    """A meter dropout: not the transient's last command, but the law's steady output, the integral frozen."""
    c = PIDController(model.sample_time, -6.8 * MM / LPM, -36 * MM / LPM, -0.05 * MM / LPM, setpoint_weight=0.7,
                      **LIMITS)
    c.reset(model.command0, [model.flow0, math.nan])
    r = model.flow0 + LPM
    u = c.step(r, [model.flow0, math.nan])  # a 1 L/min error: the P part moves the command well off the integral
    integral = c.state[0]
    steady = integral + c.kp * (c.setpoint_weight - 1.0) * r
    assert abs(u - steady) > 3 * MM
    held = c.step(r, NAN2)
    assert held == pytest.approx(steady, rel=1e-12) and c.status & HELD
    assert c.state[0] == integral and c.state[1] == 0.0  # the integral frozen, the derivative cleared
    assert c.step(r, NAN2) == held  # and it stays there for the dropout's length
    state = c.state.copy()
    assert c.step(math.nan, [model.flow0, math.nan]) == held and c.status == HELD  # no reference: hold
    np.testing.assert_array_equal(c.state, state)
    slow = PIDController(model.sample_time, -6.8 * MM / LPM, -36 * MM / LPM, tracking_time=100.0,
                         **{**LIMITS, "rate_limit": 0.01})
    slow.reset(model.command0, [model.flow0, math.nan])
    for _ in range(5):  # the integral runs ahead of the rate-limited command
        slow.step(r, [model.flow0 - LPM, math.nan])
    before = slow.last_command
    assert abs(slow.state[0] - before) > 3 * MM
    slow.step(r, NAN2)  # still within the rate limit
    assert abs(slow.last_command - before) <= 0.01 * model.sample_time * (1 + 1e-12)
    assert slow.status & RATE_LIMITED and slow.status & HELD


def test_filtered_derivative_kick_is_bounded_by_kd_over_tf_plus_ts(model):
    kd = -0.5 * MM / LPM
    c = PIDController(model.sample_time, -6.8 * MM / LPM, -1e-9, kd, derivative_weight=1.0, derivative_filter=10,
                      stroke_min=-1.0, stroke_max=1.0, rate_limit=1e6)
    c.reset(0.0, [0.0, math.nan])
    u = c.step(LPM, [0.0, math.nan])  # a 1 L/min step in the error
    p_part = -6.8 * MM
    assert u - p_part == pytest.approx(kd * LPM / (c.filter_time + c.sample_time), rel=1e-9)


def test_controller_tf_agrees_with_error_response(model):
    c = PIDController(model.sample_time, -6.8 * MM / LPM, -36 * MM / LPM, -0.05 * MM / LPM, **LIMITS)
    f = np.array([0.05, 0.5, 5.0, 25.0])
    z = np.exp(2j * np.pi * f * c.sample_time)
    np.testing.assert_allclose(c.to_tf()(z), c.error_response(z), rtol=1e-9)


def test_pid_round_trip_and_validation(model):
    c = PIDController(model.sample_time, -6.8 * MM / LPM, -36 * MM / LPM, -0.05 * MM / LPM, setpoint_weight=0.7,
                      **LIMITS)
    c.reset(14 * MM, [4.7 * LPM, math.nan])
    c.step(5.2 * LPM, [4.7 * LPM, math.nan])
    twin = block_from_dict(json.loads(json.dumps(c.to_dict())))
    for k in range(20):
        y = [(4.7 + 0.02 * k) * LPM, math.nan]
        assert twin.step(5.2 * LPM, y) == c.step(5.2 * LPM, y)
    with pytest.raises(ControllerError, match="share one sign"):
        PIController(model.sample_time, -1.0, 1.0, **LIMITS)
    with pytest.raises(ControllerError, match=r"pid.stroke_max = 0.0: must be a finite number > 0"):
        PIDController(model.sample_time, -1.0, -1.0, stroke_min=0.0, stroke_max=0.0, rate_limit=1.0)
    with pytest.raises(ControllerError, match="kind = 'lqg'"):
        block_from_dict({"kind": "lqg", "params": {}})


# --- tuning -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["pi", "pid"])
def test_ms_constrained_tuning_meets_its_bounds_and_is_stable(model, kind):
    r = tune_pid(model, kind=kind, max_sensitivity=1.4, max_complementary_sensitivity=1.0, **LIMITS)
    a = r.achieved
    assert a["stable"]
    assert a["max_sensitivity"] <= 1.4 * (1 + 1e-4)
    assert a["max_complementary_sensitivity"] <= 1.0 * (1 + 1e-4)
    # Ms bounds the margins (Astrom and Hagglund): GM >= Ms/(Ms-1), PM >= 2 asin(1/(2 Ms)).
    assert a["gain_margin_db"] >= 20 * math.log10(1.4 / 0.4) - 1e-6
    assert a["phase_margin_deg"] >= math.degrees(2 * math.asin(1 / 2.8)) - 1e-6
    # A looser Ms buys integral gain (the objective).
    looser = tune_pid(model, kind=kind, max_sensitivity=2.0, max_complementary_sensitivity=1.3, **LIMITS)
    assert abs(looser.controller.ki) > abs(r.controller.ki)


def test_margins_agree_with_python_control(model):
    r = tune_pid(model, kind="pi", **LIMITS)
    loop = r.controller.to_tf() * model.to_tf() * control.tf([1], [1, 0], model.sample_time)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(loop)
    a = r.achieved
    assert a["phase_margin_deg"] == pytest.approx(pm, abs=0.05)
    assert a["crossover_hz"] == pytest.approx(wgc / (2 * math.pi), rel=1e-3)
    assert a["gain_margin_db"] == pytest.approx(20 * math.log10(gm), abs=0.05)
    poles = control.poles(control.feedback(loop, 1))
    assert a["stable"] == bool(np.all(np.abs(poles) < 1))


def test_loop_shaping_hits_crossover_and_phase_margin(model):
    for kind in ("pi", "pid"):
        r = tune_pid(model, kind=kind, method="loop-shaping", crossover_frequency=0.5,
                     phase_margin=math.radians(55), **LIMITS)
        L = loop_response(r.controller, model, np.array([0.5]))[0]
        assert abs(L) == pytest.approx(1.0, rel=1e-9)
        assert math.degrees(np.angle(L)) + 180 == pytest.approx(55.0, abs=1e-6)
        assert r.achieved["crossover_hz"] == pytest.approx(0.5, rel=1e-3)


def test_unreachable_specification_is_refused(model):
    with pytest.raises(TuningError, match="not reachable with a PI"):
        tune_pid(model, method="loop-shaping", crossover_frequency=25.0, phase_margin=math.radians(80), **LIMITS)
    with pytest.raises(TuningError, match="max_sensitivity = 0.9"):
        tune_pid(model, max_sensitivity=0.9, **LIMITS)


def test_tuned_pi_tracks_a_step_on_the_model_without_overshoot(model):
    r = tune_pid(model, **LIMITS)
    ys, _ = linear_loop(model, r.controller, lambda k: model.flow0 + (LPM if k >= 30 else 0.0), 240)
    step = (ys[30:] - model.flow0) / LPM
    assert step.max() < 1.05
    assert abs(step[-30:].mean() - 1.0) < 0.005


# --- Kalman estimator -------------------------------------------------------------------------------------------

def meter_run(model, est, n, *, dropout=(), outlier_at=None, step_at=None, seed=3):
    """The linear plant under a PRBS-like command, a turbine meter (lag + noise), the estimator on it."""
    rng = np.random.default_rng(seed)
    a = math.exp(-model.sample_time / TURBINE_FLOW_METER.time_constant)
    x = np.zeros(model.order)
    meter = model.flow0
    u_prev = model.command0
    est.reset(u_prev, [model.flow0, math.nan])
    true, estimate, raw, status = [], [], [], []
    for k in range(n):
        du = (u_prev - model.command0) / INPUT_SCALE
        f = model.flow0 + OUTPUT_SCALE * float(model.C @ x + model.D * du)
        if step_at is not None and k >= step_at:
            f += 0.5 * LPM
        x = model.A @ x + model.B * du
        meter = a * meter + (1 - a) * f
        z = meter + TURBINE_FLOW_METER.noise_std * rng.standard_normal()
        if k in dropout:
            z = math.nan
        if k == outlier_at:
            z += 3.0 * LPM
        estimate.append(est.step(u_prev, [z, math.nan]))
        status.append(est.status)
        true.append(f)
        raw.append(z)
        u_prev = model.command0 + (0.3 * MM if (k // 40) % 2 else -0.3 * MM)
    return np.array(true), np.array(estimate), np.array(raw), np.array(status)


def estimator(model, **kw):
    return kalman_from_sensors(model, TURBINE_FLOW_METER, PUMP_PRESSURE_TRANSDUCER, **kw)


def test_measurement_covariances_come_from_the_sensor_models(model):
    est = estimator(model)
    f = TURBINE_FLOW_METER
    assert est.flow_variance == pytest.approx(f.noise_std ** 2 + f.quantization ** 2 / 12, rel=1e-12)
    p = PUMP_PRESSURE_TRANSDUCER
    from controllers.kalman import PRESSURE_MODEL_STD_BAR

    # the transducer's own variance plus the channel's model error (documented in controllers/kalman.py)
    assert est.pressure_variance == pytest.approx(p.noise_std ** 2 + p.quantization ** 2 / 12
                                                  + (PRESSURE_MODEL_STD_BAR * 1e5) ** 2, rel=1e-12)


def test_estimate_is_closer_to_the_true_flow_than_the_meter(model):
    true, est, raw, _ = meter_run(model, estimator(model), 600)
    err_est = np.std((est - true)[100:]) / LPM
    err_raw = np.std((raw - true)[100:]) / LPM
    assert err_est < 0.5 * err_raw


def test_dropout_predicts_and_outlier_is_rejected(model):
    true, est, _, status = meter_run(model, estimator(model), 400, dropout=range(150, 200), outlier_at=300)
    assert np.all(status[150:200] & HELD)
    assert np.max(np.abs(est[150:200] - true[150:200])) < 0.1 * LPM  # the model carries it
    assert status[300] & OUTLIER
    assert abs(est[300] - est[299]) < 0.1 * LPM


def test_a_lasting_change_is_taken_after_the_outlier_gate(model):
    true, est, _, status = meter_run(model, estimator(model, outlier_sigma=2.0), 500, step_at=250)
    assert np.abs(est[350:] - true[350:]).mean() < 0.05 * LPM


def test_estimator_round_trip_and_composition(model):
    est = estimator(model, sensors=("flow", "pressure"))
    law = tune_pid(model, **LIMITS).controller
    ctrl = EstimatedController(law, est)
    ctrl.reset(model.command0, [model.flow0, 0.0])
    ctrl.step(model.flow0 + LPM, [model.flow0, 0.0])
    twin = block_from_dict(json.loads(json.dumps(ctrl.to_dict())))
    assert isinstance(twin.estimator, KalmanFlowEstimator)
    for k in range(30):
        y = [model.flow0 + 0.01 * k * LPM if k % 7 else math.nan, 0.1 * k * 1e5]
        assert twin.step(model.flow0 + LPM, y) == ctrl.step(model.flow0 + LPM, y)
    ctrl.step(model.flow0 + LPM, NAN2)
    assert ctrl.status & HELD


@pytest.mark.parametrize("tau, ms, mt", [(0.0, 1.4, 1.0), (0.02, 1.7, 1.3)])
def test_batched_pi_scan_is_the_one_at_a_time_bisection(model, tau, ms, mt):
    """The tuner's batched, pruned scan gives, to the bit, what bisecting each kp in turn with single checks gives."""
    from controllers.pid import pid_response
    from controllers.tuning import (
        _closed_loop_stable,
        _Gains,
        _pi_feasible,
        _pi_scan,
        feedback_response,
        frequency_grid,
    )

    Ts = model.sample_time
    f = frequency_grid(model)
    z = np.exp(2j * np.pi * f * Ts)
    s = INPUT_SCALE / OUTPUT_SCALE
    G = model.frequency_response(f) * feedback_response(z, Ts, tau) * s
    sign = -1.0 if model.dc_gain < 0 else 1.0

    def feasible_one(kp, ki):  # one PI's check, as the scan made it before it was batched
        loop = sign * pid_response(z, kp, ki, 0.0, 0.0, Ts) * G
        margins = np.concatenate([ms - np.abs(1.0 / (1.0 + loop)), mt - np.abs(loop / (1.0 + loop))])
        return margins.min() >= 0.0 and _closed_loop_stable(_Gains(sign * kp * s, sign * ki * s), model, tau)

    kps = np.geomspace(1e-3, 1e2, 61) / (abs(model.dc_gain) * s)
    best = None
    for kp in kps:
        lo, hi = 0.0, kp / Ts
        if not feasible_one(kp, 1e-9 * hi):
            continue
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if feasible_one(kp, mid) else (lo, mid)
        if best is None or lo > best[1]:
            best = (kp, lo)
    scanned = _pi_scan(kps, z, G, sign, s, ms, mt, model, tau)
    assert best is not None and scanned is not None
    assert (scanned[0], scanned[1]) == best
    # The batched check itself, on both sides of the boundary and at it, for every kp of the grid.
    kp_grid, factor = np.meshgrid(kps, [0.5, 1 - 1e-9, 1.0, 1 + 1e-9, 2.0], indexing="ij")
    ki_grid = best[1] * factor
    batched = _pi_feasible(kp_grid.ravel(), ki_grid.ravel(), z, G, sign, s, ms, mt, model, tau)
    single = [feasible_one(kp, ki) for kp, ki in zip(kp_grid.ravel(), ki_grid.ravel())]
    assert batched.tolist() == single
    assert any(single) and not all(single)


def test_pid_tuning_skips_a_polish_that_runs_off_to_no_controller(model):
    """SLSQP from the PI optimum ran off to kp = 0 with kd = -2.7e29 here, which no PID can be built from."""
    r = tune_pid(model, kind="pid", max_sensitivity=2.0, max_complementary_sensitivity=1.3,
                 sensor_time_constant=0.02, **LIMITS)
    pi = tune_pid(model, kind="pi", max_sensitivity=2.0, max_complementary_sensitivity=1.3,
                  sensor_time_constant=0.02, **LIMITS)
    assert r.achieved["stable"]
    assert r.achieved["max_sensitivity"] <= 2.0 * (1 + 1e-6)
    assert r.achieved["max_complementary_sensitivity"] <= 1.3 * (1 + 1e-6)
    assert abs(r.controller.ki) >= abs(pi.controller.ki) * (1 - 1e-9)  # never worse than the PI it starts from


def test_ms_constrained_pi_is_the_best_on_a_brute_force_grid(model):
    """No feasible (kp, ki) on a grid around the optimum has a larger integral gain (the objective)."""
    r = tune_pid(model, **LIMITS)
    kp0, ki0 = r.controller.kp, r.controller.ki
    from controllers.tuning import _closed_loop_stable, frequency_grid

    f = frequency_grid(model)
    z = np.exp(2j * np.pi * f * model.sample_time)
    plant = model.frequency_response(f) / z  # the controller reads the last interval's flow

    def feasible(c):
        L = c.error_response(z) * plant
        return (np.abs(1 / (1 + L)).max() <= 1.4 * (1 + 1e-9) and np.abs(L / (1 + L)).max() <= 1.0 * (1 + 1e-9)
                and _closed_loop_stable(c, model, 0.0))

    assert feasible(r.controller)
    best = 0.0
    for kp in kp0 * np.geomspace(0.5, 2.0, 21):
        for ki in ki0 * np.linspace(0.8, 1.2, 41):
            if feasible(PIController(model.sample_time, kp, ki, **LIMITS)):
                best = max(best, abs(ki))
    assert best <= abs(ki0) * (1 + 1e-3)
    # Coverage: the optimum sits on the ridge where a bound becomes active, which a 21 x 41 grid meets only
    # approximately; the best grid point must still come close.
    assert best >= 0.9 * abs(ki0)


def test_a_vanishing_derivative_cannot_destabilize_the_anti_windup(model):
    """kd = 1e-20 made Td, and with it sqrt(Ti*Td), vanish: Ts/Tt of 1e8 diverged within seconds."""
    c = PIDController(model.sample_time, -6.8 * MM / LPM, -6.4 * MM / LPM, -1e-20, **LIMITS)
    assert c.tracking_time >= c.sample_time
    ys, us = linear_loop(model, c, lambda k: model.flow0 + (12.0 if k < 200 else 0.0) * LPM, 400)
    assert np.all(np.isfinite(us)) and np.all((us >= 0.0) & (us <= 23.0 * MM))
    with pytest.raises(ControllerError, match="tracking_time"):
        PIController(model.sample_time, -1.0, -1.0, tracking_time=0.1 * model.sample_time, **LIMITS)


def test_a_pid_whose_derivative_is_shorter_than_a_sample_recovers_from_saturation_as_its_pi():
    """On the friction model the Ms-constrained PID is the PI with a derivative of Td = 2.9 ms, a sixth of a
    sample. A 1 L/min step saturates the stroke for a sample or two; with Tt = sqrt(Ti*Td) = 60 ms the
    back-calculation threw the integral off there and the loop crept in on the plant's 1.2 s pole (94 % of the
    step after 2.5 s). Such a PID keeps the PI's Tt = Ti and steps as the PI does; a PID whose derivative spans
    samples keeps sqrt(Ti*Td)."""
    from pwmctl.closedloop.builtin import builtin_model

    friction = load_linear_model(builtin_model("omara-rig-friction"))
    limits = {**LIMITS, "stroke_max": 30.0 * MM}
    pi, pid = (tune_pid(friction, kind=kind, **limits).controller for kind in ("pi", "pid"))
    td = pid.kd / pid.kp
    assert 0 < td < friction.sample_time
    assert pid.tracking_time == pytest.approx(pid.kp / pid.ki, rel=1e-12)

    def step(c):
        ys, us = linear_loop(friction, c, lambda k: friction.flow0 + (LPM if k >= 30 else 0.0), 180)
        assert np.any(us[30:33] == limits["stroke_min"])  # the step saturates the stroke
        return (ys - friction.flow0) / LPM

    y_pi, y_pid = step(pi), step(pid)
    np.testing.assert_allclose(y_pid[42:], y_pi[42:], atol=0.01)  # within 1 % of the step from 0.2 s on
    assert abs(y_pid[60:] - 1.0).max() < 0.01
    longer = PIDController(friction.sample_time, pid.kp, pid.ki, pid.kp * 2 * friction.sample_time, **limits)
    assert longer.tracking_time == pytest.approx(math.sqrt(pid.kp / pid.ki * 2 * friction.sample_time), rel=1e-12)


def test_pid_never_commands_nan_or_beyond_its_limits():
    rng = np.random.default_rng(5)
    c = PIDController(1 / 60, -400.0, -380.0, -3.0, derivative_weight=1.0, **LIMITS)
    c.reset(10 * MM, [5 * LPM, math.nan])
    values = [math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, 1e-300]
    for _ in range(2000):
        r = rng.choice(values) if rng.random() < 0.2 else rng.normal(5, 3) * LPM
        y = rng.choice(values) if rng.random() < 0.2 else rng.normal(5, 3) * LPM
        u = c.step(r, [y, math.nan])
        assert math.isfinite(u) and 0.0 <= u <= 23.0 * MM
    assert np.all(np.isfinite(c.state))
    # and it still controls after the storm: the integral, left beyond the stroke's end (40 mm here), unwinds by
    # back-calculation with the tracking time Tt (here Ti: this PID's derivative is shorter than a sample) and
    # by the steady error's integral, which then moves the command inside the stroke at ki * e
    n = math.ceil(10 * c.tracking_time / c.sample_time)
    commands = []
    for _ in range(n):
        commands.append(c.step(5.2 * LPM, [5 * LPM, math.nan]))
    assert c.status == 0 and 0.0 < commands[-1] < 23.0 * MM
    rate = np.diff(commands[-10:]) / c.sample_time
    np.testing.assert_allclose(rate, c.ki * 0.2 * LPM, rtol=1e-6)  # r > y: the flow's gain is negative


def test_a_bad_parameter_is_told_what_it_is_and_the_real_range():
    from controllers.base import ControllerError, check_number

    with pytest.raises(ControllerError, match=r"pi.kp = '1.0': must be a finite number \(a str: write it without"):
        check_number("pi", "kp", "1.0")
    with pytest.raises(ControllerError) as err:
        check_number("pi", "kp", float("inf"))
    assert "[-inf, inf]" not in str(err.value)
    with pytest.raises(ControllerError, match=r"pi.ts = -1: must be a finite number > 0$"):
        check_number("pi", "ts", -1, low=0.0, low_open=True)


def test_a_physically_impossible_sample_is_never_a_lasting_change():
    """Four flow samples of 1e300 took 17 minutes to recover from when taken as a lasting change; now: none."""
    from controllers.base import OUTLIER
    from controllers.kalman import PHYSICAL_FLOW_LIMIT, KalmanFlowEstimator
    from controllers.model import load_linear_model
    from pwmctl.closedloop.builtin import builtin_model

    model = load_linear_model(builtin_model("omara-rig"))
    est = KalmanFlowEstimator(model, sensors=("flow",), flow_time_constant=0.02, flow_variance=(0.05 * 1.6667e-5) ** 2)
    est.reset(model.command0, [model.flow0, 0.0])
    for _ in range(300):
        est.step(model.command0, [model.flow0, 0.0])
    settled = est.flow_estimate()
    for value in (1e300, 1e300, 1e300, 1e300, 1e300, -1e300, 2 * PHYSICAL_FLOW_LIMIT):
        est.step(model.command0, [value, 0.0])
        assert est.status & OUTLIER
    assert est.flow_estimate() == pytest.approx(settled, rel=1e-6)  # not moved: nothing was taken as real
    est.step(model.command0, [model.flow0, 0.0])
    assert not est.status & OUTLIER and est.flow_estimate() == pytest.approx(settled, rel=1e-6)


@pytest.mark.parametrize("scenario", ["setpoint-step", "load-disturbance", "sensor-dropout"])
def test_a_start_is_bumpless_a_noisy_first_sample_moves_the_command_as_a_steady_loop_would(scenario):
    """Issue 15.4: the estimator starts at its steady-state covariance, so its first sample has the steady gain."""
    from pwmctl.closedloop.builtin import builtin_scenario
    from pwmctl.closedloop.runner import design_controller, initial_point
    from pwmctl.closedloop.scenario_file import load_scenario

    s = load_scenario(builtin_scenario(scenario))
    design = design_controller(s)
    point = initial_point(s, design.model)
    controller = design.controller
    if not isinstance(controller, EstimatedController):
        pytest.skip(f"{scenario} runs no estimator")
    sigma = math.sqrt(controller.estimator.flow_variance)
    pressure = math.nan  # the meter alone (a pressure channel, where read, only lowers the steady gain further)

    def command_change(settle: int) -> float:
        controller.reset(point.command, [point.load_flow, pressure])
        for _ in range(settle):  # the steady loop: exact samples of the steady flow
            controller.step(point.load_flow, [point.load_flow, pressure])
        before = controller.last_command
        controller.step(point.load_flow, [point.load_flow + 3.0 * sigma, pressure])
        return abs(controller.last_command - before)

    steady = command_change(600)
    first = command_change(0)
    assert steady > 0.0
    assert first <= 1.05 * steady, (first, steady)  # the old start (a large covariance) moved it several times more
