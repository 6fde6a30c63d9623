"""Nonlinear MPC on the reduced cycle-averaged model: one real-time iteration per PWM cycle, with its own EKF.

The prediction model is :attr:`controllers.nonlinear_model.NonlinearModel.reduced_step_function`: the sleeve
servo (force-limited) and the load pressure behind the valve's tabulated mean delivered flow, state
z = [x (mm), v (0.1 m/s), P (bar)], parameter theta (the needle's conductance over its nominal).

Estimator (extended Kalman filter, the state [z, theta, d, meter, l]). The flow passed to step k is the turbine
meter's sample at t_k: its first-order lag (time constant tau) driven by the mean load flow over the last
interval, when u[k-1] was held, so ``meter[k] = a meter[k-1] + (1 - a) y_mean[k-1]`` with a = exp(-Ts/tau) is a
state and the measurement is linear in it. theta is a random walk: a load change (the needle opening, a pump
speed change, the table's own error) is absorbed there, so the loop is offset-free: at rest the EKF's
innovation is zero, so the model's flow is the meter's, and the controller brings the model's flow to the
reference. The pump-pressure transducer, where it is fused (``pressure_variance`` > 0), reads the load pressure
P of the model less a drifting offset l (``z_press = P - l``): sampled at the cycle's start, with the bleed port
shut, the pump pressure is the load pressure plus the check valve's drop; the piezo transducer is AC-coupled, so
l follows its baseline's leak toward the cycle-mean pump pressure (see ``_ekf_matrices``), with a small walk.
The channel tells the EKF at once how the pressure moves, which the meter alone shows only through the valve's
weak dependence on it: a needle opening is the pressure falling while the flow rises. A missing flow sample
only predicts (HELD); a sample more than ``outlier_sigma`` standard deviations from the prediction is refused
(OUTLIER), on each channel alone. The filter starts at its steady-state covariance (the DARE at the
operating point), so the first sample moves the command no more than a later one would.

Controller (real-time iteration: one Gauss-Newton SQP step, warm-started from the last plan, shifted). With
the target command u_s (the model's static inverse: q(u_s, P_s) = r where theta kn sqrt(P_s) = r)::

    min  sum_{i<N} w_y (y_i - r)^2 + sum_{i<N} w_u (u_i - u_{i-1})^2 + (z_N - z_s)' P_f (z_N - z_s)
    s.t. stroke_min <= u_i <= stroke_max,  |u_i - u_{i-1}| <= rate_limit Ts,  u_{N-1} = u_s

y and z_N linearized about the plan's own trajectory. The terminal treatment: the input is at its target by
the end of the horizon, and P_f is the cost of the rest of the response with that input held (the discrete
Lyapunov equation of the last stage's linearization), so the horizon is in effect infinite (Rawlings and
Muske's construction for a stable plant). The QP (N - 1 variables) is solved by the dense dual active-set
solver (:mod:`controllers.qp`), exact and bounded. When it fails the step takes the last plan, shifted, and
flags FALLBACK. The command is clipped into the rate and stroke limits as a last guard on every path.

The state vector is the whole memory (the casadi functions are caches).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from functools import cached_property
from typing import Any, ClassVar

import casadi as ca
import numpy as np

from pwmctl.params import BAR, LPM, MM

from .base import (
    FALLBACK,
    HELD,
    OUTLIER,
    RATE_LIMITED,
    SATURATED,
    Block,
    ControllerError,
    check_keys,
    check_number,
    measurements,
    register,
)
from .compiled import buffered, compiled
from .kalman import PHYSICAL_FLOW_LIMIT, PHYSICAL_PRESSURE_LIMIT
from .mpc import MIN_MOVE_WEIGHT
from .nonlinear_model import N_REDUCED, NonlinearModel
from .qp import solve_dense_qp
from .riccati import refined_steady_covariance

#: The EKF's state: [x, v, P] of the model, theta, the delivered-flow offset d [L/min], the meter [L/min], the
#: pressure channel's offset l [bar] (inert, with no variance, when the channel is not fused). With
#: the meter alone theta and d are not both observable at rest (a steady shift of theta, P and d together leaves
#: the flow as it was): d is therefore not a random walk but decays (OFFSET_TIME_CONSTANT), and theta is what
#: makes the loop offset-free. d is what a pump-speed change looks like (the delivered flow falls at once, the
#: load flow follows through the accumulator); theta what a needle change looks like (the load flow jumps).
NX = 7
#: Correlation time of the offset d [s]: it hands a lasting change over to theta on this time scale. Measured on
#: the shipped scenarios (meter noise 0.1 L/min): 2 s left the pump-speed change 1.4 % off at the end, 20 s let
#: the offset's noise into the setpoint step (overshoot 6.4 %); 5 s, with d's rate at 0.2 (L/min)/s, keeps all
#: within 1 % and 5 %.
OFFSET_TIME_CONSTANT = 5.0
#: Bounds of the estimated needle conductance (over its nominal).
THETA_RANGE = (0.1, 10.0)
#: Process noise of the EKF per sample on [x (mm), v (0.1 m/s), P (bar)]: the model's error, not the plant's.
#: The pressure's is small on purpose: with the meter alone, P and theta are told apart only through the
#: valve's weak dependence on P, and 0.05 bar a sample let the pair drift (P 102 bar against the plant's 88,
#: theta 0.93), which misled the predictions after a load change.
STATE_NOISE = (0.02, 0.02, 0.002)
#: Samples on one side beyond the outlier gate that are taken as a load change, and the conductance's standard
#: deviation then (over its nominal): the needle 0.8 -> 1.0 mm^2 is a jump of 0.25.
OUTLIER_RUN = 2
THETA_JUMP = 0.3
#: The innovations' running average (weight per sample, level in standard deviations) that marks a slow change,
#: and the conductance's standard deviation it then adds. Zero-mean innovations keep the average's standard
#: deviation at sqrt(w / 2) = 0.22: a level of 1 is 4.5 of those.
DRIFT_WEIGHT = 0.1
DRIFT_LEVEL = 1.0
THETA_DRIFT = 0.03
#: Gauss-Newton iterations a step may take: one, the real-time iteration. More (while the plan moved by more than
#: SQP_TOLERANCE mm) changed no metric on the shipped NMPC scenarios and doubled the slowest step (6 -> 14 ms);
#: what one iteration needed was the line search below, not more iterations.
SQP_ITERATIONS = 1
SQP_TOLERANCE = 0.1
#: Halvings of a Gauss-Newton step that does not lower the nonlinear cost, before the step is dropped; a step no
#: larger than TRUSTED_STEP mm anywhere is taken without the search. Without the search, after a load change full
#: steps alternated for ten samples between two plans 6.7 mm apart (the table is flat at the stroke's ends, and a
#: linearization there sees no effect of the sleeve).
LINE_SEARCH_HALVINGS = 2
TRUSTED_STEP = 0.5
#: Squarings of the terminal cost's Lyapunov sum (2^10 samples), and the largest entry of A^(2^10) for which
#: the sum counts as converged (a mode of 0.9977 a sample leaves 0.095 of itself, 1 % of the squared sum; one of
#: 0.998 leaves 0.13 and gets no terminal weight, as does an unstable linearization).
LYAPUNOV_DOUBLINGS = 10
LYAPUNOV_REMAINDER = 0.1
#: The lowest load pressure the EKF keeps, over the table's lowest pressure. Half of it lies where the model is
#: smooth: above the model's own floor (1e-3 bar, below which its sqrt is cut) and below the table's edge, so that
#: an estimate resting on this floor is not on a kink. Resting at 1e-3 bar, the needle's sqrt there and the cut
#: made the EKF's covariance jump by a third with the rounding (found by the C export's comparison, on stress
#: inputs that drove the estimate down).
PRESSURE_FLOOR_RATIO = 0.5
#: The least fraction of the cycle the bleed port is shut (the delivered flow over the pump's) at which the
#: pump pressure sampled at the cycle's start is the load pressure: below it the sample may fall where the bleed
#: is open (about 0 bar), which the channel's model does not carry, and it is not used.
SAMPLED_SHUT_FRACTION = 0.15
#: The pressure channel's offset walk per sample [bar]: what the leak's model (_ekf_matrices) leaves out, the
#: check valve's drop moving with the flow and the mean pump pressure's error (3 % of ~40 bar, through the leak's
#: Ts/tau_h = 0.3 % a sample). The linear estimator, which has no leak model, walks 0.3 bar: here that let the
#: offset take 96 % of a pressure innovation (the load pressure and l nearly one variance, correlated 0.9).
PRESSURE_OFFSET_WALK_BAR = 0.02
#: The pressure channel's model error [bar], added to the transducer's own variance (pwmctl run does). At a
#: constant command the rig's sample at the cycle's start moved 15 bar in 0.1 s while the load pressure moved 2
#: (the line's ringing, and the bleed's edge near the sample at 5 L/min), which the reduced model does not carry.
#: On load-disturbance.toml (flow and pressure fused) 5 bar gave the load pressure's estimate an error of 2.7 bar
#: rms after the needle change, against 4.1 bar with the meter alone; 2 bar let that ringing into the
#: conductance (the recovery 2.6x the limit, against 2.3x with the meter alone).
PRESSURE_MODEL_STD_BAR = 5.0
#: Hewer iterations that refine the reset's Riccati solution to the filter's fixed point.
RICCATI_REFINEMENT = 6
#: Newton steps of the static inverse (the target command); 1e-9 mm after 8 on the rig's table.
INVERSE_ITERATIONS = 12
#: The proximal weight on the Gauss-Newton step [per mm^2], on the QP's diagonal (Levenberg-Marquardt). Where
#: the sleeve rests at a stroke end the outputs hardly depend on the plan's tail, and only the move weight held
#: it (the Hessian's least eigenvalue 2.4e-5 against the output's 0.25): a plan that rounding moved, and that the
#: next sample linearized about. Found by comparing the Python step with the C export's on stress inputs.
PROXIMAL_WEIGHT = 1e-3
#: Constraint changes the QP may take, per variable.
QP_ITERATIONS = 8
#: Tolerance [m] for reporting a limit as active.
ACTIVE_TOLERANCE = 1e-9
#: A command this close to a stroke end [m] is set to the end (the QP's rounding is 1e-14 m), where the move then
#: stays within the rate limit to RATE_SLACK of a step.
SNAP_TOLERANCE = 1e-12
RATE_SLACK = 1e-10

#: The state vector: [x, v, P, theta, d, meter, l], the covariance, the last and the target command, the plan,
#: then the tail below.
_COV = slice(NX, NX + NX * NX)
_LAST = NX + NX * NX
_TARGET = _LAST + 1
TAIL = ("reference_path_lpm", "innovation_average", "rejected_run", "pressure_run", "pressure_known")
_PLAN = slice(_TARGET + 1, -len(TAIL))  # plan0 .. plan{N-2}
_REFERENCE_PATH, _DRIFT, _RUN, _PRESSURE_RUN, _PRESSURE_KNOWN = range(-len(TAIL), 0)

_KEYS = ("horizon", "output_weight", "move_weight", "stroke_min", "stroke_max", "rate_limit", "flow_time_constant",
         "flow_variance", "conductance_rate", "disturbance_rate", "outlier_sigma", "reference_time_constant",
         "pressure_variance", "highpass_time_constant")
_REQUIRED = ("model", "stroke_min", "stroke_max", "rate_limit", "flow_time_constant", "flow_variance")


@register
class NMPCController(Block):
    """Nonlinear MPC with an EKF on the reduced averaged model; see the module docstring.

    Parameters
    ----------
    model
        The nonlinear averaged model (``model.json``'s ``nonlinear_model``); its sample time is the controller's.
    horizon
        Prediction horizon N [samples], at least 4.
    output_weight, move_weight
        w_y per (L/min)^2 and w_u per mm^2 of move; w_u at least MIN_MOVE_WEIGHT (1e-3) times w_y.
    stroke_min, stroke_max, rate_limit
        Command limits [m], [m/s].
    flow_time_constant, flow_variance
        The turbine meter's lag [s] and noise variance [(m^3/s)^2].
    conductance_rate
        The expected rate of change of the needle conductance, as a fraction of its nominal per second.
    disturbance_rate
        The expected rate of change of the delivered-flow offset d [(m^3/s)/s].
    outlier_sigma
        Innovation gate in standard deviations.
    reference_time_constant
        The reference path's time constant [s] (0: the reference itself over the whole horizon).
    pressure_variance
        The pump-pressure channel's variance [Pa^2]: the transducer's noise plus the channel's model error; 0 (the
        default) leaves the channel out.
    highpass_time_constant
        The transducer's charge-leakage time constant [s] (0: DC-coupled): the time constant of l's leak.

    """

    kind = "nmpc"
    #: Its linear view is a finite-difference linearization through a QP solved to 1e-10, and at a constant input
    #: its state still moves by parts in 1e8 over thousands of samples (measured: 5e-8 of the covariance in 2000,
    #: with the covariance started at the filter's own fixed point), as the loop it closes with its model comes
    #: to rest: it settles to 1e-7.
    settle_tolerance: ClassVar[float] = 1e-7
    #: The linear view (controllers/linear.py) perturbs these; not the covariance or the outlier counters.
    signal_states = ("x_mm", "v", "pressure_bar", "theta", "offset_lpm", "meter_lpm", "pressure_offset_bar",
                     "last_command", "target_command", "plan*")

    def __init__(self, model: NonlinearModel, *, horizon: int = 20, output_weight: float = 1.0,
                 move_weight: float = 0.002, stroke_min: float, stroke_max: float, rate_limit: float,
                 flow_time_constant: float, flow_variance: float, conductance_rate: float = 0.05,
                 disturbance_rate: float = 0.2 * LPM, outlier_sigma: float = 5.0,
                 reference_time_constant: float = 0.0, pressure_variance: float = 0.0,
                 highpass_time_constant: float = 0.0) -> None:
        k = self.kind
        if not isinstance(model, NonlinearModel):
            raise ControllerError(f"{k}.model: expected a NonlinearModel, got {type(model).__name__}")
        self.model = model
        self.horizon = int(check_number(k, "horizon", horizon, low=4, high=200, integer=True))
        self.output_weight = check_number(k, "output_weight", output_weight, low=0.0, low_open=True)
        # As the linear MPC's: a lighter move weight leaves the QP near-singular, and the plan then follows the
        # rounding (measured: output_weight 1e3 against 0.002, a third of a stress sequence's steps were decided
        # by it).
        self.move_weight = check_number(k, "move_weight", move_weight, low=MIN_MOVE_WEIGHT * self.output_weight)
        self.stroke_min = check_number(k, "stroke_min", stroke_min, low=0.0)
        self.stroke_max = check_number(k, "stroke_max", stroke_max, low=self.stroke_min, low_open=True,
                                       high=model.stroke * (1 + 1e-12))
        self.rate_limit = check_number(k, "rate_limit", rate_limit, low=0.0, low_open=True)
        self.flow_time_constant = check_number(k, "flow_time_constant", flow_time_constant, low=0.0)
        self.flow_variance = check_number(k, "flow_variance", flow_variance, low=0.0, low_open=True)
        self.conductance_rate = check_number(k, "conductance_rate", conductance_rate, low=0.0, low_open=True)
        self.disturbance_rate = check_number(k, "disturbance_rate", disturbance_rate, low=0.0, low_open=True)
        self.reference_time_constant = check_number(k, "reference_time_constant", reference_time_constant, low=0.0,
                                                    high=100.0)
        self.outlier_sigma = check_number(k, "outlier_sigma", outlier_sigma, low=1.0, low_open=True)
        # The pressure channel's variance: 0 or at least (1 mbar)^2 (a smaller one trusts the model's P to parts in
        # 1e5 of its level, which no averaged model is).
        self.pressure_variance = check_number(k, "pressure_variance", pressure_variance, low=0.0, high=(1e3 * BAR)**2)
        if 0.0 < self.pressure_variance < (1e-3 * BAR) ** 2:
            raise ControllerError(f"{k}.pressure_variance = {pressure_variance!r}: must be 0 (the channel not "
                                  f"fused) or at least {(1e-3 * BAR) ** 2:g} Pa^2 (1 mbar)")
        self.highpass_time_constant = check_number(k, "highpass_time_constant", highpass_time_constant, low=0.0,
                                                   high=1e6)
        super().__init__(model.sample_time)
        n = self.horizon
        self.state_names = tuple(["x_mm", "v", "pressure_bar", "theta", "offset_lpm", "meter_lpm",
                                  "pressure_offset_bar"]
                                 + [f"P{i}_{j}" for i in range(NX) for j in range(NX)]
                                 + ["last_command", "target_command"] + [f"plan{i}" for i in range(n - 1)]
                                 + list(TAIL))
        self.state = np.zeros(len(self.state_names))
        self._functions()
        # A block is always in a state it can step from (the export and a saved file check it): at rest at the
        # model's operating point until it is reset elsewhere.
        self.reset(model.command0, [model.flow0, math.nan])

    # -- casadi functions (caches) --------------------------------------------------------------------------

    def _functions(self) -> None:
        m = self.model.at_speed(1.0)
        F = m.reduced_step_function
        z = ca.SX.sym("z", N_REDUCED)
        u = ca.SX.sym("u")
        w = ca.SX.sym("w", 2)  # theta, d
        z_next, y = F(z, u, ca.vertcat(w[0], 1.0, w[1]))
        out = ca.vertcat(z_next, y)
        # Jacobians dense: the C export reads them as plain column-major arrays.
        stage = ca.Function("nmpc_stage", [z, u, w], [z_next, y, ca.densify(ca.jacobian(out, ca.vertcat(z, u)))])
        n = self.horizon
        #: The four functions a step calls, as casadi built them: the C export generates its code from these.
        self.functions = {
            "trajectory": stage.mapaccum("nmpc_trajectory", n),
            "simulation": ca.Function("nmpc_sim", [z, u, w], [z_next, y]).mapaccum("nmpc_simulation", n),
            "ekf": ca.Function("nmpc_ekf", [z, u, w], [z_next, y, ca.densify(ca.jacobian(out, ca.vertcat(z, w)))]),
        }
        # The functions a step calls, as machine code (controllers.compiled; the same numbers): in casadi's virtual
        # machine the trajectory took 0.35 ms, the EKF's model 0.17 ms and the static inverse 0.10 ms a call.
        # Each is called through its buffer (controllers.compiled.Buffered): a plain casadi call's conversions cost
        # about 70 us, as much as the static inverse's own work.
        self._trajectory = buffered(compiled(self.functions["trajectory"]))
        self._simulation = buffered(compiled(self.functions["simulation"]))
        self._ekf_step = buffered(compiled(self.functions["ekf"]))
        # The static inverse: x with q(x, P) = r, safeguarded Newton in a fixed number of steps (one call).
        pa = ca.SX.sym("pa")
        r = ca.SX.sym("r")
        lo, hi = ca.SX.sym("lo"), ca.SX.sym("hi")
        x = ca.SX.sym("x")
        q = m.delivered_flow_expression(x, pa, 1.0)
        q_of = ca.Function("q", [x, pa], [q, ca.jacobian(q, x)])
        a, b, xk = lo, hi, ca.fmin(ca.fmax(0.5 * (lo + hi), lo), hi)
        for _ in range(INVERSE_ITERATIONS):
            qk, dqk = q_of(xk, pa)
            a = ca.if_else(qk > r, xk, a)  # q falls as x rises: q(a) > r > q(b)
            b = ca.if_else(qk > r, b, xk)
            newton = xk - (qk - r) / ca.fmin(dqk, -1e-9)
            # The bracket is closed: at an exact root (q = r) b is x itself and Newton stays there. (Open, it
            # bisected away from the root and the rest of the iterations left up to 1e-3 mm of error, which the
            # C export's comparison found as a jump of the target under a change of 1e-14 in the estimate.)
            xk = ca.if_else(ca.logic_and(newton >= a, newton <= b), newton, 0.5 * (a + b))
        q_lo, _ = q_of(lo, pa)
        q_hi, _ = q_of(hi, pa)
        x_s = ca.if_else(r >= q_lo, lo, ca.if_else(r <= q_hi, hi, xk))
        self.functions["inverse"] = ca.Function("nmpc_inverse", [r, pa, lo, hi], [x_s])
        self._inverse = buffered(compiled(self.functions["inverse"]))

    # -- pieces ---------------------------------------------------------------------------------------------

    @property
    def pressure_floor(self) -> float:
        """The lowest load pressure the EKF keeps [bar] (PRESSURE_FLOOR_RATIO of the table's lowest)."""
        return PRESSURE_FLOOR_RATIO * self.model.table_pressure_min / BAR

    @property
    def _offset_pole(self) -> float:
        return math.exp(-self.sample_time / OFFSET_TIME_CONSTANT)

    @property
    def _meter_pole(self) -> float:
        return math.exp(-self.sample_time / self.flow_time_constant) if self.flow_time_constant > 0 else 0.0

    @property
    def fuses_pressure(self) -> bool:
        """Whether the EKF reads the pump-pressure transducer."""
        return self.pressure_variance > 0.0

    def _noise(self) -> np.ndarray:
        theta_std = self.conductance_rate * self.sample_time
        offset_std = self.disturbance_rate / LPM * self.sample_time
        return np.diag(np.r_[np.square(STATE_NOISE), theta_std**2, offset_std**2, (1e-3) ** 2,
                             self._pressure_offset_walk() ** 2])

    def _pressure_offset_walk(self) -> float:
        """Return the pressure channel's offset walk per sample [bar] (PRESSURE_OFFSET_WALK_BAR; 0 unfused)."""
        return PRESSURE_OFFSET_WALK_BAR if self.fuses_pressure else 0.0

    def _measurement_variance(self) -> float:
        return self.flow_variance / LPM**2

    def _pressure_variance(self) -> float:
        return self.pressure_variance / BAR**2

    @cached_property
    def pump_flow(self) -> float:
        """The pump's flow [L/min]: the table's largest delivered flow at the model's pressure (bleed always shut)."""
        m = self.model
        return max(m.delivered_flow(float(x), m.load_pressure0) for x in m.positions) / LPM

    @property
    def _highpass_pole(self) -> float:
        tau = self.highpass_time_constant
        return math.exp(-self.sample_time / tau) if self.fuses_pressure and tau > 0 else 1.0

    def _ekf_matrices(self, zr: np.ndarray, u_mm: float, theta: float, offset: float, level: float = 0.0
                      ) -> tuple[np.ndarray, float, float, np.ndarray]:
        """Return the model's prediction: z_next, the mean flow [L/min], the pressure offset l next, and F.

        The AC-coupled transducer's baseline follows the cycle-mean pump pressure with its leakage time constant.
        With the bleed open the pump pressure is about 0, shut it is the load pressure (plus the check valve's drop,
        left to l's walk), so the mean is P times the fraction of the cycle shut, which is the delivered flow over
        the pump's: l' = l + (1 - h)(P q / Q_p - l), h = exp(-Ts/tau_h). (Measured on the rig at rest, 3-7 L/min:
        the mean pump pressure is P q/Q_p to 3 %.)
        """
        z_next, y, jac = self._ekf_step(zr, u_mm, [theta, offset])
        a = self._meter_pole
        J = np.asarray(jac, dtype=float)  # d[z_next; y]/d[z; theta; d]
        y_mean = float(np.ravel(y)[0])
        Fm = np.eye(NX)
        Fm[:3, :5] = J[:3, :5]
        Fm[4, 4] = self._offset_pole
        Fm[5, :5] = (1 - a) * J[3, :5]
        Fm[5, 5] = a
        b = 1.0 - self._highpass_pole
        qp = self.pump_flow
        level_next = level + b * (zr[2] * y_mean / qp - level)
        Fm[6, :5] = b * zr[2] / qp * J[3, :5]
        Fm[6, 2] += b * y_mean / qp
        Fm[6, 6] = 1.0 - b
        return np.asarray(z_next, dtype=float).ravel(), y_mean, level_next, Fm

    def target_command(self, reference: float, theta: float, offset: float = 0.0) -> tuple[float, float]:
        """Return the command [m] whose rest flow is ``reference`` [m^3/s] at conductance ``theta``, and its pressure.

        The needle's law gives the pressure [Pa], the valve's table (monotone in x) plus the offset [L/min] the
        position: safeguarded Newton, ``INVERSE_ITERATIONS`` steps. A reference beyond reach gets the stroke's end.
        """
        m = self.model
        pb = (reference / (theta * m.needle_gain)) ** 2 / BAR
        x = float(np.ravel(self._inverse(reference / LPM - offset, pb, self.stroke_min / MM,
                                         self.stroke_max / MM))[0])
        # In metres within the stroke: mm and back can round a stroke end outwards (0.009 m -> 0.009000000000000001).
        return min(max(x * MM, self.stroke_min), self.stroke_max), pb * BAR

    # -- the Block interface --------------------------------------------------------------------------------

    def reset(self, command: float, y: Any) -> None:
        """Put the EKF at rest at ``command`` with the conductance that passes the measured flow; plan held."""
        y = measurements(y)
        m = self.model
        x = min(max(float(command), self.stroke_min), self.stroke_max)
        # A sample no meter could give is missing here as in the step.
        usable = math.isfinite(y[0]) and abs(y[0]) <= PHYSICAL_FLOW_LIMIT
        flow = float(y[0]) if usable else m.delivered_flow(x, m.load_pressure0)
        # The pressure at which the valve delivers the measured flow at this command; the needle's conductance
        # that passes it there.
        lo, hi = m.pressures[0], m.pressures[-1]
        from scipy.optimize import brentq

        def excess(pa: float) -> float:
            return m.delivered_flow(x, pa) - flow

        if excess(lo) <= 0 or excess(hi) >= 0:
            pressure = m.load_pressure0
        else:
            pressure = float(brentq(excess, lo, hi, xtol=1e-6 * hi))
        theta = min(max(flow / (m.needle_gain * math.sqrt(pressure)), THETA_RANGE[0]), THETA_RANGE[1])
        s = np.zeros(len(self.state_names))
        # The pressure channel's offset from its first sample (here, or in the first step that has one), so that an
        # AC-coupled transducer (reading about 0) and a DC-coupled one (the absolute pressure) are both right.
        zp = float(y[1]) / BAR
        known = self.fuses_pressure and math.isfinite(zp) and abs(y[1]) <= PHYSICAL_PRESSURE_LIMIT
        s[:NX] = [x / MM, 0.0, pressure / BAR, theta, 0.0, flow / LPM, pressure / BAR - zp if known else 0.0]
        s[_COV] = self._steady_covariance(s[:3], x / MM, theta).ravel()
        s[_PRESSURE_KNOWN] = 1.0 if known else 0.0
        s[_LAST] = x
        s[_TARGET] = x
        s[_PLAN] = x
        s[_REFERENCE_PATH] = flow / LPM
        self.state = s
        # One evaluation of each function now: their first call allocates, and would count in the first step.
        u_flat = np.full((1, self.horizon), x / MM)
        w_flat = np.tile([[theta], [0.0]], (1, self.horizon))  # d = 0 at rest
        self._trajectory(s[:3], u_flat, w_flat)
        self._simulation(s[:3], u_flat, w_flat)
        self.status = 0
        self.info = {}

    def _steady_covariance(self, zr: np.ndarray, u_mm: float, theta: float) -> np.ndarray:
        """Return the a posteriori covariance of the steady-state filter at rest at (zr, u_mm, theta).

        The DARE of the filter at this point (a priori) over the channels it reads, refined to the step's own fixed
        point, then one update. Without the pressure channel its offset l is left out (it acts on nothing, and
        keeps a variance of 0).
        """
        _, _, _, Fm = self._ekf_matrices(zr, u_mm, theta, 0.0)
        keep = NX if self.fuses_pressure else NX - 1
        H = np.zeros((2, NX))
        H[0, 5] = 1.0
        H[1, 2], H[1, 6] = 1.0, -1.0
        R = np.diag([self._measurement_variance(), self._pressure_variance()])
        F, Q = Fm[:keep, :keep], self._noise()[:keep, :keep]
        H, R = (H[:, :keep], R) if self.fuses_pressure else (H[:1, :keep], R[:1, :1])
        post = refined_steady_covariance(F, H, Q, R, RICCATI_REFINEMENT)
        out = np.zeros((NX, NX))
        out[:keep, :keep] = 0.5 * (post + post.T)
        return out

    @property
    def last_command(self) -> float:
        """Return the command issued last [m]."""
        return float(self.state[_LAST])

    @np.errstate(over="ignore", invalid="ignore")  # an overflow is caught: the filter keeps its last estimate
    def step(self, u: float, y: Any) -> float:
        """Take the reference [m^3/s] and the measurements; return the sleeve command [m].

        A reference that is not a number holds the last command (HELD) while the EKF goes on; one outside
        [0, PHYSICAL_FLOW_LIMIT] is taken at that bound. A flow sample outside +-PHYSICAL_FLOW_LIMIT is missing.
        """
        started = time.perf_counter()
        reference = float(u)
        y = measurements(y)
        s = self.state
        status = 0
        u_last = s[_LAST]
        zr, theta, offset, meter = s[:3].copy(), float(s[3]), float(s[4]), float(s[5])
        P = s[_COV].reshape(NX, NX)
        # 1. EKF: predict over the last interval, then correct with the meter's sample, then the pressure's.
        z_pred, y_mean, level, Fm = self._ekf_matrices(zr, u_last / MM, theta, offset, float(s[6]))
        a = self._meter_pole
        xh = np.r_[z_pred, theta, self._offset_pole * offset, a * meter + (1 - a) * y_mean, level]
        P = Fm @ P @ Fm.T + self._noise()
        flow = y[0]
        run = float(s[_RUN])
        drift = float(s[_DRIFT])
        if math.isfinite(flow) and abs(flow) <= PHYSICAL_FLOW_LIMIT and P[5, 5] >= 0.0:
            S = P[5, 5] + self._measurement_variance()
            innovation = flow / LPM - xh[5]
            if abs(innovation) > self.outlier_sigma * math.sqrt(S):
                # One sample off is an outlier; the same side OUTLIER_RUN times running is the load changing:
                # open the conductance's variance and take the sample.
                side = 1.0 if innovation > 0 else -1.0
                run = run + side if run * side > 0 else side
                if abs(run) >= OUTLIER_RUN:
                    # The jump happened over the last interval: its variance enters before the prediction, so
                    # that it reaches the meter's row (the gain depends on theta's covariance with the meter).
                    P += np.outer(Fm[:, 3], Fm[:, 3]) * THETA_JUMP**2
                    S = P[5, 5] + self._measurement_variance()
                    run = 0.0
                else:
                    status |= OUTLIER
            else:
                run = 0.0
                # A slow change (a pump speed, the table's error elsewhere) keeps the innovations on one side
                # inside the gate: their normalized average, past DRIFT_LEVEL, opens theta's variance a little.
                drift += DRIFT_WEIGHT * (innovation / math.sqrt(S) - drift)
                if abs(drift) > DRIFT_LEVEL:
                    P += np.outer(Fm[:, 3], Fm[:, 3]) * THETA_DRIFT**2
                    S = P[5, 5] + self._measurement_variance()
                    drift = 0.0
            if not status & OUTLIER:
                xh, P = _joseph(xh, P, P[:, 5] / S, innovation, self._measurement_variance(), 5)
        else:
            status |= HELD
        pressure_run, known = float(s[_PRESSURE_RUN]), float(s[_PRESSURE_KNOWN])
        zp = y[1] / BAR
        shut = y_mean / self.pump_flow >= SAMPLED_SHUT_FRACTION
        if self.fuses_pressure and shut and math.isfinite(zp) and abs(y[1]) <= PHYSICAL_PRESSURE_LIMIT:
            if not known:  # the first sample sets the offset; it carries no news of the pressure yet
                xh[6] = xh[2] - zp
                known = 1.0
            else:
                xh, P, pressure_run, rejected = self._pressure_update(xh, P, zp, pressure_run)
                if rejected:
                    status |= OUTLIER
        xh[3] = min(max(xh[3], THETA_RANGE[0]), THETA_RANGE[1])
        xh[2] = max(xh[2], self.pressure_floor)
        P = 0.5 * (P + P.T)
        if not (np.all(np.isfinite(xh)) and np.all(np.isfinite(P))):  # never a poisoned filter: keep the last
            xh, P = s[:NX].copy(), s[_COV].reshape(NX, NX).copy()
            status |= HELD
        new = s.copy()
        new[:NX] = xh
        new[_COV] = P.ravel()
        new[_DRIFT] = drift
        new[_RUN] = run
        new[_PRESSURE_RUN] = pressure_run
        new[_PRESSURE_KNOWN] = known
        if not math.isfinite(reference):  # no reference: the estimate goes on, the command and the plan hold
            self.state = new
            self.status = status | HELD
            self.info = {"estimate": float(xh[5]) * LPM, "theta": float(xh[3]), "offset": float(xh[4]) * LPM,
                         "load_pressure": float(xh[2]) * BAR, "target_command": float(s[_TARGET]),
                         "solve_time_s": time.perf_counter() - started}
            return float(u_last)
        reference = min(max(reference, 0.0), PHYSICAL_FLOW_LIMIT)
        # 2. The target and the plan to linearize about.
        u_s, p_s = self.target_command(reference, xh[3], xh[4])
        n = self.horizon
        plan = np.r_[s[_PLAN][1:], u_s]  # the last plan, shifted; its end at the new target
        plan = np.clip(plan, self.stroke_min, self.stroke_max)
        u_nom = np.r_[plan[:n - 1], u_s] / MM
        z_s = np.array([u_s / MM, 0.0, p_s / BAR])
        # The reference path: a first-order approach to the reference from where the path was (none with a time
        # constant of 0), over the horizon.
        r_lpm = reference / LPM
        a_r = math.exp(-self.sample_time / self.reference_time_constant) if self.reference_time_constant > 0 else 0.0
        path_start = float(s[_REFERENCE_PATH])
        path = r_lpm + (path_start - r_lpm) * a_r ** np.arange(1, n + 1)
        w = np.array([xh[3], xh[4]])
        solved = None
        for _ in range(SQP_ITERATIONS):
            solved = self._solve(xh[:3], w, u_nom, u_last / MM, path, z_s)
            if solved is None:
                break
            moved = np.max(np.abs(solved - u_nom[:n - 1]))
            u_nom = np.r_[solved, u_s / MM]
            if moved <= SQP_TOLERANCE:
                break
        if solved is None:
            status |= FALLBACK
            plan_free = np.r_[s[_PLAN][1:], u_s][:n - 1]
        else:
            plan_free = np.clip(solved * MM, self.stroke_min, self.stroke_max)  # mm to m may round a stroke end out
        cmd = float(plan_free[0])
        step_max = self.rate_limit * self.sample_time
        guarded = min(max(cmd, u_last - step_max, self.stroke_min), u_last + step_max, self.stroke_max)
        if abs(guarded - u_last) >= step_max * (1 - 1e-9) - min(ACTIVE_TOLERANCE, 0.5 * step_max):
            status |= RATE_LIMITED
        # A command within SNAP_TOLERANCE of a stroke end is that end: the QP leaves rounding there (parts in 1e14
        # of a metre) that would otherwise reach the valve, and make a command of "0" depend on the arithmetic.
        # The snap keeps the rate limit to 1e-10 of a step (the rounding's excess when the move was rate-limited).
        rate_room = step_max * (1 + RATE_SLACK)
        if guarded <= self.stroke_min + ACTIVE_TOLERANCE:
            if guarded <= self.stroke_min + SNAP_TOLERANCE and abs(self.stroke_min - u_last) <= rate_room:
                guarded = self.stroke_min
            status |= SATURATED
        elif guarded >= self.stroke_max - ACTIVE_TOLERANCE:
            if guarded >= self.stroke_max - SNAP_TOLERANCE and abs(self.stroke_max - u_last) <= rate_room:
                guarded = self.stroke_max
            status |= SATURATED
        new[_LAST] = guarded
        new[_TARGET] = u_s
        new[_PLAN] = np.r_[plan_free[1:], u_s] if plan_free.size > 1 else u_s
        new[_REFERENCE_PATH] = path[0]
        self.state = new
        self.status = status
        self.info = {"estimate": float(xh[5]) * LPM, "theta": float(xh[3]), "offset": float(xh[4]) * LPM,
                     "load_pressure": float(xh[2]) * BAR, "target_command": u_s,
                     "solve_time_s": time.perf_counter() - started}
        return guarded

    def _pressure_update(self, xh: np.ndarray, P: np.ndarray, zp: float, run: float
                         ) -> tuple[np.ndarray, np.ndarray, float, bool]:
        """Correct with the pressure sample ``zp`` [bar] (z = P - l): the gate and its run, then Joseph form.

        Returns the estimate, its covariance, the signed run of samples beyond the gate, and whether this sample
        was refused. One sample beyond the gate is an outlier; OUTLIER_RUN of them on one side are taken. Unlike
        the meter's, they do not open the conductance's variance: on the rig such runs were the line ringing
        against the sample more often than a load change (the meter sees a needle change within two samples).
        """
        rp = self._pressure_variance()
        S = P[2, 2] - 2.0 * P[2, 6] + P[6, 6] + rp
        innovation = zp - (xh[2] - xh[6])
        if not S > 0.0:  # a covariance no step leaves (not positive there): the sample is not used
            return xh, P, run, True
        if abs(innovation) > self.outlier_sigma * math.sqrt(S):
            side = 1.0 if innovation > 0 else -1.0
            run = run + side if run * side > 0 else side
            if abs(run) < OUTLIER_RUN:
                return xh, P, run, True
        xh, P = _joseph(xh, P, (P[:, 2] - P[:, 6]) / S, innovation, rp, 2, 6)
        return xh, P, 0.0, False

    def _cost(self, z0: np.ndarray, w: np.ndarray, u_all: np.ndarray, u_last: float, r: float, z_s: np.ndarray,
              Pf: np.ndarray) -> float:
        """Return the problem's cost on the nonlinear model for a whole plan ``u_all`` (mm, N values)."""
        Z, Y = self._simulation(z0, u_all.reshape(1, -1), np.tile(np.reshape(w, (2, 1)), (1, self.horizon)))
        Y = np.asarray(Y, dtype=float).ravel()
        eN = np.asarray(Z, dtype=float)[:, -1] - z_s
        moves = np.diff(np.r_[u_last, u_all])
        return float(self.output_weight * np.sum((Y - r) ** 2) + self.move_weight * np.sum(moves**2)
                     + eN @ Pf @ eN)

    def _solve(self, z0: np.ndarray, w: np.ndarray, u_nom: np.ndarray, u_last: float, r: float,
               z_s: np.ndarray) -> np.ndarray | None:
        """One Gauss-Newton step of the condensed QP about ``u_nom`` (mm), with a backtracking line search.

        Returns the free plan (N - 1 values, mm), or None when the QP fails. The step is halved (up to twice)
        until the nonlinear cost falls: at a stroke end the table is flat, the linearization there sees no
        effect of the sleeve, and full steps alternated between the two ends of the stroke.
        """
        n, nz = self.horizon, N_REDUCED
        nf = n - 1
        Z, Y, J = self._trajectory(z0, u_nom.reshape(1, -1), np.tile(np.reshape(w, (2, 1)), (1, n)))
        Z = np.asarray(Z, dtype=float)
        Y = np.asarray(Y, dtype=float).ravel()
        J = np.asarray(J, dtype=float).reshape(nz + 1, n, nz + 1).transpose(1, 0, 2)  # stage, row, column
        A, B, C, D = J[:, :nz, :nz], J[:, :nz, nz], J[:, nz, :nz], J[:, nz, nz]
        # Sensitivities of the outputs and of the final state to the free commands (condensing).
        Gy = np.zeros((n, nf))
        M = np.zeros((nz, nf))
        for i in range(n):
            Gy[i] = C[i] @ M
            M = A[i] @ M
            if i < nf:
                Gy[i, i] += D[i]
                M[:, i] += B[i]
        Pf = self._terminal_cost(A[-1], C[-1])
        Dm = np.eye(n) - np.eye(n, k=-1)
        Df = Dm[:, :nf]
        moves_nom = Dm @ u_nom
        moves_nom[0] -= u_last
        wy, wu = self.output_weight, self.move_weight
        eN = Z[:, -1] - z_s
        H = 2 * (wy * Gy.T @ Gy + wu * Df.T @ Df + M.T @ Pf @ M)
        g = 2 * (wy * Gy.T @ (Y - r) + wu * Df.T @ moves_nom + M.T @ Pf @ eN)
        base = wy * np.sum((Y - r) ** 2) + wu * np.sum(moves_nom**2) + eN @ Pf @ eN
        lo, hi = self.stroke_min / MM, self.stroke_max / MM
        rate = self.rate_limit * self.sample_time / MM
        free = u_nom[:nf]
        sol = solve_dense_qp(0.5 * (H + H.T) + PROXIMAL_WEIGHT * np.eye(nf), g, Df, lo - free, hi - free,
                             -rate - moves_nom, rate - moves_nom, QP_ITERATIONS * nf)
        if not sol["success"] or not np.all(np.isfinite(sol["x"])):
            return None
        step = sol["x"]
        if np.max(np.abs(step)) <= TRUSTED_STEP:  # a small step: the linearization holds, no search
            return self._feasible(free + step, u_last)
        for _ in range(LINE_SEARCH_HALVINGS + 1):
            trial = np.r_[self._feasible(free + step, u_last), u_nom[-1]]
            if self._cost(z0, w, trial, u_last, r, z_s, Pf) < base:
                return trial[:nf]
            step = 0.5 * step
        return self._feasible(free.copy(), u_last)

    def _terminal_cost(self, a: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Return the terminal weight: the output's squared deviation over the rest of the response, input held.

        P = w_y sum_k (A^k)' c'c A^k of the last stage, by doubling (its slowest mode, the load node, is about
        0.99 a sample on the rig: 2^10 samples leave 1e-5 of it). Where A^(2^10) is not below
        LYAPUNOV_REMAINDER everywhere (a mode at or beyond 1 after a bad linearization), or anything overflows,
        the sum has not converged and the weight is zero. (The test needs no eigenvalues: the C computes it alike.)
        """
        Pf = np.outer(c, c)
        Ak = np.array(a, dtype=float)
        with np.errstate(over="ignore", invalid="ignore"):
            for _ in range(LYAPUNOV_DOUBLINGS):
                Pf = Pf + Ak.T @ Pf @ Ak
                Ak = Ak @ Ak
        if np.all(np.isfinite(Pf)) and np.all(np.isfinite(Ak)) and np.max(np.abs(Ak)) <= LYAPUNOV_REMAINDER:
            return self.output_weight * Pf
        return np.zeros_like(Pf)

    def _feasible(self, plan: np.ndarray, u_last: float) -> np.ndarray:
        """Return ``plan`` (mm) inside the stroke and the rate limit from ``u_last``, entry by entry.

        The QP's own answer already is, to its tolerance; a halved step or the shifted plan need not be (the
        nominal plan starts from a command the last guard may have clipped), and the plan is the next
        linearization's start.
        """
        lo, hi = self.stroke_min / MM, self.stroke_max / MM
        rate = self.rate_limit * self.sample_time / MM
        out = np.empty_like(plan)
        previous = u_last
        for i, value in enumerate(plan):
            previous = out[i] = min(max(value, previous - rate, lo), previous + rate, hi)
        return out

    # -- the file -------------------------------------------------------------------------------------------

    def params(self) -> dict[str, Any]:
        """Return the parameters, the model's table included (SI)."""
        return {"model": self.model.to_dict(), "horizon": self.horizon, "output_weight": self.output_weight,
                "move_weight": self.move_weight, "stroke_min": self.stroke_min, "stroke_max": self.stroke_max,
                "rate_limit": self.rate_limit, "flow_time_constant": self.flow_time_constant,
                "flow_variance": self.flow_variance, "conductance_rate": self.conductance_rate,
                "disturbance_rate": self.disturbance_rate, "reference_time_constant": self.reference_time_constant,
                "outlier_sigma": self.outlier_sigma, "pressure_variance": self.pressure_variance,
                "highpass_time_constant": self.highpass_time_constant}

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> NMPCController:
        """Build the controller from :meth:`params`; every value is checked."""
        check_keys(cls.kind, params, set(_KEYS) | {"model"}, set(_REQUIRED))
        model = NonlinearModel.from_dict(params["model"], f"{cls.kind}.model")
        return cls(model, **{k: params[k] for k in _KEYS if k in params})

    def check_state(self, state: np.ndarray) -> None:
        """Refuse a state the step cannot reach: see :func:`state_problem`."""
        self.check_in_stroke(state, "last_command", self.stroke_min, self.stroke_max)
        problem = self.state_problem(state)
        if problem:
            raise ControllerError(f"{self.kind}.state.{problem}")

    def state_problem(self, state: np.ndarray) -> str:
        """Return what is wrong with ``state`` (a name, its value and what is allowed), or "" when nothing is.

        What the step keeps: finite values; the commands, the target and the plan within the stroke; the
        conductance in THETA_RANGE; the pressure at least :attr:`pressure_floor`; the covariance's diagonal at least 0;
        the outlier runs whole numbers below OUTLIER_RUN in size; the innovations' average at most DRIFT_LEVEL;
        pressure_known 0 or 1.
        """
        names = self.state_names
        lo, hi = self.stroke_min, self.stroke_max
        for name, value in zip(names, np.asarray(state, dtype=float)):
            if not math.isfinite(value):
                return f"{name} = {value!r}: must be finite"
        checks = [("theta", *THETA_RANGE), ("pressure_bar", self.pressure_floor, math.inf),
                  ("last_command", lo, hi), ("target_command", lo, hi),
                  ("innovation_average", -DRIFT_LEVEL, DRIFT_LEVEL),
                  ("rejected_run", -(OUTLIER_RUN - 1), OUTLIER_RUN - 1),
                  ("pressure_run", -(OUTLIER_RUN - 1), OUTLIER_RUN - 1), ("pressure_known", 0.0, 1.0)]
        checks += [(f"plan{i}", lo, hi) for i in range(self.horizon - 1)]
        checks += [(f"P{i}_{i}", 0.0, math.inf) for i in range(NX)]
        for name, low, high in checks:
            value = float(state[names.index(name)])
            if not low <= value <= high:
                return f"{name} = {value!r}: must be within [{low!r}, {high!r}]"
        for name in ("rejected_run", "pressure_run", "pressure_known"):
            run = float(state[names.index(name)])
            if run != math.floor(run):
                return f"{name} = {run!r}: must be a whole number"
        return ""


def _joseph(xh: np.ndarray, P: np.ndarray, K: np.ndarray, innovation: float, r: float, a: int, b: int = -1
            ) -> tuple[np.ndarray, np.ndarray]:
    """Return the update with gain K of a scalar measurement h'x, h = e_a (- e_b where b >= 0): Joseph form.

    The C export writes the same (``c_nmpc``'s ``joseph``), column for column.
    """
    IKH = np.eye(NX)
    IKH[:, a] -= K
    if b >= 0:
        IKH[:, b] += K
    return xh + K * innovation, IKH @ P @ IKH.T + np.outer(K, K) * r
