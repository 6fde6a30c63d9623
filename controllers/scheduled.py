"""A gain-scheduled PI/PID on the estimated load pressure, with an optional static feedforward (two degrees of freedom).

The rig's plant is much slower at low load pressure than at the 80 bar it is identified at (the accumulator's gas
volume grows as the pressure falls): its dominant time constant is 1.25 s at 80 bar, 1.7 s at 55 bar and 0.5 s at
200 bar (the nonlinear averaged model, 5 L/min). One PI tuned at 80 bar is too timid below and too bold above.

Three parts, all from the static map q(x, P) of the nonlinear averaged model (the mean delivered flow over a PWM
cycle at sleeve position x and load pressure P, :mod:`controllers.nonlinear_model`), which the controller carries
as a bilinear table at the nominal pump speed:

* **Load-pressure observer.** The accumulator's mass balance, C(P) dP/dt = q(x, P) - Q, driven by the command x
  applied over the last sample and the measured load flow Q, integrated by forward Euler at the sample time::

      P[k] = clip(P[k-1] + Ts (q(x[k-1], P[k-1]) - Q[k]) / C(P[k-1]),  P_low, P_high)

  C(P) is the load node's compliance: the line's oil plus the accumulator's gas above its precharge (polytropic).
  In a transient P follows the real charge and discharge; at rest it settles where q(x, P) = Q, the static map's
  own answer, with an error of (table error) / |dq/dP| (3 bar for 0.02 L/min on the rig). Its time constant
  there is C / |dq/dP| (about 5 s at 80 bar): the model error corrects slowly, the physics is followed at once.
  Forward Euler is stable while Ts |dq/dP| / C < 2 (0.004 at 80 bar; 0.7 at the precharge, the least P_low).
* **Gain schedule.** kp, ki, kd interpolated linearly in P between knots (held beyond the ends), each knot's
  gains tuned by :func:`controllers.tuning.tune_pid` to the same specification on the plant's local model there
  (:func:`local_model`). A gain change is bumpless because it is never a jump: the gains follow P, which moves
  at the rate the accumulator charges, so the gain's own share of a command change is (dkp/dP) dP e a sample.
  The integral is not compensated for it: the rule for a switched gain (moving the P term's change into the
  integral) left 3 mm in the integral over a setpoint step, as the gain fell with the error still large, and
  15 % overshoot (measured on setpoint-step). The derivative's state is rescaled by kd_new/kd_old.
* **Feedforward** (optional). The needle's conductance follows from the observer, theta = Q / sqrt(P), so the
  load pressure at the reference flow r is P_r = P (r/Q)^2, and the sleeve position that delivers r there is the
  static map's inverse x_ff = x(r, P_r). The command is x_ff plus the PID's output, so the integral carries only
  the map's error, not the operating point: a reference step moves the sleeve to its new position at once, and
  a load change (Q jumps when the needle opens) moves it toward its new one before the integral has to. The
  integral then acts on the reference through a first-order lag (``reference_time_constant``), the response
  the loop is expected to give, so that it does not add the rise's error to what the feedforward did.
  Measured on the switched plant: the setpoint step's overshoot falls from 3.8 % (the PI) to 0.2 %; on the
  load disturbance the integral still winds up on the flow's spike when the needle opens (the observer and the
  feedforward together are a second, slow integrator), and 1.5 % is left after 3 s against the PI's 1.3 %.

Arithmetic is scalar and in a fixed order, so that the C export reproduces it to rounding.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pwmctl.params import BAR, LPM, MM, ParameterError

from .base import ControllerError, check_keys, check_number, measurements, register
from .model import LinearModel, lag_pole
from .pid import I_DER, I_EDPREV, I_INT, I_U, PIDController

_STATE = ("integral", "derivative", "derivative_input", "command", "pressure_estimate", "kd_last",
          "reference_model")
I_P, I_KD, I_RM = 4, 5, 6


@dataclass(frozen=True, eq=False)
class StaticMap:
    """The plant the observer and the feedforward use (SI): a flow table and the load node's compliance.

    Attributes
    ----------
    positions, pressures
        Grid [m] and [Pa], strictly increasing.
    flow
        Mean delivered flow [m^3/s], shape (positions, pressures), non-increasing along both axes.
    fixed_compliance
        The line's oil compliance, both ends [m^3/Pa].
    accumulator_volume, precharge_pressure, polytropic_exponent
        The gas of the accumulator(s) at the load [m^3], [Pa], [-] (volume 0: none).
    end_volume, end_precharge_pressure
        A second accumulator at the needle's end [m^3], [Pa] (0: none).

    """

    positions: np.ndarray
    pressures: np.ndarray
    flow: np.ndarray
    fixed_compliance: float
    accumulator_volume: float
    precharge_pressure: float
    polytropic_exponent: float
    end_volume: float = 0.0
    end_precharge_pressure: float = 0.0
    pressure_low: float = field(init=False)

    def __post_init__(self) -> None:
        x, p, f = (np.asarray(v, dtype=float) for v in (self.positions, self.pressures, self.flow))
        for name, axis in (("positions", x), ("pressures", p)):
            if axis.ndim != 1 or axis.size < 2 or not np.all(np.isfinite(axis)) or not np.all(np.diff(axis) > 0):
                raise ControllerError(f"static_map.{name}: must be at least 2 finite, strictly increasing numbers")
        if f.shape != (x.size, p.size) or not np.all(np.isfinite(f)) or np.any(f < 0):
            raise ControllerError(f"static_map.flow: must be {x.size} x {p.size} finite numbers >= 0")
        # Non-increasing along both axes (to round-off: the tabulated periodic states carry 1e-12 of it).
        tol = 1e-9 * float(np.max(f)) if f.size else 0.0
        if np.any(np.diff(f, axis=0) > tol) or np.any(np.diff(f, axis=1) > tol):
            raise ControllerError("static_map.flow: must not rise with the sleeve position or the load pressure "
                                  "(the valve's flow falls as the sleeve rises and as the load pressure rises)")
        if p[0] <= 0:
            raise ControllerError(f"static_map.pressures: the first, {p[0]!r} Pa, must be > 0")
        for name in ("fixed_compliance", "polytropic_exponent"):
            check_number("static_map", name, getattr(self, name), low=0.0, low_open=True)
        for name in ("accumulator_volume", "precharge_pressure", "end_volume", "end_precharge_pressure"):
            check_number("static_map", name, getattr(self, name), low=0.0)
        object.__setattr__(self, "positions", x)
        object.__setattr__(self, "pressures", p)
        object.__setattr__(self, "flow", f)
        # Below the precharge only the oil is compliant (1/100 of the gas): keep the observer above it.
        low = max(p[0], 1.05 * self.precharge_pressure if self.accumulator_volume > 0 else 0.0,
                  1.05 * self.end_precharge_pressure if self.end_volume > 0 else 0.0)
        if low >= p[-1]:
            raise ControllerError(f"static_map.pressures: the table ends at {p[-1] / BAR:g} bar, at or below the "
                                  f"accumulator's precharge ({self.precharge_pressure / BAR:g} bar)")
        object.__setattr__(self, "pressure_low", float(low))

    @property
    def pressure_high(self) -> float:
        """The highest pressure the observer takes [Pa]: the table's end."""
        return float(self.pressures[-1])

    def clip_pressure(self, pressure: float) -> float:
        """Return ``pressure`` [Pa] within the observer's range [pressure_low, pressure_high]."""
        return min(max(pressure, self.pressure_low), self.pressure_high)

    @staticmethod
    def _cell(axis: np.ndarray, value: float) -> tuple[int, float]:
        """Return the grid cell of ``value`` (its ends held) and the weight of the cell's upper node."""
        v = min(max(value, axis[0]), axis[-1])
        i = 0
        while i < axis.size - 2 and v > axis[i + 1]:
            i += 1
        return i, (v - axis[i]) / (axis[i + 1] - axis[i])

    def _column(self, i: int, j: int, w: float) -> float:
        return (1.0 - w) * self.flow[i, j] + w * self.flow[i, j + 1]

    def flow_at(self, position: float, pressure: float) -> float:
        """Mean delivered flow [m^3/s] at a sleeve position [m] and load pressure [Pa]: bilinear, ends held."""
        i, u = self._cell(self.positions, position)
        j, w = self._cell(self.pressures, pressure)
        return (1.0 - u) * self._column(i, j, w) + u * self._column(i + 1, j, w)

    def position_for(self, flow: float, pressure: float) -> float:
        """Return the sleeve position [m] that delivers ``flow`` at ``pressure``: the map's inverse along x.

        The first crossing from the low end (the map does not rise with x); beyond its range, the end that
        comes nearest.
        """
        j, w = self._cell(self.pressures, pressure)
        x = self.positions
        q_prev = self._column(0, j, w)
        if flow >= q_prev:
            return float(x[0])
        for i in range(1, x.size):
            q = self._column(i, j, w)
            if q <= flow:
                return float(x[i - 1] + (q_prev - flow) / (q_prev - q) * (x[i] - x[i - 1]))
            q_prev = q
        return float(x[-1])

    def pressure_for(self, position: float, flow: float) -> float:
        """Return the load pressure [Pa] at which ``position`` delivers ``flow`` (the inverse along P), clipped."""
        p = self.pressures
        q_prev = self.flow_at(position, p[0])
        result = p[-1]
        if flow >= q_prev:
            result = p[0]
        else:
            for j in range(1, p.size):
                q = self.flow_at(position, p[j])
                if q <= flow:
                    result = p[j - 1] + (q_prev - flow) / (q_prev - q) * (p[j] - p[j - 1])
                    break
                q_prev = q
        return float(self.clip_pressure(result))

    def compliance(self, pressure: float) -> float:
        """dV/dP of the load node [m^3/Pa]: the oil, plus the gas of each accumulator above its precharge."""
        c = self.fixed_compliance
        n = self.polytropic_exponent
        if self.accumulator_volume > 0 and pressure > self.precharge_pressure:
            c += self.accumulator_volume / (n * pressure) * (self.precharge_pressure / pressure) ** (1.0 / n)
        if self.end_volume > 0 and pressure > self.end_precharge_pressure:
            c += self.end_volume / (n * pressure) * (self.end_precharge_pressure / pressure) ** (1.0 / n)
        return c

    def to_dict(self) -> dict[str, Any]:
        """Plain data (SI)."""
        return {"positions_m": self.positions.tolist(), "pressures_pa": self.pressures.tolist(),
                "flow_m3_s": self.flow.tolist(), "fixed_compliance_m3_per_pa": self.fixed_compliance,
                "accumulator_volume_m3": self.accumulator_volume, "precharge_pressure_pa": self.precharge_pressure,
                "polytropic_exponent": self.polytropic_exponent, "end_volume_m3": self.end_volume,
                "end_precharge_pressure_pa": self.end_precharge_pressure}

    @classmethod
    def from_dict(cls, data: Any) -> StaticMap:
        """Inverse of :meth:`to_dict`; every value checked."""
        keys = {"positions_m", "pressures_pa", "flow_m3_s", "fixed_compliance_m3_per_pa", "accumulator_volume_m3",
                "precharge_pressure_pa", "polytropic_exponent", "end_volume_m3", "end_precharge_pressure_pa"}
        check_keys("static_map", data, keys, keys)
        try:
            arrays = [np.asarray(data[k], dtype=float) for k in ("positions_m", "pressures_pa", "flow_m3_s")]
        except (TypeError, ValueError):
            raise ControllerError("static_map: positions_m, pressures_pa and flow_m3_s must be lists of "
                                  "numbers") from None
        return cls(*arrays, fixed_compliance=data["fixed_compliance_m3_per_pa"],
                   accumulator_volume=data["accumulator_volume_m3"],
                   precharge_pressure=data["precharge_pressure_pa"],
                   polytropic_exponent=data["polytropic_exponent"], end_volume=data["end_volume_m3"],
                   end_precharge_pressure=data["end_precharge_pressure_pa"])


def static_map_from_model(model: Any) -> StaticMap:
    """Return the :class:`StaticMap` of a nonlinear averaged model at its nominal pump speed."""
    nm = model.at_speed(1.0)
    end = nm.end_volume if nm.has_end_node else 0.0
    return StaticMap(positions=nm.positions, pressures=nm.pressures, flow=np.minimum.accumulate(
        np.minimum.accumulate(nm.flow[:, :, 0], axis=0), axis=1),  # the table's 1e-12 round-off rises removed
        fixed_compliance=nm.line_compliance + (nm.end_compliance if nm.has_end_node else 0.0),
        accumulator_volume=nm.accumulator_volume, precharge_pressure=nm.precharge_pressure,
        polytropic_exponent=nm.polytropic_exponent, end_volume=end,
        end_precharge_pressure=nm.end_precharge_pressure if end > 0 else 0.0)


def local_gain_and_time_constant(model: Any, load_pressure: float, flow: float) -> tuple[float, float, float]:
    """Linearize the nonlinear model at its steady state delivering ``flow`` [m^3/s] at ``load_pressure`` [Pa].

    Returns the sleeve position [m], the DC gain [(m^3/s)/m] and the dominant time constant [s] of the reduced
    model (:meth:`NonlinearModel.reduced_step_function`) there, the needle set so that it passes ``flow``.
    """
    import casadi as ca

    nm = model.at_speed(1.0)
    smap = static_map_from_model(nm)
    position = smap.position_for(flow, load_pressure)
    theta = flow / (nm.needle_gain * math.sqrt(load_pressure))
    z0 = np.array([position / MM, 0.0, load_pressure / BAR])
    z, u = ca.SX.sym("z", 3), ca.SX.sym("u")
    z_next, y = nm.reduced_step_function(z, u, [theta, 1.0, 0.0])
    jac = ca.Function("local_linearization", [z, u], [ca.jacobian(z_next, z), ca.jacobian(z_next, u), ca.jacobian(y, z),
                                      ca.jacobian(y, u)])
    A, B, C, D = (np.array(m, dtype=float) for m in jac(z0, position / MM))
    poles = np.linalg.eigvals(A)
    slow = poles[np.argmin(np.abs(poles - 1.0))]
    if abs(slow.imag) > 1e-9 or not 0 < slow.real < 1:
        raise ParameterError(f"local model at {load_pressure / BAR:.4g} bar: no real, stable dominant pole "
                             f"({slow:.6g})")
    gain = float((C @ np.linalg.solve(np.eye(3) - A, B) + D).item()) * LPM / MM
    return position, gain, -nm.sample_time / math.log(slow.real)


def local_model(linear: LinearModel, nonlinear: Any, load_pressure: float, flow: float) -> LinearModel:
    """Move the identified model to another operating point: DC gain and dominant pole from the nonlinear model.

    G(z) = G0(z) (K/K0) (z - p0)(1 - p) / ((z - p)(1 - p0)): the identified model G0 with its dominant pole p0
    replaced by p = exp(-Ts/tau) and its DC gain scaled, tau/tau0 and K/K0 the nonlinear model's ratios between
    the point and the identified one. What the nonlinear model leaves out (the PWM's sampling delay, the
    servo's and line's fine dynamics) stays as identified; at the identified point G = G0.
    """
    _, k0, tau0 = local_gain_and_time_constant(nonlinear, linear.load_pressure0, linear.flow0)
    position, k, tau = local_gain_and_time_constant(nonlinear, load_pressure, flow)
    poles = np.linalg.eigvals(linear.A)
    p0 = poles[np.argmin(np.abs(poles - 1.0))]
    if abs(p0.imag) > 1e-9:
        raise ParameterError(f"model: its slowest pole {p0:.6g} is not real; a local model needs a dominant lag")
    p0 = float(p0.real)
    Ts = linear.sample_time
    p = lag_pole(Ts, -Ts / math.log(p0) * tau / tau0)
    g = (k / k0) * (1.0 - p) / (1.0 - p0)
    # The section s(z) = g (z - p0)/(z - p) = g + g (p - p0)/(z - p), then G0: in series.
    n = linear.order
    A = np.block([[np.array([[p]]), np.zeros((1, n))], [np.outer(linear.B, [g * (p - p0)]), linear.A]])
    B = np.r_[1.0, linear.B * g]
    C = np.r_[linear.D * g * (p - p0), linear.C]
    return LinearModel(A=A, B=B, C=C, D=float(linear.D * g), sample_time=Ts, command0=position, flow0=flow,
                       load_pressure0=load_pressure, schedule_position=linear.schedule_position,
                       schedule_gain=linear.schedule_gain)


def _checked_list(owner: str, name: str, values: Any) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ControllerError(f"{owner}.{name} = {values!r}: must be a list of numbers") from None
    if arr.size < 1 or not np.all(np.isfinite(arr)):
        raise ControllerError(f"{owner}.{name} = {values!r}: must be a non-empty list of finite numbers")
    return arr


@register
class ScheduledPIDController(PIDController):
    """Gain-scheduled PID with a load-pressure observer and an optional static feedforward (module docstring).

    Parameters
    ----------
    sample_time
        Ts [s].
    schedule_pressure
        Knots of the schedule [Pa], strictly increasing (one knot: constant gains).
    schedule_kp, schedule_ki, schedule_kd
        The gains at each knot (SI, as :class:`controllers.pid.PIDController`'s), of one sign.
    static_map
        The plant's :class:`StaticMap`.
    feedforward
        Add the static map's inverse at the reference (two degrees of freedom).
    reference_time_constant
        With the feedforward, the integral acts on the reference through a first-order lag of this time constant
        [s] (the response the loop is expected to give), not on the raw step: the feedforward has already moved
        the sleeve, and an integral of the rise's error on top of it overshoots (measured on setpoint-step: 3.6 %
        with the bare step). 0: the raw reference.
    pressure0
        The pressure the observer starts from when the first flow sample is missing [Pa].
    **kwargs
        Limits and weights as :class:`controllers.pid.PIDController`'s.

    """

    kind = "scheduled-pid"
    state_names = _STATE

    def __init__(self, sample_time: float, schedule_pressure: Sequence[float], schedule_kp: Sequence[float],
                 schedule_ki: Sequence[float], schedule_kd: Sequence[float] | None = None, *,
                 static_map: StaticMap, feedforward: bool = True, reference_time_constant: float = 0.0,
                 pressure0: float, **kwargs: Any) -> None:
        k = self.kind
        knots = _checked_list(k, "schedule_pressure", schedule_pressure)
        kps = _checked_list(k, "schedule_kp", schedule_kp)
        kis = _checked_list(k, "schedule_ki", schedule_ki)
        kds = np.zeros_like(kps) if schedule_kd is None else _checked_list(k, "schedule_kd", schedule_kd)
        if not (kps.size == kis.size == kds.size == knots.size):
            raise ControllerError(f"{k}: schedule_pressure, schedule_kp, schedule_ki and schedule_kd have "
                                  f"{knots.size}, {kps.size}, {kis.size} and {kds.size} values: one per knot")
        if np.any(knots <= 0) or np.any(np.diff(knots) <= 0):
            raise ControllerError(f"{k}.schedule_pressure: must be > 0 and strictly increasing (Pa)")
        if not isinstance(static_map, StaticMap):
            raise ControllerError(f"{k}.static_map: expected a StaticMap, got {type(static_map).__name__}")
        if not isinstance(feedforward, bool):
            raise ControllerError(f"{k}.feedforward = {feedforward!r}: must be true or false")
        sign = np.sign(kps[np.argmax(np.abs(kps))])
        if np.any(kps * sign < 0) or np.any(kis * sign < 0) or np.any(kds * sign < 0):
            raise ControllerError(f"{k}: every knot's kp, ki and kd must share one sign")
        if self.kind == "scheduled-pi" and np.any(kds != 0):
            raise ControllerError(f"{k}.schedule_kd = {schedule_kd!r}: a PI has no derivative (use "
                                  "'scheduled-pid')")
        if np.any(kps == 0) and np.any(kds != 0):
            raise ControllerError(f"{k}.schedule_kp: 0 at a knot with kd != 0 (the derivative filter needs kp)")
        self.schedule_pressure, self.schedule_kp, self.schedule_ki, self.schedule_kd = knots, kps, kis, kds
        self.static_map = static_map
        self.feedforward = feedforward
        self.pressure0 = check_number(k, "pressure0", pressure0, low=0.0, low_open=True)
        self.reference_time_constant = check_number(k, "reference_time_constant", reference_time_constant,
                                                    low=0.0, high=1e3)
        self._reference_pole = lag_pole(float(sample_time), self.reference_time_constant)
        # The PID's own checks and defaults (tracking time, limits) on the gains at the middle knot.
        mid = knots.size // 2
        super().__init__(sample_time, float(kps[mid]), float(kis[mid]), float(kds[mid]), **kwargs)

    def gains_at(self, pressure: float) -> tuple[float, float, float]:
        """(kp, ki, kd) at a load pressure [Pa]: linear between knots, held beyond the ends."""
        knots = self.schedule_pressure
        if knots.size == 1 or pressure <= knots[0]:
            return float(self.schedule_kp[0]), float(self.schedule_ki[0]), float(self.schedule_kd[0])
        if pressure >= knots[-1]:
            return float(self.schedule_kp[-1]), float(self.schedule_ki[-1]), float(self.schedule_kd[-1])
        j = 0
        while pressure > knots[j + 1]:
            j += 1
        w = (pressure - knots[j]) / (knots[j + 1] - knots[j])

        def blend(values: np.ndarray) -> float:
            return float((1.0 - w) * values[j] + w * values[j + 1])

        return blend(self.schedule_kp), blend(self.schedule_ki), blend(self.schedule_kd)

    def feedforward_command(self, r: float, flow: float, pressure: float) -> float:
        """Return the static map's inverse at the reference r [m^3/s] and the load's pressure there (0 when off)."""
        if not self.feedforward:
            return 0.0
        target = pressure
        if flow > 1e-3 * LPM:  # the needle's conductance from the observer: P_r = P (r/Q)^2
            ratio = r / flow
            target = pressure * ratio * ratio
        return self.static_map.position_for(r, self.static_map.clip_pressure(target))

    # --- the Block interface ---------------------------------------------------------------------------------

    def reset(self, command: float, y: Any) -> None:
        """Bumpless start at ``command`` with the flow ``y[0]`` read (r taken equal to it)."""
        flow = float(measurements(y)[0])
        u = float(np.clip(command, self.stroke_min, self.stroke_max)) if math.isfinite(command) else self.stroke_min
        if math.isfinite(flow):
            pressure = self.static_map.pressure_for(u, flow)
        else:
            pressure = self.static_map.clip_pressure(self.pressure0)
        kp, _, kd = self.gains_at(pressure)
        s = np.zeros(len(_STATE))
        if math.isfinite(flow):
            s[I_INT] = u - self.feedforward_command(flow, flow, pressure) - kp * (self.setpoint_weight - 1.0) * flow
            s[I_EDPREV] = (self.derivative_weight - 1.0) * flow
        else:
            s[I_INT] = u - self.feedforward_command(self.static_map.flow_at(u, pressure), 0.0, pressure)
        s[I_U] = u
        s[I_P], s[I_KD], s[I_RM] = pressure, kd, flow if math.isfinite(flow) else 0.0
        self.state = s
        self.status = 0
        self.info = {}

    def _law_step(self, r: float, flow: float) -> float:
        """Observer, gains at its pressure, feedforward, then the PID's sample (finite inputs only)."""
        s = self.state
        smap = self.static_map
        pressure = s[I_P]
        rate = (smap.flow_at(s[I_U], pressure) - flow) / smap.compliance(pressure)
        pressure = pressure + self.sample_time * rate
        if math.isfinite(pressure):  # a huge finite flow sample overflows the rate: keep the last estimate
            s[I_P] = smap.clip_pressure(pressure)
        kp, ki, kd = self.gains_at(s[I_P])
        if s[I_KD] != 0.0:  # the derivative's state is kd times a filtered difference: rescale it with kd
            s[I_DER] *= kd / s[I_KD]
        s[I_KD] = kd
        filter_time = (kd / kp) / self.derivative_filter if kd != 0.0 else 0.0
        if not self.feedforward:
            return self._update(r, flow, kp, ki, kd, filter_time, 0.0)
        s[I_RM] = self._reference_pole * s[I_RM] + (1.0 - self._reference_pole) * r
        bias = self.feedforward_command(r, flow, s[I_P])
        return self._update(r, flow, kp, ki, kd, filter_time, bias, s[I_RM])

    def _unmeasured(self, r: float) -> float:
        """Answer a missing flow sample: the steady output at r, the gains and the feedforward at the held pressure.

        The observer has no flow to correct with, so its pressure is held; the reference path moves on.
        """
        s = self.state
        kp, _, kd = self.gains_at(s[I_P])
        s[I_KD] = kd
        if not self.feedforward:
            return self._steady_output(r, kp, 0.0)
        s[I_RM] = self._reference_pole * s[I_RM] + (1.0 - self._reference_pole) * r
        return self._steady_output(r, kp, self.feedforward_command(r, 0.0, s[I_P]))

    def check_state(self, state: np.ndarray) -> None:
        """Refuse a command outside the stroke or a pressure estimate outside the observer's range."""
        super().check_state(state)
        p = float(state[I_P])
        if not self.static_map.pressure_low <= p <= self.static_map.pressure_high:
            raise ControllerError(f"{self.kind}.state.pressure_estimate = {p!r} Pa: must be within "
                                  f"[{self.static_map.pressure_low!r}, {self.static_map.pressure_high!r}] Pa")

    def params(self) -> dict[str, Any]:
        """Plain data (SI)."""
        out = super().params()
        for name in ("kp", "ki", "kd"):
            del out[name]
        out.update({"schedule_pressure": self.schedule_pressure.tolist(), "schedule_kp": self.schedule_kp.tolist(),
                    "schedule_ki": self.schedule_ki.tolist(), "schedule_kd": self.schedule_kd.tolist(),
                    "static_map": self.static_map.to_dict(), "feedforward": self.feedforward,
                    "reference_time_constant": self.reference_time_constant, "pressure0": self.pressure0})
        return out

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> ScheduledPIDController:
        """Build from :meth:`params`."""
        required = {"sample_time", "schedule_pressure", "schedule_kp", "schedule_ki", "static_map", "stroke_min",
                    "stroke_max", "rate_limit", "pressure0"}
        optional = {"schedule_kd", "feedforward", "reference_time_constant", "setpoint_weight",
                    "derivative_weight", "derivative_filter", "tracking_time"}
        check_keys(cls.kind, params, required | optional, required)
        p = dict(params)
        p["static_map"] = StaticMap.from_dict(p["static_map"])
        return cls(p.pop("sample_time"), p.pop("schedule_pressure"), p.pop("schedule_kp"), p.pop("schedule_ki"),
                   p.pop("schedule_kd", None), **p)


@register
class ScheduledPIController(ScheduledPIDController):
    """Gain-scheduled PI: a :class:`ScheduledPIDController` with kd = 0 at every knot."""

    kind = "scheduled-pi"


def schedule_knots(linear: LinearModel, smap: StaticMap, points: int, pressure_min: float | None = None,
                   pressure_max: float | None = None) -> np.ndarray:
    """Knots [Pa]: ``points`` geometric from 0.4x to 2.5x the identified load pressure (or the given range).

    The default range covers the shipped scenarios' load pressures (55 to 200 bar about the identified 80 bar);
    it is kept within the observer's range. One point: the identified pressure.
    """
    lo = 0.4 * linear.load_pressure0 if pressure_min is None else pressure_min
    hi = 2.5 * linear.load_pressure0 if pressure_max is None else pressure_max
    lo, hi = max(lo, smap.pressure_low), min(hi, smap.pressure_high)
    if points == 1:
        return np.array([min(max(linear.load_pressure0, lo), hi)])
    if not lo < hi:
        raise ParameterError(f"schedule: pressure range [{lo / BAR:g}, {hi / BAR:g}] bar is empty within the "
                             f"static map's [{smap.pressure_low / BAR:g}, {smap.pressure_high / BAR:g}] bar")
    return np.geomspace(lo, hi, points)
