"""The Chapter 2 baselines (Eqs. 2.1-2.6)."""

import math

import numpy as np
import pytest

from pwmctl.params import BAR, LPM
from pwmctl.valve.baselines import (
    bleed_off_efficiency,
    bleed_off_load_flow,
    meter_in_efficiency,
    meter_in_load_flow,
    orifice_flow,
    pressure_centering_efficiency,
)

CD, RHO = 0.7, 800.0


def test_orifice_is_square_law_and_one_way():
    q1 = orifice_flow(1e-6, 10 * BAR, CD, RHO)
    assert float(q1) == pytest.approx(CD * 1e-6 * math.sqrt(2 * 10 * BAR / RHO))
    assert float(orifice_flow(1e-6, 40 * BAR, CD, RHO)) == pytest.approx(2 * float(q1))
    assert float(orifice_flow(1e-6, -5 * BAR, CD, RHO)) == 0.0


def test_meter_in_valve_sees_the_pressure_difference():
    # Eq. 2.1 with PP = 150 bar and PL = 50 bar: the same flow as a 100 bar drop.
    assert float(meter_in_load_flow(2e-6, 150 * BAR, 50 * BAR, CD, RHO)) == pytest.approx(
        float(orifice_flow(2e-6, 100 * BAR, CD, RHO)))
    assert float(meter_in_efficiency(0.5, 75 * BAR, 150 * BAR)) == pytest.approx(0.25)  # Eq. 2.2


def test_bleed_off_flows_add_up_and_stop_at_zero():
    qp = 12 * LPM
    area = np.array([0.0, 1e-6, 1e-3])
    ql = bleed_off_load_flow(area, qp, 65 * BAR, CD, RHO)  # Eqs. 2.3-2.4
    assert ql[0] == pytest.approx(qp)
    assert ql[1] + float(orifice_flow(1e-6, 65 * BAR, CD, RHO)) == pytest.approx(qp)
    assert ql[2] == 0.0  # the valve would pass more than the pump delivers
    assert float(bleed_off_efficiency(0.3)) == 0.3  # Eq. 2.5


def test_pressure_centering_efficiency_is_independent_of_flow():
    assert float(pressure_centering_efficiency(100 * BAR, 140 * BAR)) == pytest.approx(100 / 140)  # Eq. 2.6
