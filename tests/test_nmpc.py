"""The nonlinear MPC (issue 15, items 3 and 4): its EKF, its constraints, its file, and the shipped scenarios."""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controllers.base import FALLBACK, HELD, OUTLIER, ControllerError, block_from_dict
from controllers.nmpc import NMPCController
from controllers.nonlinear_model import load_nonlinear_model
from pwmctl.closedloop.builtin import builtin_scenario
from pwmctl.closedloop.runner import run_scenario
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.params import BAR, LPM, MM

SHIPPED = Path(__file__).parents[1] / "scenarios" / "models" / "omara-rig.json"

METER_STD = 0.1 * LPM


@pytest.fixture(scope="module")
def model():
    return load_nonlinear_model(SHIPPED)


def nmpc(model, **changes):
    kw = dict(stroke_min=0.0, stroke_max=model.stroke, rate_limit=0.4, flow_time_constant=0.02,
              flow_variance=METER_STD**2)
    kw.update(changes)
    c = NMPCController(model, **kw)
    c.reset(model.command0, [model.flow0, math.nan])
    return c


def test_the_start_is_bumpless(model):
    """A single 3-sigma meter sample moves the first command no more than the same sample, long after the start."""
    c = nmpc(model)
    first = abs(c.step(model.flow0, [model.flow0 + 3 * METER_STD, math.nan]) - model.command0)
    c = nmpc(model)
    for _ in range(300):
        c.step(model.flow0, [model.flow0, math.nan])
    before = c.last_command
    later = abs(c.step(model.flow0, [model.flow0 + 3 * METER_STD, math.nan]) - before)
    assert later > 0
    assert first <= 1.05 * later


def test_commands_keep_to_the_stroke_and_the_rate_limit(model):
    """The QP's whole plan keeps to the limits, not only the command the last guard clips."""
    from controllers.nmpc import _PLAN

    rng = np.random.default_rng(4)
    c = nmpc(model, rate_limit=0.2)
    step_max = 0.2 * model.sample_time * (1 + 1e-6) + 1e-12
    u_prev = c.last_command
    for _ in range(150):
        r = rng.uniform(1.0, 12.0) * LPM
        y = rng.uniform(0.5, 13.0) * LPM
        u = c.step(r, [y, math.nan])
        assert not c.status & FALLBACK
        plan = np.r_[u, c.state[_PLAN]]  # this command, then the rest of the plan (ending at the target)
        assert np.all(plan >= -1e-12) and np.all(plan <= model.stroke + 1e-12)
        assert abs(u - u_prev) <= step_max
        assert np.all(np.abs(np.diff(plan[:-1])) <= step_max)  # the last entry is the new target's
        u_prev = u


def test_a_missing_sample_predicts_and_a_lone_outlier_is_refused(model):
    c = nmpc(model)
    u = c.step(model.flow0, [math.nan, math.nan])
    assert c.status & HELD and math.isfinite(u)
    c = nmpc(model)
    theta_before = c.state[3]
    c.step(model.flow0, [model.flow0 + 2.0 * LPM, math.nan])
    assert c.status & OUTLIER
    assert abs(c.state[3] - theta_before) < 1e-6  # refused: the conductance only predicted (a random walk)
    c.step(model.flow0, [model.flow0, math.nan])  # the next sample is back: it was one bad sample
    assert not c.status & OUTLIER
    assert abs(c.state[3] - theta_before) < 0.01


def test_a_load_change_is_taken_within_a_few_cycles(model):
    """The needle 0.8 -> 1.0 mm^2: the flow jumps 25 %; the conductance estimate follows within 5 samples."""
    c = nmpc(model)
    jumped = 1.25 * model.flow0
    for _ in range(5):
        c.step(model.flow0, [jumped, math.nan])
    assert c.state[3] == pytest.approx(1.25, rel=0.15)


def test_the_file_round_trips_and_issues_the_same_commands(model):
    c = nmpc(model)
    again = block_from_dict(c.to_dict())
    rng = np.random.default_rng(2)
    for k in range(40):
        r = (5.5 if k > 5 else 4.77) * LPM
        y = [model.flow0 + METER_STD * rng.standard_normal(), math.nan]
        assert again.step(r, y) == c.step(r, y)


@pytest.mark.parametrize("key, value", [("horizon", 3), ("horizon", 2.5), ("move_weight", -1.0),
                                        ("move_weight", 1e-4),  # below 1e-3 of the output weight (1)
                                        ("conductance_rate", math.nan), ("outlier_sigma", 0.5),
                                        ("pressure_variance", -1.0), ("pressure_variance", 1e-6),
                                        ("highpass_time_constant", math.inf)])
def test_bad_settings_are_named(model, key, value):
    with pytest.raises(ControllerError, match=f"nmpc.{key} = "):
        nmpc(model, **{key: value})


def test_the_compiled_functions_give_the_virtual_machines_numbers(tmp_path):
    """Two implementations of one step: casadi's virtual machine and its generated C, compiled."""
    code = ("import math, numpy as np\n"
            "from controllers.nonlinear_model import load_nonlinear_model\n"
            "from controllers.nmpc import NMPCController\n"
            f"m = load_nonlinear_model({str(SHIPPED)!r})\n"
            "c = NMPCController(m, stroke_min=0.0, stroke_max=m.stroke, rate_limit=0.4, flow_time_constant=0.02,"
            " flow_variance=(1.6667e-6)**2)\n"
            "c.reset(m.command0, [m.flow0, math.nan])\n"
            "rng = np.random.default_rng(1)\n"
            "f = [getattr(c, n).function for n in ('_trajectory', '_simulation', '_ekf_step', '_inverse')]\n"
            "print('compiled', all(g.is_a('External') for g in f), 'virtual', all(not g.is_a('External') for g in f))\n"
            "print(repr([c.step(9.2e-5 if k > 3 else m.flow0, [m.flow0 + 1.6e-6 * rng.standard_normal(), math.nan])"
            " for k in range(25)]))\n")
    outs = {}
    for compile_ in ("0", "1"):
        env = {**os.environ, "PWMCTL_COMPILE": compile_, "PWMCTL_CACHE_DIR": str(tmp_path / "cache")}
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True,
                             timeout=600)
        kind, values = run.stdout.splitlines()
        outs[compile_] = (kind, np.array(eval(values)))  # noqa: S307 - our own repr of a list of floats
    assert outs["0"][0] == "compiled False virtual True" and outs["1"][0] == "compiled True virtual False"
    assert outs["1"][1] == pytest.approx(outs["0"][1], rel=1e-9, abs=1e-12)
    assert np.ptp(outs["0"][1]) > 1 * MM  # the sequence moves the sleeve: the comparison is not of constants


@pytest.fixture(scope="module")
def step_run():
    return run_scenario(load_scenario(builtin_scenario("setpoint-step-nmpc")), limit=True)


def test_the_nmpc_step_is_near_the_physical_limit(step_run):
    """Issue 15's targets for setpoint-step: rise within 1.5x the limit, overshoot 5 %, settling 1 s, error 0.5 %."""
    m = step_run.metrics
    assert m["rise_time_vs_limit"] <= 1.5
    assert m["overshoot_pct"] <= 5.0
    assert m["settling_time_s"] <= 1.0
    assert m["steady_state_error_pct"] <= 0.5
    assert m["constraint_violations"] == 0
    assert m["status_counts"]["fallback"] == 0


def test_the_nmpc_removes_a_load_change():
    result = run_scenario(load_scenario(builtin_scenario("load-disturbance-nmpc")))
    m = result.metrics
    d = m["disturbances"][0]
    assert d["recovery_time_s"] is not None and d["recovery_time_s"] < 3.0
    assert d["steady_state_error_pct"] < 0.5
    assert m["steady_state_error_pct"] < 0.5


def test_a_reference_path_makes_the_first_move_smaller(model):
    """reference_time_constant > 0: the cost follows a first-order path to the new reference, not the step."""
    moves = {}
    for tau in (0.0, 0.2):
        c = nmpc(model, reference_time_constant=tau)
        moves[tau] = abs(c.step(5.5 * LPM, [model.flow0, math.nan]) - model.command0)
    assert moves[0.2] < 0.8 * moves[0.0]


def test_a_sleeve_resting_at_a_stroke_end_sees_the_tables_slope(model):
    """The table is continued beyond the stroke's ends: its slope at an end is the same from both sides, so a
    sleeve resting there (0 +- rounding) does not switch the Gauss-Newton gradient on and off."""
    import casadi as ca

    x = ca.SX.sym("x")
    q = model.delivered_flow_expression(x, model.load_pressure0 / 1e5, 1.0)
    slope = ca.Function("slope", [x], [ca.jacobian(q, x)])
    for end in (0.0, model.stroke / 1e-3):
        below, at, above = (float(slope(end + d)) for d in (-1e-14, 0.0, 1e-14))
        assert below == pytest.approx(at, rel=1e-9) and above == pytest.approx(at, rel=1e-9)
        assert abs(at) > 0.0
    grid = model.positions / 1e-3
    for xi, pi in [(grid[0], 0), (grid[-1], 0), (grid[7], 5)]:  # the table still passes through its points
        assert model.delivered_flow(xi * 1e-3, model.pressures[pi]) == pytest.approx(
            model.flow[list(grid).index(xi), pi, model.speeds.size // 2], rel=1e-9, abs=1e-12)


def test_the_static_inverse_stays_at_an_exact_root(model):
    """A Newton step that lands on the root exactly (q = r) is kept: the bracket is closed. (Open, the inverse
    bisected away from it and ended up to 1e-3 mm off.)"""
    c = nmpc(model)
    for r_lpm in (3.0, 4.5, 5.5, 7.0, 9.1666):
        x, p = c.target_command(r_lpm * LPM, 0.99)
        flow = model.delivered_flow(x, p) / LPM
        assert flow == pytest.approx(r_lpm, abs=1e-9), r_lpm


def test_a_buffered_call_gives_the_plain_calls_numbers(model):
    """controllers.compiled.Buffered: the same outputs as casadi's own call, in the same shapes."""
    import casadi as ca

    from controllers.compiled import Buffered

    c = nmpc(model)
    n = c.horizon
    rng = np.random.default_rng(3)
    z = np.array([model.command0 / MM, 0.1, 85.0])
    u = model.command0 / MM + rng.normal(size=(1, n))
    w = np.tile([[0.97], [0.05]], (1, n))
    for name, args in [("trajectory", (z, u, w)), ("simulation", (z, u, w)), ("ekf", (z, 7.0, [1.0, 0.0])),
                       ("inverse", (5.0, 88.0, 0.0, model.stroke / MM))]:
        plain = c.functions[name](*args)
        plain = plain if isinstance(plain, tuple) else (plain,)
        fast = Buffered(c.functions[name])(*args)
        fast = fast if isinstance(fast, tuple) else (fast,)
        assert len(plain) == len(fast)
        for a, b in zip(plain, fast):
            np.testing.assert_array_equal(np.asarray(ca.DM(a)), b)


def test_a_stroke_end_not_representable_in_mm_is_never_left(model):
    """0.009 m is 9.000000000000001 mm and back: the target and the plan are clipped in metres."""
    c = nmpc(model, stroke_max=0.009)
    for r_lpm in (0.0, 0.5, 4.0, 20.0):
        for _ in range(5):
            c.step(r_lpm * LPM, [model.flow0, math.nan])
            assert c.state_problem(c.state) == ""
            assert c.stroke_min <= c.last_command <= c.stroke_max


def test_a_reset_takes_an_impossible_flow_as_missing(model):
    c = nmpc(model)
    c.reset(model.command0, [1e308, math.nan])
    assert c.state_problem(c.state) == ""
    for _ in range(20):
        assert math.isfinite(c.step(model.flow0, [model.flow0, math.nan]))
    assert c.state_problem(c.state) == ""


def test_a_table_starting_near_zero_keeps_a_positive_pressure_floor(model):
    import dataclasses

    low = dataclasses.replace(model, pressures=model.pressures * 0.1)  # the table from 1.05 bar
    assert low.table_pressure_min > 0
    assert nmpc(low).pressure_floor > 1e-3  # above the model's own square-root cut


def test_a_huge_but_finite_state_never_poisons_the_filter(model):
    """Every state the check accepts steps to one it accepts: a covariance of 1e308 overflows in the prediction,
    and the filter keeps its last estimate (HELD) instead of turning NaN for good."""
    from controllers.nmpc import _COV

    c = nmpc(model)
    c.state[_COV] = 1e308
    assert c.state_problem(c.state) == ""
    for k in range(3):
        assert math.isfinite(c.step(model.flow0, [model.flow0, math.nan]))
        assert c.status & HELD, k
        assert c.state_problem(c.state) == ""


PRESSURE_STD = 5.0 * BAR


def fused(model, **changes):
    """The NMPC fusing the pump-pressure transducer, AC-coupled as on the rig (tau_h 5 s), reset with its sample."""
    kw = dict(pressure_variance=PRESSURE_STD**2, highpass_time_constant=5.0)
    kw.update(changes)
    return nmpc(model, **kw)


def test_the_pressure_channel_needs_no_level(model):
    """The first pressure sample sets the channel's offset: a transducer reading about 0 and one reading the
    absolute pressure give the same commands, sample for sample, when their readings differ by a constant (no
    leak: with one, the baseline's model moves the offset); unfused, the pressure makes no difference at all."""
    rng = np.random.default_rng(5)
    rows = [((5.5 if k > 3 else 4.77) * LPM, model.flow0 + METER_STD * rng.standard_normal(),
             (2.0 * rng.standard_normal() - 0.3 * k) * BAR) for k in range(30)]
    ac, dc = fused(model, highpass_time_constant=0.0), fused(model, highpass_time_constant=0.0)
    ac.reset(model.command0, [model.flow0, 0.0])
    dc.reset(model.command0, [model.flow0, model.load_pressure0])
    for r, f, z in rows:
        u_ac, u_dc = ac.step(r, [f, z]), dc.step(r, [f, z + model.load_pressure0])
        assert u_ac == pytest.approx(u_dc, abs=1e-12)
    a, b = nmpc(model), nmpc(model)
    for r, f, z in rows:
        assert a.step(r, [f, z]) == b.step(r, [f, math.nan])


def test_a_lone_pressure_outlier_is_refused(model):
    """A pressure sample 100 bar off is refused (OUTLIER) and leaves the estimate where the meter alone puts it;
    two on the same side are taken (the channel changed, not one sample)."""
    c, meter_only = fused(model), fused(model)
    c.reset(model.command0, [model.flow0, 0.0])
    meter_only.reset(model.command0, [model.flow0, 0.0])
    c.step(model.flow0, [model.flow0, 100.0 * BAR])
    assert c.status & OUTLIER
    meter_only.step(model.flow0, [model.flow0, math.nan])
    np.testing.assert_array_equal(c.state[:7], meter_only.state[:7])
    c.step(model.flow0, [model.flow0, 100.0 * BAR])
    assert not c.status & OUTLIER


def test_the_fused_start_is_bumpless(model):
    """With the pressure fused too, the filter starts at its own steady state: a 3-sigma pressure sample at the
    start moves the command no more than the same sample long after it."""
    def reading(c):  # what the transducer reads where the estimate is: z = P - l
        return (c.state[2] - c.state[6]) * BAR

    def kick(c):
        before = c.last_command
        return abs(c.step(model.flow0, [model.flow0, reading(c) + 3 * PRESSURE_STD]) - before)

    c = fused(model)
    c.reset(model.command0, [model.flow0, 0.0])
    first = kick(c)
    c = fused(model)
    c.reset(model.command0, [model.flow0, 0.0])
    for _ in range(300):  # the reading follows the AC coupling's drift, as the estimate predicts it
        c.step(model.flow0, [model.flow0, reading(c)])
    later = kick(c)
    assert later > 0
    assert first <= 1.05 * later
