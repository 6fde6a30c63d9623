"""The load line's friction physics (pwmctl.rig.line) checked against exact solutions.

The rig's line throughout: L = 0.5 m, d = 10 mm, rho = 800 kg/m^3, nu = 32e-6 m^2/s (ISO VG 32 at 40 degC),
beta = 1.5e9 Pa, so c = sqrt(beta/rho) = 1369 m/s: the quarter-wave frequency c/(4L) = 685 Hz and the first
organ-pipe mode c/(2L) = 1369 Hz. Frequency responses are compared on 601 log-spaced points from 1 Hz to 1 kHz.
"""

import math

import numpy as np
import pytest
from scipy import special

from pwmctl.params import BAR, OMARA_RIG
from pwmctl.rig import line as ln

RHO, NU, LENGTH, DIAMETER, BETA = 800.0, ln.ISO_VG32_40C_VISCOSITY, 0.5, 0.010, 1.5e9
OIL = dict(rho=RHO, nu=NU, diameter=DIAMETER)
LINE = dict(OIL, length=LENGTH, bulk_modulus=BETA)
AREA = ln.bore_area(DIAMETER)
R_PER_M = ln.laminar_resistance(RHO * NU, 1.0, DIAMETER)
F = np.logspace(0.0, 3.0, 601)
S = 2j * np.pi * F
ZC0 = RHO * ln.wave_speed(RHO, BETA) / AREA  # lossless characteristic impedance: scales M12 and M21


def _normalized(m):
    n = m.copy()
    n[..., 0, 1] /= ZC0
    n[..., 1, 0] *= ZC0
    return n


def entry_error(m, ref):
    """Largest error of the four entries per frequency, M12 over Zc0 and M21 times Zc0.

    Normalized so, a lossless line's entries are cos and sin of wL/c, of order one: an absolute error is then
    well conditioned where an entry crosses zero (M11 does at the quarter-wave 685 Hz, where a relative error
    would blow up).
    """
    return np.abs(_normalized(m) - _normalized(ref)).reshape(-1, 4).max(axis=1)


@pytest.fixture(scope="module")
def exact():
    return ln.exact_line_matrix(S, **LINE)


@pytest.fixture(scope="module")
def trikha():
    return ln.line_matrix(S, friction="unsteady", **LINE)


@pytest.fixture(scope="module")
def nodes():
    return ln.rig_node_compliances(OMARA_RIG, 65.0 * BAR)


def transfer(m, nodes):
    """P_B/Q_inj: pressure at the needle valve's node per flow into node A (the pi filter's transmission)."""
    c1, c2 = nodes
    y2 = S * c2
    p_in = m[..., 0, 0] + m[..., 0, 1] * y2
    q_in = m[..., 1, 0] + m[..., 1, 1] * y2
    return 1.0 / (S * c1 * p_in + q_in)


# --- steady friction -------------------------------------------------------------------------------------------

def test_basic_elements():
    assert ln.laminar_resistance(RHO * NU, LENGTH, DIAMETER) == pytest.approx(128 * RHO * NU * LENGTH
                                                                               / (math.pi * DIAMETER**4), rel=1e-15)
    assert ln.line_inertance(RHO, LENGTH, DIAMETER) == pytest.approx(OMARA_RIG.load.line_inertance(RHO), rel=1e-15)
    assert ln.line_compliance(LENGTH, DIAMETER, BETA) * 1e6 * BETA == pytest.approx(39.27, abs=0.01)  # cc
    assert ln.reynolds_number(-1e-4, DIAMETER, NU) == pytest.approx(4e-4 / (math.pi * DIAMETER * NU))


def test_steady_drop_is_hagen_poiseuille_when_laminar():
    # Bound 1e-12: the laminar branch is R_lam Q itself; only round-off may differ.
    q = np.linspace(-1.0, 1.0, 201) * 2300.0 * math.pi * DIAMETER * NU / 4.0  # |Re| <= 2300
    dp, slope = ln.steady_pressure_drop_and_slope(q, rho=RHO, nu=NU, length=LENGTH, diameter=DIAMETER)
    r_lam = ln.laminar_resistance(RHO * NU, LENGTH, DIAMETER)
    np.testing.assert_allclose(dp, r_lam * q, rtol=1e-12, atol=0.0)
    np.testing.assert_allclose(slope, r_lam, rtol=1e-12)
    # The rig's flow (a third of 13.32 L/min, Re ~ 290) is deep in the laminar range.
    assert ln.reynolds_number(13.32 / 3 / 60e3, DIAMETER, NU) < 300.0


def _flow(re):
    return np.asarray(re) * math.pi * DIAMETER * NU / 4.0


def test_blasius_above_4000_and_the_blend_continuous_and_monotone():
    re = np.linspace(4000.0, 1e5, 500)
    dp = ln.steady_pressure_drop(_flow(re), rho=RHO, nu=NU, length=LENGTH, diameter=DIAMETER)
    v = _flow(re) / AREA
    blasius = 0.3164 * re**-0.25 * LENGTH / DIAMETER * RHO * v**2 / 2.0
    np.testing.assert_allclose(dp, blasius, rtol=1e-12)  # bound: the same formula, round-off only
    re = np.linspace(2000.0, 4500.0, 25001)
    dp, slope = ln.steady_pressure_drop_and_slope(_flow(re), rho=RHO, nu=NU, length=LENGTH, diameter=DIAMETER)
    assert np.all(np.diff(dp) > 0.0) and np.all(slope > 0.0)  # monotone
    # Continuous: no step between grid points larger than the slope allows (0.1 Re apart), at the ends included.
    dq = np.diff(_flow(re))
    assert np.all(np.diff(dp) <= 1.0001 * np.maximum(slope[:-1], slope[1:]) * dq)
    for edge in (2300.0, 4000.0):  # both sides of the ends agree to round-off, value and slope
        lo, hi = ln.steady_pressure_drop_and_slope(_flow([edge * (1 - 1e-12), edge * (1 + 1e-12)]), rho=RHO, nu=NU,
                                                   length=LENGTH, diameter=DIAMETER)
        assert lo[1] == pytest.approx(lo[0], rel=1e-9) and hi[1] == pytest.approx(hi[0], rel=1e-6)


def test_steady_drop_is_odd_and_its_slope_is_its_derivative():
    q = _flow(np.array([100.0, 2500.0, 3100.0, 3900.0, 8000.0]))
    kw = dict(rho=RHO, nu=NU, length=LENGTH, diameter=DIAMETER)
    dp, slope = ln.steady_pressure_drop_and_slope(q, **kw)
    np.testing.assert_array_equal(ln.steady_pressure_drop(-q, **kw), -dp)
    h = 1e-6 * q
    numeric = (ln.steady_pressure_drop(q + h, **kw) - ln.steady_pressure_drop(q - h, **kw)) / (2 * h)
    np.testing.assert_allclose(slope, numeric, rtol=1e-6)  # bound: central difference, O(h^2) and round-off


# --- the weighting function and the exact line -------------------------------------------------------------------

def test_trikha_low_frequency_sum_is_a_twelfth():
    # Bound 0.2 %: Trikha fitted the terms to Zielke's W; the sum is 0.08338, 0.06 % above 1/12.
    total = sum(m / n for m, n in ln.TRIKHA_TERMS)
    assert total == pytest.approx(1.0 / 12.0, rel=2e-3)


def test_exact_line_low_frequency_limit():
    # Z' -> R' + s (4/3) rho/A: the Poiseuille profile's resistance and momentum (4/3 the plug's). At 1e-4 Hz
    # the next term of the series in s r^2/nu (5e-4 there) leaves 3e-6; bound 1e-5.
    s = 2j * np.pi * 1e-4
    z = ln.exact_series_impedance(s, **OIL)
    assert abs((z - R_PER_M) / (s * 4.0 / 3.0 * RHO / AREA) - 1.0) < 1e-5
    assert ln.exact_series_impedance(0.0, **OIL) == R_PER_M
    assert ln.exact_series_impedance(2j * np.pi * 1e-9, **OIL).real == pytest.approx(R_PER_M, rel=1e-12)
    # The model's series impedance has the same limit: sum m_i/n_i = 1/12 gives its 4/3 (bound: Trikha's 0.06 %).
    zm = ln.model_series_impedance(s, **OIL)
    assert abs((zm - R_PER_M) / (s * 4.0 / 3.0 * RHO / AREA) - 1.0) < 2e-3


def test_exact_line_high_frequency_limit():
    # Z' -> s rho/A + (2 rho/A) sqrt(nu s)/r: a thin boundary layer. Z' = (s rho/A) I0(x)/I2(x) with
    # x = sqrt(s r^2/nu) (|x| = 2200 at 1 MHz), and Hankel's expansion gives I0/I2 = 1 + 2/x + 3/x^2 + ..., so the
    # second term is off by 1.5/|x| (measured 6.8e-4); bound 2/|x|. And Z'/(s rho/A) -> 1, bound 1e-3 at 1 MHz.
    s = 2j * np.pi * 1e6
    x = abs(np.sqrt(s * (DIAMETER / 2) ** 2 / NU))
    z = ln.exact_series_impedance(s, **OIL)
    boundary_layer = 2.0 * RHO / AREA * np.sqrt(NU * s) / (DIAMETER / 2)
    assert abs((z - s * RHO / AREA) / boundary_layer - 1.0) < 2.0 / x
    assert abs(z / (s * RHO / AREA) - 1.0) < 1e-3


def test_exact_impedance_is_the_textbook_bessel_form():
    # The module computes -J0/J2 (exponentially scaled); the textbook form 1/(1 - 2 J1/(kr J0)) must agree to
    # round-off (bound 1e-12) where the latter does not cancel or overflow.
    for f in (0.3, 10.0, 300.0):
        s = 2j * np.pi * f
        kr = 1j * np.sqrt(s * (DIAMETER / 2) ** 2 / NU)
        textbook = (s * RHO / AREA) / (1.0 - 2.0 * special.jv(1, kr) / (kr * special.jv(0, kr)))
        assert abs(ln.exact_series_impedance(s, **OIL) / textbook - 1.0) < 1e-12


# --- the models' frequency responses against the exact line -------------------------------------------------------

def test_single_pi_segment_lumps_well_only_far_below_the_quarter_wave(trikha):
    """Lumping error alone (same friction, lumped against distributed).

    One pi segment: within 0.5 % below 100 Hz (measured 0.21 %; the rig's mode is at 15-77 Hz for 20-120 bar),
    but off by more than 100 % (sI against Zc sin(wL/c)) at 1 kHz, past the quarter-wave 685 Hz.
    """
    one = entry_error(ln.segmented_line_matrix(S, 1, friction="unsteady", **LINE), trikha)
    assert one[F <= 100.0].max() < 5e-3
    assert one[-1] > 1.0


def test_segmented_line_converges_at_second_order(trikha):
    """Pi and T segments converge as 1/n^2 to the distributed model; 16 pi segments are within 0.5 % to 1 kHz.

    Measured lumping errors over 1 Hz-1 kHz: 1.59 (n = 1), 0.225 (2), 0.053 (4), 0.013 (8), 0.0033 (16).
    The ratio for n = 8 -> 16 is 4.0 (bound 3.6-4.4). The kernel's present lumping (all the line's compliance at
    the inlet node) is first order: 2.7 % below 100 Hz for one segment, 12x the pi segment's (bound: 5x).
    """
    errors = {n: entry_error(ln.segmented_line_matrix(S, n, friction="unsteady", **LINE), trikha).max()
              for n in (8, 16)}
    assert 3.6 < errors[8] / errors[16] < 4.4
    assert errors[16] < 5e-3
    t16 = entry_error(ln.segmented_line_matrix(S, 16, friction="unsteady", layout="T", **LINE), trikha).max()
    assert t16 < 5e-3
    low = F <= 100.0
    pi1 = entry_error(ln.segmented_line_matrix(S, 1, friction="unsteady", **LINE), trikha)[low].max()
    inlet1 = entry_error(ln.segmented_line_matrix(S, 1, friction="unsteady", layout="inlet", **LINE), trikha)[low].max()
    assert inlet1 > 5.0 * pi1


def test_trikha_weighting_error_over_the_band(exact, trikha):
    """Weighting-function error alone: the distributed Trikha line against the exact line, within 1.2 %.

    Measured 0.90 % (at 320 Hz). A test that can fail: the frictionless line (3.3 %), steady friction only (3.1 %)
    and Trikha's terms with the factor R' instead of R'/2 (1.8 %) or R'/4 (1.9 %) all exceed the bound.
    """
    bound = 0.012
    assert entry_error(trikha, exact).max() < bound
    for friction in ("none", "steady"):
        assert entry_error(ln.line_matrix(S, friction=friction, **LINE), exact).max() > bound
    for factor in (2.0, 0.5):
        wrong = [(factor * m, n) for m, n in ln.TRIKHA_TERMS]
        assert entry_error(ln.line_matrix(S, friction="unsteady", terms=wrong, **LINE), exact).max() > bound


def test_pi_filter_transmission_at_65_bar(exact, trikha, nodes):
    """P_B/Q_inj of the rig's pi filter (250 cc at A, 125 cc and 5 cc of oil at B, 65 bar) against the exact line.

    Friction sets the resonance peak at 43 Hz, so this is where the models part. Measured worst errors over
    1 Hz-1 kHz: frictionless 1310 %, steady laminar 316 %, distributed Trikha 18.6 % (at the peak: Trikha's
    three terms overstate the resistance there by 23 %), 4 pi segments with Trikha 18.7 %, 1 pi segment 19.1 %
    below 300 Hz (68 % at 1 kHz, past the quarter-wave). Bound 22 %; the negative checks fail it many times over.
    """
    ref = transfer(exact, nodes)

    def worst(m, band=slice(None)):
        return (np.abs(transfer(m, nodes) - ref) / np.abs(ref))[band].max()

    bound = 0.22
    assert worst(trikha) < bound
    assert worst(ln.segmented_line_matrix(S, 4, friction="unsteady", **LINE)) < bound
    assert worst(ln.segmented_line_matrix(S, 1, friction="unsteady", **LINE), F <= 300.0) < bound
    assert worst(ln.line_matrix(S, friction="none", **LINE)) > 10.0
    assert worst(ln.segmented_line_matrix(S, 1, friction="steady", **LINE)) > 3.0
    doubled = [(2.0 * m, n) for m, n in ln.TRIKHA_TERMS]
    assert worst(ln.line_matrix(S, friction="unsteady", terms=doubled, **LINE)) > 0.5


def test_driving_point_impedance_is_the_node_and_the_line_in_parallel(exact, nodes):
    c1, c2 = nodes
    z = ln.driving_point_impedance(exact, S * c1, S * c2)
    ref = transfer(exact, nodes) * (exact[..., 0, 0] + exact[..., 0, 1] * S * c2)
    np.testing.assert_allclose(z, ref, rtol=1e-12)


# --- the rig's mode ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def modes():
    return {p: ln.rig_load_line_mode(OMARA_RIG, p * BAR) for p in (20.0, 65.0, 120.0)}


def test_rig_mode_lumped_against_exact_at_65_bar(modes):
    """The pi-filter mode at 65 bar: exact 43.35 Hz, zeta 0.0521.

    The steady lumped model (rho L/A, R_lam): 45.39 Hz (+4.7 %: the plug inertance, not the 1.10 rho L/A the
    profile has at 43 Hz) and zeta 0.0180, a third of the exact damping (the Womersley number r sqrt(w/nu) is
    14.6: a thin boundary layer dissipates more than Poiseuille flow). With Trikha's terms: 43.20 Hz (-0.3 %),
    zeta 0.0650 (+25 %). Bounds: frequency 6 % and 1 %; damping ratio 0.30-0.40 and 1.1-1.35 of the exact.
    """
    m = modes[65.0]
    assert m.exact.frequency == pytest.approx(43.35, abs=0.05)
    assert m.exact.damping_ratio == pytest.approx(0.0521, abs=5e-4)
    assert 1.0 < m.lumped_steady.frequency / m.exact.frequency < 1.06
    assert 0.30 < m.lumped_steady.damping_ratio / m.exact.damping_ratio < 0.40
    assert abs(m.lumped_unsteady.frequency / m.exact.frequency - 1.0) < 0.01
    assert 1.1 < m.lumped_unsteady.damping_ratio / m.exact.damping_ratio < 1.35
    # The analytic formula is the steady lumped circuit's root (no conductance): round-off only.
    assert m.analytic.root == pytest.approx(m.lumped_steady.root, rel=1e-9)
    assert m.lumped_none.damping_ratio == pytest.approx(0.0, abs=1e-9)


def test_rig_mode_moves_with_pressure_and_the_needle_adds_damping(modes):
    f = [modes[p].exact.frequency for p in (20.0, 65.0, 120.0)]
    assert f[0] < f[1] < f[2]  # stiffer gas at higher pressure
    assert f[0] == pytest.approx(15.33, abs=0.05) and f[2] == pytest.approx(73.98, abs=0.05)
    for m in modes.values():  # lumped unsteady within 2 % in frequency at every pressure (measured 1.0 % at most)
        assert abs(m.lumped_unsteady.frequency / m.exact.frequency - 1.0) < 0.02
    needle = ln.rig_load_line_mode(OMARA_RIG, 65.0 * BAR, needle=True)
    assert needle.lumped_none.damping_ratio > 0.0  # the needle alone damps the frictionless line, a little
    assert needle.exact.damping_ratio > modes[65.0].exact.damping_ratio
    # The kernel's layout (line compliance all at node A) moves the lumped mode by under 0.1 %: gas dominates.
    inlet = ln.rig_load_line_mode(OMARA_RIG, 65.0 * BAR, layout="inlet")
    assert inlet.lumped_unsteady.frequency == pytest.approx(modes[65.0].lumped_unsteady.frequency, rel=1e-3)


def test_exact_root_is_a_root(modes):
    # The Newton root must zero the characteristic function relative to its terms' size (bound 1e-9).
    c1, c2 = ln.rig_node_compliances(OMARA_RIG, 65.0 * BAR)
    s = modes[65.0].exact.root
    m = ln.exact_line_matrix(s, **LINE)
    terms = [m[1, 0], m[1, 1] * s * c2, s * c1 * m[0, 0], s * c1 * m[0, 1] * s * c2]
    assert abs(sum(terms)) < 1e-9 * max(abs(t) for t in terms)


def test_bad_arguments():
    with pytest.raises(ValueError, match="friction"):
        ln.model_series_impedance(S, friction="turbulent", **OIL)
    with pytest.raises(ValueError, match="layout"):
        ln.segmented_line_matrix(S, 2, layout="L", **LINE)
    with pytest.raises(ValueError, match="n_segments"):
        ln.segmented_line_matrix(S, 0, **LINE)
    with pytest.raises(ValueError, match="end accumulator"):
        ln.rig_node_compliances(OMARA_RIG.__class__(load=OMARA_RIG.load.__class__()), 65.0 * BAR)


def test_time_domain_states_reproduce_the_impedance():
    """The kernel's form: dy_i/dt = -(n_i nu/r^2) y_i + m_i dQ/dt, drop (R_lam/2) sum y_i, integrated in time.

    Driven by Q = sin(w t) at 43 Hz from rest, after 3 s (over 100 times the slowest state's 29 ms time constant)
    the drop's sine and cosine content matches (R_lam/2) sum m_i jw/(jw + n_i nu/r^2) of
    model_series_impedance: measured 5e-10 (the integrator's rtol 1e-10; the start's transient has decayed by
    e^-85). Bound 1e-6: a wrong factor or rate would be off by order one.
    """
    from scipy.integrate import solve_ivp

    w = 2.0 * np.pi * 43.0
    m = np.array([mi for mi, _ in ln.TRIKHA_TERMS])
    rates = ln.weighting_rates(NU, DIAMETER)
    r_lam = ln.laminar_resistance(RHO * NU, LENGTH, DIAMETER)
    periods = 20
    t_end = 3.0
    t0 = t_end - periods * 2.0 * np.pi / w
    sol = solve_ivp(lambda t, y: -rates * y + m * w * np.cos(w * t), (0.0, t_end), np.zeros(3), method="LSODA",
                    rtol=1e-10, atol=1e-14, dense_output=True)
    t = np.linspace(t0, t_end, 20001)
    drop = 0.5 * r_lam * sol.sol(t).sum(axis=0)
    # Project on sin and cos over whole periods (trapezoid on a uniform grid; the endpoints' half weights).
    wt = np.full(t.size, 1.0)
    wt[[0, -1]] = 0.5
    a = 2.0 * np.sum(wt * drop * np.sin(w * t)) / (t.size - 1)
    b = 2.0 * np.sum(wt * drop * np.cos(w * t)) / (t.size - 1)
    s = 1j * w
    z = (ln.model_series_impedance(s, friction="unsteady", **OIL)
         - ln.model_series_impedance(s, friction="steady", **OIL)) * LENGTH  # the unsteady part, Q = Im e^{jwt}
    assert abs(complex(a, b) / z - 1.0) < 1e-6
