"""The full plant (issue 3): reduction to the thesis model, conservation, sleeve, load line, drive, sensors."""

import dataclasses
import json
import math

import numpy as np
import pytest

from pwmctl.cli import main
from pwmctl.params import BAR, LPM, RPM, ParameterError, PumpDrive, ValveParams, preset
from pwmctl.rig import kernel
from pwmctl.rig.plant import (
    Hold,
    accumulator_study,
    hydraulic_natural_frequency,
    plant_constants,
    run_full,
    steady_load_pressure,
    with_group,
)
from pwmctl.rig.radau import reference_full_run
from pwmctl.rig.sensors import PUMP_PRESSURE_TRANSDUCER, TURBINE_FLOW_METER, measure
from pwmctl.valve.simulate import SolverOptions, simulate

TIGHT = SolverOptions(rtol=1e-7, atol=1e-4)


@pytest.fixture(scope="module")
def rig():
    return preset("omara-rig")


@pytest.mark.parametrize("X, pl_bar", [(0.5, 65.0), (2.5, 140.0), (3.5, 65.0), (5.0, 5.0)])
def test_full_model_reduces_to_the_thesis_model(thesis, X, pl_bar):
    params = thesis.with_operating(sleeve_factor=X, load_pressure=pl_bar * BAR)
    duration = 4 * params.cycle_period
    reduced = run_full(params, [Hold(duration)]).summary()
    original = simulate(params, duration).summary()
    for key in ("load_flow_ratio", "efficiency", "mean_pump_pressure_bar", "mean_valve_flow_lpm"):
        assert reduced[key] == pytest.approx(original[key], rel=1e-9, abs=1e-12), key


@pytest.mark.parametrize("command_scale", [1.0, 0.8])
def test_full_kernel_agrees_with_an_independent_radau_model(rig, command_scale):
    # The reference writes the load node in pressure, C(P_A) dP_A/dt = Qcheck - Q, and the sleeve, line and
    # needle from their definitions; a commanded sleeve step moves the porting kinks during the run.
    command = command_scale * rig.sleeve_position
    ref = reference_full_run(rig, 0.05, sleeve_command=command, rtol=1e-9)
    tight = run_full(rig, [Hold(0.05, sleeve_position=command)], options=SolverOptions(rtol=1e-8, atol=1e-3))
    default = run_full(rig, [Hold(0.05, sleeve_position=command)])
    pairs = [(kernel.F_LOAD_VOLUME, ref.load_volume), (kernel.F_CHECK_VOLUME, ref.check_volume),
             (kernel.F_VALVE_VOLUME, ref.valve_volume), (kernel.F_INT_P, ref.pressure_integral),
             (kernel.F_INT_PA, ref.load_pressure_integral)]
    for col, expected in pairs:
        assert tight.cycle_table[:, col].sum() == pytest.approx(expected, rel=1e-8), col
        assert default.cycle_table[:, col].sum() == pytest.approx(expected, rel=5e-5), col  # see README
    assert tight.final_state[kernel.S_X] == pytest.approx(ref.final_state[3], abs=1e-9 * rig.sleeve_position)


def test_volume_is_conserved_in_every_compliance(rig):
    leaky = with_group(rig, "drive", leakage_coefficient=0.02 * LPM / BAR)
    x0 = rig.sleeve_position
    holds = [Hold(0.1), Hold(0.2, sleeve_position=0.6 * x0), Hold(0.3, sleeve_position=1.3 * x0)]
    traj = run_full(leaky, holds)
    assert traj.cycle_table[:, kernel.F_LEAK_VOLUME].sum() > 0
    assert traj.cycle_table[:, kernel.F_EVENTS].sum() > 40  # check valve and moving porting kinks
    assert abs(traj.volume_balance_error()) <= 1e-9


def test_sleeve_is_a_second_order_servo(rig):
    params = with_group(rig, "sleeve", force_limit=1e6)  # no force limit: linear servo
    s = params.sleeve
    x0 = params.sleeve_position
    step = 2e-3
    traj = run_full(params, [Hold(0.2, sleeve_position=x0 + step)], options=TIGHT)
    x = traj.column(kernel.R_X)
    t = traj.t
    zeta, wn = s.servo_damping, 2 * math.pi * s.servo_frequency
    overshoot = math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    peak = int(np.argmax(x))
    assert (x[peak] - x0 - step) / step == pytest.approx(overshoot, rel=0.02)
    assert t[peak] == pytest.approx(math.pi / (wn * math.sqrt(1 - zeta**2)), rel=0.02)
    assert x[-1] == pytest.approx(x0 + step, abs=1e-6 * step)


def test_force_limit_slows_a_large_stroke(rig):
    params = with_group(rig, "sleeve", force_limit=0.5)
    x0 = params.sleeve_position
    dx = 8e-3
    traj = run_full(params, [Hold(0.4, sleeve_position=x0 - dx)], options=TIGHT)
    x = traj.column(kernel.R_X)
    reached = traj.t[np.argmax(x <= x0 - 0.99 * dx)]
    # The first passage can be no earlier than with full acceleration F/m all the way (damping only slows it).
    fastest = math.sqrt(2 * 0.99 * dx / (0.5 / params.sleeve.mass))
    assert reached >= fastest
    assert reached < 3 * fastest  # and the actuator does use its force


def test_command_saturates_at_the_stroke_and_stops_hold(rig):
    x_max = 0.5 * rig.geometry.porting_travel_per_cycle
    traj = run_full(rig, [Hold(0.3, sleeve_position=2 * x_max)], options=TIGHT)
    x = traj.column(kernel.R_X)
    assert x.max() <= x_max + rig.sleeve.force_limit / rig.sleeve.stop_stiffness * 1.01
    assert x[-1] == pytest.approx(x_max, abs=1e-6)


@pytest.fixture(scope="module")
def settled(rig):
    pl = steady_load_pressure(rig)
    start = dataclasses.replace(rig, operating=dataclasses.replace(rig.operating, load_pressure=pl))
    return pl, run_full(start, [Hold(3.0)])


def test_load_line_settles_on_the_needle_valve_law(rig, settled):
    pl, traj = settled
    s = traj.summary(window=1.0)
    k = plant_constants(rig)
    q_needle = k[kernel.NEEDLE_GAIN] * math.sqrt(s["mean_load_pressure_bar"] * BAR)
    assert s["mean_load_flow_lpm"] * LPM == pytest.approx(q_needle, rel=2e-3)
    assert s["mean_load_pressure_bar"] * BAR == pytest.approx(pl, rel=1e-2)
    window = traj.cycles[-60:]
    assert window[:, kernel.F_CHECK_VOLUME].sum() == pytest.approx(window[:, kernel.F_LOAD_VOLUME].sum(), rel=2e-3)


def test_accumulator_trades_ripple_against_natural_frequency_and_resonates_at_the_pwm_rate(rig):
    volumes = [50e-6, 125e-6, 250e-6, 500e-6, 1e-3, 2e-3]
    rows = accumulator_study(rig, volumes)
    ripple = np.array([r["load_flow_ripple_lpm"] for r in rows])
    freq = np.array([r["hydraulic_natural_frequency_hz"] for r in rows])
    pwm = 1 / rig.cycle_period
    assert np.all(np.diff(freq) < 0)  # a larger accumulator always lowers the line's natural frequency
    # The PWM excites the line at its cycle rate: the ripple peaks where the line's mode sits nearest it.
    assert np.argmax(ripple) == np.argmin(np.abs(freq - pwm))
    # Well below that resonance the accumulator smooths as a filter: ripple falls with volume, about as 1/C.
    below = freq < 0.85 * pwm
    assert below.sum() >= 3 and np.all(np.diff(ripple[below]) < 0)
    assert ripple[below][0] / ripple[below][-1] > 0.5 * volumes[-1] / np.array(volumes)[below][0]
    assert all(0.5 < r["efficiency"] < 1 for r in rows)


@pytest.mark.parametrize("end_volume", [0.0, 125e-6])
def test_natural_frequency_is_the_lossless_line_mode(rig, end_volume):
    # Eigenvalues of the linearized line without the needle's damping: 0 and +-i*omega.
    params = with_group(rig, "load", end_accumulator_volume=end_volume)
    k = plant_constants(params)
    ca, inertance = kernel.node_compliance(80 * BAR, k), k[kernel.INERTANCE]
    if end_volume:
        cb = kernel.end_volume_compliance(80 * BAR, k)[1]
        system = np.array([[0, -1 / ca, 0], [1 / inertance, 0, -1 / inertance], [0, 1 / cb, 0]])
    else:
        system = np.array([[0, -1 / ca], [1 / inertance, 0]])
    omega = np.abs(np.linalg.eigvals(system).imag).max()
    f = hydraulic_natural_frequency(params, 80 * BAR)
    assert f == pytest.approx(omega / (2 * math.pi), rel=1e-12)
    bigger = with_group(params, "load", accumulator_volume=4 * rig.load.accumulator_volume)
    assert hydraulic_natural_frequency(bigger, 80 * BAR) < f


def test_pump_drive_sets_the_flow_and_speed_steps_change_the_cycle(rig):
    traj = run_full(rig, [Hold(0.1), Hold(0.2, valve_speed=3600 * RPM)])
    cycles = traj.cycles
    assert cycles[:, kernel.F_PUMP_VOLUME].sum() / cycles[:, kernel.F_DURATION].sum() == pytest.approx(13.32 * LPM)
    full = cycles[np.isclose(cycles[:, kernel.F_DURATION], cycles[:, kernel.F_DURATION].max(), rtol=1e-9)]
    assert full[0, kernel.F_DURATION] == pytest.approx(1 / 60)
    assert cycles[-1, kernel.F_DURATION] == pytest.approx(1 / 120)
    coupled = dataclasses.replace(rig, drive=dataclasses.replace(rig.drive, valve_on_pump_shaft=1))
    fast = run_full(coupled, [Hold(0.05, pump_speed=2400 * RPM)])
    assert fast.cycles[-1, kernel.F_DURATION] == pytest.approx(1 / 80)
    assert fast.cycles[:, kernel.F_PUMP_VOLUME].sum() / 0.05 == pytest.approx(13.32 * LPM * 2400 / 1800)


def test_leakage_takes_k_times_mean_pressure(rig):
    k_leak = 0.05 * LPM / BAR
    traj = run_full(with_group(rig, "drive", leakage_coefficient=k_leak), [Hold(0.2)], options=TIGHT)
    c = traj.cycle_table
    assert c[:, kernel.F_LEAK_VOLUME].sum() == pytest.approx(k_leak * c[:, kernel.F_INT_P].sum(), rel=1e-12)


def test_sensors_see_the_plant_through_their_own_dynamics(settled):
    _, traj = settled
    keep = traj.t >= 1.0
    t = traj.t[keep]
    flow = measure(TURBINE_FLOW_METER, t, traj.column(kernel.R_Q)[keep], seed=1, t_start=2.0)
    pressure = measure(PUMP_PRESSURE_TRANSDUCER, t, traj.column(kernel.R_P)[keep], seed=2, t_start=2.0)
    assert flow.t.size == pytest.approx(60, abs=1) and pressure.t.size == flow.t.size
    true_mean = traj.summary(window=1.0)["mean_load_flow_lpm"] * LPM
    assert np.mean(flow.value) == pytest.approx(true_mean, abs=4 * TURBINE_FLOW_METER.noise_std / math.sqrt(60))
    assert not np.array_equal(flow.value, flow.filtered)  # the controller sees noise and quantization


def test_rig_simulate_json_has_the_issue_fields(capsys):
    assert main(["simulate", "--preset", "omara-rig", "--duration", "2", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert {"mean_load_flow_lpm", "load_flow_ripple_lpm", "mean_load_pressure_bar"} <= set(data)
    assert data["averaged_over_s"] == pytest.approx(1.0, abs=0.02)
    assert 0 < data["load_flow_ripple_lpm"] < data["mean_load_flow_lpm"]


def test_params_lists_the_extensions_and_set_reaches_them(capsys):
    assert main(["params", "--preset", "omara-rig", "--set", "load.accumulator_volume_cc=500"]) == 0
    out = capsys.readouterr().out
    for name in ("sleeve.servo_frequency_hz", "load.precharge_pressure_bar", "drive.displacement_cc_per_rev"):
        assert name in out
    assert "500" in out
    assert main(["params", "--preset", "omara-rig", "--set", "sleeve.nope=1"]) == 2
    assert "sleeve.nope" in capsys.readouterr().err
    assert main(["params", "--preset", "omara-rig", "--set", "load.polytropic_exponent=3"]) == 2
    assert "load.polytropic_exponent = 3" in capsys.readouterr().err


def test_accumulator_study_cli(capsys, tmp_path):
    assert main(["study", "accumulator", "--preset", "omara-rig", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) >= 6
    assert min(r["accumulator_volume_cc"] for r in rows) <= 50 and max(r["accumulator_volume_cc"] for r in rows) >= 2000
    for row in rows:
        keys = {"accumulator_volume_cc", "load_flow_ripple_lpm", "hydraulic_natural_frequency_hz", "efficiency"}
        assert keys <= set(row)
    assert main(["study", "accumulator", "--preset", "omara-rig", "--out", str(tmp_path), "--quiet"]) == 0
    assert (tmp_path / "accumulator.png").exists() and (tmp_path / "accumulator.csv").exists()
    assert main(["study", "accumulator", "--preset", "omara1992", "--json"]) == 2


def test_rig_simulate_writes_the_full_time_series(tmp_path, capsys):
    assert main(["simulate", "--preset", "omara-rig", "--duration", "0.1", "--out", str(tmp_path)]) == 0
    header = (tmp_path / "timeseries.csv").read_text().splitlines()[0].split(",")
    for col in ("load_flow_lpm", "load_pressure_bar", "check_valve_flow_lpm", "sleeve_position_mm"):
        assert col in header
    assert (tmp_path / "timeseries.png").read_bytes()[:4] == b"\x89PNG"


def test_holds_are_checked(rig):
    with pytest.raises(ParameterError, match="pump drive"):
        run_full(dataclasses.replace(rig, drive=None), [Hold(0.01, pump_speed=100.0)])
    with pytest.raises(ParameterError, match="valve_speed"):
        run_full(rig, [Hold(0.01, valve_speed=-5.0)])
    with pytest.raises(ParameterError, match="until"):
        run_full(rig, [Hold(0.02), Hold(0.01)])


def test_thesis_commands_refuse_extended_presets(capsys):
    assert main(["map", "--preset", "omara-rig", "--out", "/nonexistent/never"]) == 2
    assert "simulate" in capsys.readouterr().err


def test_full_periodic_state_reduces_to_the_thesis_and_repeats_itself(thesis, rig):
    from pwmctl.rig.plant import periodic_full
    from pwmctl.valve.simulate import periodic_steady_state

    reduced = periodic_full(thesis)
    tight = periodic_steady_state(thesis, SolverOptions(rtol=1e-8, atol=1e-4))
    assert reduced["load_flow_ratio"] == pytest.approx(tight.load_flow_ratio, abs=1e-6)
    assert reduced["efficiency"] == pytest.approx(tight.efficiency, abs=1e-6)
    s = periodic_full(rig)
    assert s["periodic_residual"] <= 1e-9 and s["periodic_iterations"] <= 10
    # Periodic: the load node returns, so what the check valve delivers is what the needle valve takes.
    k = plant_constants(rig)
    assert s["mean_load_flow_lpm"] * LPM == pytest.approx(k[kernel.NEEDLE_GAIN] * math.sqrt(
        s["mean_load_pressure_bar"] * BAR), rel=2e-3)


def test_cycle_command_on_the_rig(capsys):
    assert main(["cycle", "--preset", "omara-rig", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["converged"] and {"load_flow_ratio", "efficiency", "mean_pump_pressure_bar",
                                  "mean_load_pressure_bar", "load_flow_ripple_lpm"} <= set(data)


def test_drive_validates_its_fields():
    with pytest.raises(Exception, match="drive.valve_on_pump_shaft"):
        PumpDrive(valve_on_pump_shaft=2)
    assert ValveParams().extended is False and preset("omara-rig").extended is True


def test_the_plot_title_gives_the_summary_over_the_same_named_window(rig):
    import matplotlib

    matplotlib.use("Agg")
    from pwmctl.rig.plant import simulate_full

    traj = simulate_full(rig, 1.6)
    s = traj.summary(window=1.0)
    fig = traj.plot(window=1.0)
    title = fig._suptitle.get_text()
    assert f"over t = {s['averaged_from_s']:.3g}–{s['averaged_to_s']:.3g} s" in title
    assert f"ripple {s['load_flow_ripple_lpm']:.3f} L/min" in title and f"η = {100 * s['efficiency']:.1f} %" in title
    assert s["averaged_to_s"] - s["averaged_from_s"] == pytest.approx(s["averaged_over_s"])
    assert s["averaged_over_s"] == pytest.approx(1.0, abs=1 / 60)


def test_a_periodic_start_is_already_steady(rig):
    from pwmctl.rig.plant import periodic_full, simulate_full

    periodic = periodic_full(rig)
    traj = simulate_full(rig, 0.5, periodic_start=True)
    cycles = traj.cycles
    flows = cycles[:, kernel.F_LOAD_VOLUME] / cycles[:, kernel.F_DURATION] / LPM
    # The periodic state is found at rtol 1e-6, the run integrates at the default 1e-2: they agree to ~1e-5.
    assert flows[0] == pytest.approx(periodic["mean_load_flow_lpm"], rel=1e-4)
    assert np.ptp(flows[:-1]) < 5e-5 * flows[0]  # the same cycle over and over (the last may be cut short)
    rest = simulate_full(rig, 0.5)
    rest_flows = rest.cycles[:, kernel.F_LOAD_VOLUME] / rest.cycles[:, kernel.F_DURATION] / LPM
    assert np.ptp(rest_flows[:-1]) > 100 * np.ptp(flows[:-1])  # from rest the load line still fills
    with pytest.raises(ParameterError, match="periodic start"):
        simulate_full(rig, 0.5, initial_pressure=10 * BAR, periodic_start=True)


def test_simulate_cli_starts_periodic_and_names_its_window(capsys):
    assert main(["simulate", "--preset", "omara-rig", "--duration", "2", "--start", "periodic", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["start"] == "periodic" and data["averaged_to_s"] == pytest.approx(2.0)
    assert data["averaged_from_s"] == pytest.approx(1.0, abs=1 / 60)
    assert main(["simulate", "--start", "periodic", "--json"]) == 2
    assert "the thesis model starts from rest" in capsys.readouterr().err


def test_a_failed_search_names_the_plant_not_a_solver_iterate(rig, monkeypatch):
    """A periodic cycle that fails at one of Brent's trial pressures is reported as a trial, with the plant."""
    from pwmctl.rig import plant
    from pwmctl.valve.simulate import SimulationError

    real = plant.delivered_flow

    def fragile(params, x, pl, options=None):
        if pl > 300 * BAR:
            raise SimulationError(f"the step size fell below 1e-15 of the cycle period (operating point X = 3.5, "
                                  f"PL = {pl / BAR:g} bar, 1800 rpm)")
        return real(params, x, pl, options)

    monkeypatch.setattr(plant, "delivered_flow", fragile)
    with pytest.raises(SimulationError) as err:
        steady_load_pressure(rig)
    text = str(err.value)
    assert "no steady load pressure for this plant (sleeve" in text and "needle 0.8 mm^2" in text
    assert "trial load pressure" in text and "PL = " not in text
    assert "the step size fell below" in text


def test_a_full_plant_cycle_that_breaks_conservation_is_refused(rig, monkeypatch):
    """The periodic search checks both volume balances of its cycle; a cycle that loses volume is never a result."""
    from pwmctl.rig import plant
    from pwmctl.valve.simulate import SimulationError

    calls = []
    real = plant.kernel.integrate_full

    def losing_volume(*args):
        status, end, table, rec, n = real(*args)
        calls.append(1)
        table = table.copy()
        table[:, kernel.F_LOAD_VOLUME] *= 1.001  # the needle valve takes 0.1 % more than the load line had
        return status, end, table, rec, n

    assert plant.periodic_full(rig)["converged"]  # the real cycle balances (to 1e-9 of the pumped volume)
    monkeypatch.setattr(plant.kernel, "integrate_full", losing_volume)
    with pytest.raises(SimulationError, match=r"no physical periodic state of the full plant at this operating "
                       r"point .*: the load line's volume balance is off by -0.000\d+ of the pumped volume"):
        plant.periodic_full(rig)
    assert calls


def test_a_slow_shaft_search_says_its_cost_first_and_stops_at_its_limit(rig):
    """10 rpm: a 3 s cycle; the search says what a Newton step costs before it starts, and keeps to its limit."""
    import time

    from pwmctl.params import with_overrides
    from pwmctl.rig.plant import periodic_full
    from pwmctl.valve.simulate import SimulationError

    slow = with_overrides(rig, {"operating.shaft_speed_rpm": 10.0})
    said = []
    began = time.perf_counter()
    with pytest.raises(SimulationError, match=r"at this operating point .* 10 rpm .*(would take at least|stopped at "
                       r"its limit of 8 s).*pwmctl simulate"):
        periodic_full(slow, time_limit=8.0, progress=lambda *a: said.append((a, time.perf_counter() - began)))
    (step, most, residual, per_step), _ = said[0]
    assert step == 0 and most == 30 and residual > 1e-9 and per_step > 1.0  # the cost, said before any step
    # Bounded: at most the limit plus one cycle (a seventh of a step) and the set-up.
    assert time.perf_counter() - began < 8.0 + per_step / 7 + 5.0
