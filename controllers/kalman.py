"""Kalman estimator of the mean load flow and a load disturbance, on filterpy, at the PWM cycle rate.

Model (scaled units: flow in L/min, pressure in bar, command in mm, deviations from the model's operating
point). At sample k the estimator receives the command du[k-1] held over the last interval and the samples
taken at the interval's end::

    x[k]     = A x[k-1] + B du[k-1]                       identified plant (n states)
    d[k]     = d[k-1] + w_d                               output disturbance: load changes, model error
    f[k]     = C x[k-1] + D du[k-1] + d[k-1]              mean flow over the last interval (the estimate)
    s[k]     = a s[k-1] + (1 - a) f[k]                    turbine meter: first-order lag tau, a = exp(-Ts/tau)
    l[k]     = l[k-1] + w_l                               the pressure channel's drifting offset
    z_flow   = s[k] + v_f                                 flow meter sample
    z_press  = kp f[k] - l[k] + v_p                       pump-pressure sample

kp = dP/dQ = 2 P0/Q0 is the needle orifice's slope at the operating point: the pump pressure sampled at the
cycle's start (the bleed port shut) follows the load pressure plus the check valve's drop. The piezo transducer
is AC-coupled: its charge leaks with tau_h, so its output drifts toward the sample's offset from the mean pump
pressure (which moves with the duty cycle) over seconds. That drift is not modelled in detail; l is a random
walk of about P0*Ts/tau_h per sample, so the channel informs on fast flow changes and the meter on the level.
On the rig the channel's measured slope is about twice kp (the duty's effect on the sampled pressure), one more
reason it is given a drifting offset rather than trusted for the level.

Noise covariances. R from the sensor models: noise_std^2 + quantization^2/12 per channel. Q: the disturbance
moves by about ``disturbance_rate``*Ts per sample (random walk); the plant's states get an input-equivalent
noise of ``model_noise`` mm through B (model error). Missing samples (NaN) skip their channel; with none left
the step only predicts (status HELD). A channel whose normalized innovation exceeds ``outlier_sigma`` is
rejected (status OUTLIER), unless it was rejected for the last ``OUTLIER_PERSISTENCE`` samples: a real, lasting
change (a load step) then is taken, and the disturbance's variance is re-opened so that the filter catches up.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter

from pwmctl.params import BAR, LPM

from .base import (
    ESTIMATOR_ONLY,
    HELD,
    OUTLIER,
    Y_FLOW,
    Y_PRESSURE,
    Block,
    ControllerError,
    check_keys,
    check_number,
    measurements,
    register,
)
from .model import INPUT_SCALE, OUTPUT_SCALE, LinearModel, lag_pole

SENSORS = ("flow", "pressure")
OUTLIER_PERSISTENCE = 3  # consecutive rejections after which a channel's sample is taken as real
#: Samples beyond these are physically impossible, never a lasting change: the turbine meter's span (20 L/min,
#: above any pump of the rig) and the pressure transducer's (+-200 bar, with room). Such a sample is rejected
#: (status OUTLIER) and does not count towards OUTLIER_PERSISTENCE.
PHYSICAL_FLOW_LIMIT = 20.0 * LPM
PHYSICAL_PRESSURE_LIMIT = 400.0 * BAR
# Least random walk of the pressure channel's offset [bar per sample]. The channel's model (the orifice slope
# alone) misses the duty cycle's effect on the pressure sampled at the cycle's start: on the rig that adds up to
# about 0.6 bar per cycle during a 1 L/min step. With a DC-coupled transducer (no leakage drift) and a smaller
# walk, those samples were gated as outliers (48 of 180 on sensor-dropout.toml).
PRESSURE_OFFSET_WALK_BAR = 0.3
# Model error of the pressure channel [bar], added to the transducer's own variance in R: on the rig the sampled
# pump pressure rose 39 bar for a 1 L/min step against the orifice slope's 34 (sensor-dropout.toml), and the duty
# cycle moves it too. Without it the channel was trusted to 0.05 bar and its samples gated as outliers.
PRESSURE_MODEL_STD_BAR = 2.0


@register
class KalmanFlowEstimator(Block):
    """Estimator block: ``step(command applied over the last interval [m], y) -> mean load flow [m^3/s]``.

    Parameters
    ----------
    model
        Identified plant; its sample time is the estimator's.
    sensors
        Channels used: a non-empty subset of ("flow", "pressure").
    flow_time_constant
        Turbine meter lag tau [s].
    flow_variance
        Flow channel noise variance [(m^3/s)^2].
    pressure_variance
        Pressure channel noise variance [Pa^2].
    highpass_time_constant
        Pressure transducer charge-leakage time constant [s]; 0 = DC-coupled.
    disturbance_rate
        Expected rate of change of the load disturbance [(m^3/s)/s].
    model_noise
        Input-equivalent plant noise [m].
    outlier_sigma
        Innovation gate in standard deviations.

    """

    kind = "kalman"
    signal_states = ("x[0-9]*", "disturbance", "flow", "meter", "offset")  # not the covariance P*, rejected_*

    def __init__(self, model: LinearModel, *, sensors: tuple[str, ...] = ("flow",), flow_time_constant: float,
                 flow_variance: float, pressure_variance: float = 1.0, highpass_time_constant: float = 0.0,
                 disturbance_rate: float = 1.0 * OUTPUT_SCALE, model_noise: float = 0.01 * INPUT_SCALE,
                 outlier_sigma: float = 5.0) -> None:
        k = self.kind
        if not isinstance(model, LinearModel):
            raise ControllerError(f"{k}.model: expected a LinearModel, got {type(model).__name__}")
        sensors = tuple(sensors)
        if not sensors or any(s not in SENSORS for s in sensors) or len(set(sensors)) != len(sensors):
            raise ControllerError(f"{k}.sensors = {list(sensors)!r}: must be a non-empty subset of {list(SENSORS)}")
        if "flow" not in sensors:  # refused wherever the estimator comes from: a scenario or a controller file
            raise ControllerError(f"{k}.sensors = {list(sensors)!r}: must include \"flow\" (the pressure channel "
                                  "has no flow level: its offset is taken from its first sample)")
        self.model = model
        self.sensors = sensors
        self.flow_time_constant = check_number(k, "flow_time_constant", flow_time_constant, low=0.0)
        self.flow_variance = check_number(k, "flow_variance", flow_variance, low=0.0, low_open=True)
        self.pressure_variance = check_number(k, "pressure_variance", pressure_variance, low=0.0, low_open=True)
        self.highpass_time_constant = check_number(k, "highpass_time_constant", highpass_time_constant, low=0.0)
        self.disturbance_rate = check_number(k, "disturbance_rate", disturbance_rate, low=0.0, low_open=True)
        self.model_noise = check_number(k, "model_noise", model_noise, low=0.0)
        self.outlier_sigma = check_number(k, "outlier_sigma", outlier_sigma, low=1.0, low_open=True)
        n = model.order
        self.state_names = tuple([f"x{i}" for i in range(n)] + ["disturbance", "flow", "meter", "offset"]
                                 + [f"P{i}_{j}" for i in range(n + 4) for j in range(n + 4)]
                                 + ["rejected_flow", "rejected_pressure", "offset_initialized"])
        super().__init__(model.sample_time)
        try:
            self._build()
        except (OverflowError, FloatingPointError) as exc:  # a huge but finite noise level squared
            raise ControllerError(f"{k}: a noise level overflows its variance ({exc}); check flow_variance, "
                                  "pressure_variance, disturbance_rate and model_noise") from None
        self.reset(model.command0, [model.flow0, math.nan])

    def _build(self) -> None:
        m = self.model
        n, Ts = m.order, m.sample_time
        N = n + 4
        self._n = n
        id_, if_, is_, il = n, n + 1, n + 2, n + 3
        a = lag_pole(Ts, self.flow_time_constant)
        kp = 2.0 * (m.load_pressure0 / BAR) / (m.flow0 / OUTPUT_SCALE)  # bar per L/min
        self.pressure_slope = kp
        F = np.zeros((N, N))
        Bu = np.zeros((N, 1))
        F[:n, :n] = m.A
        Bu[:n, 0] = m.B
        F[id_, id_] = 1.0
        F[if_, :n] = m.C
        F[if_, id_] = 1.0
        Bu[if_, 0] = m.D
        F[is_, :] = (1.0 - a) * F[if_, :]
        F[is_, is_] = a
        Bu[is_, 0] = (1.0 - a) * m.D
        F[il, il] = 1.0
        Q = np.zeros((N, N))
        Q[:n, :n] = np.outer(m.B, m.B) * (self.model_noise / INPUT_SCALE) ** 2
        Q[id_, id_] = (self.disturbance_rate / OUTPUT_SCALE * Ts) ** 2
        drift = (m.load_pressure0 / BAR) * Ts / self.highpass_time_constant if self.highpass_time_constant > 0 else 0
        Q[il, il] = max(drift, PRESSURE_OFFSET_WALK_BAR) ** 2
        H = np.zeros((2, N))
        H[0, is_] = 1.0
        H[1, if_] = kp
        H[1, il] = -1.0
        R = np.diag([self.flow_variance / OUTPUT_SCALE ** 2, self.pressure_variance / BAR ** 2])
        kf = KalmanFilter(dim_x=N, dim_z=2, dim_u=1)
        kf.F, kf.B, kf.Q, kf.H, kf.R = F, Bu, Q, H, R
        self._kf = kf
        self._channels = [i for i, s in enumerate(SENSORS) if s in self.sensors]
        self._steady_covariance = self._steady_state_covariance()

    def _steady_state_covariance(self) -> np.ndarray:
        """Return the covariance after an update in the steady-state filter: where every start begins.

        The a priori covariance solves the filter's Riccati equation over the channels it reads (scipy's
        ``solve_discrete_are`` on the dual system); one update gives the a posteriori one, which the first step
        then predicts back to the steady a priori covariance. A start at a larger covariance gave the first
        sample a gain several times the steady one: a single noisy meter sample at the start moved the command
        2.7 mm on setpoint-step, 8.5 times what it moves in the steady loop. Without the pressure channel the
        offset state is not observed: it is left out of the equation and keeps its variance of (0.1 bar)^2 (it
        acts on nothing).
        """
        from scipy.linalg import solve_discrete_are

        kf = self._kf
        N = self._n + 4
        keep = list(range(N)) if "pressure" in self.sensors else list(range(N - 1))
        F, Q = kf.F[np.ix_(keep, keep)], kf.Q[np.ix_(keep, keep)]
        H, R = kf.H[np.ix_(self._channels, keep)], kf.R[np.ix_(self._channels, self._channels)]
        try:
            with np.errstate(all="ignore"):  # a hostile noise level is refused below, not warned about
                prior = solve_discrete_are(F.T, H.T, Q, R)
                gain = prior @ H.T @ np.linalg.inv(H @ prior @ H.T + R)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ControllerError(f"{self.kind}: no steady-state covariance for these noise levels ({exc}); check "
                                  "flow_variance, pressure_variance, disturbance_rate and model_noise") from None
        a = np.eye(len(keep)) - gain @ H
        posterior = a @ prior @ a.T + gain @ R @ gain.T  # Joseph form: symmetric, and no negative variance
        P = np.diag(np.full(N, 0.1 ** 2))
        P[np.ix_(keep, keep)] = 0.5 * (posterior + posterior.T)
        diagonal = np.diag_indices(N)
        P[diagonal] = np.maximum(P[diagonal], 0.0)  # a noise-free block's variance rounds to -1e-17: it is 0
        if not np.all(np.isfinite(P)):
            raise ControllerError(f"{self.kind}: the steady-state covariance is not finite for these noise levels "
                                  "(check flow_variance, pressure_variance, disturbance_rate and model_noise)")
        return P

    # --- the Block interface ---------------------------------------------------------------------------------

    def reset(self, command: float, y: Any) -> None:
        """At rest at ``command`` [m]: the plant's steady state, the disturbance from the flow sample if present."""
        m = self.model
        du = (command - m.command0) / INPUT_SCALE if math.isfinite(command) else 0.0
        x = m.steady_state(du)
        f_model = float(m.C @ x + m.D * du)
        yy = measurements(y)
        z = yy[Y_FLOW]
        d = (z - m.flow0) / OUTPUT_SCALE - f_model if math.isfinite(z) else 0.0
        f = f_model + d
        # The pressure channel's offset: z_press = kp*f - l. It is set from the first pressure sample the
        # estimator sees (here, or in its first step), so an AC-coupled transducer (reading about 0) and a
        # DC-coupled one (reading the absolute pressure) are both right.
        zp = yy[Y_PRESSURE] / BAR
        offset, known = (self.pressure_slope * f - zp, 1.0) if math.isfinite(zp) else (0.0, 0.0)
        X = np.concatenate([x, [d, f, f, offset]])
        self.state = np.concatenate([X, self._steady_covariance.ravel(), [0.0, 0.0, known]])
        self.status = 0
        self.info = {}

    def step(self, u: float, y: Any) -> float:
        """Predict with the command ``u`` [m] held over the last interval, update with ``y``; return the flow."""
        m, kf = self.model, self._kf
        N = self._n + 4
        z_all = measurements(y)
        kf.x = self.state[:N].reshape(N, 1).copy()
        kf.P = self.state[N:N + N * N].reshape(N, N).copy()
        rejected = self.state[N + N * N:N + N * N + 2].copy()
        offset_known = self.state[-1]
        x_before, p_before = kf.x.copy(), kf.P.copy()
        du = (float(u) - m.command0) / INPUT_SCALE if math.isfinite(u) else 0.0
        kf.predict(u=np.array([[du]]))
        z_scaled = np.array([(z_all[Y_FLOW] - m.flow0) / OUTPUT_SCALE, z_all[Y_PRESSURE] / BAR])
        status = 0 if math.isfinite(u) else HELD
        impossible = (not abs(z_all[Y_FLOW]) <= PHYSICAL_FLOW_LIMIT,
                      not abs(z_all[Y_PRESSURE]) <= PHYSICAL_PRESSURE_LIMIT)
        if "pressure" in self.sensors and not offset_known and math.isfinite(z_scaled[1]) and not impossible[1]:
            kf.x[self._n + 3, 0] = float(kf.H[1, :self._n + 3] @ kf.x[:self._n + 3, 0]) - z_scaled[1]
            offset_known = 1.0
            z_scaled[1] = math.nan  # used to set the offset; it carries no flow information yet
        use = []
        for i in self._channels:
            if not math.isfinite(z_scaled[i]):
                continue
            if impossible[i]:
                status |= OUTLIER
                continue
            h = kf.H[i]
            innovation = z_scaled[i] - float(h @ kf.x[:, 0])
            s = float(h @ kf.P @ h) + kf.R[i, i]
            if innovation * innovation > self.outlier_sigma ** 2 * s:
                if rejected[i] < OUTLIER_PERSISTENCE:
                    rejected[i] += 1
                    status |= OUTLIER
                    continue
                # A lasting change: re-open the disturbance's variance, by at most (10 L/min)^2, the meter's
                # half span, so that a huge but finite sample cannot overflow it.
                kf.P[self._n, self._n] += min(innovation * innovation, 100.0)
            rejected[i] = 0.0
            use.append(i)
        if use:
            kf.update(z_scaled[use].reshape(-1, 1), R=kf.R[np.ix_(use, use)], H=kf.H[use])
        else:
            status |= HELD
        if not (np.all(np.isfinite(kf.x)) and np.all(np.isfinite(kf.P))):  # never a poisoned state
            kf.x, kf.P = x_before, p_before
            status |= HELD
        X = kf.x[:, 0]
        P = 0.5 * (kf.P + kf.P.T)
        self.state = np.concatenate([X, P.ravel(), rejected, [offset_known]])
        self.status = status
        self.info = {"disturbance": float(X[self._n]) * OUTPUT_SCALE, "channels_used": float(len(use))}
        return self.flow_estimate()

    def flow_estimate(self) -> float:
        """Return the current estimate of the last interval's mean load flow [m^3/s]."""
        return float(self.model.flow0 + OUTPUT_SCALE * self.state[self._n + 1])

    @property
    def disturbance(self) -> float:
        """Current disturbance estimate [m^3/s]."""
        return float(self.state[self._n]) * OUTPUT_SCALE

    def params(self) -> dict[str, Any]:
        """Plain data (SI)."""
        return {"model": self.model.to_dict(), "sensors": list(self.sensors),
                "flow_time_constant": self.flow_time_constant, "flow_variance": self.flow_variance,
                "pressure_variance": self.pressure_variance, "highpass_time_constant": self.highpass_time_constant,
                "disturbance_rate": self.disturbance_rate, "model_noise": self.model_noise,
                "outlier_sigma": self.outlier_sigma}

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> KalmanFlowEstimator:
        """Build from :meth:`params`."""
        p = dict(params)
        if "model" not in p:
            raise ControllerError("kalman.params: missing model")
        model = LinearModel.from_dict(p.pop("model"), source="kalman.params.model")
        required = {"flow_time_constant", "flow_variance"}
        check_keys("kalman", p, required | {"sensors", "pressure_variance", "highpass_time_constant",
                                            "disturbance_rate", "model_noise", "outlier_sigma"}, required)
        p["sensors"] = tuple(p.get("sensors", ("flow",)))
        return cls(model, **p)


def sensor_variance(sensor: Any) -> float:
    """Return a sensor model's measurement variance (SI): its white noise plus its quantization's, q^2/12."""
    return sensor.noise_std ** 2 + sensor.quantization ** 2 / 12.0


def kalman_from_sensors(model: LinearModel, flow_sensor: Any, pressure_sensor: Any, *,
                        sensors: tuple[str, ...] = ("flow",), disturbance_rate: float = 1.0 * OUTPUT_SCALE,
                        outlier_sigma: float = 5.0) -> KalmanFlowEstimator:
    """Build the estimator with its measurement covariances from the sensor models (:mod:`pwmctl.rig.sensors`)."""
    return KalmanFlowEstimator(model, sensors=sensors, flow_time_constant=flow_sensor.time_constant,
                               flow_variance=max(sensor_variance(flow_sensor), (1e-4 * OUTPUT_SCALE) ** 2),
                               pressure_variance=sensor_variance(pressure_sensor) + (PRESSURE_MODEL_STD_BAR * BAR) ** 2,
                               highpass_time_constant=pressure_sensor.highpass_time_constant,
                               disturbance_rate=disturbance_rate, outlier_sigma=outlier_sigma)


@register
class EstimatedController(Block):
    """A control law that runs on the estimator's flow instead of the raw measurement: itself a controller.

    ``step(reference, y)``: the estimator takes the command of the last step and ``y``; the law takes the
    reference and ``[estimate, y[1]]``. Status is the union of both, plus ESTIMATOR_ONLY when y[0] is missing.
    """

    kind = "estimated"

    def __init__(self, law: Block, estimator: KalmanFlowEstimator) -> None:
        if abs(law.sample_time - estimator.sample_time) > 1e-12 * law.sample_time:
            raise ControllerError(f"estimated: the law's sample time {law.sample_time:g} s differs from the "
                                  f"estimator's {estimator.sample_time:g} s")
        self.law = law
        self.estimator = estimator
        self.state_names = (tuple(f"law.{s}" for s in law.state_names)
                            + tuple(f"estimator.{s}" for s in estimator.state_names) + ("command",))
        super().__init__(law.sample_time)
        self.state = np.concatenate([law.state, estimator.state, [law.last_command]])

    def set_state(self, state: Any) -> None:
        """Replace the state; the law's and the estimator's parts go to them.

        Only here: ``step`` works on the parts directly, so that a law with caches beside its state keeps them
        from step to step (the shipped laws keep all their memory in the state).
        """
        super().set_state(state)
        nl, ne = len(self.law.state_names), len(self.estimator.state_names)
        self.law.set_state(self.state[:nl])
        self.estimator.set_state(self.state[nl:nl + ne])

    @property
    def last_command(self) -> float:
        """Return the command issued last [m] (the law's, which the estimator takes as its input)."""
        return float(self.state[-1])

    def check_state(self, state: np.ndarray) -> None:
        """Refuse a law state the law refuses, or a last command outside the law's stroke."""
        nl = len(self.law.state_names)
        self.law.check_state(state[:nl])
        if hasattr(self.law, "stroke_min"):
            self.check_in_stroke(state, "command", self.law.stroke_min, self.law.stroke_max)

    def _join(self, command: float) -> None:
        self.state = np.concatenate([self.law.state, self.estimator.state, [command]])

    def reset(self, command: float, y: Any) -> None:
        """Reset both at the operating point; the law sees the estimator's flow.

        The estimator starts at the plant's ``command``; the last command is the law's (clipped into its stroke).
        """
        self.estimator.reset(command, y)
        flow = self.estimator.flow_estimate()
        self.law.reset(command, [flow, measurements(y)[Y_PRESSURE]])
        self._join(self.law.last_command)
        self.status = 0
        self.info = {}

    def step(self, u: float, y: Any) -> float:
        """Take the reference ``u`` [m^3/s] and measurements; return the sleeve command [m]."""
        yy = measurements(y)
        flow = self.estimator.step(float(self.state[-1]), yy)
        command = self.law.step(u, [flow, yy[Y_PRESSURE]])
        self._join(command)
        self.status = self.law.status | self.estimator.status
        if not math.isfinite(yy[Y_FLOW]):
            self.status |= ESTIMATOR_ONLY
        self.info = {**self.law.info, "estimate": flow, "disturbance": self.estimator.disturbance}
        return command

    def params(self) -> dict[str, Any]:
        """Both blocks, with their states."""
        return {"law": self.law.to_dict(), "estimator": self.estimator.to_dict()}

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> EstimatedController:
        """Build from :meth:`params`."""
        from .base import block_from_dict

        if not isinstance(params, Mapping) or "law" not in params or "estimator" not in params:
            raise ControllerError("estimated.params: needs 'law' and 'estimator'")
        est = block_from_dict(params["estimator"], "estimated.params.estimator")
        if not isinstance(est, KalmanFlowEstimator):
            raise ControllerError(f"estimated.params.estimator.kind = {est.kind!r}: must be 'kalman'")
        return cls(block_from_dict(params["law"], "estimated.params.law"), est)
