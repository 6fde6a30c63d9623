"""Calibration of the porting travel per cycle to a reported operating point.

The literal kinematics (v = pi*D*n, T = 1/(2n), so v*T = pi*D/2) give QL/QP of a few percent at the
conditions of Fig. 3.3, where the thesis reports 36.23 %. The travel per cycle is therefore a geometry
parameter, ``ValveGeometry.porting_travel_factor`` (the ratio to pi*D/cycles_per_revolution), and it is
fitted here to one operating point. It scales with D and does not depend on speed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from scipy.optimize import brentq

from pwmctl.params import ParameterError, ValveParams
from pwmctl.valve.simulate import SolverOptions, periodic_steady_state

#: Tolerances used for calibration: tight, so that a stored constant does not carry integrator error.
CALIBRATION_SOLVER = SolverOptions(rtol=1e-7, atol=1e-4)


@dataclass(frozen=True)
class CalibrationResult:
    """The fitted porting travel and what it achieves."""

    porting_travel_factor: float
    porting_travel_per_cycle: float  # m
    literal_travel_per_cycle: float  # m
    target_load_flow_ratio: float
    achieved_load_flow_ratio: float
    efficiency: float
    evaluations: int
    params: ValveParams


def _with_factor(params: ValveParams, factor: float) -> ValveParams:
    geometry = dataclasses.replace(params.geometry, porting_travel_factor=factor)
    return dataclasses.replace(params, geometry=geometry)


def calibrate_porting_travel(
    params: ValveParams,
    target_load_flow_ratio: float,
    *,
    max_factor: float = 20.0,
    options: SolverOptions = CALIBRATION_SOLVER,
) -> CalibrationResult:
    """Fit ``porting_travel_factor`` so that the periodic QL/QP at ``params.operating`` is the target.

    QL/QP rises monotonically with the travel per cycle (the window stays 2x long while the closed part of
    the cycle grows), so the root is bracketed between the factor at which the window fills the cycle
    (QL/QP = 0 or nearly) and ``max_factor``; it is found with Brent's method.

    Parameters
    ----------
    params
        Plant and the reported operating point (sleeve factor, load pressure, shaft speed).
    target_load_flow_ratio
        The reported QL/QP, as a fraction in (0, 1).
    max_factor
        Upper end of the search bracket.
    options
        Solver tolerances of each periodic steady state (tight by default).

    Raises
    ------
    ParameterError
        If the target is not in (0, 1) or cannot be reached within the bracket.

    """
    if not (isinstance(target_load_flow_ratio, (int, float)) and 0.0 < target_load_flow_ratio < 1.0):
        raise ParameterError(f"load_flow_ratio = {target_load_flow_ratio!r} is outside the allowed range (0, 1)")
    if params.operating.sleeve_factor <= 0.0:
        raise ParameterError(
            f"operating.sleeve_factor = {params.operating.sleeve_factor:g}: calibration needs a porting window, "
            "so the sleeve factor must be > 0"
        )
    g = params.geometry
    low = params.operating.sleeve_factor * g.diamond_diagonal / g.literal_travel_per_cycle
    evaluations = 0

    def mismatch(factor: float) -> float:
        nonlocal evaluations
        evaluations += 1
        stats = periodic_steady_state(_with_factor(params, factor), options)
        return stats.load_flow_ratio - target_load_flow_ratio

    f_low = mismatch(low * (1 + 1e-12)) if low > 0 else -target_load_flow_ratio
    f_high = mismatch(max_factor)
    if f_low > 0 or f_high < 0:
        raise ParameterError(
            f"load_flow_ratio = {target_load_flow_ratio:g} cannot be reached at this operating point with a "
            f"porting_travel_factor in [{low:.4g}, {max_factor:g}] (QL/QP spans "
            f"[{f_low + target_load_flow_ratio:.4g}, {f_high + target_load_flow_ratio:.4g}])"
        )
    factor = brentq(mismatch, low * (1 + 1e-12), max_factor, xtol=1e-13, rtol=1e-12)
    fitted = _with_factor(params, factor)
    stats = periodic_steady_state(fitted, options)
    return CalibrationResult(
        porting_travel_factor=factor,
        porting_travel_per_cycle=fitted.geometry.porting_travel_per_cycle,
        literal_travel_per_cycle=fitted.geometry.literal_travel_per_cycle,
        target_load_flow_ratio=target_load_flow_ratio,
        achieved_load_flow_ratio=stats.load_flow_ratio,
        efficiency=stats.efficiency,
        evaluations=evaluations,
        params=fitted,
    )

