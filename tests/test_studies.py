"""The trends of §3.2, checked on the map studies (predictions of the model, not fits)."""

import numpy as np
import pytest

from pwmctl.params import BAR, MM, RPM
from pwmctl.valve.baselines import bleed_off_efficiency, meter_in_efficiency
from pwmctl.valve.studies import map_studies


@pytest.fixture(scope="module")
def studies(thesis):
    return map_studies(thesis, positions=21)


def efficiency_at(rows, q):
    """Efficiency interpolated at the given QL/QP along one curve."""
    ratio = np.array([r["load_flow_ratio"] for r in rows])
    eta = np.array([r["efficiency"] for r in rows])
    order = np.argsort(ratio)
    return np.interp(q, ratio[order], eta[order])


INTERIOR = np.linspace(0.1, 0.85, 16)


def test_every_study_has_its_points(studies):
    assert len(studies["fig3_4_load_flow"].rows) == 21 * 5
    assert {r["shaft_speed_rpm"] for r in studies["fig3_9_shaft_speed"].rows} == {900, 1800, 3600, 7200, 14400}


def test_efficiency_falls_with_shaft_speed_toward_bleed_off(studies):
    curves = studies["fig3_9_shaft_speed"].curves()
    excess = [efficiency_at(rows, INTERIOR) - INTERIOR for _, rows in sorted(curves.items())]
    for slow, fast in zip(excess[:-1], excess[1:]):
        assert np.all(fast < slow)
    assert np.all(excess[-1] > 0) and excess[-1].mean() < 0.5 * excess[1].mean()  # approaching the asymptote


def test_doubling_compliance_lowers_efficiency_but_keeps_the_advantage(studies):
    rows = studies["fig3_6_compliance"].rows
    for pl in (5.0, 20.0, 65.0, 140.0):
        nominal = efficiency_at([r for r in rows if r["compliance_scale"] == 1 and r["load_pressure_bar"] == pl],
                                INTERIOR)
        doubled = efficiency_at([r for r in rows if r["compliance_scale"] == 2 and r["load_pressure_bar"] == pl],
                                INTERIOR)
        assert np.all(nominal - doubled > 0)
        ahead = nominal > INTERIOR  # where the nominal valve beats bleed-off, the doubled one still does
        assert np.all(doubled[ahead] > INTERIOR[ahead])


def test_compliance_study_and_speed_study_agree_by_time_scaling(studies):
    doubled = [r for r in studies["fig3_6_compliance"].rows if r["compliance_scale"] == 2
               and r["load_pressure_bar"] == 65.0]
    faster = studies["fig3_9_shaft_speed"].curves()[3600.0]
    for a, b in zip(doubled, faster):
        assert a["load_flow_ratio"] == pytest.approx(b["load_flow_ratio"], abs=2e-5)
        assert a["efficiency"] == pytest.approx(b["efficiency"], abs=2e-5)


def test_larger_shaft_raises_efficiency_most_at_low_flow(studies):
    rows = studies["fig3_10_shaft_diameter"].rows
    for pl in (5.0, 20.0, 65.0, 140.0):
        small = efficiency_at([r for r in rows if r["shaft_diameter_mm"] == 19.05 and r["load_pressure_bar"] == pl],
                              INTERIOR)
        large = efficiency_at([r for r in rows if r["shaft_diameter_mm"] == 38.1 and r["load_pressure_bar"] == pl],
                              INTERIOR)
        gain = large - small
        assert np.all(gain > 0)
        low, mid = np.interp([0.1, 0.6], INTERIOR, gain)
        assert low > 2 * mid  # "substantially for the low load flow region and slightly for the rest"


def test_load_flow_is_nearly_linear_in_sleeve_position(studies):
    for pl, rows in studies["fig3_4_load_flow"].curves().items():
        z = np.array([r["normalized_sleeve_position"] for r in rows])
        q = np.array([r["load_flow_ratio"] for r in rows])
        keep = (z > 0) & (q > 0.02)  # leave out X = 0 and the starved end of the stroke
        slope, offset = np.polyfit(z[keep], q[keep], 1)
        assert np.abs(slope * z[keep] + offset - q[keep]).max() < 0.07, pl
        assert -1.1 < slope < -0.9


def test_load_flow_varies_radically_with_load_pressure_only_when_it_is_very_small(thesis):
    res = map_studies(thesis, positions=11, load_pressures=[0.5 * BAR, 2 * BAR, 65 * BAR, 140 * BAR],
                      shaft_speeds=[1800 * RPM], shaft_diameters=[19.05 * MM], compliance_scales=[1.0])
    curves = {pl: np.array([r["load_flow_ratio"] for r in rows])
              for pl, rows in res["fig3_4_load_flow"].curves().items()}
    low = np.abs(curves[2.0] - curves[0.5])[1:-1].mean() / 1.5  # per bar
    high = np.abs(curves[140.0] - curves[65.0])[1:-1].mean() / 75.0
    assert low > 20 * high


def test_pwm_beats_bleed_off_and_meter_in(studies, thesis):
    c = thesis.circuit
    for pl, rows in studies["fig3_5_efficiency"].curves().items():
        q = np.array([r["load_flow_ratio"] for r in rows])
        eta = np.array([r["efficiency"] for r in rows])
        inside = (q > 0.005) & (q < 0.85)
        assert np.all(eta[inside] > bleed_off_efficiency(q[inside]))
        assert np.all(eta[inside] > meter_in_efficiency(q[inside], pl * BAR, rows[0]["relief_pressure_bar"] * BAR))
        # Near QL/QP = 1 the check valve's own drop Qp*Rc0, which the Chapter 2 baselines leave out, costs
        # more than switching saves: there the PWM efficiency is bounded below by that loss alone.
        drop = c.pump_flow * c.check_valve_resistance
        upper = q >= 0.85
        assert np.all(eta[upper] >= q[upper] * pl * BAR / (pl * BAR + drop) - 0.02)
