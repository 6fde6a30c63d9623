"""Identification of the cycle-averaged plant, from sleeve-position command to mean load flow (issue 4).

Everything runs on the full switched plant (:mod:`pwmctl.rig.kernel`), as a rig engineer would: the command is
held over each PWM cycle (a zero-order hold at the cycle rate, as a sampled controller applies it) and the
output is the mean load flow over each cycle. That cycle-synchronous average removes the switching ripple
exactly, so every experiment yields one input and one output sample per cycle.

The models are continuous transfer functions with an explicit transport delay, G(s) = e^(-s*tau)*K/P(s). Their
discrete form at the cycle rate is exact for that sampling: held input, delay split into whole and fractional
cycles, and a cycle-mean output (:func:`discretize_cycle_mean`). The measured frequency response is therefore
compared with the discrete model evaluated on the unit circle, with no approximation between the two.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import control
import numpy as np
from scipy.linalg import expm
from scipy.optimize import least_squares

from pwmctl.output import json_ready
from pwmctl.params import BAR, CC, LPM, MM, ParameterError, ValveParams
from pwmctl.rig import kernel
from pwmctl.rig.plant import initial_state, plant_constants, steady_load_pressure

# ---------------------------------------------------------------------------------------------------------------
# Running the switched plant cycle by cycle


@dataclass(frozen=True)
class IdentificationPoint:
    """An operating point of the switched plant, settled, from which experiments start.

    Attributes
    ----------
    params
        Plant, with ``operating.load_pressure`` at the steady load pressure of this point.
    state
        Full-plant state at the start of a cycle after settling.
    command
        Sleeve position command of the point [m].
    load_flow
        Mean load flow at the point [m^3/s] (over the last second of settling).
    load_pressure
        Mean load pressure [Pa].
    period
        PWM cycle period [s].

    """

    params: ValveParams
    state: np.ndarray
    command: float
    load_flow: float
    load_pressure: float
    period: float


class BelowPrechargeError(ParameterError):
    """The steady load pressure is below an accumulator's precharge: the accumulator is empty there."""


def _run(point_params: ValveParams, state: np.ndarray, commands: np.ndarray, rtol: float = 1e-2
         ) -> tuple[np.ndarray, np.ndarray]:
    k = plant_constants(point_params)
    status, end, means = kernel.run_cycles(state, np.ascontiguousarray(commands, dtype=float), k, rtol, 1.0, 10**9)
    if status != 0:
        from pwmctl.valve.simulate import _STATUS_TEXT, SimulationError

        raise SimulationError(f"the switched plant failed during an experiment: {_STATUS_TEXT[status]}")
    return end, means


def settle_point(params: ValveParams, sleeve_position: float | None = None, *, settle: float = 3.0
                 ) -> IdentificationPoint:
    """Bring the switched plant to a steady operating point and return it.

    The load pressure starts at the value where the valve's mean delivered flow equals the needle valve's
    (:func:`pwmctl.rig.plant.steady_load_pressure`), then the full plant runs ``settle`` seconds.
    """
    if params.load is None:
        raise ParameterError("identification needs a plant with a load line (the omara-rig preset has one)")
    x = params.sleeve_position if sleeve_position is None else sleeve_position
    g = params.geometry
    p = dataclasses.replace(params, operating=dataclasses.replace(
        params.operating, sleeve_factor=2 * x / g.diamond_diagonal))
    pl = steady_load_pressure(p)
    load = p.load
    precharge = max(load.precharge_pressure if load.accumulator_volume > 0 else 0.0,
                    load.end_precharge_pressure if load.end_accumulator_volume > 0 else 0.0)
    if pl < precharge:
        # With the accumulator empty the load node keeps only the line's oil; its fast mode with the line's
        # inertance makes the ideal check valve chatter, a different plant from the one identified here.
        raise BelowPrechargeError(f"steady load pressure {pl / BAR:.1f} bar at X = {p.operating.sleeve_factor:.2f} is "
                             f"below the accumulator precharge {precharge / BAR:g} bar")
    p = dataclasses.replace(p, operating=dataclasses.replace(p.operating, load_pressure=pl))
    period = p.cycle_period
    n = max(2, round(settle / period))
    end, means = _run(p, initial_state(p), np.full(n, x))
    last = means[-round(1.0 / period):]
    return IdentificationPoint(params=p, state=end, command=x, load_flow=float(last[:, 0].mean()),
                               load_pressure=float(last[:, 1].mean()), period=period)


def respond(point: IdentificationPoint, commands: np.ndarray) -> np.ndarray:
    """Mean load flow of each cycle [m^3/s] while ``commands`` [m] are held cycle by cycle from the point."""
    return _run(point.params, point.state, commands)[1][:, 0]


# ---------------------------------------------------------------------------------------------------------------
# Experiments


def _envelope(params: ValveParams, sleeve_factors: Sequence[float], needle_areas: Sequence[float], settle: float
              ) -> Any:
    """Yield (needle area, sleeve factor, settled point or None below the precharge) over the envelope."""
    for area in needle_areas:
        p = dataclasses.replace(params, load=dataclasses.replace(params.load, needle_valve_area=area))
        for X in sleeve_factors:
            try:
                yield area, X, settle_point(p, X * p.geometry.diamond_diagonal / 2, settle=settle)
            except BelowPrechargeError:
                yield area, X, None


def static_sweep(params: ValveParams, sleeve_factors: Sequence[float], needle_areas: Sequence[float],
                 progress: Callable[[int, int], None] | None = None) -> list[dict[str, float]]:
    """Steady mean load flow against sleeve position at several loads (needle-valve openings [m^2])."""
    rows = []
    total = len(sleeve_factors) * len(needle_areas)
    for area, X, pt in _envelope(params, sleeve_factors, needle_areas, settle=2.0):
        rows.append({"needle_area_mm2": area / MM**2, "sleeve_factor": X,
                     "sleeve_position_mm": X * params.geometry.diamond_diagonal / 2 / MM,
                     "load_flow_lpm": math.nan if pt is None else pt.load_flow / LPM,
                     "load_pressure_bar": math.nan if pt is None else pt.load_pressure / BAR})
        if progress:
            progress(len(rows), total)
    return rows


def step_test(point: IdentificationPoint, amplitude: float, *, before: float = 0.5, after: float = 20.0
              ) -> dict[str, Any]:
    """Step the sleeve command by ``amplitude`` [m] from a settled point; return gain, delay, time constant."""
    nb, na = round(before / point.period), round(after / point.period)
    u = np.r_[np.full(nb, point.command), np.full(na, point.command + amplitude)]
    y = respond(point, u)
    y0 = y[:nb].mean()
    final = y[-round(2.0 / point.period):].mean()
    gain = (final - y0) / amplitude
    dy = (y[nb:] - y0) / (final - y0)
    crossed = np.nonzero(dy >= 0.632)[0]
    started = np.nonzero(dy >= 0.02)[0]
    return {
        "sleeve_position_mm": point.command / MM,
        "amplitude_mm": amplitude / MM,
        "load_pressure_bar": point.load_pressure / BAR,
        "gain_lpm_per_mm": gain * MM / LPM,
        "time_constant_s": float(crossed[0] * point.period) if crossed.size else math.nan,
        "apparent_delay_s": float(started[0] * point.period) if started.size else math.nan,
        "u": u - point.command,
        "y": y - y0,
    }


def prbs(n: int, clock: int, seed: int) -> np.ndarray:
    """Return a random +-1 sequence, n samples long, that switches only at multiples of ``clock`` samples."""
    rng = np.random.default_rng(seed)
    levels = rng.choice([-1.0, 1.0], size=math.ceil(n / clock))
    return np.repeat(levels, clock)[:n]


def ac_sweep(point: IdentificationPoint, frequencies: Sequence[float], amplitude: float, *, settle: float = 20.0,
             min_window: float = 5.0, progress: Callable[[int, int], None] | None = None) -> list[dict[str, float]]:
    """Frequency response by single-sine tests, one per frequency, with cycle-synchronous averaging.

    The sine is held cycle by cycle (the controller's zero-order hold). After ``settle`` seconds the response
    is projected on the excitation over a whole number of periods (at least two, and at least ``min_window``
    seconds). The coherence is the magnitude-squared coherence across those periods (1: all of the output at
    that frequency is linear response to the input); ``magnitude_sigma`` is the standard error of the magnitude
    from the residual after removing the sinusoid.
    """
    T = point.period
    out = []
    for i, f in enumerate(frequencies):
        if not 0 < f < 0.5 / T:
            raise ParameterError(f"frequency {f:g} Hz is outside (0, {0.5 / T:g}) Hz, the PWM Nyquist band")
        # A whole number of periods in a whole number of cycles: choose the cycle count, adjust the frequency.
        # Both even, so that the window splits into at least two segments of whole periods and whole cycles.
        periods = 2 * math.ceil(max(2, min_window * f) / 2)
        n_meas = 2 * max(1, round(periods / (2 * f * T)))
        f_used = periods / (n_meas * T)
        if not f_used < 0.5 / T:
            raise ParameterError(f"frequency {f:g} Hz is too close to the PWM Nyquist frequency {0.5 / T:g} Hz")
        n_settle = round(settle / T)
        k = np.arange(n_settle + n_meas)
        u = amplitude * np.sin(2 * math.pi * f_used * k * T)
        y = respond(point, point.command + u)
        um, ym = u[n_settle:], y[n_settle:] - y[n_settle:].mean()
        basis = np.exp(-2j * math.pi * f_used * np.arange(n_meas) * T)
        U = um @ basis
        Y = ym @ basis
        H = Y / U
        # Residual after removing the fitted sinusoid (and the mean): the part of y not explained at f.
        model = np.real((Y * 2 / n_meas) * np.conj(basis))
        residual = ym - model
        sigma = float(np.sqrt(np.mean(residual**2) * 2 / n_meas)) / amplitude
        segments = math.gcd(n_meas, periods)  # each segment: whole periods in whole cycles
        seg = n_meas // segments
        Us = np.array([um[j * seg:(j + 1) * seg] @ basis[:seg] for j in range(segments)])
        Ys = np.array([ym[j * seg:(j + 1) * seg] @ basis[:seg] for j in range(segments)])
        coherence = float(abs(np.sum(np.conj(Us) * Ys)) ** 2 / (np.sum(abs(Us) ** 2) * np.sum(abs(Ys) ** 2)))
        out.append({"frequency_hz": f_used, "response": complex(H), "coherence": coherence,
                    "magnitude_sigma": sigma})
        if progress:
            progress(i + 1, len(frequencies))
    return out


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
        return np.array([(C @ np.linalg.solve(zi * eye - A, B) + D)[0, 0] for zi in z])

    @property
    def dc_gain(self) -> float:
        """Static gain [m^3/s per m]."""
        return float(np.real(self.continuous(0)))

    @property
    def dominant_pole(self) -> float:
        """The slowest pole's real part [1/s] (negative)."""
        return float(max(np.real(control.poles(self.continuous))))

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


def averaged_model(point: IdentificationPoint) -> DelayedModel:
    """Build the physics-based cycle-averaged model at an operating point.

    - Valve: Eq. 3.22 averaged over a cycle is the periodic-steady-state mean delivered flow q(x, P_A) of the
      thesis model at a constant load pressure; its slopes dq/dx and dq/dP_A come from central differences.
    - PWM modulation. The porting samples the sleeve at the closing edge, t_c = (2x/S)*T into the cycle, and a
      change there moves the edge where the delivery starts: in small signal an impulse at t_c
      (:func:`discretize_pwm_edge`), equivalent for slow signals to a held input delayed by t_c - T/2.
    - Sleeve. The actuator's position loop (w, zeta) has, by t_c, covered the fraction a0 of a step commanded
      at the cycle's start (its step response at t_c); the rest arrives a cycle later, which adds (1 - a0)*T.
      The servo's own lag is otherwise hidden inside the cycle, so it is not cascaded as a transfer function.
    - Load line: C_A dP_A/dt = q - Q, I dQ/dt = P_A - P_B, C_B dP_B/dt = Q - Qn(P_B) (without the end node,
      I dQ/dt = P_A - Qn^-1(Q)), linearized at the point; the output is the needle valve's flow.
    """
    from pwmctl.rig.plant import delivered_flow
    from pwmctl.valve.simulate import SolverOptions

    p = point.params
    k = plant_constants(p)
    x0, pl = point.command, point.load_pressure
    tight = SolverOptions(rtol=1e-6, atol=1e-3)

    def delivered(x: float, pa: float) -> float:
        return delivered_flow(p, x, pa, tight)

    dx, dp = 1e-5, 0.01 * pl
    kx = (delivered(x0 + dx, pl) - delivered(x0 - dx, pl)) / (2 * dx)
    kp = (delivered(x0, pl + dp) - delivered(x0, pl - dp)) / (2 * dp)
    ca = kernel.node_compliance(pl, k)
    inertance = k[kernel.INERTANCE]
    kn = k[kernel.NEEDLE_GAIN]
    T = point.period
    t_close = 2 * x0 / p.geometry.porting_travel_per_cycle * T
    s = p.sleeve
    edge = min(t_close / T, 0.999)  # the servo is modelled explicitly, read at the edge (sampled_servo)
    if k[kernel.HAS_END]:
        cb = kernel.end_volume_compliance(pl, k)[1]
        gn = kn / (2 * math.sqrt(pl))  # dQn/dP_B
        # states dP_A, dQ, dP_B; input dq (delivered-flow change from the sleeve)
        A = [[kp / ca, -1 / ca, 0], [1 / inertance, 0, -1 / inertance], [0, 1 / cb, -gn / cb]]
        line = control.ss(A, [[1 / ca], [0], [0]], [[0, 0, gn]], [[0]])
    else:
        rq = 2 * abs(point.load_flow) / kn**2  # d(Q|Q|/kn^2)/dQ
        A = [[kp / ca, -1 / ca], [1 / inertance, -rq / inertance]]
        line = control.ss(A, [[1 / ca], [0]], [[0, 1]], [[0]])
    import warnings

    with warnings.catch_warnings():  # SI coefficients span many decades; the conversion is still exact enough
        warnings.simplefilter("ignore")
        g = control.minreal(kx * control.ss2tf(line), verbose=False)
    return DelayedModel(g, (edge - 0.5) * T, T, name="physics-based averaged", edge_phase=edge,
                        actuator=(s.servo_frequency, s.servo_damping))


# ---------------------------------------------------------------------------------------------------------------
# The whole identification


# Log-spaced, and denser from 3 to 8 Hz, where the load line's resonance (above the PWM Nyquist frequency on the
# rig) aliases to at the cycle rate.
DEFAULT_FREQUENCIES = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 3.0, 3.5, 4.0, 4.5, 5.0, 5.5, 6.0, 7.0, 8.5, 10.0, 14.0,
                       20.0, 25.0, 29.0)


@dataclass
class IdentificationResult:
    """Everything :func:`identify` measured and fitted; :meth:`write` saves it."""

    point: IdentificationPoint
    model: DelayedModel
    averaged: DelayedModel
    candidates: list[dict[str, Any]]
    sweep: list[dict[str, Any]]
    static: list[dict[str, float]]
    steps: list[dict[str, Any]]
    validation: dict[str, Any]
    estimation: dict[str, Any]
    schedule: list[dict[str, float]]
    quality: dict[str, Any]
    nonlinearity: list[str] = field(default_factory=list)
    candidate_models: dict[tuple[int, bool], DelayedModel] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """Return the contents of ``model.json`` (a value that is not finite is written as null)."""
        return json_ready(self._json())

    def _json(self) -> dict[str, Any]:
        pt = self.point
        return {
            "operating_point": {
                "sleeve_position_mm": pt.command / MM,
                "sleeve_factor": 2 * pt.command / pt.params.geometry.diamond_diagonal,
                "load_flow_lpm": pt.load_flow / LPM,
                "load_pressure_bar": pt.load_pressure / BAR,
                "needle_valve_area_mm2": pt.params.load.needle_valve_area / MM**2,
                "accumulator_volume_cc": pt.params.load.accumulator_volume / CC,
                "sample_time_s": pt.period,
            },
            "model": self.model.to_dict(),
            "averaged_model": self.averaged.to_dict(),
            "order_selection": {"criterion": "BIC on the AC sweep (complex relative error, coherence-weighted)",
                                "candidates": self.candidates},
            "validation": {k: v for k, v in self.validation.items() if k not in ("u", "y", "y_model")},
            "estimation": {k: v for k, v in self.estimation.items() if k not in ("u", "y", "y_model")},
            "quality": self.quality,
            "step_tests": [{k: v for k, v in s.items() if k not in ("u", "y")} for s in self.steps],
            "gain_schedule": self.schedule,
            "static_sweep": self.static,
            "nonlinearity": self.nonlinearity,
            # The switched plant's AC-sweep points, so that a report can overlay them on the model's Bode plot
            # from model.json alone (magnitude in (L/min)/mm, as in frequency_response.csv).
            "ac_sweep": [{k: r[k] for k in ("frequency_hz", "magnitude", "phase_deg", "coherence",
                                            "magnitude_sigma")} for r in self.frequency_rows()],
        }

    def frequency_rows(self) -> list[dict[str, float]]:
        """Return the rows of ``frequency_response.csv``."""
        f = np.array([p["frequency_hz"] for p in self.sweep])
        Hm = self.model.discrete_response(f)
        Ha = self.averaged.discrete_response(f)
        rows = []
        for pt, hm, ha in zip(self.sweep, Hm, Ha):
            H = pt["response"]
            rows.append({
                "frequency_hz": pt["frequency_hz"],
                "magnitude": abs(H) * MM / LPM, "phase_deg": math.degrees(np.angle(H)),
                "coherence": pt["coherence"], "magnitude_sigma": pt["magnitude_sigma"] * MM / LPM,
                "model_magnitude": abs(hm) * MM / LPM, "model_phase_deg": math.degrees(np.angle(hm)),
                "averaged_magnitude": abs(ha) * MM / LPM, "averaged_phase_deg": math.degrees(np.angle(ha)),
            })
        return rows

    def write(self, directory: str | Path) -> list[Path]:
        """Write model.json, frequency_response.csv, static_sweep.csv, bode.png and validation.png."""
        import csv

        from pwmctl.output import write_outputs
        from pwmctl.report import identification_bode_figure, identification_validation_figure, save_figure

        def write_json(path: str) -> None:
            with open(path, "w") as fh:
                json.dump(self.to_json(), fh, indent=2, allow_nan=False)

        def table(rows: list[dict[str, float]]) -> Callable[[str], None]:
            def write(path: str) -> None:
                with open(path, "w", newline="") as fh:
                    writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
                    writer.writeheader()
                    writer.writerows(rows)
            return write

        return write_outputs(directory, {
            "model.json": write_json,
            "frequency_response.csv": table(self.frequency_rows()),
            "static_sweep.csv": table(self.static),
            "gain_schedule.csv": table(self.schedule),
            "bode.png": lambda path: save_figure(identification_bode_figure(self), path),
            "validation.png": lambda path: save_figure(identification_validation_figure(self), path),
        })


def _time_fit(model: DelayedModel, u: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    y_model = simulate_model(model, u)
    return nrmse_fit(y, y_model), y_model


def _gain_schedule(params: ValveParams, sleeve_factors: Sequence[float], needle_areas: Sequence[float]
                   ) -> list[dict[str, float]]:
    rows = []
    for area, X, pt in _envelope(params, sleeve_factors, needle_areas, settle=1.0):
        if pt is not None:
            m = averaged_model(pt)
            rows.append({"needle_area_mm2": area / MM**2, "sleeve_factor": X,
                         "load_pressure_bar": pt.load_pressure / BAR, "load_flow_lpm": pt.load_flow / LPM,
                         "dc_gain_lpm_per_mm": m.dc_gain * MM / LPM,
                         "dominant_pole_hz": -m.dominant_pole / (2 * math.pi), "delay_ms": m.delay * 1e3})
    return rows


def identify(
    params: ValveParams,
    *,
    frequencies: Sequence[float] = DEFAULT_FREQUENCIES,
    sweep_amplitude: float = 0.1 * MM,
    step_amplitudes: Sequence[float] = (0.15 * MM, 0.4 * MM),
    step_factors: Sequence[float] = (2.5, 3.5, 4.5),
    static_factors: Sequence[float] = (1.0, 1.75, 2.5, 3.25, 4.0, 4.75, 5.5),
    needle_areas: Sequence[float] = (0.6e-6, 0.8e-6, 1.0e-6),
    schedule_factors: Sequence[float] = (2.0, 3.0, 4.0, 5.0),
    prbs_amplitude: float = 0.25 * MM,
    prbs_seconds: float = 40.0,
    progress: Callable[[str, int, int], None] | None = None,
) -> IdentificationResult:
    """Identify the cycle-averaged plant at ``params``' operating point, by experiments on the switched plant.

    1. Settle at the operating point. 2. Static sweep (sleeve factor x needle opening). 3. Step tests, up and
    down, two amplitudes, three operating points. 4. Broadband: a PRBS for estimation and another (other seed
    and clock) for validation. 5. AC sweep. 6. Fit the candidates (order 1, 2, 3, 3 + actuator, 3 with a zero +
    actuator), each driven at the PWM's closing edge, to the sweep, choose by BIC,
    report the time-domain NRMSE fit on both PRBS runs. 7. The physics-based averaged model. 8. A gain schedule
    over sleeve factor x needle opening from the averaged model. 9. Quality: the fitted model against the sweep
    from the lowest sweep frequency to a third of the PWM Nyquist frequency (2 dB, 10 deg).
    """
    def tick(stage: str, done: int, total: int) -> None:
        if progress:
            progress(stage, done, total)

    nyquist = 0.5 / params.cycle_period
    freqs = sorted(float(f) for f in frequencies)
    if len(freqs) < 3 or not all(0 < f < nyquist for f in freqs) or freqs[0] > nyquist / 3:
        raise ParameterError(f"frequencies = {list(frequencies)!r}: give at least 3, all in (0, {nyquist:g}) Hz "
                             f"(the PWM Nyquist band), the lowest at or below {nyquist / 3:g} Hz")
    if not step_amplitudes or any(a <= 0 for a in step_amplitudes):
        raise ParameterError(f"step_amplitudes = {list(step_amplitudes)!r}: give at least one, each > 0")
    tick("settle", 0, 1)
    point = settle_point(params)
    T = point.period
    tick("settle", 1, 1)
    static = static_sweep(params, static_factors, needle_areas, lambda d, n: tick("static sweep", d, n))
    steps = []
    nominal_factor = 2 * point.command / params.geometry.diamond_diagonal
    factors = [nominal_factor] + [X for X in step_factors if abs(X - nominal_factor) > 1e-9]  # always the point
    total = len(factors) * len(step_amplitudes) * 2
    for X in factors:
        pt = point if X == nominal_factor else settle_point(params, X * params.geometry.diamond_diagonal / 2)
        for a in step_amplitudes:
            for sign in (1, -1):
                steps.append(step_test(pt, sign * a))
                tick("step tests", len(steps), total)
    n_prbs = round(prbs_seconds / T)
    u_est = prbs_amplitude * prbs(n_prbs, 30, seed=3)
    u_val = prbs_amplitude * prbs(n_prbs, 45, seed=11)
    y_est = respond(point, point.command + u_est) - point.load_flow
    y_val = respond(point, point.command + u_val) - point.load_flow
    tick("broadband", 1, 1)
    sweep = ac_sweep(point, frequencies, sweep_amplitude, progress=lambda d, n: tick("AC sweep", d, n))
    nominal = [s for s in steps if abs(s["sleeve_position_mm"] - point.command / MM) < 1e-9]
    taus = [s["time_constant_s"] for s in nominal if math.isfinite(s["time_constant_s"])]
    guess = {"gain": float(np.mean([s["gain_lpm_per_mm"] for s in nominal])) * LPM / MM,
             "time_constant": float(np.mean(taus)) if taus else 1.0, "delay": 0.005}
    f_line = _natural_frequency(point)
    candidates, models = [], {}
    for order, with_actuator in ((1, False), (2, False), (3, False), (3, True), (4, True)):
        # Order 3 carries the load line's resonance, which may lie above the PWM Nyquist frequency and alias
        # into the band as a sharp peak: start it where the measured peak says it is (see _resonance_seeds).
        if with_actuator and order == 3:  # start from the best order-3 fit, plus an actuator
            x3 = models[(3, False)][1]
            fits = [fit_model(sweep, T, order, guess, actuator=True, start=np.r_[x3, 40.0, 0.7])]
        elif with_actuator:  # order 4: the order-3 + actuator fit with a zero at infinity to start
            x3a = models[(3, True)][1]
            fits = [fit_model(sweep, T, order, guess, actuator=True, start=np.r_[x3a[:4], 0.0, x3a[4:]])]
        elif order == 3:
            fits = [fit_model(sweep, T, order, {**guess, "resonance_hz": f, "damping": 0.02})
                    for f in _resonance_seeds(sweep, T, f_line)]
        else:
            fits = [fit_model(sweep, T, order, guess)]
        model, crit = min(fits, key=lambda mc: mc[1]["rss"])
        x_fit = crit.pop("x")
        crit["estimation_fit_percent"] = _time_fit(model, u_est, y_est)[0]
        crit["validation_fit_percent"] = _time_fit(model, u_val, y_val)[0]
        crit["delay_ms"] = model.delay * 1e3
        candidates.append(crit)
        models[(order, with_actuator)] = (model, x_fit)
    best = min(candidates, key=lambda c: c["bic"])
    model = models[(best["order"], best["actuator"])][0]
    averaged = averaged_model(point)
    fit_val, ym_val = _time_fit(model, u_val, y_val)
    fit_est, ym_est = _time_fit(model, u_est, y_est)
    fit_avg = _time_fit(averaged, u_val, y_val)[0]
    validation = {"fit_percent": fit_val, "averaged_model_fit_percent": fit_avg,
                  "run": f"PRBS, {prbs_seconds:g} s, clock {45 * T:.2f} s, amplitude {prbs_amplitude / MM:g} mm, "
                         "seed 11 (not used in fitting)", "u": u_val, "y": y_val, "y_model": ym_val}
    estimation = {"fit_percent": fit_est, "run": f"PRBS, clock {30 * T:.2f} s, seed 3", "u": u_est, "y": y_est,
                  "y_model": ym_est}
    f = np.array([p["frequency_hz"] for p in sweep])
    H = np.array([p["response"] for p in sweep])
    band = (f >= f.min()) & (f <= (0.5 / T) / 3 * (1 + 1e-9))
    err_db = 20 * np.log10(np.abs(model.discrete_response(f) / H))
    err_deg = np.degrees(np.angle(model.discrete_response(f) / H))
    quality = {"band_hz": [float(f[band].min()), float(f[band].max())],
               "max_magnitude_error_db": float(np.abs(err_db[band]).max()),
               "max_phase_error_deg": float(np.abs(err_deg[band]).max()),
               "meets_2db_10deg": bool(np.abs(err_db[band]).max() <= 2 and np.abs(err_deg[band]).max() <= 10),
               "note": f"The band runs from the lowest sweep frequency to a third of the PWM Nyquist frequency "
                       f"({(0.5 / T) / 3:.0f} Hz); the load line's natural frequency is {f_line:.0f} Hz."}
    tick("gain schedule", 0, 1)
    schedule = _gain_schedule(params, schedule_factors, needle_areas)
    tick("gain schedule", 1, 1)
    notes = _nonlinearity(steps, static, schedule, sweep)
    return IdentificationResult(point=point, model=model, averaged=averaged, candidates=candidates, sweep=sweep,
                                static=static, steps=steps, validation=validation, estimation=estimation,
                                schedule=schedule, quality=quality, nonlinearity=notes,
                                candidate_models={key: m for key, (m, _) in models.items()})


def _resonance_seeds(sweep: list[dict[str, Any]], T: float, f_line: float) -> list[float]:
    """Candidate continuous resonance frequencies [Hz] for the order-3 fit.

    Above a first-order pole |H|*f is flat, so a resonance shows as the sweep point where |H|*f stands highest
    above its neighbours. Sampled once per cycle, a resonance at f_r appears at |f_r - k/T|: the seeds are the
    frequencies that alias onto that peak (nearest the line's computed natural frequency first), a little either
    side because the peak is sharp, and the line's computed frequency itself.
    """
    f = np.array([p["frequency_hz"] for p in sweep])
    score = np.abs([p["response"] for p in sweep]) * f
    inner = np.arange(1, len(f) - 1)
    bump = score[inner] / np.sqrt(score[inner - 1] * score[inner + 1])
    f_peak = float(f[inner[np.argmax(bump)]])
    fs = 1.0 / T
    images = sorted((k * fs + sign * f_peak for k in (1, 2) for sign in (-1, 1)), key=lambda c: abs(c - f_line))
    seeds = [images[0] + d for d in (-0.2, 0.0, 0.2)] + [images[1]]
    return [s for s in seeds if s > 0] + [f_line]


def _natural_frequency(point: IdentificationPoint) -> float:
    from pwmctl.rig.plant import hydraulic_natural_frequency

    return hydraulic_natural_frequency(point.params, point.load_pressure)


def _nonlinearity(steps: list[dict[str, Any]], static: list[dict[str, float]], schedule: list[dict[str, float]],
                  sweep: list[dict[str, Any]]) -> list[str]:
    """Where the switched plant departs from one linear model: said plainly, not fitted around."""
    notes = []
    by_point: dict[float, list[dict[str, Any]]] = {}
    for s in steps:
        by_point.setdefault(s["sleeve_position_mm"], []).append(s)
    for x, tests in by_point.items():
        gains = [t["gain_lpm_per_mm"] for t in tests]
        spread = (max(gains) - min(gains)) / abs(np.mean(gains))
        if spread > 0.05:
            notes.append(f"step gain at x = {x:.2f} mm varies by {100 * spread:.0f} % with the step's size and "
                         "direction")
    gains = [r["dc_gain_lpm_per_mm"] for r in schedule]
    notes.append(f"across the envelope the DC gain spans {min(gains):.3f} to {max(gains):.3f} L/min per mm "
                 f"({max(gains) / min(gains):.2f}x), the dominant pole "
                 f"{min(r['dominant_pole_hz'] for r in schedule):.3f} to "
                 f"{max(r['dominant_pole_hz'] for r in schedule):.3f} Hz, the PWM delay "
                 f"{min(r['delay_ms'] for r in schedule):.1f} to {max(r['delay_ms'] for r in schedule):.1f} ms")
    outside = [r for r in static if math.isnan(r["load_flow_lpm"])]
    if outside:
        notes.append("not measured, the load pressure there falls below the accumulator precharge and the empty "
                     "accumulator leaves a stiff line on which the check valve chatters: " + ", ".join(
                         f"X = {r['sleeve_factor']:g} at {r['needle_area_mm2']:g} mm^2" for r in outside))
    for area in sorted({r["needle_area_mm2"] for r in static}):
        rows = sorted((r for r in static if r["needle_area_mm2"] == area and not math.isnan(r["load_flow_lpm"])),
                      key=lambda r: r["sleeve_factor"])
        if len(rows) < 3:
            continue
        slopes = np.diff([r["load_flow_lpm"] for r in rows]) / np.diff([r["sleeve_position_mm"] for r in rows])
        if abs(slopes[-1]) < 0.5 * abs(np.median(slopes)) or abs(slopes[0]) < 0.5 * abs(np.median(slopes)):
            notes.append(f"needle {area:g} mm^2: the static map flattens at the end of the stroke "
                         f"(slopes {slopes[0]:.3f} ... {slopes[-1]:.3f} L/min per mm)")
        low = [r for r in rows if r["load_pressure_bar"] < 10]
        if low:
            notes.append(f"needle {area:g} mm^2: load pressure below 10 bar at X >= {low[0]['sleeve_factor']:g};"
                         " there the square-law bleed makes the flow sensitive to load pressure (§3.2)")
    weak = [p["frequency_hz"] for p in sweep if p["coherence"] < 0.9]
    if weak:
        notes.append("coherence below 0.9 at " + ", ".join(f"{f:g}" for f in weak) + " Hz: near the PWM Nyquist "
                     "frequency the line's resonance aliases and the ripple is not fully averaged out")
    return notes


def load_model(path: str | Path) -> dict[str, Any]:
    """Load ``model.json`` into python-control objects.

    Returns
    -------
    dict
        ``continuous`` (TransferFunction, rational part), ``delay`` [s], ``discrete`` (TransferFunction in z
        with the delay inside, dt = the cycle period), ``averaged_continuous``, ``averaged_delay``,
        ``averaged_discrete``, ``operating_point`` and ``validation``.

    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ParameterError(f"{path}: cannot read a model ({exc})") from None
    try:
        out: dict[str, Any] = {"operating_point": data["operating_point"], "validation": data["validation"]}
        for key, prefix in (("model", ""), ("averaged_model", "averaged_")):
            m = data[key]
            out[prefix + "continuous"] = control.tf(m["continuous"]["num"], m["continuous"]["den"])
            out[prefix + "delay"] = float(m["continuous"]["delay_s"])
            out[prefix + "discrete"] = control.tf(m["discrete"]["num"], m["discrete"]["den"], m["discrete"]["dt"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ParameterError(f"{path}: not a pwmctl model file (missing or bad {exc})") from None
    return out
