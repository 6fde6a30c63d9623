"""Linear offset-free MPC on the identified model, one small condensed QP per PWM cycle (casadi ``qrqp``).

Signals are those of :mod:`.model`: du = (u - command0)/INPUT_SCALE [mm], dy = (y - flow0)/OUTPUT_SCALE
[L/min]. The prediction model carries an integrating output disturbance d::

    x[k+1] = A x[k] + alpha B du[k],   dy[k] = C x[k] + alpha D du[k] + d[k],   d[k+1] = d[k]

with alpha = model.gain_at(u_prev)/model.dc_gain when ``gain_schedule`` is on, else 1.

Timing: the flow passed to step k is the mean over the previous interval, when u[k-1] was held. Step k

1. corrects x_hat[k-1], d_hat with that flow against C x_hat[k-1] + alpha D du[k-1] + d_hat (steady-state
   Kalman gain; a missing flow, or one more than MAX_INNOVATION from the prediction, skips the correction and
   sets HELD);
2. predicts x_hat[k] = A x_hat[k-1] + alpha B du[k-1];
3. solves, for the positions p_i = u[k+i] - u[k-1], i < Nu (u held after the control horizon Nu)::

       min  sum_{i<N} q (y_hat[k+i] - r)^2 + sum_{i<Nu} rw (p_i - p_{i-1})^2        (p_{-1} = 0)
       s.t. stroke_min <= u[k-1] + p_i <= stroke_max,   |p_i - p_{i-1}| <= rate_limit*Ts

   and applies u[k] = u[k-1] + p_0. The plan it keeps is the moves p_i - p_{i-1}.

   In positions the stroke limits are simple bounds and the rate limits general constraints. Written in moves
   (the stroke a cumulative sum), qrqp cycled on singular steps at the stroke limits until ``max_iter``: 4 of
   2401 solves of a random input sequence failed, and a perturbation of one ulp in g flipped solves at a stroke
   limit between success and failure. In positions none of those 2401 solves failed and none needed more
   than 13 iterations (measured on the shipped MPC beside the C export, which exposed it).

   qrqp still fails on some tunings (a slow rate limit, a light move weight: "failed to calculate search
   direction"), and on random QPs it claimed success off the constraints. Its answer is therefore checked, and a
   failed solve goes to a dense dual active-set solver (:mod:`controllers.qp`, Goldfarb and Idnani), which is
   exact, cannot cycle and is bounded by the number of constraint changes.

When both fail (not converged, not finite, or off the constraints) the step uses the last feasible plan,
shifted by its age, and once that is used up a saturated, anti-windup PI on the same error; the status bit
FALLBACK is set. The command is clipped into the rate and stroke limits as a last guard on every path.

The state vector is the whole memory (the solver object is a cache). Each solve starts from the last plan,
shifted, with zero multipliers: warm-started multipliers saved iterations only while a limit was active, and
there qrqp's active-set guess from them sometimes ran to ``max_iter`` (106 iterations on one step of an
open-loop stress sequence, against at most 11 cold); a bounded solve matters more on a real-time target.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg as sla

from pwmctl.params import ParameterError

from .base import (
    FALLBACK,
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
from .model import INPUT_SCALE, OUTPUT_SCALE, LinearModel
from .qp import solve_dense_qp

#: Tolerance on the QP's constraints, in scaled units (mm): a plan off by more is rejected.
QP_TOLERANCE = 1e-6
#: Tolerance [m] for reporting a limit as active (SATURATED, RATE_LIMITED).
ACTIVE_TOLERANCE = 1e-9
#: Iterations qrqp may take, per variable (and no more than ``max_iter``).
QRQP_ITERATIONS = 3
#: Constraint changes the dense QP solver may take, per variable (and no more than ``max_iter``).
DENSE_QP_ITERATIONS = 8
#: Least move weight, relative to the output weight (see ``MPCController``'s ``move_weight``).
MIN_MOVE_WEIGHT = 1e-3
#: Largest flow innovation [L/min] the observer takes. A sample further from the prediction (the meter spans
#: about 10 L/min) is not a flow: taken, 1e300 m^3/s made the state 1e301 and 1e308 made it NaN for good.
MAX_INNOVATION = 1000.0
#: Warm-start moves smaller than this (mm) start the next solve as zero.
MOVE_FLOOR = 1e-9

_KEYS = ("horizon", "control_horizon", "output_weight", "move_weight", "stroke_min", "stroke_max", "rate_limit",
         "gain_schedule", "max_iter", "observer_disturbance_noise", "observer_state_noise",
         "observer_measurement_noise", "fallback_kp", "fallback_ki", "reference_time_constant")
_REQUIRED = ("model", "stroke_min", "stroke_max", "rate_limit")


def moves_of(positions: np.ndarray) -> np.ndarray:
    """Return the moves p_i - p_{i-1} (p_{-1} = 0) of the QP's positions."""
    return np.diff(np.concatenate([[0.0], np.asarray(positions, dtype=float)]))


def dominant_time_constant(model: LinearModel) -> float:
    """Slowest time constant of the model [s]: -Ts/ln|z| of its real positive pole nearest 1.

    Without a real positive pole, the pole of largest modulus is taken.
    """
    poles = np.linalg.eigvals(model.A)
    real = [p.real for p in poles if abs(p.imag) < 1e-12 and 0.0 < p.real < 1.0]
    z = max(real) if real else float(max(abs(poles)))
    z = min(max(z, 1e-12), 1.0 - 1e-12)
    return -model.sample_time / math.log(z)


def default_fallback_gains(model: LinearModel) -> tuple[float, float]:
    """IMC PI gains (kp [m/(m^3/s)], ki [m/(m^3/s)/s]) for the fallback.

    The model is taken as first order plus one sample of dead time: K e^{-Ts s}/(tau s + 1), with K the DC gain
    and tau :func:`dominant_time_constant`. The IMC rule with the closed-loop time constant lambda = tau (no
    faster than the open loop: the fallback must be robust rather than fast) gives
    kp = tau/(K (lambda + Ts)), ki = kp/tau.
    """
    K = model.dc_gain
    tau = dominant_time_constant(model)
    kp = tau / (K * (tau + model.sample_time))
    return kp, kp / tau


@register
class MPCController(Block):
    """Offset-free linear MPC (see the module docstring); SI at the interface.

    Parameters
    ----------
    model
        The identified plant; sets the sample time.
    horizon
        Prediction horizon N [samples].
    control_horizon
        Number of free moves Nu <= N [samples]; the command is held after it.
    output_weight
        q, on the squared flow error in (L/min)^2; > 0.
    move_weight
        rw, on the squared move in mm^2; at least :data:`MIN_MOVE_WEIGHT` times ``output_weight``.
    stroke_min, stroke_max
        Command limits [m].
    rate_limit
        Largest command rate [m/s].
    gain_schedule
        Scale B and D by model.gain_at(u_prev)/model.dc_gain in the predictions and the observer.
    max_iter
        Iteration limit of the QP solver.
    observer_disturbance_noise
        Standard deviation of the output disturbance's random-walk increment per sample [L/min]; larger
        makes d_hat (hence the offset correction) faster and noisier.
    observer_state_noise
        Standard deviation of the process noise on each model state per sample [state units of the
        balanced, scaled model: C maps them to L/min]; 0 runs the model open loop and leaves all the
        correction to d_hat.
    observer_measurement_noise
        Standard deviation of the flow measurement noise [L/min]. Only the ratios of the three noises
        matter (they set the steady-state Kalman gain, from ``scipy.linalg.solve_discrete_are``).
    reference_time_constant
        T_ref [s]: the cost tracks a first-order path from the current flow estimate to the reference,
        r_i = y + (r - y)(1 - exp(-(i+1) Ts/T_ref)), instead of the step itself; 0 tracks the step. A path
        keeps the MPC from kicking the sleeve across the stroke on a setpoint step, which on the nonlinear
        plant (faster and stronger at high load pressure than the identified model) overshoots.
    fallback_kp, fallback_ki
        Gains of the fallback PI [m/(m^3/s)] and [m/(m^3/s)/s]; default :func:`default_fallback_gains`.
        They must have the sign of the plant gain (or be zero), not both zero.

    Notes
    -----
    ``state``: ``x_hat_0..`` (model states, scaled units), ``d_hat`` [m^3/s], ``u_prev`` [m], ``plan_0..``
    (the last feasible moves [m]), ``plan_age`` (samples since that plan was computed; ``control_horizon``
    means none left), ``pi_integral`` [m] (the fallback PI's integral, bias included; it tracks the applied
    command, so switching to the PI is bumpless).

    ``info``: ``solve_time_s`` (the solver call(s) alone), ``iterations`` (of the QP solver), ``fallback``
    (1.0 when the step did not
    use a fresh solution), ``fallback_plan`` / ``fallback_pi`` (which fallback), ``dense_qp`` (qrqp failed and
    the dense solver solved the step's QP), ``alpha`` (gain-schedule factor), ``disturbance_m3_s``.

    """

    kind = "mpc"
    signal_states = ("x_hat_*", "d_hat", "u_prev")  # plan_*, plan_age, pi_integral act only on a fallback

    def __init__(self, model: LinearModel, *, horizon: int = 40, control_horizon: int = 8,
                 output_weight: float = 1.0, move_weight: float = 0.05, stroke_min: float, stroke_max: float,
                 rate_limit: float, gain_schedule: bool = False, max_iter: int = 100,
                 observer_disturbance_noise: float = 0.02, observer_state_noise: float = 0.01,
                 observer_measurement_noise: float = 0.05, fallback_kp: float | None = None,
                 fallback_ki: float | None = None, reference_time_constant: float = 0.0) -> None:
        k = self.kind
        if not isinstance(model, LinearModel):
            raise ControllerError(f"{k}.model: expected a LinearModel, got {type(model).__name__}")
        self.model = model
        self.horizon = check_number(k, "horizon", horizon, low=1, high=10000, integer=True)
        self.control_horizon = check_number(k, "control_horizon", control_horizon, low=1, high=self.horizon,
                                            integer=True)
        self.output_weight = check_number(k, "output_weight", output_weight, low=0.0, low_open=True)
        # A lighter move weight leaves the QP near-singular: on stress sequences qrqp then failed (rw = 0: 218
        # fallbacks in 3000 steps; 1e-4: 33; 1e-3: none), and some of its "successes" were not optimal.
        self.move_weight = check_number(k, "move_weight", move_weight, low=MIN_MOVE_WEIGHT * self.output_weight)
        self.stroke_min = check_number(k, "stroke_min", stroke_min)
        self.stroke_max = check_number(k, "stroke_max", stroke_max, low=self.stroke_min, low_open=True)
        self.rate_limit = check_number(k, "rate_limit", rate_limit, low=0.0, low_open=True)
        if not isinstance(gain_schedule, bool):
            raise ControllerError(f"{k}.gain_schedule = {gain_schedule!r}: must be true or false")
        self.gain_schedule = gain_schedule
        self.max_iter = check_number(k, "max_iter", max_iter, low=1, high=1e6, integer=True)
        self.observer_disturbance_noise = check_number(k, "observer_disturbance_noise", observer_disturbance_noise,
                                                       low=0.0, low_open=True)
        self.observer_state_noise = check_number(k, "observer_state_noise", observer_state_noise, low=0.0)
        self.reference_time_constant = check_number(k, "reference_time_constant", reference_time_constant,
                                                    low=0.0)
        self.observer_measurement_noise = check_number(k, "observer_measurement_noise", observer_measurement_noise,
                                                       low=0.0, low_open=True)
        if not (math.isfinite(model.dc_gain) and model.dc_gain != 0.0):
            raise ControllerError(f"{k}.model: DC gain {model.dc_gain!r} (m^3/s)/m; must be finite and non-zero")
        kp0, ki0 = default_fallback_gains(model)
        sign_low, sign_high = (-math.inf, 0.0) if model.dc_gain < 0 else (0.0, math.inf)
        self.fallback_kp = check_number(k, "fallback_kp", kp0 if fallback_kp is None else fallback_kp,
                                        low=sign_low, high=sign_high)
        self.fallback_ki = check_number(k, "fallback_ki", ki0 if fallback_ki is None else fallback_ki,
                                        low=sign_low, high=sign_high)
        if self.fallback_kp == 0.0 and self.fallback_ki == 0.0:
            raise ControllerError(f"{k}.fallback_kp = 0 and {k}.fallback_ki = 0: at least one must be non-zero")

        n, nu = model.order, self.control_horizon
        self.state_names = (tuple(f"x_hat_{i}" for i in range(n)) + ("d_hat", "u_prev")
                            + tuple(f"plan_{i}" for i in range(nu)) + ("plan_age", "pi_integral"))
        self._i_d = n
        self._i_u = n + 1
        self._i_plan = n + 2
        self._i_age = n + 2 + nu
        self._i_int = n + 3 + nu
        super().__init__(model.sample_time)
        self._build()
        self.reset(model.command0, [math.nan, math.nan])

    # --- set-up ----------------------------------------------------------------------------------------------

    def _build(self) -> None:
        """Observer gain, condensed prediction matrices and the QP solver (once, from the parameters)."""
        m = self.model
        A, B, C, D = m.A, m.B, m.C, m.D
        n, N, nu = m.order, self.horizon, self.control_horizon
        # Steady-state Kalman gain of the augmented model (filter form: correct, then predict).
        Aa = np.block([[A, np.zeros((n, 1))], [np.zeros((1, n)), np.ones((1, 1))]])
        Ca = np.append(C, 1.0).reshape(1, -1)
        Q = np.diag(np.append(np.full(n, self.observer_state_noise ** 2), self.observer_disturbance_noise ** 2))
        R = np.array([[self.observer_measurement_noise ** 2]])
        try:
            P = sla.solve_discrete_are(Aa.T, Ca.T, Q, R)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ControllerError(f"{self.kind}: no steady-state Kalman gain for the observer noises ({exc})") from None
        self.kalman_gain = (P @ Ca.T).ravel() / float((Ca @ P @ Ca.T + R)[0, 0])
        # Condensed prediction: y_hat = Phi x + alpha (s0 du_prev + G0 p) + d.
        Phi = np.empty((N, n))
        markov = np.empty(N)  # impulse response: D, C B, C A B, ...
        markov[0] = D
        row = C.copy()
        for i in range(N):
            Phi[i] = row
            if i + 1 < N:
                markov[i + 1] = row @ B
            row = row @ A
        Gamma = np.zeros((N, N))
        for i in range(N):
            Gamma[i, :i + 1] = markov[i::-1]
        E = np.zeros((N, nu))  # du[k+i] - du_prev = p[min(i, Nu-1)]
        E[np.arange(N), np.minimum(np.arange(N), nu - 1)] = 1.0
        self._Phi = Phi
        self._s0 = Gamma.sum(axis=1)
        self._G0 = Gamma @ E
        self._diff = np.eye(nu) - np.eye(nu, k=-1)  # moves = diff @ p
        # Cost (casadi's 1/2 x'Hx + g'x): H = alpha^2 H_out + H_move, g = alpha g_out @ free.
        self._H_out = 2.0 * self.output_weight * (self._G0.T @ self._G0)
        self._H_move = 2.0 * self.move_weight * (self._diff.T @ self._diff)
        self._g_out = 2.0 * self.output_weight * self._G0.T
        self._steps = np.arange(1, nu + 1, dtype=float)
        tref = self.reference_time_constant
        self._ref_path = (1.0 - np.exp(-np.arange(1, self.horizon + 1) * self.sample_time / tref) if tref > 0
                          else np.ones(self.horizon))
        self._steady = self.model.steady_state(1.0)  # x per unit du at rest
        opts = {"max_iter": self.qrqp_iterations, "print_iter": False, "print_header": False, "print_info": False,
                "error_on_fail": False}
        self._solver = ca.conic("mpc_qp", "qrqp", {"h": ca.Sparsity.dense(nu, nu),
                                                   "a": ca.Sparsity.dense(nu, nu)}, opts)
        # Zero-copy evaluation on owned buffers (converting ten numpy arguments costs ~0.3 ms a call): the
        # inputs are views into one array, so one test checks them all for finiteness.
        self._buffer, self._evaluate = self._solver.buffer()
        sizes = [self._solver.nnz_in(i) for i in range(self._solver.n_in())]
        self._qp_data = np.zeros(sum(sizes))
        edges = np.cumsum([0, *sizes])
        self._qp_in = {name: self._qp_data[edges[i]:edges[i + 1]] for i, name in enumerate(self._solver.name_in())}
        self._qp_out = {name: np.zeros(self._solver.nnz_out(i)) for i, name in enumerate(self._solver.name_out())}
        for i, name in enumerate(self._solver.name_in()):
            self._buffer.set_arg(i, memoryview(self._qp_in[name]))
        for i, name in enumerate(self._solver.name_out()):
            self._buffer.set_res(i, memoryview(self._qp_out[name]))
        # what _solve_qp fills, in its argument order; h and a as column-major (nu, nu) views
        self._qp_views = [self._qp_in[name].reshape((nu, nu), order="F") if name in ("h", "a") else self._qp_in[name]
                          for name in ("h", "g", "a", "lbx", "ubx", "lba", "uba", "x0", "lam_x0", "lam_a0")]

    @property
    def qrqp_iterations(self) -> int:
        """Return qrqp's iteration limit: ``max_iter``, at most 3 per variable.

        Where it succeeds, qrqp solves these QPs in at most 13 iterations (8 variables, 2400 random QPs of
        benchmarks/bench_mpc_qp.py); beyond that it is cycling, and the dense solver is the faster way out.
        """
        return int(min(self.max_iter, QRQP_ITERATIONS * self.control_horizon))

    @property
    def dense_iterations(self) -> int:
        """Return the dense solver's limit on constraint changes: ``max_iter``, at most 8 per variable."""
        return int(min(self.max_iter, DENSE_QP_ITERATIONS * self.control_horizon))

    def _alpha(self, u_prev: float) -> float:
        """Gain-schedule factor at the command ``u_prev`` [m] (1 without a schedule)."""
        if not self.gain_schedule:
            return 1.0
        return self.model.gain_at(u_prev) / self.model.dc_gain

    # --- the Block interface ---------------------------------------------------------------------------------

    def reset(self, command: float, y: Any) -> None:
        """Rest at ``command`` [m] (clipped into the stroke) with the flow ``y[0]`` read (d_hat matches it)."""
        m = self.model
        flow = float(measurements(y)[0])
        command = float(command)
        u = float(np.clip(command if math.isfinite(command) else m.command0, self.stroke_min, self.stroke_max))
        du = (u - m.command0) / INPUT_SCALE
        alpha = self._alpha(u)
        x = self._steady * (alpha * du)
        d = (flow - m.flow0) / OUTPUT_SCALE - (m.C @ x + alpha * m.D * du) if math.isfinite(flow) else 0.0
        s = np.zeros(len(self.state_names))
        s[:m.order] = x
        s[self._i_d] = d * OUTPUT_SCALE
        s[self._i_u] = u
        s[self._i_age] = self.control_horizon  # no plan left
        s[self._i_int] = u
        self.state = s
        self.status = 0
        self.info = {}

    def set_state(self, state: Any) -> None:
        """Replace the explicit state; the plan age must be a whole number in [0, control_horizon]."""
        arr = np.asarray(state, dtype=float).reshape(-1)
        if arr.size == len(self.state_names):
            check_number(self.kind, "state.plan_age", float(arr[self._i_age]), low=0, high=self.control_horizon,
                         integer=True)
        super().set_state(arr)

    @property
    def last_command(self) -> float:
        """Return the last command [m] (``u_prev``)."""
        return float(self.state[self._i_u])

    def check_state(self, state: np.ndarray) -> None:
        """Refuse a last command off the stroke."""
        self.check_in_stroke(state, "u_prev", self.stroke_min, self.stroke_max)

    def step(self, u: float, y: Any) -> float:
        """One sample: reference ``u`` [m^3/s], measurements ``y``; returns the sleeve command [m]."""
        m = self.model
        n, nu = m.order, self.control_horizon
        r = float(u)
        flow = float(measurements(y)[0])
        s = self.state
        x = s[:n].copy()
        d = s[self._i_d] / OUTPUT_SCALE
        u_prev = float(s[self._i_u])
        du_prev = (u_prev - m.command0) / INPUT_SCALE
        alpha = self._alpha(u_prev)
        status = 0
        info: dict[str, float] = {"fallback": 0.0, "alpha": alpha}

        # 1. correct x_hat[k-1], d_hat with the flow of the last interval; 2. predict x_hat[k].
        y_model = float(m.C @ x + alpha * m.D * du_prev + d)
        innovation = (flow - m.flow0) / OUTPUT_SCALE - y_model if math.isfinite(flow) else math.nan
        if abs(innovation) <= MAX_INNOVATION:
            z = np.append(x, d) + self.kalman_gain * innovation
            x, d = z[:n], float(z[n])
        else:  # missing, or so far off that it would wreck the observer for good: predicted instead
            status |= HELD
            flow = m.flow0 + OUTPUT_SCALE * y_model
        x = m.A @ x + (alpha * du_prev) * m.B
        s[:n] = x
        s[self._i_d] = d * OUTPUT_SCALE
        info["disturbance_m3_s"] = d * OUTPUT_SCALE
        age = int(s[self._i_age])  # set_state keeps it an integer in [0, Nu]

        if not math.isfinite(r):
            self.status = status | HELD
            s[self._i_age] = min(age + 1, nu)
            self.info = info
            return u_prev

        # 3. the QP from x_hat[k].
        max_move = self.rate_limit * self.sample_time / INPUT_SCALE
        ref = (r - m.flow0) / OUTPUT_SCALE
        if self.reference_time_constant > 0.0:
            y_now = float(m.C @ x + alpha * m.D * du_prev + d)  # the estimate of this interval's flow
            ref = y_now + (ref - y_now) * self._ref_path
        free = self._Phi @ x + alpha * du_prev * self._s0 + d - ref
        h = alpha ** 2 * self._H_out + self._H_move
        g = alpha * (self._g_out @ free)
        steps = max_move * self._steps
        # stroke_min <= u[k+i] <= stroke_max on the positions, relaxed to what the rate allows if u_prev is off
        # the stroke; the rate on the moves
        lbx = np.minimum((self.stroke_min - u_prev) / INPUT_SCALE, steps)
        ubx = np.maximum((self.stroke_max - u_prev) / INPUT_SCALE, -steps)
        lba, uba = np.full(nu, -max_move), np.full(nu, max_move)
        plan_prev = s[self._i_plan:self._i_plan + nu] / INPUT_SCALE
        moves0 = np.zeros(nu)
        rest = plan_prev[age + 1:]
        moves0[:rest.size] = rest
        # Moves of rounding size (1e-17 mm, where a limit is active) start at zero: qrqp's path from a start a
        # rounding error outside a bound differs from its path from the bound (found beside the C export).
        moves0[np.abs(moves0) < MOVE_FLOOR] = 0.0
        x0 = np.cumsum(moves0)  # the shifted plan as positions
        lam_x0 = np.zeros(nu)  # cold multipliers: see the module docstring
        lam_a0 = np.zeros(nu)
        bounds = (lbx, ubx, lba, uba)
        t0 = time.perf_counter()
        sol = self._solve_qp(h, g, self._diff, lbx, ubx, lba, uba, x0, lam_x0, lam_a0)
        solve_time = float(sol.get("solve_time_s", time.perf_counter() - t0))
        ok = self._acceptable(sol, bounds)
        if sol.get("dense"):
            info["dense_qp"] = 1.0
        info["solve_time_s"] = solve_time
        info["iterations"] = float(sol.get("iterations", math.nan))

        error = r - flow
        if ok:
            moves = moves_of(sol["x"])
            s[self._i_plan:self._i_plan + nu] = moves * INPUT_SCALE
            s[self._i_age] = 0
            command = u_prev + moves[0] * INPUT_SCALE
        else:
            status |= FALLBACK
            info["fallback"] = 1.0
            if age + 1 < nu:  # the last feasible plan, shifted
                age += 1
                s[self._i_age] = age
                command = u_prev + s[self._i_plan + age]
                info["fallback_plan"] = 1.0
            else:  # the PI
                s[self._i_age] = nu
                command = s[self._i_int] + self.fallback_ki * self.sample_time * error + self.fallback_kp * error
                info["fallback_pi"] = 1.0

        command, limits = self._guard(command, u_prev)
        integral = command - self.fallback_kp * error  # tracks the applied command: bumpless, no windup
        if math.isfinite(integral):  # a huge reference overflows kp * error: keep the last (the state stays finite)
            s[self._i_int] = integral
        s[self._i_u] = command
        self.status = status | limits
        self.info = info
        return command

    def _solve_qp(self, h: np.ndarray, g: np.ndarray, a: np.ndarray, lbx: np.ndarray, ubx: np.ndarray,
                  lba: np.ndarray, uba: np.ndarray, x0: np.ndarray, lam_x0: np.ndarray,
                  lam_a0: np.ndarray) -> dict[str, Any]:
        """Solve the QP (numeric data, casadi's ``qrqp`` layout; matrices dense).

        Returns ``{"x", "lam_x", "lam_a"}`` (float arrays), ``success``, ``iterations`` and ``solve_time_s`` (of
        the solver calls alone, by ``time.perf_counter``). A solver exception
        (e.g. ill-posed bounds) is reported as ``success = False``, and so is data that is not finite, which is
        not sent at all (``qrqp`` reports success on NaN data, returning x0).

        When qrqp's answer is not acceptable (it failed, or claimed success off the constraints: seen 0.5 mm
        off on random QPs), the same QP goes to the dense dual active-set solver of :mod:`controllers.qp`,
        which cannot cycle; ``dense`` is then True and ``iterations`` counts both.
        """
        for buffer, value in zip(self._qp_views, (h, g, a, lbx, ubx, lba, uba, x0, lam_x0, lam_a0)):
            np.copyto(buffer, value)
        if not np.isfinite(self._qp_data).all():
            nan = np.full(self.control_horizon, math.nan)
            return {"x": nan, "lam_x": nan.copy(), "lam_a": nan.copy(), "success": False, "iterations": 0.0,
                    "solve_time_s": 0.0}
        t0 = time.perf_counter()
        try:
            self._evaluate()
            elapsed = time.perf_counter() - t0
            stats = self._buffer.stats()
            success = self._buffer.ret() == 0 and bool(stats.get("success", False))
        except RuntimeError:
            elapsed = time.perf_counter() - t0
            stats, success = {}, False
        out = self._qp_out
        sol = {"x": out["x"].copy(), "lam_x": out["lam_x"].copy(), "lam_a": out["lam_a"].copy(),
               "success": success, "iterations": float(stats.get("iter_count", math.nan)), "solve_time_s": elapsed}
        if self._acceptable(sol, (lbx, ubx, lba, uba)):
            return sol
        t0 = time.perf_counter()
        dense = solve_dense_qp(h, g, a, lbx, ubx, lba, uba, self.dense_iterations)
        zeros = np.zeros(self.control_horizon)
        return {"x": dense["x"], "lam_x": zeros, "lam_a": zeros.copy(), "success": dense["success"],
                "iterations": sol["iterations"] + dense["iterations"], "dense": True,
                "solve_time_s": elapsed + time.perf_counter() - t0}

    def _acceptable(self, sol: Mapping[str, Any], bounds: tuple[np.ndarray, ...]) -> bool:
        """Whether the solve succeeded with a finite plan on its constraints (within :data:`QP_TOLERANCE`)."""
        lbx, ubx, lba, uba = bounds
        x = np.asarray(sol.get("x", []), dtype=float).ravel()
        if not sol.get("success", False) or x.size != self.control_horizon or not np.all(np.isfinite(x)):
            return False
        moves = moves_of(x)
        worst = max(float(np.max(lbx - x)), float(np.max(x - ubx)), float(np.max(lba - moves)),
                    float(np.max(moves - uba)))
        return worst <= QP_TOLERANCE

    def _guard(self, command: float, u_prev: float) -> tuple[float, int]:
        """Clip ``command`` into the rate limit about ``u_prev``, then into the stroke; the active-limit bits."""
        max_step = self.rate_limit * self.sample_time
        if not math.isfinite(command):
            command = u_prev
        command = min(max(command, u_prev - max_step), u_prev + max_step)
        command = min(max(command, self.stroke_min), self.stroke_max)
        status = 0
        # Within ACTIVE_TOLERANCE of a stroke limit the command is the limit, exactly. Otherwise u_prev may sit
        # an ulp inside it, and the next QP's stroke bound is 3e-15 mm instead of 0: on that near-degenerate bound
        # qrqp failed where it solved the exact one (found when the C export, an ulp apart, took another path).
        if command <= self.stroke_min + ACTIVE_TOLERANCE:
            command = self.stroke_min
            status |= SATURATED
        elif command >= self.stroke_max - ACTIVE_TOLERANCE:
            command = self.stroke_max
            status |= SATURATED
        if abs(command - u_prev) >= max_step - ACTIVE_TOLERANCE:
            status |= RATE_LIMITED
        return float(command), status

    def params(self) -> dict[str, Any]:
        """Plain data: the model (:meth:`LinearModel.to_dict`) and the constructor's arguments (SI)."""
        out: dict[str, Any] = {"model": self.model.to_dict()}
        for key in _KEYS:
            out[key] = getattr(self, key)
        return out

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> MPCController:
        """Build from :meth:`params`; validates every value."""
        k = cls.kind
        check_keys(k, params, set(_KEYS) | {"model"}, set(_REQUIRED))
        if not isinstance(params["model"], Mapping):
            raise ControllerError(f"{k}.model: expected a table (LinearModel.to_dict), "
                                  f"got {type(params['model']).__name__}")
        try:
            model = LinearModel.from_dict(params["model"], source=f"{k}.model")
        except ParameterError as exc:
            raise ControllerError(f"{k}.model: {exc}") from None
        kwargs = {key: params[key] for key in _KEYS if key in params}
        return cls(model, **kwargs)
