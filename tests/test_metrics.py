"""Metrics against hand-computed responses: a first-order step, a delayed band entry, the ripple's cycle merge."""

import math

import numpy as np
import pytest

from pwmctl.closedloop.loop import LoopResult
from pwmctl.closedloop.metrics import (
    cycle_ripple,
    interval_mean_reference,
    interval_reference,
    loop_metrics,
    step_metrics,
)
from pwmctl.params import LPM, preset
from pwmctl.rig import kernel

T = 1 / 60
TAU = 0.2


def first_order(t, start, a, b):
    """Interval means of a + (b - a)(1 - exp(-(t - start)/tau)) over (t[i-1], t[i]]."""
    def integral(x):
        x = np.maximum(x - start, 0.0)
        return (b - a) * (x + TAU * np.exp(-x / TAU) - TAU)
    y = np.empty_like(t)
    y[0] = a
    y[1:] = a + (integral(t[1:]) - integral(t[:-1])) / np.diff(t)
    return y


def test_first_order_step_metrics_are_the_analytic_ones():
    t = np.arange(0, 181) * T
    y = first_order(t, 0.5, 4.5 * LPM, 5.5 * LPM)
    m = step_metrics(t, y, 0.5, 3.0, 4.5 * LPM, 5.5 * LPM)
    # Interval means lag the signal by about half an interval; the sample grid quantizes to T.
    assert m["rise_time_s"] == pytest.approx(TAU * math.log(9), abs=1.5 * T)
    assert m["settling_time_s"] == pytest.approx(TAU * math.log(50), abs=1.5 * T)
    assert m["overshoot_pct"] == 0.0
    assert m["steady_state_error_pct"] < 1e-3


def test_iae_of_a_first_order_step_is_step_times_tau():
    t = np.arange(0, 301) * T
    r = np.where(t >= 0.5, 5.5, 4.5) * LPM
    y = first_order(t, 0.5, 4.5 * LPM, 5.5 * LPM)
    samples = {k: np.full(t.size, math.nan) for k in ("flow_measured", "pressure_measured", "flow_estimated",
                                                      "command", "sleeve_position", "pump_pressure",
                                                      "load_pressure", "solve_time")}
    samples.update(t=t, reference=r, flow_true=y, status=np.zeros(t.size))
    table = np.zeros((4, kernel.N_FULL_STATS))
    table[:, kernel.F_DURATION] = T
    table[:, kernel.F_PUMP_ENERGY] = 1.0
    table[:, kernel.F_LOAD_ENERGY] = 0.8
    table[:, kernel.F_CYCLE] = np.arange(4)
    result = LoopResult(samples=samples, cycle_table=table, params=preset("omara-rig"), sample_time=T,
                        stroke=(0.0, 0.02), rate_limit=1.0, events=[{"event": "constraint check", "violations": 0}])
    m = loop_metrics(result, [(0.5, 4.5 * LPM, 5.5 * LPM)], [])
    assert m["iae"] == pytest.approx(1.0 * TAU, rel=2e-3)  # (L/min) s: the step of 1 L/min times tau
    assert m["efficiency"] == pytest.approx(0.8)


def test_the_efficiency_window_does_not_turn_on_the_last_bit_of_a_row_ending_at_its_start():
    """Rows of T, the window's start (3/4 of 16 T) on a row's end: a row counts by its middle, so the durations'
    last bits (a co-simulation's rows are differences of sums) do not move it in or out."""
    t = np.arange(0, 17) * T
    samples = {k: np.full(t.size, math.nan) for k in ("flow_measured", "pressure_measured", "flow_estimated",
                                                      "command", "sleeve_position", "pump_pressure",
                                                      "load_pressure", "solve_time")}
    samples.update(t=t, reference=np.full(t.size, LPM), flow_true=np.full(t.size, LPM), status=np.zeros(t.size))
    efficiencies = []
    for row, nudge in ((None, 0), (11, -1), (11, 1), (15, -1), (15, 1)):  # the row ending at 12 T, the last
        table = np.zeros((16, kernel.N_FULL_STATS))
        table[:, kernel.F_DURATION] = T
        if row is not None:
            table[row, kernel.F_DURATION] = np.nextafter(T, T + nudge)
        table[:, kernel.F_PUMP_ENERGY] = 1.0
        table[:, kernel.F_LOAD_ENERGY] = np.where(np.arange(16) < 12, 0.5, 0.9)
        table[:, kernel.F_CYCLE] = np.arange(16)
        result = LoopResult(samples=samples, cycle_table=table, params=preset("omara-rig"), sample_time=T,
                            stroke=(0.0, 0.02), rate_limit=1.0,
                            events=[{"event": "constraint check", "violations": 0}])
        efficiencies.append(loop_metrics(result, [], [])["efficiency"])
    assert efficiencies == [pytest.approx(0.9, abs=1e-12)] * 5  # the last four rows, whatever the bits


def test_interval_reference_is_the_value_held_over_each_interval():
    r = np.array([1.0, 1.0, 2.0, 2.0, 3.0])
    np.testing.assert_array_equal(interval_reference(r), [1.0, 1.0, 1.0, 2.0, 2.0])


def test_ripple_merges_a_cycle_split_into_fragments():
    table = np.zeros((7, kernel.N_FULL_STATS))
    table[:, kernel.F_CYCLE] = [0, 1, 1, 2, 3, 3, 4]  # cycles 1 and 3 come in two fragments
    table[:, kernel.F_Q_MAX] = [9, 5, 6, 7, 4, 8, 9]
    table[:, kernel.F_Q_MIN] = [0, 2, 1, 3, 3, 2, 0]
    np.testing.assert_array_equal(cycle_ripple(table), [6 - 1, 7 - 3, 8 - 2])  # first and last are partial


def test_a_step_between_samples_counts_from_when_it_happens():
    t = np.arange(0, 5) * 0.1
    r = interval_mean_reference(t, lambda x: 1.0 if x >= 0.125 else 0.0)
    np.testing.assert_allclose(r, [0.0, 0.0, 0.75, 1.0, 1.0])
