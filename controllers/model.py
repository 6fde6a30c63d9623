"""The identified plant as the controllers use it: a discrete state-space deviation model at the PWM cycle rate.

The model file is what ``pwmctl identify`` writes (``model.json``). Its discrete transfer function (SI: sleeve
position [m] in, mean load flow [m^3/s] out, the delay inside) is realized here in balanced coordinates, on
scaled signals: input in units of ``INPUT_SCALE`` (1 mm) and output in units of ``OUTPUT_SCALE`` (1 L/min)
about the operating point. The scaling is numerical conditioning only (SI coefficients span twelve decades);
every interface stays in SI.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as sla

from pwmctl.params import LPM, MM, ParameterError

INPUT_SCALE = MM  # m per model input unit
OUTPUT_SCALE = LPM  # m^3/s per model output unit


#: The largest model order accepted (states of the discrete model, delay included); the rig's is 6.
MAX_ORDER = 16


def lag_pole(sample_time: float, time_constant: float) -> float:
    """Pole a = exp(-Ts/tau) of a first-order lag sampled every Ts (0 for tau = 0: no lag)."""
    return math.exp(-sample_time / time_constant) if time_constant > 0 else 0.0


@dataclass(frozen=True, eq=False)
class LinearModel:
    """x[k+1] = A x[k] + B du[k], dy[k] = C x[k] + D du[k]; du = (u - command0)/INPUT_SCALE, dy likewise.

    Attributes
    ----------
    A, B, C, D
        Balanced realization (B a column, C a row), scaled units.
    sample_time
        The PWM cycle period the model was identified at [s].
    command0, flow0, load_pressure0
        Operating point: sleeve position [m], mean load flow [m^3/s], load pressure [Pa].
    schedule_position, schedule_gain
        Gain schedule at the operating point's needle opening: sleeve positions [m] and DC gains
        [(m^3/s)/m], increasing in position; empty when the file has none.

    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    sample_time: float
    command0: float
    flow0: float
    load_pressure0: float
    schedule_position: np.ndarray
    schedule_gain: np.ndarray

    def __post_init__(self) -> None:
        n = self.A.shape[0]
        if n > MAX_ORDER:
            raise ParameterError(f"model: order {n} exceeds {MAX_ORDER}: the identified rig needs 6, and the exported "
                                 "C's memory per step grows with the order's square (an MPC's with the horizon too), "
                                 "past what a HIL target's stack holds")
        if self.A.shape != (n, n) or self.B.shape != (n,) or self.C.shape != (n,):
            raise ParameterError(f"model: A {self.A.shape}, B {self.B.shape}, C {self.C.shape} do not fit")
        if not np.all(np.isfinite(self.A)) or max(abs(np.linalg.eigvals(self.A))) >= 1.0:
            raise ParameterError("model: A must be finite and stable (all poles inside the unit circle)")
        for name in ("sample_time", "command0", "flow0"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"model.{name} = {v!r}: must be a finite number > 0")
        xp, fp = self.schedule_position, self.schedule_gain
        if xp.ndim != 1 or fp.ndim != 1:
            raise ParameterError("model: schedule_position_m and schedule_gain_m3_s_per_m must be flat lists")
        if fp.shape != xp.shape:
            raise ParameterError(f"model: schedule_position_m has {xp.size} values and schedule_gain_m3_s_per_m "
                                 f"{fp.size}; they must be two lists of one length")
        if not (np.all(np.isfinite(xp)) and np.all(np.isfinite(fp)) and np.all(np.diff(xp) > 0)):
            raise ParameterError("model: schedule_position_m must be finite and strictly increasing, and "
                                 "schedule_gain_m3_s_per_m finite")
        if fp.size and not np.all(fp * self.dc_gain > 0):
            raise ParameterError(f"model: schedule_gain_m3_s_per_m must be non-zero and of the sign of the DC gain "
                                 f"({self.dc_gain:.4g} (m^3/s)/m): a gain of the other sign would turn the MPC's "
                                 "prediction round, and 0 would freeze it")

    @property
    def order(self) -> int:
        """Number of states."""
        return int(self.A.shape[0])

    @property
    def dc_gain(self) -> float:
        """Steady-state gain [(m^3/s)/m]."""
        g = float(self.C @ self.steady_state(1.0) + self.D)
        return g * OUTPUT_SCALE / INPUT_SCALE

    def steady_state(self, du: float) -> np.ndarray:
        """Return the state at rest under the held input ``du`` (scaled units): x = (I - A)^-1 B du."""
        return np.linalg.solve(np.eye(self.order) - self.A, self.B * du)

    def gain_at(self, sleeve_position: float) -> float:
        """DC gain [(m^3/s)/m] at a sleeve position, interpolated in the schedule (its ends held)."""
        if self.schedule_position.size == 0:
            return self.dc_gain
        return float(np.interp(sleeve_position, self.schedule_position, self.schedule_gain))

    def frequency_response(self, f: np.ndarray) -> np.ndarray:
        """G(e^{j 2 pi f T}) in SI [(m^3/s)/m]."""
        z = np.exp(2j * math.pi * np.asarray(f, dtype=float) * self.sample_time)
        n = self.order
        # one batched solve of (z I - A) x = B for every z (the same LAPACK solve per z as one call each, a tenth
        # of the time: the tuners evaluate this thousands of times); C x as one dot product per z, as before
        lhs = z[:, None, None] * np.eye(n) - self.A
        x = np.linalg.solve(lhs, np.broadcast_to(np.asarray(self.B, dtype=complex)[:, None], (z.size, n, 1)))
        out = np.array([self.C @ xi + self.D for xi in x[..., 0]])
        return out * OUTPUT_SCALE / INPUT_SCALE

    def resampled(self, factor: int) -> LinearModel:
        """Return the model at ``factor`` times the sample time, input held, output the interval's mean.

        Exact lifting: x[k+m] = A^m x + (sum_i A^i) B du and mean y = (1/m) sum_j y[k+j].
        """
        m = int(factor)
        if m != factor or m < 1:
            raise ParameterError(f"resample factor = {factor!r}: must be an integer >= 1")
        n = self.order
        Ak, Bk = np.eye(n), np.zeros(n)  # A^j and sum_{i<j} A^i B
        Csum, Dsum = np.zeros(n), 0.0
        for _ in range(m):
            Csum += self.C @ Ak
            Dsum += self.C @ Bk + self.D
            Bk = self.A @ Bk + self.B
            Ak = self.A @ Ak
        return LinearModel(A=Ak, B=Bk, C=Csum / m, D=float(Dsum) / m, sample_time=m * self.sample_time,
                           command0=self.command0, flow0=self.flow0, load_pressure0=self.load_pressure0,
                           schedule_position=self.schedule_position, schedule_gain=self.schedule_gain)

    def to_tf(self) -> Any:
        """Return the model as a python-control discrete transfer function in SI (sleeve m -> flow m^3/s)."""
        import control

        sys = control.ss(self.A, self.B.reshape(-1, 1), self.C.reshape(1, -1), [[self.D]], self.sample_time)
        return control.ss2tf(sys) * (OUTPUT_SCALE / INPUT_SCALE)

    def to_dict(self) -> dict[str, Any]:
        """Plain data, SI at the edges, for controller files."""
        return {"A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(), "D": self.D,
                "sample_time_s": self.sample_time, "command0_m": self.command0, "flow0_m3_s": self.flow0,
                "load_pressure0_pa": self.load_pressure0,
                "schedule_position_m": self.schedule_position.tolist(),
                "schedule_gain_m3_s_per_m": self.schedule_gain.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "model") -> LinearModel:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(A=np.array(data["A"], dtype=float), B=np.array(data["B"], dtype=float),
                       C=np.array(data["C"], dtype=float), D=float(data["D"]),
                       sample_time=float(data["sample_time_s"]), command0=float(data["command0_m"]),
                       flow0=float(data["flow0_m3_s"]), load_pressure0=float(data["load_pressure0_pa"]),
                       schedule_position=np.array(data.get("schedule_position_m", []), dtype=float),
                       schedule_gain=np.array(data.get("schedule_gain_m3_s_per_m", []), dtype=float))
        except ParameterError as exc:  # the model's own check: its message says what is wrong
            raise ParameterError(f"{source}: {str(exc).removeprefix('model: ')}") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise ParameterError(f"{source}: not a linear model (missing or bad {exc})") from None


def balanced_realization(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Balanced state-space realization of a stable, proper discrete transfer function num(z)/den(z).

    The Gramians solve the discrete Lyapunov equations; the balancing transform is the square-root method.
    """
    from scipy.signal import tf2ss

    A, B, C, D = tf2ss(num, den)
    Wc = sla.solve_discrete_lyapunov(A, B @ B.T)
    Wo = sla.solve_discrete_lyapunov(A.T, C.T @ C)
    Lc = sla.cholesky(Wc + 1e-300 * np.eye(len(A)), lower=True)
    Lo = sla.cholesky(Wo + 1e-300 * np.eye(len(A)), lower=True)
    U, s, Vt = np.linalg.svd(Lo.T @ Lc)
    root = np.diag(s ** -0.5)
    T = Lc @ Vt.T @ root
    Ti = root @ U.T @ Lo.T
    return Ti @ A @ T, (Ti @ B).ravel(), (C @ T).ravel(), float(D.ravel()[0])


def load_linear_model(path: str | Path) -> LinearModel:
    """Read ``model.json`` (from ``pwmctl identify``) into a :class:`LinearModel`."""
    from pwmctl.output import read_json

    return linear_model_from_dict(read_json(path, "model"), str(path))


def linear_model_from_dict(data: Any, source: str = "model") -> LinearModel:
    """Build a :class:`LinearModel` from a model file's data (``operating_point`` and ``model.discrete``)."""
    path = source
    try:
        disc = data["model"]["discrete"]
        op = data["operating_point"]
        num = np.array(disc["num"], dtype=float) * (INPUT_SCALE / OUTPUT_SCALE)
        den = np.array(disc["den"], dtype=float)
        dt = float(disc["dt"])
        command0 = float(op["sleeve_position_mm"]) * MM
        half_diagonal = command0 / float(op["sleeve_factor"])
        needle = float(op["needle_valve_area_mm2"])
        rows = sorted((float(r["sleeve_factor"]) * half_diagonal, float(r["dc_gain_lpm_per_mm"]) * LPM / MM)
                      for r in data.get("gain_schedule", []) if abs(float(r["needle_area_mm2"]) - needle) < 1e-9)
        A, B, C, D = balanced_realization(num, den)
        return LinearModel(A=A, B=B, C=C, D=D, sample_time=dt, command0=command0,
                           flow0=float(op["load_flow_lpm"]) * LPM,
                           load_pressure0=float(op["load_pressure_bar"]) * 1e5,
                           schedule_position=np.array([r[0] for r in rows]),
                           schedule_gain=np.array([r[1] for r in rows]))
    except (KeyError, TypeError, ValueError, ZeroDivisionError, np.linalg.LinAlgError) as exc:
        raise ParameterError(f"{path}: not a pwmctl model file (missing or bad {exc})") from None
