"""The load line's losses in the compiled plant (issue 19): line friction and accumulator ports.

Volume conservation with every loss on, the line's mean drop against Hagen-Poiseuille and Blasius, the losses'
damping of the ripple, the lossless line left as it was, the periodic search, and the C export's refusal.
"""

import math

import numpy as np
import pytest

from pwmctl.export.plant_c import PlantExportError, plant_c_sources
from pwmctl.params import LPM, preset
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


@pytest.mark.parametrize("friction, ports", [(1, 0), (2, 0), (0, 1), (2, 1)])
@pytest.mark.parametrize("end_accumulator", [True, False])
def test_volume_is_conserved_with_every_loss(friction, ports, end_accumulator):
    """Pumped = leaked + bled + delivered + stored (both sides, the accumulators behind their ports) to 1e-12."""
    params = lossy(line_friction=friction, accumulator_ports=ports,
                   **({} if end_accumulator else {"end_accumulator_volume": 0.0}))
    k = plant.plant_constants(params)
    assert k[kernel.HAS_LOSSES] == 1.0 and (k[kernel.HAS_END] == 1.0) == end_accumulator
    tr = plant.simulate_full(params, 0.3)
    assert abs(tr.volume_balance_error()) < 1e-12
    st = tr.final_state
    assert st[kernel.S_VGA] > 0.0 and st[kernel.S_PGA] > params.load.precharge_pressure
    if not ports:  # without a port loss the accumulator's pressure is its node's
        assert st[kernel.S_PGA] == pytest.approx(st[kernel.S_PA], rel=1e-9)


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


def test_the_c_export_refuses_a_lossy_line_by_name():
    with pytest.raises(PlantExportError, match=r"load\.line_friction = 2.*set both to 0"):
        plant_c_sources(lossy(line_friction=2))
