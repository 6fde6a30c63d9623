"""The gain-scheduled PI/PID and its feedforward (issue 15, item 5): the local models, the static map, the
load-pressure observer against the switched plant, the schedule, the start, the file and the refusals (the C
export: tests/test_export_c.py)."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from controllers.base import ControllerError, block_from_dict
from controllers.model import load_linear_model
from controllers.nonlinear_model import load_nonlinear_model
from controllers.scheduled import (
    ScheduledPIController,
    local_gain_and_time_constant,
    local_model,
    schedule_knots,
    static_map_from_model,
)
from controllers.tuning import tune_pid
from pwmctl.closedloop.builtin import builtin_scenario
from pwmctl.closedloop.runner import design_controller, initial_point, run_scenario
from pwmctl.closedloop.scenario_file import ScenarioError, load_scenario
from pwmctl.params import BAR, LPM, MM

SHIPPED = Path(__file__).parents[1] / "scenarios" / "models" / "omara-rig.json"
LIMITS = {"stroke_min": 0.0, "stroke_max": 23e-3, "rate_limit": 0.4}


@pytest.fixture(scope="module")
def models():
    return load_linear_model(SHIPPED), load_nonlinear_model(SHIPPED)


@pytest.fixture(scope="module")
def smap(models):
    return static_map_from_model(models[1])


def scheduled(scenario_name, **schedule):
    s = load_scenario(builtin_scenario(scenario_name))
    c = s.controller
    return dataclasses.replace(s, controller=dataclasses.replace(
        c, kind="scheduled-pi", schedule=dataclasses.replace(c.schedule, **schedule)))


@pytest.fixture(scope="module")
def load_run():
    """load-disturbance (needle 0.8 -> 1.0 mm^2 at 1 s) with the scheduled PI and its feedforward."""
    return run_scenario(scheduled("load-disturbance"))


def test_the_local_model_at_the_identified_point_is_the_identified_model(models):
    linear, nonlinear = models
    here = local_model(linear, nonlinear, linear.load_pressure0, linear.flow0)
    f = np.geomspace(1e-3, 29.0, 200)
    np.testing.assert_allclose(here.frequency_response(f), linear.frequency_response(f), rtol=1e-9)


def test_a_local_model_has_the_nonlinear_models_gain_and_time_constant_ratios(models):
    """At 55 bar (the load-disturbance run's end) the plant is slower: its model's dominant pole moves so."""
    linear, nonlinear = models
    _, k0, tau0 = local_gain_and_time_constant(nonlinear, linear.load_pressure0, linear.flow0)
    _, k, tau = local_gain_and_time_constant(nonlinear, 55 * BAR, 5 * LPM)
    assert tau > 1.2 * tau0  # the accumulator's gas volume grows as the pressure falls
    there = local_model(linear, nonlinear, 55 * BAR, 5 * LPM)
    assert there.dc_gain == pytest.approx(linear.dc_gain * k / k0, rel=1e-9)
    def dominant(m):  # the real pole nearest 1 (the identified model's 5.5 Hz pair has a larger modulus)
        poles = np.linalg.eigvals(m.A)
        real = poles[np.abs(poles.imag) < 1e-12].real
        return -m.sample_time / math.log(real.max())

    assert dominant(there) == pytest.approx(dominant(linear) * tau / tau0, rel=1e-9)
    # and the step tests of the identification, on the switched plant, say the same: slower at low pressure
    assert 4.0 < local_gain_and_time_constant(nonlinear, 27.5 * BAR, 2.8 * LPM)[2] < 6.0  # measured 4.5-4.9 s


def test_the_static_map_is_the_table_and_inverts_itself(models, smap):
    nm = models[1].at_speed(1.0)
    i, j = 24, 6
    assert smap.flow_at(nm.positions[i], nm.pressures[j]) == pytest.approx(nm.flow[i, j, 0], rel=1e-9)
    for x_mm, p_bar in ((8.0, 40.0), (14.4, 80.5), (12.7, 150.0), (18.0, 30.0)):
        q = smap.flow_at(x_mm * MM, p_bar * BAR)
        assert smap.position_for(q, p_bar * BAR) == pytest.approx(x_mm * MM, rel=1e-9)
        assert smap.pressure_for(x_mm * MM, q) == pytest.approx(p_bar * BAR, rel=1e-6)
    # the table's steady state agrees with the nonlinear model's own (its B-spline) to the table's error
    z = models[1].steady_state(models[1].command0)
    assert smap.flow_at(models[1].command0, z[2] * BAR) == pytest.approx(z[3] * LPM, abs=0.02 * LPM)


def test_a_static_map_checks_itself(smap):
    with pytest.raises(ControllerError, match="static_map.flow: must not rise"):
        dataclasses.replace(smap, flow=smap.flow[::-1])
    with pytest.raises(ControllerError, match="static_map.positions"):
        dataclasses.replace(smap, positions=smap.positions[::-1])
    with pytest.raises(ControllerError, match=r"static_map.polytropic_exponent = -1"):
        dataclasses.replace(smap, polytropic_exponent=-1)


def test_the_middle_knot_is_the_plain_tuning_and_gains_blend_between_knots(models):
    linear, nonlinear = models
    s = scheduled("setpoint-step")
    design = design_controller(s)
    law = design.law
    plain = tune_pid(linear, kind="pi", stroke_min=law.stroke_min, stroke_max=law.stroke_max,
                     rate_limit=law.rate_limit)
    knots = law.schedule_pressure
    assert knots[2] == pytest.approx(linear.load_pressure0, rel=1e-12)  # 0.4x .. 2.5x, geometric: 1x in the middle
    assert law.schedule_kp[2] == pytest.approx(plain.controller.kp, rel=1e-3)
    assert law.schedule_ki[2] == pytest.approx(plain.controller.ki, rel=1e-3)
    assert abs(law.schedule_kp[0]) > abs(law.schedule_kp[2]) > abs(law.schedule_kp[-1])  # slower plant: more gain
    mid = 0.5 * (knots[1] + knots[2])
    assert law.gains_at(mid)[0] == pytest.approx(0.5 * (law.schedule_kp[1] + law.schedule_kp[2]), rel=1e-12)
    assert law.gains_at(0.5 * knots[0])[0] == law.schedule_kp[0]  # held beyond the ends
    for name in ("max_sensitivity", "max_complementary_sensitivity"):  # every knot meets the specification
        assert all(k[name] <= getattr(s.controller.tuning, name) + 1e-6 for k in design.tuning.achieved["schedule"])


def test_the_observer_finds_the_switched_plants_load_pressure(load_run):
    """After the needle opens the load pressure falls from 88 to 55 bar; the observer follows it."""
    law = block_from_dict(load_run.controller_file).law  # the file's state is the design's start
    samples = load_run.loop.samples
    true = samples["load_pressure"]
    start_estimate = law.state[4]
    # at the start: the static map's inverse at the operating point, within the table's error / |dq/dP|
    assert start_estimate == pytest.approx(true[0], rel=0.15)
    final = load_run.design.law.state[4]
    assert final == pytest.approx(true[-1], rel=0.08)
    assert true[-1] < 0.7 * true[0]  # the point of the test: a large move, followed


def test_on_the_load_disturbance_it_keeps_the_limits_and_ends_near_the_reference(load_run):
    """What it reaches, not the 1 % specification: 1.5 % is left at the end of this 4 s run (the PI: 1.3 %)."""
    m = load_run.metrics
    assert m["constraint_violations"] == 0
    (event,) = m["disturbances"]
    assert event["peak_error_lpm"] < 1.5
    assert m["steady_state_error_pct"] < 2.0


def test_the_feedforward_removes_the_setpoint_steps_overshoot():
    """Measured: 3.8 % overshoot with the PI, 0.1-0.2 % with the scheduled PI and its feedforward.

    The last 0.3 % comes in slowly (the integral, on the accumulator's slow pole at the new pressure): at the end
    of the shipped 3 s run it is at the 2 % band's edge, and a 6 s run settles at 4.25 s.
    """
    plain = run_scenario(load_scenario(builtin_scenario("setpoint-step"))).metrics["steps"][0]
    with_feedforward = run_scenario(scheduled("setpoint-step")).metrics["steps"][0]
    assert plain["overshoot_pct"] > 2.0
    assert with_feedforward["overshoot_pct"] < 1.0
    assert with_feedforward["steady_state_error_pct"] < 0.5
    longer = run_scenario(dataclasses.replace(scheduled("setpoint-step"), duration=6.0)).metrics["steps"][0]
    assert longer["settling_time_s"] is not None and longer["steady_state_error_pct"] < 0.5


def test_the_feedforward_moves_the_sleeve_to_the_static_inverse_at_a_step(models, smap):
    linear, _ = models
    law = ScheduledPIController(linear.sample_time, [linear.load_pressure0], [-400.0], [-380.0],
                                static_map=smap, feedforward=True, reference_time_constant=0.0,
                                pressure0=linear.load_pressure0, setpoint_weight=0.0, **LIMITS)
    point_flow = smap.flow_at(linear.command0, linear.load_pressure0)
    law.reset(linear.command0, [point_flow, math.nan])
    assert law.state[4] == pytest.approx(linear.load_pressure0, rel=1e-9)
    r = point_flow + 1.0 * LPM
    u = law.step(r, [point_flow, math.nan])
    pressure = law.state[4]
    target = smap.position_for(r, pressure * (r / point_flow) ** 2)
    # b = 0: the P term and the integral's start cancel (the integral's first increment comes after the output)
    assert u == pytest.approx(target, abs=1e-9)
    assert u < linear.command0 - 1.5 * MM  # more flow: the sleeve moved down, by the static map's 2 mm


@pytest.mark.parametrize("feedforward", [True, False])
def test_at_rest_it_stays_at_rest_and_a_3_sigma_first_sample_moves_it_as_a_steady_loop_would(feedforward):
    s = scheduled("setpoint-step", feedforward=feedforward)
    design = design_controller(s)
    point = initial_point(s, design.model)
    c = design.controller
    sigma = math.sqrt(c.estimator.flow_variance)

    def command_change(settle: int) -> float:
        c.reset(point.command, [point.load_flow, math.nan])
        for _ in range(settle):
            c.step(point.load_flow, [point.load_flow, math.nan])
        before = c.last_command
        c.step(point.load_flow, [point.load_flow + 3.0 * sigma, math.nan])
        return abs(c.last_command - before)

    c.reset(point.command, [point.load_flow, math.nan])
    for _ in range(600):  # exact samples of the steady flow: nothing moves
        c.step(point.load_flow, [point.load_flow, math.nan])
    assert c.last_command == pytest.approx(point.command, abs=0.01 * MM)
    steady = command_change(600)
    first = command_change(0)
    assert steady > 0 and first <= 1.05 * steady


def test_the_file_round_trip_steps_alike(models, smap):
    linear, _ = models
    law = ScheduledPIController(linear.sample_time, [50 * BAR, 80 * BAR, 120 * BAR], [-560.0, -410.0, -260.0],
                                [-345.0, -383.0, -398.0], static_map=smap, reference_time_constant=0.25,
                                pressure0=80 * BAR, **LIMITS)
    law.reset(linear.command0, [linear.flow0, math.nan])
    copy = block_from_dict(law.to_dict())
    rng = np.random.default_rng(1)
    for _ in range(200):
        r, y = linear.flow0 + rng.normal(0, 0.5) * LPM, linear.flow0 + rng.normal(0, 0.5) * LPM
        assert copy.step(r, [y, math.nan]) == law.step(r, [y, math.nan])
    np.testing.assert_array_equal(copy.state, law.state)


def test_bad_schedules_are_refused_with_the_key(models, smap, tmp_path):
    linear, _ = models
    with pytest.raises(ControllerError, match="schedule_pressure, schedule_kp, schedule_ki and schedule_kd have 2, 1"):
        ScheduledPIController(linear.sample_time, [50 * BAR, 80 * BAR], [-1.0], [-1.0], static_map=smap,
                              pressure0=80 * BAR, **LIMITS)
    with pytest.raises(ControllerError, match="share one sign"):
        ScheduledPIController(linear.sample_time, [50 * BAR, 80 * BAR], [-1.0, 1.0], [-1.0, -1.0],
                              static_map=smap, pressure0=80 * BAR, **LIMITS)
    with pytest.raises(ControllerError, match="a PI has no derivative"):
        ScheduledPIController(linear.sample_time, [80 * BAR], [-1.0], [-1.0], [-0.1], static_map=smap,
                              pressure0=80 * BAR, **LIMITS)
    text = (Path(builtin_scenario("setpoint-step")).read_text()
            .replace('kind = "pi"', 'kind = "scheduled-pi"'))
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[controller.tuning]", "[controller.schedule]\npoints = 0\n\n[controller.tuning]")
                   .replace('builtin = "omara-rig"', f'file = "{SHIPPED}"'))
    with pytest.raises(ScenarioError, match=r"controller\.schedule\.points = 0"):
        load_scenario(bad)
    assert 'kind = "scheduled-pi"' in text


def test_the_command_line_offers_every_controller_kind_a_scenario_can_name():
    """The CLI writes the kinds out (it starts without numpy): they must stay those of the scenario schema."""
    from pwmctl.cli import build_parser
    from pwmctl.closedloop.scenario import CONTROLLER_KINDS

    run = next(a for a in build_parser()._subparsers._group_actions[0].choices["run"]._actions
               if a.dest == "controller")
    assert tuple(run.choices) == CONTROLLER_KINDS


def test_knots_keep_to_the_observers_range(models, smap):
    linear, _ = models
    knots = schedule_knots(linear, smap, 5, 1 * BAR, 5000 * BAR)
    assert knots[0] == smap.pressure_low and knots[-1] == smap.pressure_high
