"""The one interface that every controller and the estimator implement.

A block is discrete, with a sample time. It maps (u, y) to one output at each sample:

* ``u`` is its scalar input: the reference load flow [m^3/s] for a controller, the sleeve command applied over
  the last sample [m] for an estimator;
* ``y`` is the measurement vector ``[load flow (m^3/s), pump pressure (Pa)]``; a missing sample is NaN;
* the output is the sleeve-position command [m] for a controller, the estimated mean load flow [m^3/s] for an
  estimator.

Its parameters are plain data (``params()``, JSON-ready, SI) and its state is explicit (``state``, a flat float
array with ``state_names``), so the same object runs in simulation, saves to JSON and loads back, and can be
turned into C. ``reset(command, y)`` puts the block at rest at the current operating point (bumpless start).
After each ``step`` the block reports ``status`` (bit flags, :data:`STATUS_BITS`) and ``info`` (diagnostics
of that step, e.g. an MPC's solve time).
"""

from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from pwmctl.params import _LARGEST_INT, ParameterError, _shortened_int

#: Status bits of a step. 0 is OK.
SATURATED = 1  # the command hit the stroke limits
RATE_LIMITED = 2  # the command hit the rate limit
HELD = 4  # an input was missing or not finite: the output was held / the estimator only predicted
FALLBACK = 8  # the MPC's solve failed or was infeasible; the step used its fallback
OUTLIER = 16  # the estimator rejected a measurement as an outlier
ESTIMATOR_ONLY = 32  # the controller ran on the estimate while the raw measurement was missing
STATUS_BITS: dict[str, int] = {"saturated": SATURATED, "rate_limited": RATE_LIMITED, "held": HELD,
                               "fallback": FALLBACK, "outlier": OUTLIER, "estimator_only": ESTIMATOR_ONLY}

#: Index of each measurement in ``y``.
Y_FLOW, Y_PRESSURE = 0, 1
N_MEASUREMENTS = 2


class ControllerError(ParameterError):
    """A controller's parameters or file are invalid; the message names the key, the value and what is allowed."""


def status_names(status: int) -> list[str]:
    """Names of the bits set in ``status``."""
    return [name for name, bit in STATUS_BITS.items() if status & bit]


def measurements(y: Any) -> np.ndarray:
    """Return ``y`` as the float measurement vector [flow, pump pressure]; NaN marks a missing sample."""
    arr = np.asarray(y, dtype=float).reshape(-1)
    if arr.size != N_MEASUREMENTS:
        raise ControllerError(f"y has {arr.size} values; a block takes [load flow m^3/s, pump pressure Pa]")
    return arr


def check_number(owner: str, name: str, value: Any, *, low: float = -math.inf, high: float = math.inf,
                 low_open: bool = False, high_open: bool = False, integer: bool = False) -> float:
    """Validate one parameter; return it as float (or int). The error names owner.name, the value and the range."""
    ok_type = isinstance(value, (int, float)) and not isinstance(value, bool)
    huge = ok_type and isinstance(value, int) and abs(value) > _LARGEST_INT  # beyond a float: never converted
    if huge:
        ok_type = False
    if integer:
        ok_type = ok_type and float(value).is_integer()
    if ok_type:
        v = float(value)
        ok = math.isfinite(v) and (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    else:
        ok = False
    if not ok:
        kind = "an integer" if integer else "a finite number"
        if math.isfinite(low) and math.isfinite(high):
            where = f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        elif math.isfinite(low):
            where = f" {'>' if low_open else '>='} {low:g}"
        elif math.isfinite(high):
            where = f" {'<' if high_open else '<='} {high:g}"
        else:
            where = ""
        got = f" (a {type(value).__name__}: write it without quotes)" if isinstance(value, str) else ""
        shown = _shortened_int(value) if huge else repr(value)
        raise ControllerError(f"{owner}.{name} = {shown}: must be {kind}{where}{got}")
    return int(value) if integer else float(value)


def check_keys(owner: str, params: Any, allowed: set[str], required: set[str]) -> None:
    """Refuse a parameter table with unknown or missing keys; the error names them and what is allowed."""
    if not isinstance(params, Mapping):
        raise ControllerError(f"{owner}.params: expected a table, got {type(params).__name__}")
    unknown = set(params) - allowed
    if unknown:
        raise ControllerError(f"{owner}.params: unknown key(s) {', '.join(sorted(map(str, unknown)))} "
                              f"(allowed: {', '.join(sorted(allowed))})")
    missing = required - set(params)
    if missing:
        raise ControllerError(f"{owner}.params: missing {', '.join(sorted(missing))}")


class Block(ABC):
    """A discrete block: controller or estimator. See the module docstring for the contract."""

    #: Name under which the block is saved and loaded ("pi", "pid", "mpc", "kalman", "estimated").
    kind: ClassVar[str] = ""
    #: Names of the entries of ``state``.
    state_names: tuple[str, ...] = ()
    #: (linear view) fnmatch patterns of the states that carry the signal; None = all. See controllers/linear.py.
    signal_states: ClassVar[tuple[str, ...] | None] = None
    #: (linear view) how still the view must be, relative, before :func:`controllers.linear.settle` stops.
    settle_tolerance: ClassVar[float] = 1e-11

    def __init__(self, sample_time: float) -> None:
        self.sample_time = check_number(self.kind or "block", "sample_time_s", sample_time, low=0.0, low_open=True)
        self.state = np.zeros(len(self.state_names))
        self.status = 0
        self.info: dict[str, float] = {}

    @abstractmethod
    def reset(self, command: float, y: Any) -> None:
        """Put the block at rest at the operating point: command [m] applied, measurements ``y`` read."""

    @abstractmethod
    def step(self, u: float, y: Any) -> float:
        """Advance one sample: input ``u`` and measurements ``y`` in, output out (see the module docstring)."""

    @abstractmethod
    def params(self) -> dict[str, Any]:
        """Return the parameters as plain JSON-ready data (SI), enough for :meth:`from_params`."""

    @classmethod
    @abstractmethod
    def from_params(cls, params: Mapping[str, Any]) -> Block:
        """Build the block from :meth:`params`; validates every value."""

    def to_dict(self) -> dict[str, Any]:
        """``{"kind", "params", "state", "state_names"}``: what :func:`block_from_dict` reads back."""
        return {"kind": self.kind, "params": self.params(), "state_names": list(self.state_names),
                "state": [float(v) for v in self.state]}

    def set_state(self, state: Any) -> None:
        """Replace the explicit state (a float vector of ``len(state_names)``)."""
        try:
            arr = np.asarray(state, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ControllerError(f"{self.kind}.state: expected a list of {len(self.state_names)} numbers "
                                  f"({', '.join(self.state_names[:6])}{' ...' if len(self.state_names) > 6 else ''})"
                                  ) from None
        if arr.size != len(self.state_names):
            raise ControllerError(f"{self.kind}.state has {arr.size} values; this block has "
                                  f"{len(self.state_names)} ({', '.join(self.state_names)})")
        bad = [f"{name} = {float(v)!r}" for name, v in zip(self.state_names, arr) if not math.isfinite(v)]
        if bad:
            raise ControllerError(f"{self.kind}.state: {', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}: "
                                  "every entry must be a finite number")
        self.state = arr.copy()

    @property
    def last_command(self) -> float:
        """Return the command the block issued last [m] (a controller); NaN for a block that issues none."""
        return math.nan

    def check_state(self, state: np.ndarray) -> None:
        """Refuse a state the block could not have reached (a command outside the stroke); none by default.

        Called on a state read from a file (:func:`block_from_dict`) and before an export, not by
        :meth:`set_state`: a linearization sets states off the reachable set on purpose.
        """
        del state  # nothing to check for a block without limits

    def check_in_stroke(self, state: np.ndarray, name: str, low: float, high: float) -> None:
        """Refuse ``state[name]`` outside [low, high] (a command: the step promises one within the stroke)."""
        value = float(state[self.state_names.index(name)])
        if not low <= value <= high:
            raise ControllerError(f"{self.kind}.state.{name} = {value!r} m: must be within the stroke "
                                  f"[{low!r}, {high!r}] m")


_REGISTRY: dict[str, type[Block]] = {}


def register(cls: type[Block]) -> type[Block]:
    """Class decorator: make ``cls`` loadable by its ``kind`` (done once, at import)."""
    _REGISTRY[cls.kind] = cls
    return cls


def _known_kinds() -> dict[str, type[Block]]:
    from . import kalman, mpc, nmpc, pid, scheduled  # noqa: F401  (importing registers the kinds)

    return _REGISTRY


def block_from_dict(data: Mapping[str, Any], source: str = "controller") -> Block:
    """Rebuild a block from :meth:`Block.to_dict`; the state is restored when present."""
    if not isinstance(data, Mapping):
        raise ControllerError(f"{source}: expected a table with 'kind' and 'params', got {type(data).__name__}")
    kinds = _known_kinds()
    kind = data.get("kind")
    if kind not in kinds:
        raise ControllerError(f"{source}.kind = {kind!r}: must be one of {', '.join(sorted(kinds))}")
    if not isinstance(data.get("params"), Mapping):
        raise ControllerError(f"{source}.params: missing or not a table")
    block = kinds[kind].from_params(data["params"])
    if "state" in data:
        block.set_state(data["state"])
        block.check_state(block.state)
    return block


def save_controller(block: Block, path: str | Path) -> None:
    """Write ``block.to_dict()`` as JSON, all or nothing (a temporary file renamed into place)."""
    from pwmctl.output import write_outputs

    path = Path(path)
    data = block.to_dict()

    def write(target: str) -> None:
        with open(target, "w") as fh:
            json.dump(data, fh, indent=1, allow_nan=False)

    write_outputs(path.parent, {path.name: write})


def load_controller(path: str | Path) -> Block:
    """Read a controller (or estimator) written by :func:`save_controller`."""
    from pwmctl.output import read_json

    try:
        data = read_json(path, "controller")
    except ParameterError as exc:
        raise ControllerError(str(exc)) from None
    try:
        return block_from_dict(data, source=str(path))
    except ParameterError as exc:  # every message names the file
        message = str(exc)
        raise ControllerError(message if message.startswith(str(path)) else f"{path}: {message}") from None
