"""A linear view of any block, by exact linearization of its step map.

Every block is a discrete map ``(state, u, y) -> (state', output)``. Where no limit is active that map is
affine: a PI/PID; the MPC with no constraint active (``qrqp``'s active-set solution is then the unconstrained
one); the Kalman update at a fixed covariance. :func:`linearize` measures it by central differences of
``step`` around an operating point (the block's state set with ``set_state`` before each evaluation), which
for an affine map is exact up to round-off::

    ds[k+1] = A ds[k] + B_u du[k] + B_y dy[k]
    dout[k] = C ds[k] + D_u du[k] + D_y dy[k]

with ``ds`` the deviation of the signal states, ``du`` of the block's input (the reference for a controller)
and ``dy`` of the measurements ``[load flow, pump pressure]``. :class:`LinearView` turns it into python-control
discrete state-space systems: measured flow -> command, reference -> command.

States that do not carry the signal
-----------------------------------
Blocks declare them: :attr:`controllers.base.Block.signal_states` lists fnmatch patterns of the states that do
(None: all). The Kalman estimator leaves out its covariance ``P*`` (which evolves on its own, independent of
the data; the view holds it at its current value, so linearize at its steady state, see :func:`settle`) and
its outlier bookkeeping; the MPC leaves out its stored plan, ``plan_age`` and the fallback PI's integral, which
act only when a solve fails. A composite block's state named ``part.name``, where ``part`` is an attribute of
the block that is itself a block (``EstimatedController``: ``law.*``, ``estimator.*``), follows that part's
declaration. Declaring is preferred to detecting: a covariance entry does reach the output (through the gain)
away from an equilibrium, and some bookkeeping states (an integer plan age) cannot even be perturbed.

Step sizes. An affine map's central difference is exact for any step that activates no limit; round-off sets
the error, about eps*|value|/h. So each variable's step is sized, over three passes, so that its effect on the
output over the next few samples is ``relative_step`` times the output's size (the observability of the
variable in the current estimate of the view); a variable with no effect on the output is stepped by
``relative_step`` times its own size. Any limit bit in a perturbed step's status is an error.
"""

from __future__ import annotations

import fnmatch
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .base import FALLBACK, HELD, N_MEASUREMENTS, OUTLIER, RATE_LIMITED, SATURATED, Block, ControllerError

#: Status bits that mean the block was not on its linear branch.
LIMIT_BITS = SATURATED | RATE_LIMITED | HELD | FALLBACK | OUTLIER


class LinearizationError(ControllerError):
    """No linear view at this operating point (a limit is active, or the input is missing)."""


def signal_state_mask(block: Block) -> np.ndarray:
    """Return a boolean mask over ``block.state_names``: True for the states that carry the signal.

    See the module docstring: the block's :attr:`~controllers.base.Block.signal_states` patterns (None: all);
    a state named ``part.name`` of a composite block follows the part's own declaration.
    """
    mask = np.zeros(len(block.state_names), dtype=bool)
    parts: dict[str, tuple[dict[str, int], np.ndarray]] = {}  # each part's mask once, not once per state of it
    for i, name in enumerate(block.state_names):
        head, dot, rest = name.partition(".")
        part = getattr(block, head, None) if dot else None
        if isinstance(part, Block) and head not in parts:
            parts[head] = ({n: j for j, n in enumerate(part.state_names)}, signal_state_mask(part))
        if isinstance(part, Block) and rest in parts[head][0]:
            index, part_mask = parts[head]
            mask[i] = bool(part_mask[index[rest]])
        elif block.signal_states is None:
            mask[i] = True
        else:
            mask[i] = any(fnmatch.fnmatchcase(name, pattern) for pattern in block.signal_states)
    return mask


def structural_reduction(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Return the indices of the states that the input reaches and that reach the output, by the zero pattern.

    State i drives state j where ``A[j, i] != 0``. The states no input reaches (transitively) keep a zero
    deviation, and those that reach no output cannot be seen, so dropping the rest is exact. It keeps every
    state that a round-off non-zero connects: conservative, never wrong. (A finite-difference Jacobian has exact
    zeros where a variable does not enter the computation at all, which is where the dead states are.)
    """
    B = np.asarray(B).reshape(A.shape[0], -1)
    C = np.asarray(C).reshape(-1, A.shape[0])
    link = A != 0.0

    def closure(start: np.ndarray, edges: np.ndarray) -> np.ndarray:
        seen = start.copy()
        frontier = start.copy()
        while frontier.any():
            new = edges[:, frontier].any(axis=1) & ~seen
            seen |= new
            frontier = new
        return seen

    reached = closure((B != 0.0).any(axis=1), link)
    seen = closure((C != 0.0).any(axis=0), link.T)
    return np.nonzero(reached & seen)[0]


@dataclass(frozen=True, eq=False)
class LinearView:
    """A block's step map linearized at an operating point (see the module docstring); SI at the interface.

    Attributes
    ----------
    A, B_u, B_y, C, D_u, D_y
        ``A`` (n, n), ``B_u`` (n,), ``B_y`` (n, 2), ``C`` (n,), ``D_u`` float, ``D_y`` (2,): deviations of the
        signal states in the block's own units.
    sample_time
        [s].
    state_names
        The signal states (rows of A).
    state_scale
        A natural size of each signal state (its finite-difference step over ``relative_step``), which the
        python-control systems use as the state's unit, so that their rank decisions are balanced.
    operating_state
        The block's whole state at the operating point.
    operating_input, operating_measurement, operating_output
        u0, y0 (2,) and the output of the step from there.
    drift
        state' - state of the signal states at the operating point (zero at an equilibrium).
    nonlinearity
        Largest relative gap between the forward and backward differences: round-off for an affine map.
    kind
        The block's kind.

    """

    A: np.ndarray
    B_u: np.ndarray
    B_y: np.ndarray
    C: np.ndarray
    D_u: float
    D_y: np.ndarray
    sample_time: float
    state_names: tuple[str, ...]
    state_scale: np.ndarray
    operating_state: np.ndarray
    operating_input: float
    operating_measurement: np.ndarray
    operating_output: float
    drift: np.ndarray
    nonlinearity: float
    kind: str

    @property
    def order(self) -> int:
        """Number of signal states."""
        return int(self.A.shape[0])

    def _system(self, b: np.ndarray, d: np.ndarray, minimal: bool, sign: float = 1.0) -> Any:
        """Return the python-control system with input columns ``b`` (n, m) and feedthrough ``d`` (m,).

        The states are in their :attr:`state_scale` units; ``minimal`` keeps the states the inputs reach and
        that reach the output.
        """
        import control

        s = self.state_scale
        a = self.A * (1.0 / s)[:, None] * s[None, :]
        bb = np.asarray(b, dtype=float).reshape(self.order, -1) / s[:, None]
        c = (self.C * s).reshape(1, -1)
        if minimal:
            keep = structural_reduction(a, bb, c)
            a, bb, c = a[np.ix_(keep, keep)], bb[keep], c[:, keep]
        return control.ss(a, bb, sign * c, sign * np.asarray(d, dtype=float).reshape(1, -1), self.sample_time)

    def measurement_to_command(self, minimal: bool = True) -> Any:
        """Return the discrete system from the measured flow y[0] [m^3/s] to the output (command [m])."""
        return self._system(self.B_y[:, 0], self.D_y[:1], minimal)

    def feedback_controller(self, minimal: bool = True) -> Any:
        """Return the measurement's path with its sign flipped: C(z) from the error, for a negative-feedback loop.

        For a PI/PID this is :meth:`controllers.pid.PIDController.to_tf`. ``minimal``: without the states that
        the measurement does not reach or that do not reach the output (:func:`structural_reduction`).
        """
        return self._system(self.B_y[:, 0], self.D_y[:1], minimal, sign=-1.0)

    def reference_to_command(self, minimal: bool = True) -> Any:
        """Return the discrete system from the block's input u (the reference [m^3/s]) to its output."""
        return self._system(self.B_u, [self.D_u], minimal)

    def controller_system(self, minimal: bool = True) -> Any:
        """Return one realization with inputs [reference, measured flow] and the command out (raw signs).

        The closed loop needs it: the two paths share the controller's states.
        """
        return self._system(np.column_stack([self.B_u, self.B_y[:, 0]]), [self.D_u, self.D_y[0]], minimal)

    def simulate(self, u: Any, y: Any) -> np.ndarray:
        """Return the view's outputs for inputs ``u`` (k,) and measurements ``y`` (k, 2), from the operating point.

        Absolute values in and out; the drift is included, so for an affine block this reproduces ``step``.
        A measurement that was missing (NaN) at the operating point is taken as unchanged.
        """
        u = np.asarray(u, dtype=float).reshape(-1)
        y = np.asarray(y, dtype=float).reshape(len(u), N_MEASUREMENTS)
        y0 = np.where(np.isfinite(self.operating_measurement), self.operating_measurement, 0.0)
        dy = np.where(np.isfinite(self.operating_measurement), y - y0, 0.0)
        ds = np.zeros(self.order)
        out = np.empty(len(u))
        for k in range(len(u)):
            du = u[k] - self.operating_input
            out[k] = self.operating_output + self.C @ ds + self.D_u * du + self.D_y @ dy[k]
            ds = self.A @ ds + self.B_u * du + self.B_y @ dy[k] + self.drift
        return out


def _evaluate(block: Block, state: np.ndarray, u: float, y: np.ndarray) -> tuple[float, np.ndarray, int]:
    block.set_state(state)
    out = float(block.step(u, y))
    return out, np.array(block.state, dtype=float), int(block.status)


def linearize(block: Block, u: float, y: Any, *, relative_step: float = 1e-3) -> LinearView:
    """Linearize ``block``'s step at its current state, input ``u`` and measurements ``y``.

    The block is left as it was (state, status, info); a block with caches beyond its state would lose them,
    as after any ``set_state``.

    Parameters
    ----------
    block
        Any :class:`controllers.base.Block`.
    u
        The block's input at the operating point (a controller's reference [m^3/s]).
    y
        Measurements ``[load flow m^3/s, pump pressure Pa]``; the flow must be finite, a NaN pressure stays NaN.
    relative_step
        Size of each variable's effect on the output, relative to the output (see the module docstring).

    Raises
    ------
    LinearizationError
        When the step at the operating point, or a perturbed one, sets a limit bit (:data:`LIMIT_BITS`).

    """
    y0 = np.array(y, dtype=float).reshape(-1)
    if y0.size != N_MEASUREMENTS or not math.isfinite(y0[0]) or not math.isfinite(float(u)):
        raise LinearizationError(f"linearize {block.kind}: u = {u!r}, y = {list(y0)!r}: u and the flow y[0] must "
                                 "be finite numbers")
    if not 0.0 < relative_step <= 0.1:
        raise LinearizationError(f"linearize: relative_step = {relative_step!r}: must be in (0, 0.1]")
    saved = (np.array(block.state, dtype=float), block.status, dict(block.info))
    s0 = saved[0].copy()
    mask = signal_state_mask(block)
    idx = np.nonzero(mask)[0]
    n = idx.size
    names = tuple(block.state_names[i] for i in idx)
    y_free = [j for j in range(N_MEASUREMENTS) if math.isfinite(y0[j])]
    # The variables: signal states, u, the finite measurements.
    values = np.r_[s0[idx], float(u), y0[y_free]]
    nv = values.size

    def run(v: np.ndarray) -> tuple[np.ndarray, int]:
        s = s0.copy()
        s[idx] = v[:n]
        yy = y0.copy()
        yy[y_free] = v[n + 1:]
        out, s1, status = _evaluate(block, s, float(v[n]), yy)
        return np.r_[out, s1[idx]], status

    try:
        f0, status0 = run(values)
        if status0 & LIMIT_BITS:
            raise LinearizationError(f"linearize {block.kind}: the step at the operating point has status "
                                     f"{status0}: a limit is active, so there is no linear view there")
        out_scale = abs(f0[0]) if f0[0] != 0.0 else 1e-6
        h = relative_step * np.maximum(np.abs(values), 1e-8)
        J = np.zeros((1 + n, nv))
        gap = 0.0
        for _ in range(3):
            for i in range(nv):
                vp, vm = values.copy(), values.copy()
                vp[i] += h[i]
                vm[i] -= h[i]
                fp, sp = run(vp)
                fm, sm = run(vm)
                bad = (sp | sm) & LIMIT_BITS & ~status0
                if bad:
                    raise LinearizationError(f"linearize {block.kind}: stepping {_variable(names, i, y_free)} by "
                                             f"{h[i]:.3g} sets status {bad}: the operating point is at a limit")
                J[:, i] = (fp - fm) / (2.0 * h[i])
                span = np.abs(fp - fm)
                curve = np.abs(fp - 2.0 * f0 + fm)
                rel = curve[span > 0] / span[span > 0]
                gap = max(gap, float(rel.max())) if rel.size else gap
            h = _step_sizes(J, n, values, out_scale, relative_step, h)
            gap_final = gap
            gap = 0.0
    finally:
        block.set_state(saved[0])
        block.status, block.info = saved[1], saved[2]
    A, Bu, C, Du = J[1:, :n], J[1:, n], J[0, :n], float(J[0, n])
    By, Dy = np.zeros((n, N_MEASUREMENTS)), np.zeros(N_MEASUREMENTS)
    for k, j in enumerate(y_free):
        By[:, j] = J[1:, n + 1 + k]
        Dy[j] = J[0, n + 1 + k]
    scale = _step_sizes(J, n, values, out_scale, relative_step, h)[:n] / relative_step
    return LinearView(A=A, B_u=Bu, B_y=By, C=C, D_u=Du, D_y=Dy, sample_time=block.sample_time, state_names=names,
                      state_scale=scale, operating_state=s0, operating_input=float(u), operating_measurement=y0,
                      operating_output=float(f0[0]), drift=f0[1:] - s0[idx], nonlinearity=gap_final,
                      kind=block.kind)


def _variable(names: tuple[str, ...], i: int, y_free: list[int]) -> str:
    n = len(names)
    if i < n:
        return f"state {names[i]}"
    return "u" if i == n else f"y[{y_free[i - n - 1]}]"


def _step_sizes(J: np.ndarray, n: int, values: np.ndarray, out_scale: float, relative_step: float,
                previous: np.ndarray) -> np.ndarray:
    """Return the steps that move the output by ``relative_step * out_scale`` within the next n + 5 samples."""
    A, C = J[1:, :n], J[0, :n]
    effect = np.abs(J[0]).copy()  # the direct effect on this sample's output
    row = C.copy()
    inputs = J[1:, n:]
    for _ in range(n + 5):
        effect[:n] = np.maximum(effect[:n], np.abs(row))
        effect[n:] = np.maximum(effect[n:], np.abs(row @ inputs))
        row = row @ A
        if not np.all(np.isfinite(row)) or np.max(np.abs(row), initial=0.0) > 1e300:
            break
    h = previous.copy()
    seen = effect > 0
    h[seen] = relative_step * out_scale / effect[seen]
    dead = ~seen
    h[dead] = relative_step * np.maximum(np.abs(values[dead]), 1e-8)
    return h


def settle(block: Block, u: float, y: Any, *, check_every: int = 200, max_steps: int = 20000,
           tol: float | None = None) -> int:
    """Step ``block`` at constant ``u`` and ``y`` until its linear view stops changing; return the steps taken.

    This brings a Kalman estimator's covariance (held fixed by the view) to its steady state. Every
    ``check_every`` steps the block is linearized; it has settled when no entry of the view (in its state
    units, see :attr:`LinearView.state_scale`) moved by more than ``tol`` relative to the largest (default: the
    block's ``settle_tolerance``).

    Raises
    ------
    LinearizationError
        When it has not settled within ``max_steps``.

    """
    def signature() -> np.ndarray:
        view = linearize(block, u, y)
        s = view.state_scale
        parts = [view.A * (1.0 / s)[:, None] * s[None, :], view.B_u / s, view.B_y / s[:, None], view.C * s,
                 [view.D_u], view.D_y]
        return np.concatenate([np.ravel(p) for p in parts])

    if tol is None:
        tol = block.settle_tolerance
        if getattr(block, "law", None) is not None:  # a law on an estimator: the looser of the two
            tol = max(tol, block.law.settle_tolerance)
    last = signature()
    steps = 0
    while steps < max_steps:
        for _ in range(check_every):
            block.step(u, y)
        steps += check_every
        now = signature()
        if now.shape == last.shape and np.max(np.abs(now - last)) <= tol * max(np.max(np.abs(now)), 1e-300):
            return steps
        last = now
    raise LinearizationError(f"settle {block.kind}: the linear view still changes after max_steps = {max_steps}")
