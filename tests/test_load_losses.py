"""The load line's losses in the compiled plant (issue 19): line friction and accumulator ports.

Volume conservation with every loss on, the line's mean drop against Hagen-Poiseuille and Blasius, the losses'
damping of the ripple, the lossless line left as it was, the periodic search, and the C export's refusal.
"""

import math

import numpy as np
import pytest

from pwmctl.export.plant_c import PlantExportError, plant_c_sources
from pwmctl.params import LPM, ParameterError, preset
from pwmctl.rig import kernel, line, plant

RIG = preset("omara-rig")
LOSS_CONSTANTS = range(kernel.N_LOSSLESS_CONST, kernel.N_CONST)
LOSS_STATES = range(kernel.N_LOSSLESS_STATE, kernel.N_STATE)


def lossy(params=RIG, **changes):
    return plant.with_group(params, "load", **changes)


def periodic_run(params, cycles=5):
    """``cycles`` PWM cycles of the plant's periodic steady state (:func:`pwmctl.rig.plant.periodic_full`)."""
    s = plant.periodic_full(params, with_state=True, time_limit=120.0)
    return plant.run_full(s["params"], [plant.Hold(until=s["params"].cycle_period * cycles)], state=s["state"])


def run_mean(tr, column):
    """Time-weighted mean of a recorded column over the run (trapezoids on the steps)."""
    t, y = tr.t, tr.column(column)
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)) / (t[-1] - t[0]))


def test_the_lossless_line_has_no_loss_constants_or_states():
    """With both switches at 0 (the default) the kernel gets the constants and state it always got."""
    assert RIG.load.lossless
    k = plant.plant_constants(RIG)
    assert not np.any(k[list(LOSS_CONSTANTS)])
    assert not np.any(plant.initial_state(RIG)[list(LOSS_STATES)])


@pytest.mark.parametrize("friction, ports, segments", [(1, 0, 1), (2, 0, 1), (0, 1, 1), (2, 1, 1), (0, 0, 3),
                                                       (2, 0, 8), (2, 1, 4)])
@pytest.mark.parametrize("end_accumulator", [True, False])
def test_volume_is_conserved_with_every_loss(friction, ports, segments, end_accumulator):
    """Pumped = leaked + bled + delivered + stored (both sides, inner nodes, the accumulators behind their ports)."""
    if segments > 1 and not end_accumulator:
        with pytest.raises(ParameterError, match=r"load\.line_segments = \d: a segmented line needs its end node"):
            lossy(line_segments=segments, end_accumulator_volume=0.0)
        return
    params = lossy(line_friction=friction, accumulator_ports=ports, line_segments=segments,
                   **({} if end_accumulator else {"end_accumulator_volume": 0.0}))
    k = plant.plant_constants(params)
    assert k[kernel.HAS_LOSSES] == 1.0 and (k[kernel.HAS_END] == 1.0) == end_accumulator
    tr = plant.simulate_full(params, 0.3)
    assert abs(tr.volume_balance_error()) < 1e-12
    st = tr.final_state
    if ports:  # the accumulator behind its port holds its share of the side's oil, at its own pressure
        assert st[kernel.S_VGA] > 0.0 and st[kernel.S_PGA] > params.load.precharge_pressure
    else:  # without ports the accumulator is part of its node, as before
        assert not np.any(st[[kernel.S_VGA, kernel.S_PGA, kernel.S_QPA, kernel.S_VGB, kernel.S_PGB, kernel.S_QPB]])
    assert np.any(st[[kernel.S_Y1, kernel.S_Y2, kernel.S_Y3]]) == (friction == 2)
    inner = st[kernel.S_VSEG:kernel.S_VSEG + kernel.MAX_SEGMENTS - 1]
    assert np.all(inner[:segments - 1] > 0.0) and not np.any(inner[segments - 1:])


def test_the_mean_drop_over_the_line_is_hagen_poiseuille():
    """Over periodic cycles, mean(P_A - P_load) = 128 mu L/(pi d^4) mean(Q) (laminar: Re about 300 here).

    Over whole periodic cycles the inertance's and the frequency-dependent terms' shares average to zero, and
    the line's mean flow is the load's; the bound, 0.5 %, is the trapezoids' error on the recorded steps and the
    drop's small share (0.05 bar) of pressures near 67 bar.
    """
    params = lossy(line_friction=2)
    tr = periodic_run(params)
    load = params.load
    r_lam = line.laminar_resistance(params.circuit.oil_density * load.oil_viscosity, load.line_length,
                                    load.line_diameter)
    drop = run_mean(tr, kernel.R_PA) - run_mean(tr, kernel.R_PLOAD)
    q = run_mean(tr, kernel.R_Q)
    reynolds = 4.0 * q / (math.pi * load.line_diameter * load.oil_viscosity)
    assert 100 < reynolds < 2300
    assert drop == pytest.approx(r_lam * q, rel=0.005)
    assert r_lam == pytest.approx(128.0 * 800.0 * 32e-6 * 0.5 / (math.pi * 0.01**4), rel=1e-12)


def test_a_turbulent_lines_mean_drop_is_blasius():
    """A thin oil (1 mm^2/s) takes the line to Re about 9000, where the drop is Blasius's.

    Without the end accumulator the recorded load flow is the line's own, so the mean drop over periodic cycles
    must be the mean of Blasius's drop over the recorded flow (the inertance's share averages to zero; 1 %: the
    trapezoids on the steps). Blasius's formula is written out here, 0.3164 Re^-0.25 L/d rho v^2/2, not taken
    from the library. The mean flow's drop alone is not the mean drop: the flow swings by tens of per cent with
    so little damping, and the drop goes as Q^1.75.
    """
    params = lossy(line_friction=1, oil_viscosity=1.0e-6, end_accumulator_volume=0.0)
    tr = periodic_run(params)
    load = params.load
    d = load.line_diameter
    q = tr.column(kernel.R_Q)
    reynolds = 4.0 * np.abs(q) / (math.pi * d * load.oil_viscosity)
    assert reynolds.min() > 4000
    v = q / (math.pi * d**2 / 4.0)
    blasius = 0.3164 * reynolds**-0.25 * load.line_length / d * params.circuit.oil_density * v * np.abs(v) / 2.0
    t = tr.t
    mean_blasius = float(np.sum(0.5 * (blasius[1:] + blasius[:-1]) * np.diff(t)) / (t[-1] - t[0]))
    drop = run_mean(tr, kernel.R_PA) - run_mean(tr, kernel.R_PLOAD)
    assert drop == pytest.approx(mean_blasius, rel=0.01)
    laminar = line.laminar_resistance(params.circuit.oil_density * load.oil_viscosity, load.line_length, d)
    assert drop > 2.0 * laminar * run_mean(tr, kernel.R_Q)  # the turbulent branch is the one that acted


def test_the_line_drop_is_smooth_across_the_transition():
    """The kernel's blend from laminar (Re 2300) to Blasius (Re 4000): continuous, monotone, its slope its own."""
    k = plant.plant_constants(lossy(line_friction=1))
    q_per_re = 1.0 / k[kernel.LINE_RE_PER_FLOW]
    re = np.linspace(2000.0, 4500.0, 2501)
    drop = np.array([kernel.line_drop(r * q_per_re, k)[0] for r in re])
    slope = np.array([kernel.line_drop(r * q_per_re, k)[1] for r in re])
    assert np.all(np.diff(drop) > 0.0)
    numeric = np.gradient(drop, re * q_per_re)
    assert np.max(np.abs(numeric[1:-1] / slope[1:-1] - 1.0)) < 2e-3
    for edge in (kernel.RE_LAMINAR, kernel.RE_TURBULENT):  # no jump in the drop or its slope at the blend's ends
        below, above = (np.array(kernel.line_drop(edge * (1.0 + e) * q_per_re, k)) for e in (-1e-9, 1e-9))
        np.testing.assert_allclose(above, below, rtol=1e-6)
    assert kernel.line_drop(-re[100] * q_per_re, k)[0] == -drop[100]  # odd in the flow


def test_the_kernels_drop_is_the_line_librarys():
    """The compiled drop and its slope equal pwmctl.rig.line's (the one the exact-solution tests check)."""
    params = lossy(line_friction=1)
    load = params.load
    k = plant.plant_constants(params)
    q = np.r_[-np.geomspace(1e-7, 1e-2, 40), np.geomspace(1e-7, 1e-2, 40)]  # Re from 0.4 to 40 000
    compiled = np.array([kernel.line_drop(x, k) for x in q])
    drop, slope = line.steady_pressure_drop_and_slope(q, rho=params.circuit.oil_density, nu=load.oil_viscosity,
                                                      length=load.line_length, diameter=load.line_diameter)
    np.testing.assert_allclose(compiled[:, 0], drop, rtol=1e-12)
    np.testing.assert_allclose(compiled[:, 1], slope, rtol=1e-12)


def test_the_losses_damp_the_ripple_in_order():
    """The same plant from the same start: each loss added takes ripple away, none adds it."""
    ripple = {}
    for name, changes in (("none", {}), ("steady", {"line_friction": 1}), ("unsteady", {"line_friction": 2})):
        tr = plant.simulate_full(lossy(**changes) if changes else RIG, 0.5)
        ripple[name] = tr.summary()["load_flow_ripple_lpm"]
    assert ripple["none"] > ripple["steady"] > ripple["unsteady"] > 0.5 * ripple["none"]


def test_the_periodic_search_converges_with_the_losses():
    """The shooting search includes the losses' states and finds a cycle that repeats and conserves volume."""
    params = lossy(line_friction=2, accumulator_ports=1)
    s = plant.periodic_full(params, with_state=True, time_limit=120.0)
    st = s["state"]
    assert st[kernel.S_VGA] > 0.0 and np.all(np.isfinite(st))
    tr = plant.run_full(s["params"], [plant.Hold(until=s["params"].cycle_period * 3)], state=st)
    flows = tr.cycles[:, kernel.F_LOAD_VOLUME] / tr.cycles[:, kernel.F_DURATION]
    assert np.ptp(flows) < 1e-6 * LPM * 1e3  # cycle means repeat to a micro-litre per minute scale
    assert abs(tr.volume_balance_error()) < 1e-12


def test_the_c_export_refuses_ports_and_segments_by_name():
    for changes in ({"accumulator_ports": 1}, {"line_segments": 2}):
        with pytest.raises(PlantExportError, match=r"load\.accumulator_ports = \d, load\.line_segments = \d"):
            plant_c_sources(lossy(**changes))
    assert "pwmctl_plant.c" in plant_c_sources(lossy(line_friction=2))  # friction is in the C


def test_the_chain_and_the_lossless_stage_agree_on_one_frictional_segment(monkeypatch):
    """Two implementations of the same line: the chain solver forced on one segment without ports, against the
    lossless line's stage with friction (what that plant runs). Their step-size controls differ, so the bound is
    the tolerance's: cycle means to 1e-5, and each cycle's load-flow swing (which the friction sets) to 1e-3."""
    params = lossy(line_friction=2)
    k = plant.plant_constants(params)
    assert k[kernel.CHAIN] == 0.0
    base = plant.simulate_full(params, 0.3)
    real = plant.plant_constants

    def chained(*args, **kwargs):
        k = real(*args, **kwargs)
        k[kernel.CHAIN] = 1.0
        return k

    monkeypatch.setattr(plant, "plant_constants", chained)
    chain = plant.simulate_full(params, 0.3)
    for col in (kernel.F_LOAD_VOLUME, kernel.F_INT_PLOAD, kernel.F_INT_P):
        a, b = (tr.cycles[:, col] / tr.cycles[:, kernel.F_DURATION] for tr in (base, chain))
        np.testing.assert_allclose(b, a, rtol=1e-5)
    a, b = (tr.cycles[:, kernel.F_Q_MAX] - tr.cycles[:, kernel.F_Q_MIN] for tr in (base, chain))
    np.testing.assert_allclose(b, a, rtol=1e-3)


def test_segments_converge_and_keep_the_mean_drop():
    """More pi segments: the ripple converges (without ports, where the line's oil barely matters: the gas holds
    270 times more), and the mean drop over the whole line stays Hagen-Poiseuille's."""
    ripple = {}
    for n in (2, 4, 8):
        params = lossy(line_friction=2, line_segments=n)
        tr = plant.simulate_full(params, 0.5)
        ripple[n] = tr.summary(window=0.2)["load_flow_ripple_lpm"]
    assert abs(ripple[8] - ripple[4]) <= 0.01 * ripple[8]
    assert abs(ripple[4] - ripple[2]) <= 0.01 * ripple[8]
    params = lossy(line_friction=2, line_segments=4)
    tr = periodic_run(params)
    load = params.load
    r_lam = line.laminar_resistance(params.circuit.oil_density * load.oil_viscosity, load.line_length,
                                    load.line_diameter)
    drop = run_mean(tr, kernel.R_PA) - run_mean(tr, kernel.R_PLOAD)
    assert drop == pytest.approx(r_lam * run_mean(tr, kernel.R_Q), rel=0.005)


def test_the_simulated_segmented_line_transmits_as_its_model_and_nears_the_exact_line():
    """The switched plant's periodic cycle, Fourier-analysed at the PWM harmonics (60-360 Hz): the transmission
    P_B/Q_c from the check valve's flow to the load pressure, through accumulator A, the line in 4 pi segments with
    Trikha's friction, and the end node with its accumulator and the needle (linearized at the cycle's means).

    Against the same network from pwmctl.rig.line's segmented matrix: 0.5 % where the gas's nonlinearity is
    negligible, 5 % at 120 and 180 Hz, where it is not (its intermodulation falls with the ripple: at 120 Hz
    6.2 %, 0.6 % and 0.14 % with a 250, 1000 and 4000 cc accumulator); measured 0.03-0.3 % and 3.8/2.2 %. Against
    the exact (Bessel) line, 240-360 Hz: within 1.5 % (measured 0.5-1.2 %), where one lumped segment's
    network is 3-10 % off: the segments are what brings the line's upper band in.
    """
    from pwmctl.valve.simulate import SolverOptions

    base = lossy(line_friction=2, line_segments=4, accumulator_volume=1000e-6)
    load = base.load
    area = math.pi * load.line_diameter**2 / 4.0
    params = lossy(base, line_volume=area * load.line_length)  # the library's line holds its bore's oil
    s = plant.periodic_full(params, with_state=True, time_limit=120.0)
    p = s["params"]
    period = p.cycle_period
    tr = plant.run_full(p, [plant.Hold(until=period)], state=s["state"], options=SolverOptions(rtol=1e-9, atol=1e-3))
    t = tr.t - tr.t[0]
    qc, pb = tr.column(kernel.R_QC), tr.column(kernel.R_PLOAD)
    ks = np.arange(1, 7)

    def coefficient(x, harmonic):
        e = x * np.exp(-2j * math.pi * harmonic * t / period)
        return np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(t)) / period

    simulated = np.array([coefficient(pb, h) / coefficient(qc, h) for h in ks])
    c, load = p.circuit, p.load
    pb_mean = float(np.real(coefficient(pb, 0)))
    pa_mean = float(np.real(coefficient(tr.column(kernel.R_PA), 0)))
    c_a = line.gas_compliance(load.accumulator_volume, load.precharge_pressure, pa_mean, load.polytropic_exponent)
    c_a += load.check_valve_node_volume / c.bulk_modulus
    c_b = line.gas_compliance(load.end_accumulator_volume, load.end_precharge_pressure, pb_mean,
                              load.polytropic_exponent) + load.end_volume / c.bulk_modulus
    needle = load.needle_discharge_coefficient * load.needle_valve_area * math.sqrt(2.0 / c.oil_density)
    s_ = 2j * math.pi * ks / period
    y_a, y_b = s_ * c_a, s_ * c_b + needle / (2.0 * math.sqrt(pb_mean))
    geometry = dict(rho=c.oil_density, nu=load.oil_viscosity, length=load.line_length, diameter=load.line_diameter,
                    bulk_modulus=c.bulk_modulus)

    def transmission(m):
        return 1.0 / (y_a * (m[:, 0, 0] + m[:, 0, 1] * y_b) + (m[:, 1, 0] + m[:, 1, 1] * y_b))

    model = transmission(line.segmented_line_matrix(s_, 4, friction="unsteady", layout="pi", **geometry))
    exact = transmission(line.exact_line_matrix(s_, **geometry))
    one = transmission(line.segmented_line_matrix(s_, 1, friction="unsteady", layout="inlet", **geometry))
    error = np.abs(simulated / model - 1.0)
    assert np.all(error[[0, 3, 4, 5]] < 0.005), error
    assert np.all(error[[1, 2]] < 0.05), error
    assert np.all(np.abs(simulated / exact - 1.0)[3:] < 0.015)
    assert np.all(np.abs(one / exact - 1.0)[3:] > 0.03)


def test_the_shipped_frictional_model_was_identified_on_the_frictional_plant():
    """``omara-rig-friction`` is ``pwmctl identify --preset omara-rig --set load.line_friction=2``: its operating
    point is that plant's settled state (0.03 bar above the lossless plant's, the line's mean drop moving the
    check valve's node), and the averaged plant it describes is the lossless one's to a few per cent (the
    friction damps the line's mode; the cycle-mean flow is the valve's)."""
    import json

    from pwmctl.closedloop.builtin import builtin_model
    from pwmctl.identify.experiments import settle_point
    from pwmctl.params import BAR

    files = {name: json.loads(builtin_model(name).read_text()) for name in ("omara-rig", "omara-rig-friction")}
    for name, params in (("omara-rig", RIG), ("omara-rig-friction", lossy(line_friction=2))):
        point = settle_point(params)
        shipped = files[name]["operating_point"]
        assert shipped["load_pressure_bar"] == pytest.approx(point.load_pressure / BAR, rel=1e-9), name
        assert shipped["load_flow_lpm"] == pytest.approx(point.load_flow / LPM, rel=1e-9), name
    pressures = [files[name]["operating_point"]["load_pressure_bar"] for name in files]
    assert pressures[1] - pressures[0] > 0.01
    gains = [files[name]["model"]["dc_gain_lpm_per_mm"] for name in files]
    assert gains[1] == pytest.approx(gains[0], rel=0.03)
    assert files["omara-rig-friction"]["validation"]["fit_percent"] >= 90
    assert files["omara-rig-friction"]["quality"]["meets_2db_10deg"]
    # and its dynamics are the damped line's: the lossless plant's sweep (each file holds the switched plant's)
    # and model carry the line's mode aliased into the cycle means near 5.5 Hz, a bump in |H| f of 3.4 over its
    # neighbours; with friction the mode is damped and neither the sweep nor the model has one
    from controllers.model import load_linear_model

    def bump(f, magnitude):
        score = magnitude * f
        return score[1:-1] / np.sqrt(score[:-2] * score[2:])

    for name, low, high in (("omara-rig", 2.5, np.inf), ("omara-rig-friction", 0.0, 1.25)):
        sweep = files[name]["ac_sweep"]
        f = np.array([row["frequency_hz"] for row in sweep])
        near = (f[1:-1] > 5.0) & (f[1:-1] < 6.0)
        measured = bump(f, np.array([row["magnitude"] for row in sweep]))
        modelled = bump(f, np.abs(load_linear_model(builtin_model(name)).frequency_response(f)))
        for b in (measured, modelled):
            assert low < b[near].max() < high, (name, b[near])
        assert measured.max() < high, name
