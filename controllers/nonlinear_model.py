"""The nonlinear cycle-averaged plant: the valve's mean delivered flow as a table, with the servo and load line.

``pwmctl identify`` writes it into ``model.json`` (key ``nonlinear_model``) beside the linear models; the NMPC,
the nonlinear estimator and the physical-limit computation read it from there. Its parts:

- Valve. Eq. 3.22 averaged over a cycle: the mean flow q(x, P_A, n) the valve delivers through the check valve
  at a sleeve position x, a constant load-node pressure P_A and a pump speed n (the thesis model's periodic
  steady state), tabulated by :func:`pwmctl.identify.nonlinear.nonlinear_model` and interpolated by a cubic
  B-spline (casadi ``interpolant``), so that it has smooth first and second derivatives. The pump node's own
  time constant (microseconds with the bleed open) is inside the average.
- Sleeve servo. m dv/dt = sat(kp (xc - x) - kd v) - b v, with the actuator's force limit, as the full plant
  (:func:`pwmctl.rig.kernel.sleeve_accel`). The saturation is rounded over 1 % of the force limit, so that an
  optimizer sees a derivative. The end stops are left out (2000 N/mm against a 0.1 kg sleeve is a 700 Hz mode
  that a cycle-rate model cannot carry): the valve's table holds x at the ends of the stroke instead.
- Load line (:mod:`pwmctl.rig.kernel`). C_A(P_A) dP_A/dt = q - Q; I dQ/dt = P_A - P_B;
  C_B(P_B) dP_B/dt = Q - theta kn sqrt(P_B), the accumulators polytropic (p V^n = const). Without an end node,
  I dQ/dt = P_A - Q|Q|/(theta kn)^2. The output is the needle valve's flow, the load flow.

Signals are scaled for the solvers: the state z = [x (mm), v (0.1 m/s), P_A (bar), Q (L/min), P_B (bar)], the input
xc in mm, the parameters p = [theta (needle conductance over its nominal), n / n0 (pump speed over its nominal), d
(an offset added to the delivered flow [L/min]: what an estimator uses for the table's error and for a pump-speed
change it does not measure)]. A discrete step (:meth:`NonlinearModel.step_function`) is classical Runge-Kutta over
one sample with ``substeps`` sub-steps and the load flow's mean over the sample as a quadrature, as the loop reports
it. What it does not carry: the PWM's sampling of the sleeve at the closing edge (a delay of a few milliseconds, the
linear models' ``delay_s``), the flow ripple, and any change of the valve shaft's own speed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from pwmctl.params import BAR, LPM, MM, ParameterError

#: Scales of the state [x, v, P_A, Q, P_B] (SI per unit), of the input (m per unit).
STATE_SCALE = np.array([MM, 0.1, BAR, LPM, BAR])
STATE_NAMES = ("sleeve_position", "sleeve_velocity", "load_node_pressure", "line_flow", "end_node_pressure")
INPUT_SCALE = MM
N_STATE = 5
N_PARAM = 3  # needle conductance factor, pump speed ratio, delivered-flow offset [L/min]
#: Rounding of the force limit, as a fraction of it.
FORCE_ROUNDING = 0.01
#: Largest |h * lambda| of a Runge-Kutta sub-step on the model's fastest mode.
RK4_STEP = 0.5
#: Least pressure [bar] the square roots see.
PRESSURE_FLOOR = 1e-3
#: The reduced model's state (quasi-static line) and its servo sub-steps per sample.
N_REDUCED = 3
REDUCED_SUBSTEPS = 4


def _simpson_weights(m: int) -> list[float]:
    """Composite Simpson weights for the mean over m (even) equal sub-intervals, m + 1 points."""
    w = [1.0] + [4.0 if i % 2 else 2.0 for i in range(1, m)] + [1.0]
    return [v / (3.0 * m) for v in w]


def _positive(source: str, name: str, value: Any, *, zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{source}: nonlinear_model.{name} = {value!r}: must be a number") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not zero):
        raise ParameterError(f"{source}: nonlinear_model.{name} = {value!r}: must be a finite number "
                             f"{'>= 0' if zero else '> 0'}")
    return v


def _grid(source: str, name: str, value: Any, least: int) -> np.ndarray:
    try:
        g = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ParameterError(f"{source}: nonlinear_model.{name}: must be a list of numbers") from None
    if g.size < least or not np.all(np.isfinite(g)) or np.any(np.diff(g) <= 0):
        raise ParameterError(f"{source}: nonlinear_model.{name}: must be at least {least} finite numbers, "
                             f"strictly increasing (given {g.size})")
    return g


@dataclass(frozen=True, eq=False)
class NonlinearModel:
    """The nonlinear cycle-averaged plant (SI). See the module docstring.

    Attributes
    ----------
    sample_time
        The controller's sample, one PWM cycle [s].
    positions, pressures, speeds
        Grid of the delivered-flow table: sleeve position [m], load-node pressure [Pa], pump speed [rad/s]
        (one speed: the plant has no drive, and the table no speed axis).
    flow
        Mean delivered flow [m^3/s], shape (positions, pressures, speeds).
    mass, viscous_damping, servo_kp, servo_kd, force_limit, stroke
        The sleeve and its position loop (kg, N s/m, N/m, N s/m, N, m): as the full plant's constants.
    accumulator_volume, precharge_pressure, polytropic_exponent, line_compliance
        The load node: gas volume [m^3], precharge [Pa], exponent, the line's oil compliance [m^3/Pa].
    inertance
        The line's [kg/m^4].
    needle_gain
        Needle valve flow per sqrt(pressure) at the nominal opening [m^3/s/Pa^0.5]; ``needle_area`` [m^2].
    end_volume, end_precharge_pressure, end_compliance
        The node at the needle's end (0, 0, 0: none).
    command0, flow0, load_pressure0, pump_speed0
        The operating point the file was identified at.
    substeps
        Runge-Kutta sub-steps per sample.

    """

    sample_time: float
    positions: np.ndarray
    pressures: np.ndarray
    speeds: np.ndarray
    flow: np.ndarray
    mass: float
    viscous_damping: float
    servo_kp: float
    servo_kd: float
    force_limit: float
    stroke: float
    accumulator_volume: float
    precharge_pressure: float
    polytropic_exponent: float
    line_compliance: float
    inertance: float
    needle_gain: float
    needle_area: float
    end_volume: float
    end_precharge_pressure: float
    end_compliance: float
    command0: float
    flow0: float
    load_pressure0: float
    pump_speed0: float
    substeps: int

    def __post_init__(self) -> None:
        # A model built directly (or by dataclasses.replace) is checked as one read from a file is.
        if not isinstance(self.substeps, int) or isinstance(self.substeps, bool) or not 1 <= self.substeps <= 1000:
            raise ParameterError(f"nonlinear_model.substeps = {self.substeps!r}: must be an integer in [1, 1000]")
        grids = (np.asarray(self.positions).size, np.asarray(self.pressures).size, np.asarray(self.speeds).size)
        if np.shape(self.flow) != grids or not np.all(np.isfinite(self.flow)):
            raise ParameterError(f"nonlinear_model.delivered_flow: must be {grids[0]} x {grids[1]} x {grids[2]} "
                                 "finite numbers (its grids)")
        for name in ("sample_time", "mass", "servo_kp", "force_limit", "stroke", "polytropic_exponent",
                     "line_compliance", "inertance", "needle_gain", "needle_area", "pump_speed0"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ParameterError(f"nonlinear_model.{name} = {value!r}: must be a finite number > 0")

    @property
    def has_end_node(self) -> bool:
        """True when the needle valve's end of the line has its own node (accumulator or compliance)."""
        return self.end_volume > 0 or self.end_compliance > 0

    # -- the pieces as casadi expressions (scaled signals) ------------------------------------------------

    @staticmethod
    def _extended(axis: np.ndarray) -> np.ndarray:
        """``axis`` one grid step longer at each end."""
        return np.r_[2 * axis[0] - axis[1], axis, 2 * axis[-1] - axis[-2]]

    @cached_property
    def _table_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """The table's position [mm] and pressure [bar] axes, each one point longer at each end."""
        pressures = self._extended(self.pressures / BAR)
        # Kept positive: a table starting near 0 bar would extend below it (half its first pressure instead).
        pressures[0] = max(pressures[0], 0.5 * pressures[1])
        return self._extended(self.positions / MM), pressures

    @property
    def table_pressure_min(self) -> float:
        """The lowest pressure of the table's extended axis [Pa]: below it the table's flow is held (a kink)."""
        return float(self._table_axes[1][0]) * BAR

    @cached_property
    def _table(self) -> ca.Function:
        """The delivered-flow table as a cubic B-spline, its position and pressure axes one point longer each end.

        The added points continue the table linearly beyond its edges, so that the spline is smooth across them.
        Clipped at the edges instead, the flow's derivative jumped to 0 exactly where the sleeve rests at a stroke
        end: a sleeve state of 0 +- 1e-17 mm moved the gradient of the NMPC's Gauss-Newton QP by 5 % with the
        rounding (found by comparing the Python step with the C export's); likewise a load pressure at the
        table's lowest.
        """
        values = self.flow / LPM
        for axis, grid in enumerate(self._table_axes):
            # Linear in the axis from the first (last) two points, out to the added point.
            lo = (grid[1] - grid[0]) / (grid[2] - grid[1])
            hi = (grid[-1] - grid[-2]) / (grid[-2] - grid[-3])
            first = np.take(values, [0], axis) * (1 + lo) - np.take(values, [1], axis) * lo
            last = np.take(values, [-1], axis) * (1 + hi) - np.take(values, [-2], axis) * hi
            values = np.concatenate([first, values, last], axis=axis)
        axes = list(self._table_axes)
        if self.speeds.size > 1:
            axes.append(self.speeds / self.pump_speed0)
        else:
            values = values[:, :, 0]
        return ca.interpolant("delivered_flow", "bspline", axes, values.ravel(order="F"))

    def delivered_flow_expression(self, x_mm: Any, pa_bar: Any, speed_ratio: Any) -> Any:
        """Mean delivered flow [L/min] (casadi): the table; its arguments clipped into its axes.

        The position and pressure axes reach one grid step beyond the table's own (:attr:`_table`).
        """
        positions, pressures = self._table_axes
        x = ca.fmin(ca.fmax(x_mm, positions[0]), positions[-1])
        pa = ca.fmin(ca.fmax(pa_bar, max(pressures[0], PRESSURE_FLOOR)), pressures[-1])
        if self.speeds.size > 1:
            n = ca.fmin(ca.fmax(speed_ratio, self.speeds[0] / self.pump_speed0),
                        self.speeds[-1] / self.pump_speed0)
            return self._table(ca.vertcat(x, pa, n))
        return self._table(ca.vertcat(x, pa))

    @staticmethod
    def _gas_compliance(p: Any, v0: float, p0: float, n: float, c_fixed: float) -> Any:
        """dV/dP of a node [m^3/Pa] at p [Pa]: fixed compliance plus an accumulator above its precharge."""
        c = c_fixed
        if v0 > 0:
            gas = v0 / (n * p) * (p0 / p) ** (1.0 / n)
            c = c + ca.if_else(p > p0, gas, 0.0)
        return c

    def _soft_saturation(self, f: Any) -> Any:
        fm, eps = self.force_limit, FORCE_ROUNDING * self.force_limit
        return 0.5 * (ca.sqrt((f + fm) ** 2 + eps**2) - ca.sqrt((f - fm) ** 2 + eps**2))

    def rates(self, z: Any, u: Any, p: Any) -> tuple[Any, Any]:
        """Return dz/dt (scaled per second) and the load flow [L/min] at state z, command u [mm], parameters p."""
        x, v = z[0] * MM, z[1] * 0.1
        pa, q, pb = ca.fmax(z[2], PRESSURE_FLOOR) * BAR, z[3] * LPM, ca.fmax(z[4], PRESSURE_FLOOR) * BAR
        xc = u * MM
        force = self._soft_saturation(self.servo_kp * (xc - x) - self.servo_kd * v) - self.viscous_damping * v
        delivered = (self.delivered_flow_expression(z[0], z[2], p[1]) + p[2]) * LPM
        ca_node = self._gas_compliance(pa, self.accumulator_volume, self.precharge_pressure,
                                       self.polytropic_exponent, self.line_compliance)
        kn = p[0] * self.needle_gain
        if self.has_end_node:
            cb = self._gas_compliance(pb, self.end_volume, self.end_precharge_pressure, self.polytropic_exponent,
                                      self.end_compliance)
            load = kn * ca.sqrt(pb)
            dq = (pa - pb) / self.inertance
            dpb = (q - load) / cb
        else:
            load = q
            dq = (pa - q * ca.fabs(q) / kn**2) / self.inertance
            dpb = 0.0 * pb
        dz = ca.vertcat(v / MM, force / self.mass / 0.1, (delivered - q) / ca_node / BAR, dq / LPM, dpb / BAR)
        return dz, load / LPM

    @cached_property
    def step_function(self) -> ca.Function:
        """Return the discrete step as a casadi Function (z, u, p) -> (z next, mean load flow [L/min]); SX, RK4."""
        z = ca.SX.sym("z", N_STATE)
        u = ca.SX.sym("u")
        p = ca.SX.sym("p", N_PARAM)
        h = self.sample_time / self.substeps
        zk = z
        mean = 0.0
        for _ in range(self.substeps):
            k1, y1 = self.rates(zk, u, p)
            k2, y2 = self.rates(zk + 0.5 * h * k1, u, p)
            k3, y3 = self.rates(zk + 0.5 * h * k2, u, p)
            k4, y4 = self.rates(zk + h * k3, u, p)
            zk = zk + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            mean = mean + (y1 + 2 * y2 + 2 * y3 + y4) / (6.0 * self.substeps)
        return ca.Function("averaged_step", [z, u, p], [zk, mean], ["z", "u", "p"], ["z_next", "flow"])

    @cached_property
    def reduced_step_function(self) -> ca.Function:
        """Return the controllers' discrete step (zr, u, p) -> (zr next, mean load flow [L/min]); SX.

        The line taken as quasi-static (its inertance's mode, about 50 Hz on the rig, lies above the sample
        rate's Nyquist frequency): P_A = P_B = P, (C_A(P) + C_B(P)) dP/dt = q - theta kn sqrt(P), so the state is
        zr = [x (mm), v (0.1 m/s), P (bar)]. The servo runs ``REDUCED_SUBSTEPS`` RK4 sub-steps; the delivered
        flow is the Simpson mean over the sample (at its start, middle and end) at the sample's starting
        pressure, and the pressure takes one RK4 step with it. Three table look-ups a sample instead of
        4 x ``substeps``: each costs about 3 us with its derivative, which is what an NMPC's budget is spent on.
        """
        z = ca.SX.sym("z", N_REDUCED)
        u = ca.SX.sym("u")
        p = ca.SX.sym("p", N_PARAM)
        m = REDUCED_SUBSTEPS
        h = self.sample_time / m
        xc = u * MM

        def servo(x: Any, v: Any) -> tuple[Any, Any]:
            force = self._soft_saturation(self.servo_kp * (xc - x) - self.servo_kd * v) - self.viscous_damping * v
            return v, force / self.mass

        x, v = z[0] * MM, z[1] * 0.1
        xs = [x]
        for _ in range(m):
            k1x, k1v = servo(x, v)
            k2x, k2v = servo(x + 0.5 * h * k1x, v + 0.5 * h * k1v)
            k3x, k3v = servo(x + 0.5 * h * k2x, v + 0.5 * h * k2v)
            k4x, k4v = servo(x + h * k3x, v + h * k3v)
            x = x + h / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
            v = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
            xs.append(x)
        # Simpson over the sample's two halves: the table at the start, the middle and the end of the sample.
        weights = _simpson_weights(2)
        points = [xs[0], xs[m // 2], xs[m]]
        q_mean = (sum(w * self.delivered_flow_expression(xi / MM, z[2], p[1]) for w, xi in zip(weights, points))
                  + p[2]) * LPM
        kn = p[0] * self.needle_gain

        def pressure_rate(pb: Any) -> tuple[Any, Any]:
            pr = ca.fmax(pb, PRESSURE_FLOOR) * BAR
            c = self._gas_compliance(pr, self.accumulator_volume, self.precharge_pressure, self.polytropic_exponent,
                                     self.line_compliance)
            if self.has_end_node:
                c = c + self._gas_compliance(pr, self.end_volume, self.end_precharge_pressure,
                                             self.polytropic_exponent, self.end_compliance)
            load = kn * ca.sqrt(pr)
            return (q_mean - load) / c / BAR, load / LPM

        T = self.sample_time
        r1, y1 = pressure_rate(z[2])
        r2, y2 = pressure_rate(z[2] + 0.5 * T * r1)
        r3, y3 = pressure_rate(z[2] + 0.5 * T * r2)
        r4, y4 = pressure_rate(z[2] + T * r3)
        pressure = z[2] + T / 6.0 * (r1 + 2 * r2 + 2 * r3 + r4)
        flow = (y1 + 2 * y2 + 2 * y3 + y4) / 6.0
        z_next = ca.vertcat(x / MM, v / 0.1, pressure)
        return ca.Function("reduced_step", [z, u, p], [z_next, flow], ["z", "u", "p"], ["z_next", "flow"])

    def at_speed(self, speed_ratio: float = 1.0) -> NonlinearModel:
        """Return the model with a two-axis table: the slice of the table at a pump speed ratio on its grid.

        A two-axis B-spline costs about a quarter of a three-axis one (16 coefficients a look-up, not 64): what
        an NMPC that does not measure the pump speed uses (its conductance state takes a speed change).
        """
        if self.speeds.size == 1:
            return self
        ratios = self.speeds / self.pump_speed0
        i = int(np.argmin(np.abs(ratios - speed_ratio)))
        if abs(ratios[i] - speed_ratio) > 1e-9:
            grid = ", ".join(f"{r:g}" for r in ratios)
            raise ParameterError(f"speed ratio {speed_ratio:g}: not on the table's grid ({grid})")
        return dataclasses.replace(self, speeds=self.speeds[i:i + 1], flow=self.flow[:, :, i:i + 1],
                                   pump_speed0=float(self.speeds[i]))

    def reduce(self, z: np.ndarray) -> np.ndarray:
        """Return the reduced state [x, v, P] of a full state (P: the needle end's pressure, the load's)."""
        z = np.asarray(z, dtype=float)
        return np.array([z[0], z[1], z[4] if self.has_end_node else z[2]])

    # -- numerical use -------------------------------------------------------------------------------------

    def delivered_flow(self, sleeve_position: float, load_pressure: float, pump_speed: float | None = None
                       ) -> float:
        """Mean delivered flow [m^3/s] from the table (SI in and out)."""
        n = 1.0 if pump_speed is None else pump_speed / self.pump_speed0
        return float(self.delivered_flow_expression(sleeve_position / MM, load_pressure / BAR, n)) * LPM

    def needle_flow(self, pressure: float, needle_area: float | None = None) -> float:
        """Flow through the needle valve [m^3/s] at an inlet pressure [Pa]."""
        theta = 1.0 if needle_area is None else needle_area / self.needle_area
        return theta * self.needle_gain * math.sqrt(max(pressure, 0.0))

    def steady_state(self, command: float, *, needle_area: float | None = None, pump_speed: float | None = None
                     ) -> np.ndarray:
        """Scaled state z at rest at a sleeve command [m]: delivered flow = needle flow (Brent on P_A)."""
        from scipy.optimize import brentq

        theta = 1.0 if needle_area is None else needle_area / self.needle_area
        lo, hi = self.pressures[0], self.pressures[-1]

        def mismatch(pa: float) -> float:
            return self.delivered_flow(command, pa, pump_speed) - self.needle_flow(pa) * theta

        if mismatch(lo) <= 0:
            pa = lo
        elif mismatch(hi) >= 0:
            pa = hi
        else:
            pa = float(brentq(mismatch, lo, hi, xtol=1e-9 * hi))
        q = self.needle_flow(pa) * theta
        return np.array([command / MM, 0.0, pa / BAR, q / LPM, pa / BAR])

    def parameters(self, needle_area: float | None = None, pump_speed: float | None = None) -> np.ndarray:
        """Return the parameters p for a needle opening [m^2], a pump speed [rad/s] (None: nominal), d = 0."""
        theta = 1.0 if needle_area is None else needle_area / self.needle_area
        n = 1.0 if pump_speed is None else pump_speed / self.pump_speed0
        return np.array([theta, n, 0.0])

    def simulate(self, commands: np.ndarray, z0: np.ndarray, parameters: np.ndarray | None = None, *,
                 reduced: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Run sample by sample: command [m] held over each sample; per-sample parameters (n, 2) or one row.

        Returns the states after each sample (n, 5; scaled) and the mean load flow over each sample [m^3/s].
        ``reduced``: the controllers' model (:attr:`reduced_step_function`), from ``z0`` full or reduced.
        """
        u = np.asarray(commands, dtype=float).reshape(-1) / MM
        n = u.size
        if parameters is None:
            parameters = self.parameters()
        pp = np.broadcast_to(np.asarray(parameters, dtype=float), (n, N_PARAM))
        z0 = np.asarray(z0, dtype=float)
        if reduced and z0.size == N_STATE:
            z0 = self.reduce(z0)
        run = (self.reduced_step_function if reduced else self.step_function).mapaccum(n)
        z, y = run(z0, u.reshape(1, -1), pp.T)
        return np.array(z).T, np.array(y).ravel() * LPM

    # -- the file ------------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Return the ``nonlinear_model`` entry of ``model.json`` (units in the keys)."""
        return {
            "name": "nonlinear cycle-averaged (delivered-flow table, sleeve servo, load line)",
            "sample_time_s": self.sample_time,
            "sleeve_position_mm": list(self.positions / MM),
            "load_pressure_bar": list(self.pressures / BAR),
            "pump_speed_rpm": list(self.speeds * 60 / (2 * math.pi)),
            "delivered_flow_lpm": (self.flow / LPM).tolist(),
            "delivered_flow_layout": "[sleeve position][load pressure][pump speed]",
            "sleeve": {"mass_kg": self.mass, "viscous_damping_n_s_per_m": self.viscous_damping,
                       "servo_kp_n_per_m": self.servo_kp, "servo_kd_n_s_per_m": self.servo_kd,
                       "force_limit_n": self.force_limit, "stroke_mm": self.stroke / MM},
            "load": {"accumulator_volume_cc": self.accumulator_volume * 1e6,
                     "precharge_pressure_bar": self.precharge_pressure / BAR,
                     "polytropic_exponent": self.polytropic_exponent,
                     "line_compliance_mm3_per_bar": self.line_compliance * 1e9 * BAR,
                     "inertance_kg_per_m4": self.inertance,
                     "needle_gain_lpm_per_sqrt_bar": self.needle_gain * math.sqrt(BAR) / LPM,
                     "needle_valve_area_mm2": self.needle_area * 1e6,
                     "end_accumulator_volume_cc": self.end_volume * 1e6,
                     "end_precharge_pressure_bar": self.end_precharge_pressure / BAR,
                     "end_compliance_mm3_per_bar": self.end_compliance * 1e9 * BAR},
            "operating_point": {"sleeve_position_mm": self.command0 / MM, "load_flow_lpm": self.flow0 / LPM,
                                "load_pressure_bar": self.load_pressure0 / BAR,
                                "pump_speed_rpm": self.pump_speed0 * 60 / (2 * math.pi)},
            "substeps": self.substeps,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "model") -> NonlinearModel:
        """Build the model from :meth:`to_dict`'s data; every value is checked."""
        try:
            sleeve, load, op = data["sleeve"], data["load"], data["operating_point"]
            pos = _grid(source, "sleeve_position_mm", data["sleeve_position_mm"], 4) * MM
            prs = _grid(source, "load_pressure_bar", data["load_pressure_bar"], 4) * BAR
            spd = np.asarray(data["pump_speed_rpm"], dtype=float).reshape(-1) * (2 * math.pi / 60)
            if spd.size != 1:
                spd = _grid(source, "pump_speed_rpm", data["pump_speed_rpm"], 4) * (2 * math.pi / 60)
            flow = np.asarray(data["delivered_flow_lpm"], dtype=float) * LPM
            if flow.shape != (pos.size, prs.size, spd.size) or not np.all(np.isfinite(flow)) or np.any(flow < 0):
                raise ParameterError(f"{source}: nonlinear_model.delivered_flow_lpm: must be "
                                     f"{pos.size} x {prs.size} x {spd.size} finite numbers >= 0 (its grids)")
            substeps = data["substeps"]
            if not isinstance(substeps, int) or isinstance(substeps, bool) or not 1 <= substeps <= 1000:
                raise ParameterError(f"{source}: nonlinear_model.substeps = {substeps!r}: must be an integer in "
                                     "[1, 1000]")
            pos_ = lambda name, v, zero=False: _positive(source, name, v, zero=zero)  # noqa: E731
            return cls(
                sample_time=pos_("sample_time_s", data["sample_time_s"]), positions=pos, pressures=prs,
                speeds=spd, flow=flow,
                mass=pos_("sleeve.mass_kg", sleeve["mass_kg"]),
                viscous_damping=pos_("sleeve.viscous_damping_n_s_per_m", sleeve["viscous_damping_n_s_per_m"],
                                     True),
                servo_kp=pos_("sleeve.servo_kp_n_per_m", sleeve["servo_kp_n_per_m"]),
                servo_kd=pos_("sleeve.servo_kd_n_s_per_m", sleeve["servo_kd_n_s_per_m"], True),
                force_limit=pos_("sleeve.force_limit_n", sleeve["force_limit_n"]),
                stroke=pos_("sleeve.stroke_mm", sleeve["stroke_mm"]) * MM,
                accumulator_volume=pos_("load.accumulator_volume_cc", load["accumulator_volume_cc"], True) * 1e-6,
                precharge_pressure=pos_("load.precharge_pressure_bar", load["precharge_pressure_bar"], True) * BAR,
                polytropic_exponent=pos_("load.polytropic_exponent", load["polytropic_exponent"]),
                line_compliance=pos_("load.line_compliance_mm3_per_bar", load["line_compliance_mm3_per_bar"])
                * 1e-9 / BAR,
                inertance=pos_("load.inertance_kg_per_m4", load["inertance_kg_per_m4"]),
                needle_gain=pos_("load.needle_gain_lpm_per_sqrt_bar", load["needle_gain_lpm_per_sqrt_bar"])
                * LPM / math.sqrt(BAR),
                needle_area=pos_("load.needle_valve_area_mm2", load["needle_valve_area_mm2"]) * 1e-6,
                end_volume=pos_("load.end_accumulator_volume_cc", load["end_accumulator_volume_cc"], True) * 1e-6,
                end_precharge_pressure=pos_("load.end_precharge_pressure_bar", load["end_precharge_pressure_bar"],
                                            True) * BAR,
                end_compliance=pos_("load.end_compliance_mm3_per_bar", load["end_compliance_mm3_per_bar"], True)
                * 1e-9 / BAR,
                command0=pos_("operating_point.sleeve_position_mm", op["sleeve_position_mm"], True) * MM,
                flow0=pos_("operating_point.load_flow_lpm", op["load_flow_lpm"]) * LPM,
                load_pressure0=pos_("operating_point.load_pressure_bar", op["load_pressure_bar"]) * BAR,
                pump_speed0=pos_("operating_point.pump_speed_rpm", op["pump_speed_rpm"]) * (2 * math.pi / 60),
                substeps=substeps)
        except (KeyError, TypeError, ValueError) as exc:
            raise ParameterError(f"{source}: nonlinear_model is incomplete or malformed ({exc}); re-identify the "
                                 "plant with pwmctl identify") from None


def load_nonlinear_model(path: str | Path) -> NonlinearModel:
    """Read the ``nonlinear_model`` of a ``model.json``; a file without one gets an error that says what to do."""
    from pwmctl.output import read_json

    data = read_json(path, "model")
    if not isinstance(data, Mapping) or "nonlinear_model" not in data:
        raise ParameterError(f"{path}: has no nonlinear_model (written by pwmctl identify since issue 15): "
                             "identify the plant again with pwmctl identify to get one")
    return NonlinearModel.from_dict(data["nonlinear_model"], str(path))
