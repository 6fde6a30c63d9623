"""PI/PID tuning on the identified discrete model, to explicit specifications, with the margins achieved.

The loop is L(z) = C(z) G(z) H(z): the controller as implemented (:meth:`PIDController.error_response`), the
identified cycle-rate model, and the feedback path H. The controllers read the mean flow of the last sample
interval, so H = 1/z on the estimate; on the raw turbine meter (a first-order lag tau sampled at the interval
ends) H = (1 - a)/(z - a), a = exp(-Ts/tau), which carries that delay too.

Methods
-------
``ms-constrained`` (default): maximize the integral gain |ki| subject to max |S| <= Ms and max |T| <= Mt on a
dense frequency grid up to the Nyquist frequency (the MIGO design of Astrom and Hagglund, with their Mt
constraint). Maximizing ki minimizes the IAE after a load disturbance; Ms bounds both the gain and phase margins
(GM >= Ms/(Ms-1), PM >= 2 asin(1/(2 Ms))). Mt matters here: the rig's plant is lag-dominant (a 1.2 s pole
against a few tens of ms of delay), where Ms = 1.4 alone lets MIGO pick Ti << tau and the setpoint step
overshoots by about 30 % even with b = 0 (measured on the identified model); Mt = 1 removes the peak of T
and brings it to about 1 %. The method needs no crossover guess and sees the aliased line resonance of the rig,
which a two-point rule would not.
``loop-shaping``: place the gain crossover at a chosen frequency with a chosen phase margin, solved exactly at
that frequency (PI: two real equations in kp, ki; PID: the same with Td = Ti/4).

Either way the result reports what the tuning achieved: crossover, phase and gain margins, Ms, Mt, the
closed-loop bandwidth and stability, computed on the same loop.

"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from scipy.optimize import brentq, minimize

from pwmctl.params import ParameterError

from .base import ControllerError
from .model import INPUT_SCALE, OUTPUT_SCALE, LinearModel, lag_pole
from .pid import PIController, PIDController, pid_response

METHODS = ("ms-constrained", "loop-shaping")


class TuningError(ParameterError):
    """The specification cannot be met; the message says which and what the plant allows."""


@dataclass(frozen=True)
class TuningResult:
    """A tuned controller with its specification and the loop properties it achieved."""

    controller: PIDController
    method: str
    spec: dict[str, float]
    achieved: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Plain data for reports and controller files."""
        return {"method": self.method, "spec": self.spec, "achieved": self.achieved}


def frequency_grid(model: LinearModel, n: int = 800) -> np.ndarray:
    """Frequencies [Hz] from 1e-3 Hz to just below the Nyquist frequency, for loop analysis.

    Log-spaced, denser near Nyquist, and dense (0.1 % steps) within 10 % of each of the model's oscillatory
    poles, whose peaks are sharp.
    """
    nyquist = 0.5 / model.sample_time
    parts = [np.geomspace(1e-3, nyquist * 0.999, n), np.linspace(0.5 * nyquist, 0.999 * nyquist, n // 4)]
    for pole in np.linalg.eigvals(model.A):
        fp = abs(np.angle(pole)) / (2 * math.pi * model.sample_time)
        if fp > 1e-3:
            parts.append(fp * np.linspace(0.9, 1.1, 201))
    f = np.unique(np.concatenate(parts))
    return f[(f > 0) & (f < nyquist)]


def feedback_response(z: np.ndarray, sample_time: float, sensor_time_constant: float) -> np.ndarray:
    """H(z) of the feedback path (see the module docstring)."""
    if sensor_time_constant <= 0.0:
        return 1.0 / z
    a = lag_pole(sample_time, sensor_time_constant)
    return (1.0 - a) / (z - a)


def loop_response(controller: PIDController, model: LinearModel, f: np.ndarray,
                  sensor_time_constant: float = 0.0) -> np.ndarray:
    """L(e^{j 2 pi f Ts}) = C G H, dimensionless."""
    z = np.exp(2j * math.pi * np.asarray(f, dtype=float) * model.sample_time)
    return (controller.error_response(z) * model.frequency_response(f)
            * feedback_response(z, model.sample_time, sensor_time_constant))


class _Gains(NamedTuple):
    """What :func:`_closed_loop_stable` reads of a controller: a PI's gains (no derivative)."""

    kp: float
    ki: float
    kd: float = 0.0
    filter_time: float = 0.0


def _closed_loop_matrix(controller: PIDController | _Gains, model: LinearModel, sensor_time_constant: float
                        ) -> np.ndarray:
    """Return the sampled loop's state matrix (scaled units) with r = 0: plant, measurement, integral, derivative."""
    Ts = model.sample_time
    s = OUTPUT_SCALE / INPUT_SCALE
    kp, ki, kd = controller.kp * s, controller.ki * s, controller.kd * s
    n = model.order
    # Plant (n), feedback path (1 state: measurement), controller: integral (1) and derivative filter (1).
    # Measurement m[k+1] = a m[k] + (1 - a) y[k], with a = 0 for a pure one-sample delay.
    a = lag_pole(Ts, sensor_time_constant)
    tf = controller.filter_time
    # u = I + kp*(-m) + D, D' = (tf*D + kd*(-m' + m))/(tf+Ts): with r = 0; states: x, m, I, D, m_prev(for D)
    N = n + 4
    M = np.zeros((N, N))
    ix, im, ii, idd, imp = slice(0, n), n, n + 1, n + 2, n + 3
    # u[k] as a row over the state at k, after D's update: D_k = (tf D_{k-1} + kd(-m_k + m_{k-1}))/(tf+Ts)
    g = 1.0 / (tf + Ts) if kd != 0.0 else 0.0
    u_row = np.zeros(N)
    u_row[ii] = 1.0
    u_row[im] = -kp - kd * g
    u_row[idd] = tf * g if kd != 0.0 else 0.0
    u_row[imp] = kd * g
    y_row = np.zeros(N)
    y_row[ix] = model.C
    y_row += model.D * u_row
    M[ix, :] = np.outer(model.B, u_row)
    M[ix, ix] += model.A
    M[im, :] = (1 - a) * y_row
    M[im, im] += a
    M[ii, :] = 0.0
    M[ii, ii] = 1.0
    M[ii, im] += -ki * Ts
    M[idd, :] = 0.0
    if kd != 0.0:
        M[idd, idd] = tf * g
        M[idd, im] = -kd * g
        M[idd, imp] = kd * g
    M[imp, im] = 1.0
    return M


def _closed_loop_stable(controller: PIDController | _Gains, model: LinearModel, sensor_time_constant: float
                        ) -> bool:
    """Closed-loop poles of the sampled loop (state space, scaled units) inside the unit circle."""
    M = _closed_loop_matrix(controller, model, sensor_time_constant)
    return bool(np.max(np.abs(np.linalg.eigvals(M))) < 1.0)


def _pi_loops_stable(kp: np.ndarray, ki: np.ndarray, model: LinearModel, sensor_time_constant: float
                     ) -> np.ndarray:
    """:func:`_closed_loop_stable` of many PIs (gains in SI, kd = 0) at once, element for element the same.

    The PI's matrices differ from the one of kp = ki = 0 in two entries per row: the command row's kp, and the
    integral's -ki*Ts. They are filled with the same products as :func:`_closed_loop_matrix` forms, and the
    batched eigenvalue call runs the same LAPACK routine on each, so each answer is the one a single check gives.
    """
    s = OUTPUT_SCALE / INPUT_SCALE
    kp_s, ki_s = kp * s, ki * s
    n = model.order
    im, ii = n, n + 1
    base = _closed_loop_matrix(_Gains(0.0, 0.0), model, sensor_time_constant)
    M = np.repeat(base[None, :, :], kp.size, axis=0)
    u_im = -kp_s - 0.0  # the command row's measurement entry, -kp - kd*g with kd = 0
    M[:, :n, im] = model.B[None, :] * u_im[:, None]
    a = lag_pole(model.sample_time, sensor_time_constant)
    M[:, im, im] = (1 - a) * (0.0 + model.D * u_im) + a
    M[:, ii, im] = -ki_s * model.sample_time
    return np.max(np.abs(np.linalg.eigvals(M)), axis=1) < 1.0


def _pi_feasible(kp: np.ndarray, ki: np.ndarray, z: np.ndarray, G: np.ndarray, sign: float, s: float,
                 max_sensitivity: float, max_complementary_sensitivity: float, model: LinearModel,
                 sensor_time_constant: float) -> np.ndarray:
    """Which PIs (scaled gains kp, ki; G in scaled units) meet max|S| <= Ms and max|T| <= Mt with a stable loop.

    The loop is formed with the same operations, in the same order, as one PI's check in :func:`tune_pid`
    (``sign * pid_response(z, kp, ki, 0, 0, Ts) * G``), one row per PI; stability is checked only where the
    bounds hold, as the single check's ``and`` does.
    """
    Ts = model.sample_time
    loop = sign * (kp[:, None] + (ki * Ts)[:, None] / (z - 1.0)[None, :]) * G[None, :]
    ok = ((max_sensitivity - np.abs(1.0 / (1.0 + loop))).min(axis=1) >= 0.0) & (
        (max_complementary_sensitivity - np.abs(loop / (1.0 + loop))).min(axis=1) >= 0.0)
    if ok.any():
        ok[ok] = _pi_loops_stable(sign * kp[ok] * s, sign * ki[ok] * s, model, sensor_time_constant)
    return ok


def _pi_scan(kps: np.ndarray, z: np.ndarray, G: np.ndarray, sign: float, s: float, max_sensitivity: float,
             max_complementary_sensitivity: float, model: LinearModel, sensor_time_constant: float,
             iterations: int = 40) -> np.ndarray | None:
    """Return the (kp, ki) of the largest feasible ki over the gains ``kps`` (scaled units), or None.

    For each kp, ki is bisected on [0, kp/Ts] (Ti >= Ts) for the largest value at which the bounds hold and the
    sampled loop is stable (:func:`_pi_feasible`); a kp infeasible at a vanishing ki is skipped. All bisections
    advance together, one batched check per step, and each (kp, ki) gets the answer a check of its own gives.
    Only the largest ki is wanted, so a kp whose upper bound falls below the best ki found so far stops there:
    its final ki could only be smaller. The winner's bisection runs through the same midpoints as one run
    alone, so the result is the same, to the bit, as bisecting every kp in turn.
    """
    def feasible(kp: np.ndarray, ki: np.ndarray) -> np.ndarray:
        return _pi_feasible(kp, ki, z, G, sign, s, max_sensitivity, max_complementary_sensitivity, model,
                            sensor_time_constant)

    hi = kps / model.sample_time
    start = feasible(kps, 1e-9 * hi)
    if not start.any():
        return None
    kps, lo, hi = kps[start], np.zeros(int(start.sum())), hi[start]
    active = np.ones(kps.size, dtype=bool)
    for _ in range(iterations):
        mid = 0.5 * (lo[active] + hi[active])
        ok = feasible(kps[active], mid)
        lo[active] = np.where(ok, mid, lo[active])
        hi[active] = np.where(ok, hi[active], mid)
        active &= hi >= lo.max()
    i = int(np.argmax(lo))  # the first of equal values, as max() over the kps in turn takes
    return np.array([kps[i], lo[i]])


def loop_properties(controller: PIDController, model: LinearModel, sensor_time_constant: float = 0.0
                    ) -> dict[str, Any]:
    """Crossover, margins, Ms, Mt, bandwidth and stability of the sampled loop."""
    f = frequency_grid(model)
    L = loop_response(controller, model, f, sensor_time_constant)
    S = 1.0 / (1.0 + L)
    T = L / (1.0 + L)
    mag = np.abs(L)
    out: dict[str, Any] = {"max_sensitivity": float(np.abs(S).max()),
                           "max_complementary_sensitivity": float(np.abs(T).max()),
                           "stable": _closed_loop_stable(controller, model, sensor_time_constant)}
    cross = np.nonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))[0]
    if cross.size:
        i = cross[0]
        w = (0.0 - math.log(mag[i])) / (math.log(mag[i + 1]) - math.log(mag[i]))
        fc = math.exp(math.log(f[i]) + w * (math.log(f[i + 1]) - math.log(f[i])))
        Lc = loop_response(controller, model, np.array([fc]), sensor_time_constant)[0]
        out["crossover_hz"] = fc
        out["phase_margin_deg"] = float(math.degrees(math.pi + np.angle(Lc)) % 360.0)
    else:
        out["crossover_hz"] = math.nan
        out["phase_margin_deg"] = math.nan
    # Phase crossovers: Im L = 0 with Re L < 0, bracketed on the grid and refined by brentq.
    def imag(fq: float) -> float:
        return float(loop_response(controller, model, np.array([fq]), sensor_time_constant)[0].imag)

    gms = []
    for i in np.nonzero((np.sign(L.imag[:-1]) != np.sign(L.imag[1:])) & (L.real[:-1] < 0))[0]:
        fq = brentq(imag, f[i], f[i + 1], xtol=1e-12 * f[i])
        gms.append(1.0 / abs(loop_response(controller, model, np.array([fq]), sensor_time_constant)[0]))
    out["gain_margin_db"] = float(20 * math.log10(min(gms))) if gms else math.inf
    below = np.nonzero(np.abs(T) < 1.0 / math.sqrt(2.0))[0]
    out["bandwidth_hz"] = float(f[below[0]]) if below.size else math.nan
    return out


def _build(kind: str, model: LinearModel, kp: float, ki: float, kd: float, limits: dict[str, float],
           setpoint_weight: float, derivative_weight: float, derivative_filter: float) -> PIDController:
    cls = PIController if kind == "pi" else PIDController
    return cls(model.sample_time, kp, ki, kd, setpoint_weight=setpoint_weight, derivative_weight=derivative_weight,
               derivative_filter=derivative_filter, **limits)


def tune_pid(model: LinearModel, *, kind: str = "pi", method: str = "ms-constrained", max_sensitivity: float = 1.4,
             max_complementary_sensitivity: float = 1.0, phase_margin: float = math.radians(60.0),
             crossover_frequency: float = 1.0,
             setpoint_weight: float = 1.0, derivative_weight: float = 0.0, derivative_filter: float = 10.0,
             stroke_min: float, stroke_max: float, rate_limit: float, sensor_time_constant: float = 0.0
             ) -> TuningResult:
    """Tune a PI or PID on ``model`` (its sample time is the controller's; see :meth:`LinearModel.resampled`).

    Parameters
    ----------
    model
        The identified plant.
    kind
        "pi" or "pid".
    method
        "ms-constrained" or "loop-shaping" (see the module docstring).
    max_sensitivity, max_complementary_sensitivity
        Ms and Mt bounds of "ms-constrained" (max|S| and max|T|).
    phase_margin, crossover_frequency
        Targets of "loop-shaping": [rad] and [Hz].
    setpoint_weight, derivative_weight, derivative_filter
        b, c and N of the controller (see :mod:`controllers.pid`).
    stroke_min, stroke_max, rate_limit
        The command's limits [m] and rate limit [m/s].
    sensor_time_constant
        0 when the controller runs on the estimate; the flow meter's lag [s] on the raw measurement.

    """
    if kind not in ("pi", "pid"):
        raise TuningError(f"kind = {kind!r}: must be 'pi' or 'pid'")
    if method not in METHODS:
        raise TuningError(f"method = {method!r}: must be one of {', '.join(METHODS)}")
    limits = {"stroke_min": stroke_min, "stroke_max": stroke_max, "rate_limit": rate_limit}
    Ts = model.sample_time
    nyquist = 0.5 / Ts
    sign = -1.0 if model.dc_gain < 0 else 1.0
    s = INPUT_SCALE / OUTPUT_SCALE  # G_scaled = G_SI * s, C_SI = C_scaled * s
    weights = (setpoint_weight, derivative_weight, derivative_filter)

    def make(p: np.ndarray) -> PIDController:
        # A derivative below a millionth of kp*Ts is the optimizer's round-off of kd = 0; keep it exactly 0.
        kd = sign * p[2] * s if kind == "pid" and p[2] > 1e-6 * p[0] * Ts else 0.0
        return _build(kind, model, sign * p[0] * s, sign * p[1] * s, kd, limits, *weights)

    if method == "loop-shaping":
        if not (0 < crossover_frequency < nyquist):
            raise TuningError(f"crossover_frequency = {crossover_frequency!r} Hz: must be in (0, {nyquist:g}) Hz")
        if not (0 < phase_margin < math.pi / 2):
            raise TuningError(f"phase_margin = {math.degrees(phase_margin):g} deg: must be in (0, 90) deg")
        spec = {"crossover_hz": crossover_frequency, "phase_margin_deg": math.degrees(phase_margin)}
        fc = np.array([crossover_frequency])
        z = np.exp(2j * math.pi * fc * Ts)[0]
        plant = model.frequency_response(fc)[0] * feedback_response(z, Ts, sensor_time_constant) * s  # scaled
        target = np.exp(1j * (phase_margin - math.pi)) / plant  # C(z) required at fc, scaled

        def shape(ti: float) -> complex:  # C(z)/kp with Ti = ti (and Td = Ti/4)
            td = ti / 4.0 if kind == "pid" else 0.0
            return pid_response(z, 1.0, 1.0 / ti, td, td / derivative_filter, Ts)

        def imag(log_ti: float) -> float:
            ratio = target / shape(math.exp(log_ti))
            return float(ratio.imag)

        grid = np.linspace(math.log(Ts), math.log(1e4), 400)
        vals = np.array([imag(g) for g in grid])
        roots = []
        for i in np.nonzero(np.sign(vals[:-1]) != np.sign(vals[1:]))[0]:
            r = brentq(imag, grid[i], grid[i + 1], xtol=1e-12)
            kp = (target / shape(math.exp(r))).real
            if kp * sign > 0:
                roots.append((r, kp))
        if not roots:
            phase = math.degrees(np.angle(plant))
            raise TuningError(f"loop-shaping: a phase margin of {math.degrees(phase_margin):g} deg at "
                              f"{crossover_frequency:g} Hz is not reachable with a {kind.upper()}: the loop's phase "
                              f"without the controller is {phase:.0f} deg there; lower the crossover or the margin")
        log_ti, kp = max(roots, key=lambda rk: rk[0])  # the largest Ti: the least integral action that fits
        ti = math.exp(log_ti)
        p = np.array([abs(kp), abs(kp) / ti, abs(kp) * ti / 4.0])
        ctrl = make(p)
    else:
        if not (1.0 < max_sensitivity <= 4.0):
            raise TuningError(f"max_sensitivity = {max_sensitivity!r}: must be in (1, 4]")
        if not (1.0 <= max_complementary_sensitivity <= 4.0):
            raise TuningError(f"max_complementary_sensitivity = {max_complementary_sensitivity!r}: must be in [1, 4]")
        spec = {"max_sensitivity": max_sensitivity, "max_complementary_sensitivity": max_complementary_sensitivity}
        f = frequency_grid(model)
        z = np.exp(2j * math.pi * f * Ts)
        G = model.frequency_response(f) * feedback_response(z, Ts, sensor_time_constant) * s  # scaled units
        g0 = abs(model.dc_gain) * s  # |G(1)| in scaled units, (L/min)/mm
        tf_ratio = 1.0 / derivative_filter

        def controller_response(p: np.ndarray) -> np.ndarray:
            kd = p[2] if kind == "pid" and p[2] > 0 else 0.0
            return sign * pid_response(z, p[0], p[1], kd, (kd / max(p[0], 1e-12)) * tf_ratio, Ts)

        def margins(p: np.ndarray) -> np.ndarray:
            loop = controller_response(p) * G
            return np.concatenate([max_sensitivity - np.abs(1.0 / (1.0 + loop)),
                                   max_complementary_sensitivity - np.abs(loop / (1.0 + loop))])

        n_p = 3 if kind == "pid" else 2
        best = None
        starts = []
        if kind == "pi":
            # The feasible set is not convex and SLSQP from a few guesses can stall on an inactive constraint
            # (measured: Ms 1.12 against a bound of 1.4). So scan kp on a log grid, find each kp's largest
            # feasible ki by bisection, and polish the best with SLSQP.
            p_best = _pi_scan(np.geomspace(1e-3, 1e2, 61) / g0, z, G, sign, s, max_sensitivity,
                              max_complementary_sensitivity, model, sensor_time_constant)
            if p_best is not None:
                best = (np.r_[p_best, 0.0], make(p_best))
                starts.append(p_best)
        else:
            starts = [np.array([kp0 / g0, 0.1 * kp0 / g0, 0.01 * kp0 / g0]) for kp0 in (0.05, 0.2, 0.5, 1.0)]
        if kind == "pid":  # the PI optimum is a feasible PID (kd = 0): start there too, and keep it as a candidate
            pi = tune_pid(model, kind="pi", method=method, max_sensitivity=max_sensitivity,
                          max_complementary_sensitivity=max_complementary_sensitivity, stroke_min=stroke_min,
                          stroke_max=stroke_max, rate_limit=rate_limit, sensor_time_constant=sensor_time_constant)
            p_pi = np.array([abs(pi.controller.kp), abs(pi.controller.ki), 0.0]) / s
            best = (p_pi, make(p_pi))
            starts += [p_pi + np.array([0.0, 0.0, 0.02 * p_pi[0] * t]) for t in (0.05, 0.2)]
        for x0 in starts:  # a few starts: the problem is not convex
            res = minimize(lambda p: -p[1], x0, method="SLSQP", bounds=[(0.0, None)] * n_p,
                           constraints=[{"type": "ineq", "fun": margins}],
                           options={"maxiter": 300, "ftol": 1e-10})
            p = np.r_[res.x, 0.0][:3] if n_p == 2 else res.x
            if not (np.all(np.isfinite(p)) and p[1] > 0):
                continue
            ok = margins(p[:n_p]).min() >= -1e-6
            try:
                cand = make(p)
            except ControllerError:  # SLSQP can run off to kp = 0 with a huge kd: no controller, no candidate
                continue
            if ok and _closed_loop_stable(cand, model, sensor_time_constant) and (best is None or p[1] > best[0][1]):
                best = (p, cand)
        if best is None:
            raise TuningError(f"ms-constrained: no stabilizing {kind.upper()} found with max|S| <= "
                              f"{max_sensitivity:g} and max|T| <= {max_complementary_sensitivity:g}; allow larger "
                              "bounds")
        ctrl = best[1]
    achieved = loop_properties(ctrl, model, sensor_time_constant)
    if not achieved["stable"]:
        raise TuningError(f"{method}: the tuned {kind.upper()} does not stabilize the sampled loop "
                          f"(kp = {ctrl.kp:g}, ki = {ctrl.ki:g}); change the specification")
    spec.update({"setpoint_weight": setpoint_weight, "derivative_weight": derivative_weight,
                 "derivative_filter": derivative_filter, "sensor_time_constant_s": sensor_time_constant})
    return TuningResult(controller=ctrl, method=method, spec=spec, achieved=achieved)
