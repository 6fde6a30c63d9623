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
              actuator: bool = False, start: np.ndarray | None = None) -> tuple[DelayedModel, dict[str, Any]]:
    """Fit G(s) of the given order, driven at the PWM's closing edge, to measured points by least squares.

    The parameters are G's and the edge's phase within the cycle (its continuous equivalent is a delay of
    (phase - 1/2)*T); the discrete response is exact (:func:`discretize_pwm_edge`).

    Residuals are the complex relative errors, weighted by the square root of each point's coherence. Returns
    the model and its criteria: RSS, AIC and BIC over the 2N real residuals (and, under "x", the parameters,
    so that a richer fit can start from them). ``start`` overrides the initial parameters built from ``guess``.
    """
    f = np.array([pt["frequency_hz"] for pt in points])
    H = np.array([pt["response"] for pt in points])
    w = np.sqrt(np.clip([pt["coherence"] for pt in points], 0.0, 1.0))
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
    p0, lo, hi = [*p0, phi0], [*lo, 0.0], [*hi, 0.999]
    n_g = len(p0) - 1
    if actuator:
        p0, lo, hi = [*p0, guess.get("actuator_hz", 40.0), 0.7], [*lo, 2.0, 0.05], [*hi, 1000.0, 3.0]

    def build(p: np.ndarray) -> DelayedModel:
        phi = float(p[n_g])
        act = (float(p[n_g + 1]), float(p[n_g + 2])) if actuator else None
        return DelayedModel(_structure(order, p[:n_g]), (phi - 0.5) * period, period, edge_phase=phi, actuator=act)

    def residual(p: np.ndarray) -> np.ndarray:
        model = build(p)
        e = (model.discrete_response(f) - H) / np.abs(H) * w
        return np.r_[e.real, e.imag]

    if start is not None:
        p0 = np.clip(start, np.array(lo) + 1e-12, np.array(hi) - 1e-12)
    sol = least_squares(residual, p0, bounds=(lo, hi), x_scale="jac", max_nfev=200)
    label = f"identified, order {order}" + (" + actuator" if actuator else "")
    model = dataclasses.replace(build(sol.x), name=label)
    n = 2 * len(f)
    k = len(sol.x)
    rss = float(np.sum(sol.fun**2))
    crit = {"order": order, "actuator": actuator, "parameters": k, "rss": rss,
            "aic": n * math.log(rss / n) + 2 * k,
            "bic": n * math.log(rss / n) + k * math.log(n), "x": sol.x.tolist()}
    return model, crit


def nrmse_fit(y: np.ndarray, y_model: np.ndarray) -> float:
    """Fit percentage 100*(1 - ||y - y_model|| / ||y - mean(y)||)."""
    return float(100.0 * (1.0 - np.linalg.norm(y - y_model) / np.linalg.norm(y - np.mean(y))))


def simulate_model(model: DelayedModel, u: np.ndarray) -> np.ndarray:
    """Response of the discrete model to an input sequence (deviations), from rest."""
    return np.asarray(control.forced_response(model.discrete, U=u).outputs).ravel()
