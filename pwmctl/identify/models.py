"""The identified model's form: a continuous transfer function with a transport delay, and its exact discrete form.

G(s) = e^(-s*tau)*K/P(s). Its discrete form at the cycle rate is exact for that sampling: held input, delay split
into whole and fractional cycles, and a cycle-mean output (:func:`discretize_cycle_mean`). The measured frequency
response is therefore compared with the discrete model evaluated on the unit circle, with no approximation between
the two. The PWM edge and the sampled sleeve servo are discretized here too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import control
import numpy as np
from scipy.linalg import expm

from pwmctl.params import LPM, MM, ParameterError

# ---------------------------------------------------------------------------------------------------------------
# Models


def discretize_cycle_mean(sys_c: control.StateSpace, delay: float, T: float) -> control.StateSpace:
    """Exact discrete model at period T of a strictly proper continuous system with an input delay.

    The input is held over each cycle [kT, (k+1)T) and the output is the mean over that cycle. The delay
    tau = d*T + theta (0 <= theta < T) splits each cycle's input between u[k-d-1] (for the first theta) and
    u[k-d]; the cycle mean comes from an integrator of the output appended to the state. The discrete state is
    [x(kT), u[k-1], ..., u[k-d-1]].
    """
    A, B, C = np.asarray(sys_c.A), np.asarray(sys_c.B), np.asarray(sys_c.C)
    if np.any(np.asarray(sys_c.D)):
        raise ValueError("discretize_cycle_mean needs a strictly proper system")
    if delay < 0:
        raise ParameterError(f"delay = {delay!r} s must be >= 0")
    n = A.shape[0]
    d = int(math.floor(delay / T + 1e-12))
    theta = delay - d * T
    # Augmented system with the output integral z: [x; z]' = [[A, 0], [C, 0]] [x; z] + [B; 0] u.
    Aa = np.zeros((n + 1, n + 1))
    Aa[:n, :n] = A
    Aa[n, :n] = C[0]
    Ba = np.zeros((n + 1, 1))
    Ba[:n] = B

    def phi_gamma(h: float) -> tuple[np.ndarray, np.ndarray]:
        m = np.zeros((n + 2, n + 2))
        m[: n + 1, : n + 1] = Aa * h
        m[: n + 1, n + 1:] = Ba * h
        e = expm(m)
        return e[: n + 1, : n + 1], e[: n + 1, n + 1:]

    Phi, _ = phi_gamma(T)
    Phi_rest, Gam_b = phi_gamma(T - theta)  # the part of the cycle after the delayed switch: input u[k-d]
    _, Gam_first = phi_gamma(theta)
    Gam_a = Phi_rest @ Gam_first  # the first theta of the cycle: input u[k-d-1], propagated to the cycle's end
    # x(k+1) and the cycle mean y[k] = (z(k+1) - z(k))/T.
    Fx, Ga, Gb = Phi[:n, :n], Gam_a[:n], Gam_b[:n]
    Hx, Ja, Jb = Phi[n, :n] / T, Gam_a[n] / T, Gam_b[n] / T
    m = d + 1  # stored inputs u[k-1] .. u[k-d-1]
    N = n + m
    Ad = np.zeros((N, N))
    Bd = np.zeros((N, 1))
    Cd = np.zeros((1, N))
    Dd = np.zeros((1, 1))
    Ad[:n, :n] = Fx
    Cd[0, :n] = Hx
    # u[k-d-1] is the last stored input; u[k-d] is the current input when d = 0, else stored input d.
    Ad[:n, n + m - 1] += Ga[:, 0]
    Cd[0, n + m - 1] += Ja[0]
    if d == 0:
        Bd[:n, 0] += Gb[:, 0]
        Dd[0, 0] += Jb[0]
    else:
        Ad[:n, n + d - 1] += Gb[:, 0]
        Cd[0, n + d - 1] += Jb[0]
    # shift register of past inputs
    Bd[n, 0] = 1.0
    for j in range(1, m):
        Ad[n + j, n + j - 1] = 1.0
    return control.ss(Ad, Bd, Cd, Dd, T)


def discretize_pwm_edge(sys_c: control.StateSpace, edge_phase: float, T: float) -> control.StateSpace:
    """Exact discrete model at period T of a continuous system driven the way the PWM valve drives its load.

    A small change of the sleeve does not rescale a cycle's delivered flow: it moves the closing edge, where
    the delivery starts, so the cycle delivers a sliver more or less volume right at that edge. In small
    signal the valve therefore acts as an impulse of area T*u[k] at kT + edge_phase*T (natural sampling of a
    trailing-edge modulator), which keeps the static gain. The output is the cycle mean. For slow signals this
    is a held input delayed by (edge_phase - 1/2)*T; near the cycle rate its flat spectrum excites a resonance
    far more than a hold (whose spectrum is sinc(f*T)) would.
    """
    A, B, C = np.asarray(sys_c.A), np.asarray(sys_c.B), np.asarray(sys_c.C)
    if np.any(np.asarray(sys_c.D)):
        raise ValueError("discretize_pwm_edge needs a strictly proper system")
    if not 0.0 <= edge_phase < 1.0:
        raise ParameterError(f"edge_phase = {edge_phase!r} must be in [0, 1)")
    n = A.shape[0]
    Aa = np.zeros((n + 1, n + 1))
    Aa[:n, :n] = A
    Aa[n, :n] = C[0]
    Ba = np.zeros(n + 1)
    Ba[:n] = B[:, 0]
    full = expm(Aa * T)
    kick = expm(Aa * ((1.0 - edge_phase) * T)) @ Ba * T  # the impulse at edge_phase*T, carried to the cycle end
    return control.ss(full[:n, :n], kick[:n].reshape(n, 1), (full[n, :n] / T).reshape(1, n),
                      np.array([[kick[n] / T]]), T)


def sampled_servo(frequency_hz: float, damping: float, edge_phase: float, T: float) -> control.StateSpace:
    """Return the sleeve's position loop, driven by a held command and read at the closing edge each cycle.

    x_s(kT + edge_phase*T) from u held over [kT, (k+1)T): exact, state the loop's position and velocity.
    """
    w = 2 * math.pi * frequency_hz
    A = np.array([[0.0, 1.0], [-w * w, -2 * damping * w]])
    B = np.array([[0.0], [w * w]])

    def phi_gamma(h: float) -> tuple[np.ndarray, np.ndarray]:
        m = np.zeros((3, 3))
        m[:2, :2] = A * h
        m[:2, 2:] = B * h
        e = expm(m)
        return e[:2, :2], e[:2, 2:]

    Phi, Gam = phi_gamma(T)
    Phi_e, Gam_e = phi_gamma(edge_phase * T)
    return control.ss(Phi, Gam, Phi_e[:1, :], Gam_e[:1, :], T)


@dataclass(frozen=True)
class DelayedModel:
    """A continuous model e^(-s*delay)*G(s), with its exact discrete form at the cycle rate.

    Attributes
    ----------
    continuous
        The rational part G(s), a python-control TransferFunction (input m, output m^3/s).
    delay
        Transport delay [s].
    period
        Sample time of the discrete form [s].
    name
        What the model is.

    """

    continuous: control.TransferFunction
    delay: float
    period: float
    name: str = ""
    edge_phase: float | None = None
    actuator: tuple[float, float] | None = None  # the sleeve loop's (natural frequency [Hz], damping)

    @property
    def discrete(self) -> control.StateSpace:
        """The exact discrete model at ``period``, cycle-mean output.

        With ``edge_phase`` set, the input acts at the PWM's closing edge (:func:`discretize_pwm_edge`) and
        ``delay`` is its continuous equivalent, (edge_phase - 1/2)*T; else a held input after ``delay``.
        """
        import warnings

        with warnings.catch_warnings():  # SI coefficients span many decades; the realization is still exact
            warnings.simplefilter("ignore")
            realization = control.ss(self.continuous)
        if self.edge_phase is not None:
            edge = discretize_pwm_edge(realization, self.edge_phase, self.period)
            if self.actuator is None:
                return edge
            servo = sampled_servo(*self.actuator, self.edge_phase, self.period)
            return control.series(servo, edge)
        return discretize_cycle_mean(realization, self.delay, self.period)

    @property
    def discrete_tf(self) -> control.TransferFunction:
        """The discrete model as a transfer function in z."""
        import warnings

        with warnings.catch_warnings():  # SI coefficients span many decades; the conversion is exact enough
            warnings.simplefilter("ignore")
            return control.ss2tf(self.discrete)

    def discrete_response(self, f: np.ndarray) -> np.ndarray:
        """Evaluate the discrete model on the unit circle, z = e^(j*2*pi*f*T)."""
        z = np.exp(2j * math.pi * np.asarray(f, dtype=float) * self.period)
        sys_d = self.discrete
        A, B, C, D = (np.asarray(m, dtype=complex) for m in (sys_d.A, sys_d.B, sys_d.C, sys_d.D))
        eye = np.eye(A.shape[0])
        # One batched solve (the same LAPACK solve per frequency as a loop, at a fraction of the overhead).
        x = np.linalg.solve(z[:, None, None] * eye - A, np.broadcast_to(B, (z.size, *B.shape)))
        return (C @ x)[:, 0, 0] + D[0, 0]

    @property
    def dc_gain(self) -> float:
        """Static gain [m^3/s per m]."""
        return float(np.real(self.continuous(0)))

    @property
    def dominant_pole(self) -> float:
        """The slowest pole's real part [1/s] (negative)."""
        # The roots of the denominator alone: control.poles on a transfer function normalizes the numerator too,
        # and warns (scipy's BadCoefficients) about its vanishing leading terms, which do not touch the poles.
        den = np.asarray(self.continuous.den[0][0], dtype=float)
        return float(max(np.real(np.roots(den))))

    def to_dict(self) -> dict[str, Any]:
        """Return the model as JSON-friendly data (SI)."""
        num = np.asarray(self.continuous.num[0][0], dtype=float)
        den = np.asarray(self.continuous.den[0][0], dtype=float)
        tf_d = self.discrete_tf
        return {
            "name": self.name,
            "input": "sleeve position command deviation [m]",
            "output": "cycle-mean load flow deviation [m^3/s]",
            "continuous": {"num": num.tolist(), "den": den.tolist(), "delay_s": self.delay},
            "pwm_edge_phase": self.edge_phase,
            "actuator": None if self.actuator is None else {"natural_frequency_hz": self.actuator[0],
                                                             "damping": self.actuator[1]},
            "discrete": {"num": np.asarray(tf_d.num[0][0], dtype=float).tolist(),
                         "den": np.asarray(tf_d.den[0][0], dtype=float).tolist(), "dt": self.period,
                         "note": "exact for the PWM's closing-edge modulation (or a held input with the delay) "
                                 "and a cycle-mean output"},
            "dc_gain_lpm_per_mm": self.dc_gain * MM / LPM,
            "dominant_pole_hz": -self.dominant_pole / (2 * math.pi),
            "delay_ms": self.delay * 1e3,
        }
