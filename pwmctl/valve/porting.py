"""The valve's porting (opening) area A(s, x): Eqs. 3.12-3.21, its breakpoints and its cycle integral.

``s`` is the porting travel within the cycle (s = v*t, the shaft surface travel since the window began to
open) and ``x`` the sleeve position. Writing A in (s, x) rather than t lets a moving sleeve use the same
geometry.

Geometry (Fig. 2.7, Fig. 3.1). Each diamond hole is a square of side W whose edges lie at +-45 deg to the
direction of travel; its diagonal along the travel is d = W*sqrt(2). The sleeve's opening edge is parallel to
one pair of hole edges and its closing edge to the other pair, and the two edges are 2x apart along the travel.
After a travel s the opening edge has uncovered a depth s/sqrt(2) across the first pair of edges, and the
closing edge leaves a depth (2x - s)/sqrt(2) across the second pair. The open part of each hole is therefore a
rectangle, and with two holes::

    A(s, x) = 2 * clip(s/sqrt(2), 0, W) * clip((2x - s)/sqrt(2), 0, W)

which reproduces Eqs. 3.12-3.21 exactly in all three regimes (see :func:`porting_area_printed`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

SQRT2 = math.sqrt(2.0)


def porting_area(s: ArrayLike, x: ArrayLike, diamond_side: float) -> NDArray[np.float64]:
    """Porting area A(s, x) of the two diamond holes [m^2] (Eqs. 3.12-3.21, in the compact form above).

    Parameters
    ----------
    s
        Porting travel within the cycle [m]; A is zero for s <= 0 and s >= 2x.
    x
        Sleeve position [m] (x = X*d/2).
    diamond_side
        Side W of a diamond hole [m].

    """
    s = np.asarray(s, dtype=float)
    x = np.asarray(x, dtype=float)
    uncovered = np.clip(s / SQRT2, 0.0, diamond_side)
    remaining = np.clip((2.0 * x - s) / SQRT2, 0.0, diamond_side)
    return 2.0 * uncovered * remaining


@njit(cache=True, inline="always")
def porting_area_scalar(s: float, x: float, diamond_side: float) -> float:  # pragma: no cover - compiled
    """Scalar, compiled twin of :func:`porting_area` for the integrator."""
    a = s / SQRT2
    if a < 0.0:
        a = 0.0
    elif a > diamond_side:
        a = diamond_side
    b = (2.0 * x - s) / SQRT2
    if b < 0.0:
        b = 0.0
    elif b > diamond_side:
        b = diamond_side
    return 2.0 * a * b


def porting_area_printed(s: float, x: float, diamond_side: float) -> float:
    """Porting area from the thesis's piecewise Eqs. 3.12-3.21, regime by regime, as printed in time t = s/v.

    This is a literal transcription, kept as an independent check of :func:`porting_area`.

    Corrections to the printed text, from continuity and geometry:

    - Eq. 3.8 (unsimplified, 1 <= X <= 2) is printed for W*sqrt(2)/v <= t <= 2*W*sqrt(2)/v, and Eq. 3.9 gives
      A = 0 for W*sqrt(2)/v <= t <= T, which overlaps it. The closing edge reaches the far corner of the hole at
      s = 2x, where A of Eq. 3.8 is zero, so the bounds are W*sqrt(2)/v <= t <= 2x/v and 2x/v <= t <= T, as the
      simplified Eqs. 3.18 and 3.19 state. The printed bounds agree with these only at X = 2.
    - The regimes overlap at X = 1 and X = 2, where the neighbouring formulas agree (continuity in x).
    """
    W = diamond_side
    d = W * SQRT2
    X = 2.0 * x / d
    if s <= 0.0 or s >= 2.0 * x:
        return 0.0  # Eqs. 3.15, 3.19, 3.21; before the window opens A is zero too
    if X >= 2.0:
        if s <= d:
            return SQRT2 * W * s  # Eq. 3.12
        if s <= 2.0 * x - d:
            return 2.0 * W * W  # Eq. 3.13
        return SQRT2 * W * (2.0 * x - s)  # Eq. 3.14
    if X >= 1.0:
        if s <= 2.0 * x - d:
            return SQRT2 * W * s  # Eq. 3.16
        if s <= d:
            return (2.0 * x - s) * s  # Eq. 3.17
        return SQRT2 * W * (2.0 * x - s)  # Eq. 3.18 (bound corrected: up to s = 2x)
    return s * (2.0 * x - s)  # Eq. 3.20


def porting_breakpoints(x: float, diamond_side: float, travel_per_cycle: float) -> NDArray[np.float64]:
    """Travels within one cycle at which A(s, x) changes formula, sorted, from 0 to ``travel_per_cycle``.

    A is a polynomial of degree <= 2 in s between consecutive breakpoints. They are s = 0, s = d (the opening
    edge reaches the far corner), s = 2x - d (the closing edge reaches the near corner), s = 2x (closed) and the
    end of the cycle.
    """
    d = diamond_side * SQRT2
    candidates = np.array([0.0, d, 2.0 * x - d, 2.0 * x, travel_per_cycle])
    inside = candidates[(candidates >= 0.0) & (candidates <= travel_per_cycle)]
    return np.unique(inside)


def porting_area_integral(x: float, diamond_side: float) -> float:
    """Closed-form integral of A(s, x) over one cycle, int A ds [m^3], regime by regime.

    For X >= 2 the area is a trapezoid of height 2W^2 and mean width 2x - d. For 1 <= X <= 2 the two ramps
    (Eqs. 3.16, 3.18) and the parabola of Eq. 3.17 add up. For X <= 1 the parabola of Eq. 3.20 gives (2x)^3/6.
    """
    W = diamond_side
    d = W * SQRT2
    X = 2.0 * x / d
    if x <= 0.0:
        return 0.0
    if X >= 2.0:
        return 2.0 * W * W * (2.0 * x - d)
    if X >= 1.0:
        u = 2.0 * x - d
        ramps = SQRT2 * W * u * u  # two triangles of base u and height sqrt(2)*W*u
        parabola = x * (d * d - u * u) - (d**3 - u**3) / 3.0
        return ramps + parabola
    return (2.0 * x) ** 3 / 6.0
