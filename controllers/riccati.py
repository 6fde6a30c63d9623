"""The steady-state Kalman filter's covariance, refined to the filter's own fixed point (the NMPC's EKF)."""

from __future__ import annotations

import warnings

import numpy as np
import scipy.linalg as sla


def refined_steady_covariance(F: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray,
                              refinements: int) -> np.ndarray:
    """Return the a posteriori covariance of the steady-state filter of (F, H, Q, R).

    The DARE's a priori solution (scipy), refined by ``refinements`` Hewer iterations, then one update (Joseph).
    Where the Riccati solver fails, the iterations start from 1e-2 I.
    """
    n = F.shape[0]
    try:
        prior = sla.solve_discrete_are(F.T, H.T, Q, R)
    except (ValueError, np.linalg.LinAlgError):
        prior = np.eye(n) * 1e-2
    # Refine to the step's own fixed point (Hewer's iteration: the gain from the covariance, then the covariance
    # of that gain from a Lyapunov equation; quadratic): the Riccati solver's answer for this nearly
    # unobservable pair (the conductance against the pressure) is a few parts in 1e9 off it, and the filter
    # would creep there over thousands of samples.
    eye = np.eye(n)
    for _ in range(refinements):
        gain = prior @ H.T @ np.linalg.inv(H @ prior @ H.T + R)
        closed = F @ (eye - gain @ H)
        try:
            with warnings.catch_warnings():  # an ill-conditioned step is judged below (finite, converging)
                warnings.simplefilter("ignore", sla.LinAlgWarning)
                new = sla.solve_discrete_lyapunov(closed, F @ gain @ R @ gain.T @ F.T + Q)
        except (ValueError, np.linalg.LinAlgError):
            break
        if not np.all(np.isfinite(new)):
            break
        done = np.max(np.abs(new - prior)) <= 1e-15 * np.max(np.abs(new))
        prior = 0.5 * (new + new.T)
        if done:
            break
    gain = prior @ H.T @ np.linalg.inv(H @ prior @ H.T + R)
    IKH = eye - gain @ H
    post = IKH @ prior @ IKH.T + gain @ R @ gain.T
    return post
