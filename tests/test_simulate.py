import dataclasses
import math

import numpy as np
import pytest

from pwmctl.params import BAR, OMARA1992_PORTING_TRAVEL_FACTOR, ParameterError
from pwmctl.valve.calibrate import calibrate_porting_travel
from pwmctl.valve.radau import reference_cycle, reference_periodic_cycle
from pwmctl.valve.simulate import SolverOptions, periodic_steady_state, simulate

TIGHT = SolverOptions(rtol=1e-9, atol=1e-6)
# Operating points across the regimes of the porting area and the load range.
POINTS = [(0.5, 65.0), (1.5, 140.0), (3.5, 65.0), (3.5, 2.0), (5.0, 20.0)]


def at(params, X, pl_bar, **changes):
    return params.with_operating(sleeve_factor=X, load_pressure=pl_bar * BAR, **changes)


def test_fig_3_3_is_reproduced_within_a_tenth_of_a_point(thesis):
    stats = periodic_steady_state(at(thesis, 3.5, 65.0))  # the default tolerance a user gets
    assert abs(100 * stats.load_flow_ratio - 36.23) <= 0.1


def test_calibration_on_fig_3_3_gives_the_preset_travel(thesis):
    result = calibrate_porting_travel(at(thesis, 3.5, 65.0), 0.3623)
    assert result.porting_travel_factor == pytest.approx(OMARA1992_PORTING_TRAVEL_FACTOR, rel=1e-6)
    assert result.achieved_load_flow_ratio == pytest.approx(0.3623, abs=1e-9)


def test_literal_kinematics_give_a_few_percent(thesis):
    literal = dataclasses.replace(thesis, geometry=dataclasses.replace(thesis.geometry, porting_travel_factor=1.0))
    assert 0.02 <= periodic_steady_state(at(literal, 3.5, 65.0)).load_flow_ratio <= 0.03


def test_calibration_rejects_unreachable_targets(thesis):
    with pytest.raises(ParameterError, match="load_flow_ratio"):
        calibrate_porting_travel(at(thesis, 3.5, 65.0), 1.2)


@pytest.mark.parametrize("X, pl_bar", POINTS)
def test_converges_to_the_radau_reference(thesis, X, pl_bar):
    params = at(thesis, X, pl_bar)
    ref = reference_periodic_cycle(params, rtol=1e-11)
    qp = params.circuit.pump_flow
    tight = periodic_steady_state(params, TIGHT)
    assert tight.load_flow_ratio == pytest.approx(ref.load_flow_ratio(qp), abs=1e-9)
    assert tight.mean_pump_pressure == pytest.approx(ref.pressure_integral / ref.duration, rel=1e-8)
    assert tight.valve_dissipation == pytest.approx(ref.valve_energy / ref.duration, rel=1e-7, abs=1e-6)
    errors = [abs(periodic_steady_state(params, SolverOptions(rtol=r)).load_flow_ratio - ref.load_flow_ratio(qp))
              for r in (1e-2, 1e-4, 1e-6)]
    assert errors[0] <= 1e-5  # the documented accuracy of the default tolerance: 0.001 percentage point
    assert errors[2] <= errors[0] and errors[2] <= 1e-8


def test_volume_is_conserved_over_a_transient_with_switching(thesis):
    traj = simulate(at(thesis, 3.5, 65.0), 0.2, initial_pressure=0.0)
    assert sum(c.check_valve_events for c in traj.cycles) >= 20
    assert abs(traj.volume_balance_error()) <= 1e-9
    for cycle in traj.cycles:
        assert abs(cycle.volume_balance_error) <= 1e-9


def test_reference_conserves_volume_too(thesis):
    params = at(thesis, 2.5, 100.0)
    ref = reference_cycle(params, 101 * BAR, rtol=1e-10)
    c = params.circuit
    pumped = c.pump_flow * ref.duration
    stored = c.compliance * (ref.pressure_end - ref.pressure_start)
    assert abs(pumped - ref.valve_volume - ref.load_volume - stored) / pumped <= 1e-9


@pytest.mark.parametrize("X, pl_bar", POINTS)
def test_energy_balance_of_the_periodic_cycle(thesis, X, pl_bar):
    # Over a periodic cycle the stored energy returns: pump power = load + valve + check valve.
    s = periodic_steady_state(at(thesis, X, pl_bar), TIGHT)
    assert s.pump_power == pytest.approx(s.load_power + s.valve_dissipation + s.check_valve_dissipation, rel=1e-7)


def test_pressure_never_below_zero_and_check_valve_never_back_flows(thesis):
    traj = simulate(at(thesis, 5.5, 140.0), 0.1, initial_pressure=0.0)
    assert traj.pump_pressure.min() >= 0.0
    assert traj.load_flow.min() >= -1e-9 * thesis.circuit.pump_flow
    closed = traj.pump_pressure < 140.0 * BAR * (1 - 1e-9)
    assert np.all(traj.load_flow[closed] <= 1e-9 * thesis.circuit.pump_flow)


def test_periodic_state_is_the_thesis_equilibrium_cycling(thesis):
    # §3.2-1: equilibrium cycling is reached in the first cycle; cycles 2 and 3 give the time averages.
    params = at(thesis, 2.5, 65.0)
    periodic = periodic_steady_state(params, TIGHT)
    assert abs(periodic.pressure_end - periodic.pressure_start) <= 1e-9 * 65 * BAR
    traj = simulate(params, 3 * params.cycle_period, options=TIGHT)
    summary = traj.summary()
    assert summary["averaged_cycles"] == [2, 3]
    assert summary["load_flow_ratio"] == pytest.approx(periodic.load_flow_ratio, abs=1e-8)
    assert summary["efficiency"] == pytest.approx(periodic.efficiency, abs=1e-8)


def test_doubling_compliance_equals_halving_the_period(thesis):
    # Eq. 3.22 in tau = t/T depends on C/T only.
    params = at(thesis, 3.0, 65.0)
    doubled_c = dataclasses.replace(params, circuit=dataclasses.replace(params.circuit, compliance_scale=2.0))
    doubled_n = params.with_operating(shaft_speed=2 * params.operating.shaft_speed)
    a, b = periodic_steady_state(doubled_c, TIGHT), periodic_steady_state(doubled_n, TIGHT)
    assert a.load_flow_ratio == pytest.approx(b.load_flow_ratio, abs=1e-8)
    assert a.efficiency == pytest.approx(b.efficiency, abs=1e-8)


def test_closed_valve_sends_all_flow_to_the_load(thesis):
    s = periodic_steady_state(at(thesis, 0.0, 65.0), TIGHT)
    c = thesis.circuit
    assert s.load_flow_ratio == pytest.approx(1.0, abs=1e-12)
    assert s.mean_pump_pressure == pytest.approx(65 * BAR + c.pump_flow * c.check_valve_resistance, rel=1e-9)


def test_window_filling_the_cycle_starves_a_high_load(thesis):
    s = periodic_steady_state(at(thesis, thesis.geometry.max_sleeve_factor, 140.0))
    assert s.load_flow_ratio == 0.0 and s.max_pump_pressure < 140 * BAR


def test_recorded_samples_cover_the_run_in_order(thesis):
    # A tight tolerance needs more samples than the first buffer holds: the run is repeated, not cut short.
    traj = simulate(at(thesis, 3.5, 65.0), 0.05, options=SolverOptions(rtol=1e-7))
    assert traj.t[0] == 0.0 and traj.t[-1] == pytest.approx(0.05, rel=1e-12)
    assert np.all(np.diff(traj.t) > 0) and traj.t.size > 400 * 3
    assert len(traj.cycles) == 3 and sum(c.steps for c in traj.cycles) == traj.t.size - 1


def test_simulate_rejects_bad_run_settings(thesis):
    with pytest.raises(ParameterError, match="duration"):
        simulate(thesis, -1.0)
    with pytest.raises(ParameterError, match="initial_pressure_bar"):
        simulate(thesis, 0.01, initial_pressure=math.nan)
    with pytest.raises(ParameterError, match="solver.rtol"):
        SolverOptions(rtol=2.0)


def test_a_cycle_that_breaks_conservation_is_never_a_result(thesis):
    import dataclasses

    from pwmctl.params import LPM
    from pwmctl.valve.simulate import SimulationError, check_physical, periodic_steady_state

    good = periodic_steady_state(thesis)
    assert check_physical(good, thesis) is good and abs(good.volume_balance_error) < 1e-12
    for bad in (dataclasses.replace(good, volume_balance_error=-13.0),
                dataclasses.replace(good, mean_valve_flow=160 * LPM)):
        with pytest.raises(SimulationError, match="no physical periodic state at this operating point X = 3.5"):
            check_physical(bad, thesis)
