"""Discrete PI and PID with anti-windup, a filtered derivative, setpoint weighting and bumpless start.

At sample k, with reference r and measured flow y (the mean load flow over the last sample interval)::

    P = kp * (b*r - y)
    D = Tf/(Tf + Ts) * D + kd/(Tf + Ts) * (e_d - e_d_prev),   e_d = c*r - y,  Tf = (kd/kp)/N,  |D| <= stroke
    v = I + P + D
    u = clip(clip(v, u_prev - rate*Ts, u_prev + rate*Ts), stroke_min, stroke_max)
    I = I + ki*Ts*(r - y) + (Ts/Tt)*(u - v)         (back-calculation anti-windup)
    I = clip(I, stroke_min - stroke, stroke_max + stroke)

``I`` carries the bias, so the form needs no operating point: ``reset(command, y)`` sets I so that the first
output equals ``command`` when r = y (bumpless start). The derivative is a backward difference on a first-order
filter (stable for any Tf >= 0); with kd = 0 the controller is a PI. A missing flow sample (a meter dropout)
freezes I and commands the law's steady output I + kp*(b - 1)*r, within the rate and stroke limits; a missing
reference holds the last command. Sign: the valve's flow falls as the sleeve position rises, so tuned gains are
negative.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from .base import (
    HELD,
    RATE_LIMITED,
    SATURATED,
    Block,
    ControllerError,
    check_keys,
    check_number,
    measurements,
    register,
)

_STATE = ("integral", "derivative", "derivative_input", "command")
I_INT, I_DER, I_EDPREV, I_U = range(4)


def pid_response(z: Any, kp: float, ki: float, kd: float, filter_time: float, sample_time: float) -> Any:
    """C(z) of the implemented PID from the error to the command: kp + ki Ts/(z - 1) + kd (z - 1)/((Tf + Ts) z - Tf)."""
    c = kp + ki * sample_time / (z - 1.0)
    if kd != 0.0:
        c = c + kd * (z - 1.0) / ((filter_time + sample_time) * z - filter_time)
    return c


@register
class PIDController(Block):
    """PID controller (see the module docstring); all quantities SI (sleeve m, flow m^3/s).

    Parameters
    ----------
    sample_time
        Ts [s].
    kp, ki, kd
        Proportional [m/(m^3/s)], integral [m/(m^3/s)/s] and derivative [m s/(m^3/s)] gains.
    stroke_min, stroke_max
        Command limits [m].
    rate_limit
        Largest command rate [m/s].
    setpoint_weight, derivative_weight
        b and c, in [0, 1].
    derivative_filter
        N: the derivative's filter time constant is Td/N.
    tracking_time
        Anti-windup time constant Tt [s], at least Ts (a larger discrete back-calculation gain Ts/Tt would
        overshoot and, above 2, diverge); default sqrt(Ti*Td) for a PID whose Td is at least Ts, Ti for a PI
        and for a PID whose Td is shorter than a sample (Ti = kp/ki, Td = kd/kp), raised to Ts where smaller.

    """

    kind = "pid"
    state_names = _STATE

    def __init__(self, sample_time: float, kp: float, ki: float, kd: float = 0.0, *, stroke_min: float,
                 stroke_max: float, rate_limit: float, setpoint_weight: float = 1.0, derivative_weight: float = 0.0,
                 derivative_filter: float = 10.0, tracking_time: float | None = None) -> None:
        super().__init__(sample_time)
        k = self.kind
        self.kp = check_number(k, "kp", kp)
        self.ki = check_number(k, "ki", ki)
        self.kd = check_number(k, "kd", kd)
        if self.kind == "pi" and self.kd != 0.0:
            raise ControllerError(f"pi.kd = {kd!r}: a PI has no derivative (use kind 'pid')")
        if self.kp == 0.0 and self.ki == 0.0:
            raise ControllerError(f"{k}.kp = {kp!r} and {k}.ki = {ki!r}: at least one must be non-zero")
        if self.kp * self.ki < 0 or self.kp * self.kd < 0:
            raise ControllerError(f"{k}: kp = {kp!r}, ki = {ki!r}, kd = {kd!r} must share one sign")
        self.stroke_min = check_number(k, "stroke_min", stroke_min)
        self.stroke_max = check_number(k, "stroke_max", stroke_max, low=self.stroke_min, low_open=True)
        self.rate_limit = check_number(k, "rate_limit", rate_limit, low=0.0, low_open=True)
        self.setpoint_weight = check_number(k, "setpoint_weight", setpoint_weight, low=0.0, high=1.0)
        self.derivative_weight = check_number(k, "derivative_weight", derivative_weight, low=0.0, high=1.0)
        self.derivative_filter = check_number(k, "derivative_filter", derivative_filter, low=1.0, high=1000.0)
        if self.kd != 0.0 and self.kp == 0.0:
            raise ControllerError(f"{k}.kp = 0 with kd = {kd!r}: the derivative filter Td/N needs kp != 0")
        if tracking_time is None:
            ti = self.kp / self.ki if self.ki != 0.0 else math.inf
            td = self.kd / self.kp if self.kp != 0.0 else 0.0
            # Astrom and Hagglund's sqrt(Ti*Td) is for a derivative that shapes the loop. One shorter than a sample
            # only differences the last two samples, and with it the rule pulls Tt far below Ti: on the rig's
            # friction model (Td = 2.9 ms, Ti = 1.2 s, the PI's zero on the plant's 1.2 s pole) Tt = 60 ms
            # threw the integral off at every saturated sample of a 1 L/min step, and the loop crept the last
            # 6 % in on the 1.2 s pole. Such a PID keeps the PI's Tt = Ti.
            derivative_acts = td >= self.sample_time
            tracking_time = math.sqrt(ti * td) if derivative_acts and math.isfinite(ti) else ti
            if not math.isfinite(tracking_time) or tracking_time <= 0:
                tracking_time = 10.0 * self.sample_time
            tracking_time = max(tracking_time, self.sample_time)
        self.tracking_time = check_number(k, "tracking_time", tracking_time, low=self.sample_time)
        self.filter_time = (self.kd / self.kp) / self.derivative_filter if self.kd != 0.0 else 0.0
        self.reset(0.5 * (self.stroke_min + self.stroke_max), [math.nan, math.nan])

    # --- the Block interface ---------------------------------------------------------------------------------

    def reset(self, command: float, y: Any) -> None:
        """Bumpless start at ``command`` with the flow ``y[0]`` read (r taken equal to it)."""
        y0 = float(measurements(y)[0])
        u = float(np.clip(command, self.stroke_min, self.stroke_max)) if math.isfinite(command) else self.stroke_min
        s = np.zeros(len(_STATE))
        if math.isfinite(y0):
            s[I_INT] = u - self.kp * (self.setpoint_weight - 1.0) * y0
            s[I_EDPREV] = (self.derivative_weight - 1.0) * y0
        else:
            s[I_INT] = u
        s[I_U] = u
        self.state = s
        self.status = 0
        self.info = {}

    def step(self, u: float, y: Any) -> float:
        """One sample: reference ``u`` [m^3/s], measurements ``y``; returns the sleeve command [m]."""
        r = float(u)
        flow = float(measurements(y)[0])
        if not math.isfinite(r):
            return self._hold()
        if not math.isfinite(flow):
            return self._unmeasured(r)
        return self._law_step(r, flow)

    def _law_step(self, r: float, flow: float) -> float:
        """Run the law on finite inputs: here with the constant gains (a scheduled PID chooses its own)."""
        return self._update(r, flow, self.kp, self.ki, self.kd, self.filter_time, 0.0)

    def _unmeasured(self, r: float) -> float:
        """Answer a missing flow sample with the law's steady output at r (see :meth:`_steady_output`)."""
        return self._steady_output(r, self.kp, 0.0)

    def _hold(self) -> float:
        """Hold the last command, and say so: the reference was missing or not finite."""
        self.status = HELD
        return float(self.state[I_U])

    def _steady_output(self, r: float, kp: float, bias: float) -> float:
        """Command what the law gives at zero error, I + kp (b - 1) r + bias, with the integral frozen; say HELD.

        A flow sample is missing (a meter dropout). The last command is the wrong one to hold: it was set by the
        error of a transient (after a step it sits near the stroke's flow end), and held for a dropout it delivers
        that flow for as long (measured on sensor-dropout: 44 % overshoot held, 1.2 % at the integral's output).
        The integral is the law's estimate of the command that holds the reference; the proportional and
        derivative parts act on an error that is not seen, so they are left out (the derivative's state is
        cleared). The rate and stroke limits still apply.
        """
        s = self.state
        s[I_DER] = 0.0
        v = s[I_INT] + kp * (self.setpoint_weight - 1.0) * r + bias
        if not math.isfinite(v):
            return self._hold()
        step_max = self.rate_limit * self.sample_time
        cmd = min(max(v, s[I_U] - step_max), s[I_U] + step_max)
        status = HELD | (RATE_LIMITED if cmd != v else 0)
        clipped = min(max(cmd, self.stroke_min), self.stroke_max)
        if clipped != cmd:
            status |= SATURATED
        s[I_U] = clipped
        self.status = status
        return float(clipped)

    def _update(self, r: float, flow: float, kp: float, ki: float, kd: float, filter_time: float,
                bias: float, integral_reference: float | None = None) -> float:
        """Run the law's sample with these gains; ``bias`` [m] is added to the output before the limits.

        ``integral_reference``: what the integral takes as its reference (default r).
        """
        s = self.state
        Ts = self.sample_time
        p = kp * (self.setpoint_weight * r - flow)
        ed = self.derivative_weight * r - flow
        span = self.stroke_max - self.stroke_min
        if kd != 0.0:
            tf = filter_time
            der = (tf * s[I_DER] + kd * (ed - s[I_EDPREV])) / (tf + Ts)
            # A derivative kick beyond a whole stroke moves nothing more; bounded, it cannot hold a huge value.
            s[I_DER] = min(max(der, -span), span) if math.isfinite(der) else 0.0
        if math.isfinite(ed):  # r - flow of two huge finite values overflows: keep the last (the state stays finite)
            s[I_EDPREV] = ed
        v = s[I_INT] + p + s[I_DER] + bias
        if not math.isfinite(v):  # never a NaN command: hold, and say so
            return self._hold()
        step_max = self.rate_limit * Ts
        lo, hi = s[I_U] - step_max, s[I_U] + step_max
        cmd = min(max(v, lo), hi)
        status = RATE_LIMITED if cmd != v else 0
        clipped = min(max(cmd, self.stroke_min), self.stroke_max)
        if clipped != cmd:
            status |= SATURATED
        ri = r if integral_reference is None else integral_reference
        integral = s[I_INT] + ki * Ts * (ri - flow) + (Ts / self.tracking_time) * (clipped - v)
        if math.isfinite(integral):  # an overflowing input must not poison the state for good
            # Bounded as well: huge but finite inputs would otherwise wind it beyond what back-calculation
            # unwinds in any useful time. One stroke either side of the stroke leaves room for the bias that
            # setpoint weighting puts into I (kp*(b - 1)*y).
            s[I_INT] = min(max(integral, self.stroke_min - span), self.stroke_max + span)
        s[I_U] = clipped
        self.status = status
        return float(clipped)

    @property
    def last_command(self) -> float:
        """Return the last command [m]."""
        return float(self.state[I_U])

    def check_state(self, state: np.ndarray) -> None:
        """Refuse a last command outside the stroke."""
        self.check_in_stroke(state, "command", self.stroke_min, self.stroke_max)

    def params(self) -> dict[str, Any]:
        """Plain data (SI)."""
        return {"sample_time": self.sample_time, "kp": self.kp, "ki": self.ki, "kd": self.kd,
                "stroke_min": self.stroke_min, "stroke_max": self.stroke_max, "rate_limit": self.rate_limit,
                "setpoint_weight": self.setpoint_weight, "derivative_weight": self.derivative_weight,
                "derivative_filter": self.derivative_filter, "tracking_time": self.tracking_time}

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> PIDController:
        """Build from :meth:`params`."""
        required = {"sample_time", "kp", "ki", "stroke_min", "stroke_max", "rate_limit"}
        check_keys(cls.kind, params, required | {"kd", "setpoint_weight", "derivative_weight", "derivative_filter",
                                                 "tracking_time"}, required)
        p = dict(params)
        return cls(p.pop("sample_time"), p.pop("kp"), p.pop("ki"), p.pop("kd", 0.0), **p)

    # --- linear view -----------------------------------------------------------------------------------------

    def error_response(self, z: np.ndarray) -> np.ndarray:
        """C(z) from the error (b = c = 1, no limits) to the command, at complex z."""
        return pid_response(np.asarray(z, dtype=complex), self.kp, self.ki, self.kd, self.filter_time,
                            self.sample_time)

    def to_tf(self) -> Any:
        """C(z) as a python-control discrete transfer function (error [m^3/s] -> command [m])."""
        import control

        z = control.tf([1.0, 0.0], [1.0], self.sample_time)
        return control.minreal(pid_response(z, self.kp, self.ki, self.kd, self.filter_time, self.sample_time),
                               verbose=False)


@register
class PIController(PIDController):
    """PI controller: a :class:`PIDController` with kd = 0."""

    kind = "pi"

    def __init__(self, sample_time: float, kp: float, ki: float, kd: float = 0.0, **kwargs: Any) -> None:
        super().__init__(sample_time, kp, ki, kd, **kwargs)
