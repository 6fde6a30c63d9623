import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from pwmctl.valve.porting import (
    porting_area,
    porting_area_integral,
    porting_area_printed,
    porting_area_scalar,
    porting_breakpoints,
)

W = 5.81e-3
D = W * math.sqrt(2)
TRAVEL = 46.5e-3
sleeve = st.floats(0.0, TRAVEL / 2)
travel = st.floats(-5e-3, TRAVEL + 5e-3)


@given(s=travel, x=sleeve)
def test_compact_form_matches_printed_equations(s, x):
    assert math.isclose(float(porting_area(s, x, W)), porting_area_printed(s, x, W), rel_tol=1e-12,
                        abs_tol=1e-12 * W * W)
    assert math.isclose(porting_area_scalar(s, x, W), float(porting_area(s, x, W)), rel_tol=1e-14, abs_tol=1e-20)


@given(s=travel, x=sleeve)
def test_area_bounded_and_zero_outside_window(s, x):
    a = float(porting_area(s, x, W))
    assert 0.0 <= a <= 2 * W * W
    if s <= 0.0 or s >= 2 * x:
        assert a == 0.0


@given(s=travel, x=sleeve, ds=st.floats(-1e-4, 1e-4), dx=st.floats(-1e-4, 1e-4))
def test_area_is_lipschitz_continuous_in_travel_and_sleeve(s, x, ds, dx):
    # |dA/ds| <= 2*sqrt(2)*W and |dA/dx| <= 2*sqrt(2)*W: no jump anywhere, regime boundaries included.
    x2 = min(max(x + dx, 0.0), TRAVEL / 2)
    jump = abs(float(porting_area(s + ds, x2, W)) - float(porting_area(s, x, W)))
    assert jump <= 2 * math.sqrt(2) * W * (abs(ds) + 2 * abs(x2 - x)) * (1 + 1e-9) + 1e-18


@settings(max_examples=60)
@given(x=sleeve)
def test_cycle_integral_matches_closed_form(x):
    bps = porting_breakpoints(x, W, TRAVEL)
    total = sum(quad(lambda s: porting_area_printed(s, x, W), a, b, epsabs=0, epsrel=1e-12)[0]
                for a, b in zip(bps[:-1], bps[1:]))
    assert math.isclose(total, porting_area_integral(x, W), rel_tol=1e-9, abs_tol=1e-18)


def test_regime_shapes():
    # X >= 2: a plateau of 2W^2; X = 1: a parabola peaking at W^2/2 (Fig. 3.1d); X < 1 never fully open.
    x2 = 2.5 * D / 2
    assert float(porting_area(x2, x2, W)) == 2 * W * W
    x1 = D / 2
    assert math.isclose(float(porting_area(x1, x1, W)), W * W / 2, rel_tol=1e-12)  # a W/2 square per hole
    x05 = 0.5 * D / 2
    assert float(porting_area(np.linspace(0, 2 * x05, 101), x05, W).max()) < W * W


def test_compiled_breakpoints_agree_with_the_python_ones():
    from pwmctl.valve.integrator import _breakpoints

    for X in (0.0, 0.5, 1.0, 1.5, 2.0, 3.5, 5.0, TRAVEL / D):
        x = X * D / 2
        assert np.array_equal(_breakpoints(x, W, TRAVEL), porting_breakpoints(x, W, TRAVEL))


def test_breakpoints_split_the_area_into_polynomials():
    for X in (0.5, 1.0, 1.5, 2.0, 3.5, 5.0):
        x = X * D / 2
        bps = porting_breakpoints(x, W, TRAVEL)
        assert bps[0] == 0.0 and bps[-1] == TRAVEL
        for a, b in zip(bps[:-1], bps[1:]):
            s = np.linspace(a, b, 9)
            coeffs = np.polyfit(s, porting_area(s, x, W), 2)
            assert np.allclose(np.polyval(coeffs, s), porting_area(s, x, W), atol=1e-14)
