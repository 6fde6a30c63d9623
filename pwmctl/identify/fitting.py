"""Fitting a model structure to the experiments (least squares on the AC sweep and the step), and its scores."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import control
import numpy as np
from scipy.optimize import least_squares

from pwmctl.identify.models import DelayedModel


def _structure(order: int, p: np.ndarray) -> control.TransferFunction:
    """Build G(s) from the parameter vector.

    Gain and time constants (order 1, 2), a time constant and a resonance (3), and that with a zero (4).
    """
    K = p[0]
    if order == 1:
        den = [p[1], 1.0]
    elif order == 2:
        den = np.polymul([p[1], 1.0], [p[2], 1.0])
    elif order in (3, 4):
        wn, zeta = p[2], p[3]
        den = np.polymul([p[1], 1.0], [1 / wn**2, 2 * zeta / wn, 1.0])
    else:
        raise ValueError(order)
    num = [K] if order != 4 else [K * p[4], K]  # order 4: order 3 with a zero, K*(b*s + 1)
    return control.tf(num, list(den))


def fit_model(points: list[dict[str, Any]], period: float, order: int, guess: dict[str, float],
              actuator: bool = False, start: np.ndarray | None = None,
              meter: bool = False,
              fixed_actuator: tuple[float, float] | None = None,
              fixed_edge: float | None = None) -> tuple[DelayedModel, dict[str, Any]]:
    """Fit G(s) of the given order, driven at the PWM's closing edge, to measured points by least squares.

    The parameters are G's and the edge's phase within the cycle (its continuous equivalent is a delay of
    (phase - 1/2)*T); the discrete response is exact (:func:`discretize_pwm_edge`).

    Residuals are the complex relative errors, weighted by each point's ``weight`` where it has one (a record's
    estimate: the ratio of |H| to its random error), else by the square root of its coherence (the
    simulator's sweep). Returns the model and its criteria: RSS, AIC and BIC over the 2N real residuals (and,
    under "x", the parameters, so that a richer fit can start from them). ``start`` overrides the initial
    parameters built from ``guess``. With ``meter``, the points also carry a flow meter's first-order lag,
    1/(1 + j f/f_m), fitted as one more parameter (the last; reported as ``meter_bandwidth_hz``): the model
    returned is the plant's, without it. ``fixed_actuator`` (natural frequency [Hz], damping) puts a known
    sleeve loop in series without fitting it (a plant's own, where the data cannot resolve it);
    ``fixed_edge`` does the same for the PWM edge's phase (the geometry's).
    """
    f = np.array([pt["frequency_hz"] for pt in points])
    H = np.array([pt["response"] for pt in points])
    w = np.array([pt["weight"] if "weight" in pt else math.sqrt(min(max(pt["coherence"], 0.0), 1.0))
                  for pt in points])
    K0, tau0, delay0 = guess["gain"], guess["time_constant"], guess["delay"]
    if order == 1:
        p0, lo, hi = [K0, tau0], [-np.inf, 1e-4], [np.inf, 1e3]
    elif order == 2:
        p0, lo, hi = [K0, tau0, 0.01], [-np.inf, 1e-4, 1e-5], [np.inf, 1e3, 10.0]
    elif order == 4:
        p0, lo, hi = [K0, tau0, 2 * math.pi * 50.0, 0.05, 0.0], [-np.inf, 1e-4, 2 * math.pi, 0.002, -1.0], [
            np.inf, 1e3, 2 * math.pi * 300, 3.0, 1.0]
    else:
        wn0 = 2 * math.pi * guess.get("resonance_hz", 30.0)
        p0, lo, hi = [K0, tau0, wn0, guess.get("damping", 0.2)], [-np.inf, 1e-4, 2 * math.pi, 0.002], [
            np.inf, 1e3, 2 * math.pi * 300, 3.0]
    phi0 = min(max(delay0 / period + 0.5, 0.05), 0.95)
    if fixed_edge is None:
        p0, lo, hi = [*p0, phi0], [*lo, 0.0], [*hi, 0.999]
        n_g = len(p0) - 1
    else:
        n_g = len(p0)
    if actuator:
        p0, lo, hi = [*p0, guess.get("actuator_hz", 40.0), 0.7], [*lo, 2.0, 0.05], [*hi, 1000.0, 3.0]
    n_model = len(p0)
    if meter:
        p0, lo, hi = [*p0, guess.get("meter_hz", 8.0)], [*lo, 0.2], [*hi, 1000.0]

    def build(p: np.ndarray) -> DelayedModel:
        phi = float(p[n_g]) if fixed_edge is None else fixed_edge
        act = (float(p[n_g + 1]), float(p[n_g + 2])) if actuator else fixed_actuator
        return DelayedModel(_structure(order, p[:n_g]), (phi - 0.5) * period, period, edge_phase=phi, actuator=act)

    def residual(p: np.ndarray) -> np.ndarray:
        model = build(p)
        lag = 1.0 / (1.0 + 1j * f / p[n_model]) if meter else 1.0
        e = (model.discrete_response(f) * lag - H) / np.abs(H) * w
        return np.r_[e.real, e.imag]

    if start is not None:
        if meter and len(start) == n_model:
            start = np.r_[start, p0[-1]]
        p0 = np.clip(start, np.array(lo) + 1e-12, np.array(hi) - 1e-12)
    # Converged to the minimum, not to least_squares' default 1e-8 tolerances: stopped there the coefficients sit
    # 3e-6 from the minimum, and where they stop moves with the numpy/scipy release (the shipped model, made with
    # an older one, was 1.6e-6 off a fresh fit under scipy 1.17). At 1e-12 a fit takes 7-125 evaluations.
    sol = least_squares(residual, p0, bounds=(lo, hi), x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12,
                        max_nfev=1000)
    label = f"identified, order {order}" + (" + actuator" if actuator else "") + (
        f" + the plant's actuator ({fixed_actuator[0]:g} Hz)" if fixed_actuator and not actuator else "") + (
        f" and PWM edge ({fixed_edge:.3f} of the cycle)" if fixed_edge is not None else "")
    model = dataclasses.replace(build(sol.x), name=label)
    n = 2 * len(f)
    k = len(sol.x)
    rss = float(np.sum(sol.fun**2))
    crit = {"order": order, "actuator": actuator if fixed_actuator is None or actuator else "fixed",
            "parameters": k, "rss": rss,
            "aic": n * math.log(rss / n) + 2 * k,
            "bic": n * math.log(rss / n) + k * math.log(n), "x": sol.x[:n_model].tolist()}
    if meter:
        crit["meter_bandwidth_hz"] = float(sol.x[n_model])
        # Its standard error from the Jacobian: the residuals are already in units of each point's random error.
        J = np.asarray(sol.jac)
        try:
            cov = np.linalg.pinv(J.T @ J) * rss / max(n - k, 1)
            crit["meter_bandwidth_std_hz"] = float(math.sqrt(max(cov[n_model, n_model], 0.0)))
        except np.linalg.LinAlgError:
            crit["meter_bandwidth_std_hz"] = math.inf
    return model, crit


def nrmse_fit(y: np.ndarray, y_model: np.ndarray) -> float:
    """Fit percentage 100*(1 - ||y - y_model|| / ||y - mean(y)||)."""
    return float(100.0 * (1.0 - np.linalg.norm(y - y_model) / np.linalg.norm(y - np.mean(y))))


def simulate_model(model: DelayedModel, u: np.ndarray) -> np.ndarray:
    """Response of the discrete model to an input sequence (deviations), from rest."""
    return np.asarray(control.forced_response(model.discrete, U=u).outputs).ravel()


#: The simulator's candidate structures: (order, with a fitted actuator).
STRUCTURES: tuple[tuple[int, bool | str], ...] = ((1, False), (2, False), (3, False), (3, True), (4, True))


def fit_candidates(points: list[dict[str, Any]], period: float, guess: dict[str, float],
                   structures: tuple[tuple[int, bool | str], ...], resonance_starts: list[float], *,
                   damping: float, meter: bool = False, fixed_actuator: tuple[float, float] | None = None,
                   fixed_edge: float | None = None) -> list[tuple[DelayedModel, dict[str, Any], np.ndarray]]:
    """Fit each candidate structure to the points; return (model, criteria, parameters) for each, in order.

    ``structures``: (order, actuator) with actuator False, True (fitted: order 3 starts from the order-3 fit,
    order 4 from the order-3 + actuator fit, so both must come after those) or "fixed" (``fixed_actuator``
    in series and the edge at ``fixed_edge``, unfitted; left out when ``fixed_actuator`` is None). Order 3
    starts its resonance from each of ``resonance_starts`` [Hz] with ``damping`` and keeps the best. The
    criteria carry ``delay_ms``.
    """
    fitted: dict[tuple[int, bool | str], np.ndarray] = {}
    out = []
    for order, actuator in structures:
        if actuator == "fixed":
            if fixed_actuator is None:
                continue
            fits = [fit_model(points, period, order, guess, meter=meter, fixed_actuator=fixed_actuator,
                              fixed_edge=fixed_edge)]
        elif actuator and order == 3:
            fits = [fit_model(points, period, order, guess, actuator=True, start=np.r_[fitted[(3, False)], 40.0, 0.7],
                              meter=meter)]
        elif actuator:
            x3a = fitted[(3, True)]
            fits = [fit_model(points, period, order, guess, actuator=True, start=np.r_[x3a[:4], 0.0, x3a[4:]],
                              meter=meter)]
        elif order == 3:
            fits = [fit_model(points, period, order, {**guess, "resonance_hz": f, "damping": damping}, meter=meter)
                    for f in resonance_starts]
        else:
            fits = [fit_model(points, period, order, guess, meter=meter)]
        model, crit = min(fits, key=lambda mc: mc[1]["rss"])
        fitted[(order, actuator)] = np.asarray(crit.pop("x"))
        crit["delay_ms"] = model.delay * 1e3
        out.append((model, crit, fitted[(order, actuator)]))
    return out
