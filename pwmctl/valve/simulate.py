"""Simulation of the switched model: transient runs (Trajectory) and the periodic steady state.

Both run the compiled integrator of :mod:`pwmctl.valve.integrator` on Eq. 3.22 with the porting area of
Eqs. 3.12-3.21. A cycle starts where the porting window begins to open (s = 0).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.params import BAR, LPM, RPM, ParameterError, ValveParams
from pwmctl.valve import integrator
from pwmctl.valve.cycles import CycleStats

#: Sample buffer to allocate per cycle of a recorded run; a run that needs more is repeated with twice as much.
STEPS_PER_CYCLE_ESTIMATE = 400

#: Longest transient run, in cycles: about 160 recorded steps a cycle, so some 130 MB of samples at most.
MAX_RECORDED_CYCLES = 20_000


class SimulationError(RuntimeError):
    """The integrator could not complete a run (step size underflow, too many steps, no periodic state)."""


@dataclass(frozen=True)
class SolverOptions:
    """Tolerances of the compiled integrator and of the periodic-steady-state search.

    Attributes
    ----------
    rtol
        Relative tolerance per step on the pump pressure and, as a fraction of Qp, on the flows it drives.
        At the default the cycle-mean QL/QP is within 1e-5 (0.001 percentage point) of a Radau reference
        with rtol 1e-11, over the porting range and 2-140 bar (see ``tests/test_simulate.py``).
    atol
        Absolute tolerance per step on the pump pressure [Pa].
    periodic_tol
        The periodic steady state is accepted when |P(T) - P(0)| <= periodic_tol * max(PL, 1 bar).
    max_iterations
        Most one-cycle maps tried in the periodic-steady-state search.
    max_steps
        Most accepted steps in one run.

    """

    rtol: float = 1e-2
    atol: float = 1.0
    periodic_tol: float = 1e-9
    max_iterations: int = 50
    max_steps: int = 50_000_000

    def __post_init__(self) -> None:
        for name, low, high in (("rtol", 1e-13, 0.1), ("atol", 1e-12, 1e5), ("periodic_tol", 1e-15, 1e-3)):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and low <= value <= high):
                raise ParameterError(f"solver.{name} = {value!r} is outside the allowed range [{low:g}, {high:g}]")
        for name in ("max_iterations", "max_steps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ParameterError(f"solver.{name} = {value!r} must be a whole number >= 1")


def kernel_arguments(params: ValveParams) -> tuple[float, ...]:
    """Return the scalars the compiled kernels take, in SI: (T, S, x, W, Qp, Cd*sqrt(2/rho), 1/Rc0, PL, C)."""
    g, c, o = params.geometry, params.circuit, params.operating
    return (
        params.cycle_period,
        g.porting_travel_per_cycle,
        params.sleeve_position,
        g.diamond_side,
        c.pump_flow,
        c.discharge_coefficient * math.sqrt(2.0 / c.oil_density),
        1.0 / c.check_valve_resistance,
        o.load_pressure,
        c.compliance,
    )


_STATUS_TEXT = {
    integrator.STEP_TOO_SMALL: "the step size fell below 1e-15 of the cycle period",
    integrator.TOO_MANY_STEPS: "the run took more steps than solver.max_steps",
    integrator.NOT_CONVERGED: "the periodic steady state was not reached within solver.max_iterations cycles",
}


def _describe(params: ValveParams) -> str:
    o = params.operating
    return (f"operating point X = {o.sleeve_factor:g}, PL = {o.load_pressure / BAR:g} bar, "
            f"{o.shaft_speed / RPM:g} rpm")


def _periodic_tolerance(params: ValveParams, options: SolverOptions) -> float:
    return options.periodic_tol * max(params.operating.load_pressure, BAR)


def periodic_steady_state(params: ValveParams, options: SolverOptions | None = None) -> CycleStats:
    """Statistics of the periodic steady state of Eq. 3.22 at one operating point.

    The state is found by shooting on the one-cycle map P(0) -> P(T) with secant updates, until
    |P(T) - P(0)| <= ``options.periodic_tol`` * max(PL, 1 bar). Only that converged cycle is reported.

    Parameters
    ----------
    params
        Plant and operating point.
    options
        Solver tolerances; defaults to :class:`SolverOptions`.

    Raises
    ------
    SimulationError
        If the integrator fails or the search does not converge.

    """
    options = options or SolverOptions()
    status, iterations, residual, row = integrator.periodic_cycle(
        *kernel_arguments(params),
        options.rtol,
        options.atol,
        _periodic_tolerance(params, options),
        options.max_iterations,
    )
    if status != integrator.OK:
        raise SimulationError(f"{_STATUS_TEXT[status]} ({_describe(params)})")
    return check_physical(CycleStats.from_row(row, params, iterations=iterations, residual=residual), params)


#: A cycle whose volume balance is off by more than this fraction of the pumped volume is not a result (the
#: integrator conserves volume to round-off: 1e-16 measured).
BALANCE_TOLERANCE = 1e-9


def check_physical(stats: CycleStats, params: ValveParams) -> CycleStats:
    """Return ``stats`` if the cycle conserves volume and its flows are ones the pump can give; else refuse it.

    A result that breaks conservation is never reported as a result: the integrator could not resolve this
    operating point (its steps were too coarse for the cycle), whatever the periodic search said.
    """
    qp = stats.pump_flow
    problems = []
    if not abs(stats.volume_balance_error) <= BALANCE_TOLERANCE:
        problems.append(f"the volume balance is off by {stats.volume_balance_error:.3g} of the pumped volume")
    slack = 1e-6 * qp
    if not -slack <= stats.mean_valve_flow <= qp + slack or not -slack <= stats.mean_load_flow <= qp + slack:
        problems.append(f"its mean flows (valve {stats.mean_valve_flow / LPM:.4g}, load "
                        f"{stats.mean_load_flow / LPM:.4g} L/min) are not within the pump's {qp / LPM:.4g} L/min")
    if problems:
        raise SimulationError(f"no physical periodic state at this {_describe(params)}: " + "; ".join(problems)
                              + " (the integrator cannot resolve it; a smaller --rtol may)")
    return stats


def periodic_sweep(
    points: Sequence[ValveParams],
    options: SolverOptions | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
    chunk: int | None = None,
) -> list[CycleStats]:
    """Periodic steady states of many operating points, in parallel over the local cores.

    Parameters
    ----------
    points
        Parameter sets, one per operating point.
    options
        Solver tolerances.
    progress
        Called as ``progress(done, total)`` after each chunk.
    chunk
        Points per parallel batch (default: about 1/40 of the sweep, at least 8).

    Raises
    ------
    SimulationError
        If any point fails; the message names it.

    """
    options = options or SolverOptions()
    n = len(points)
    if n == 0:
        return []
    args = np.array([kernel_arguments(p) for p in points], dtype=float)
    ptol = np.array([_periodic_tolerance(p, options) for p in points])
    chunk = chunk or max(8, math.ceil(n / 40))
    results: list[CycleStats] = []
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        cols = [np.ascontiguousarray(args[start:stop, j]) for j in range(args.shape[1])]
        status, iterations, residual, rows = integrator.periodic_cycle_batch(
            *cols, options.rtol, options.atol, ptol[start:stop], options.max_iterations
        )
        for i in range(stop - start):
            if status[i] != integrator.OK:
                raise SimulationError(f"{_STATUS_TEXT[int(status[i])]} ({_describe(points[start + i])})")
            results.append(check_physical(
                CycleStats.from_row(rows[i], points[start + i], iterations=iterations[i], residual=residual[i]),
                points[start + i]))
        if progress is not None:
            progress(stop, n)
    return results


@dataclass(frozen=True)
class Trajectory:
    """A transient run of the switched model: accepted-step samples and per-cycle statistics.

    The samples are the integrator's own step ends, so they include every porting breakpoint and every check
    valve switching; they are not evenly spaced.

    Attributes
    ----------
    t, porting_area, pump_pressure, valve_flow, load_flow
        Arrays in SI (s, m^2, Pa, m^3/s, m^3/s).
    cycle_table
        The integrator's per-cycle statistics (one row per cycle touched by the run), from which
        :attr:`cycles` is built on first use.
    params
        The parameters of the run.

    """

    t: np.ndarray
    porting_area: np.ndarray
    pump_pressure: np.ndarray
    valve_flow: np.ndarray
    load_flow: np.ndarray
    cycle_table: np.ndarray
    params: ValveParams
    options: SolverOptions = field(default_factory=SolverOptions)

    @functools.cached_property
    def cycles(self) -> list[CycleStats]:
        """Statistics of each cycle touched by the run; the last may be partial (see ``CycleStats.duration``)."""
        return [CycleStats.from_row(row, self.params) for row in self.cycle_table]

    def complete_cycles(self) -> list[int]:
        """Return the indices of the cycles the run covers completely."""
        period = self.params.cycle_period
        return [i for i, c in enumerate(self.cycles) if c.duration >= period * (1.0 - 1e-9)]

    def averaged_cycles(self) -> list[int]:
        """Cycles the summary averages over: the complete ones after the first, as in §3.2-1.

        With fewer than two complete cycles, all complete cycles; with none, every (partial) cycle.
        """
        complete = self.complete_cycles()
        if len(complete) >= 2:
            return complete[1:]
        return complete or list(range(len(self.cycles)))

    def summary(self) -> dict[str, Any]:
        """Mean flows, pressures and efficiency over :meth:`averaged_cycles` (display units in the keys)."""
        chosen = [self.cycles[i] for i in self.averaged_cycles()]
        duration = sum(c.duration for c in chosen)

        def mean(attr: str) -> float:
            return sum(getattr(c, attr) * c.duration for c in chosen) / duration

        qp, pl = self.params.circuit.pump_flow, self.params.operating.load_pressure
        mean_p, mean_ql = mean("mean_pump_pressure"), mean("mean_load_flow")
        return {
            "duration_s": float(self.t[-1] - self.t[0]),
            "averaged_cycles": [i + 1 for i in self.averaged_cycles()],
            "cycles": len(self.cycles),
            "load_flow_ratio": mean_ql / qp,
            "efficiency": pl * mean_ql / (qp * mean_p) if mean_p > 0 else 0.0,
            "mean_pump_pressure_bar": mean_p / BAR,
            "max_pump_pressure_bar": max(c.max_pump_pressure for c in chosen) / BAR,
            "min_pump_pressure_bar": min(c.min_pump_pressure for c in chosen) / BAR,
            "mean_load_flow_lpm": mean_ql / LPM,
            "mean_valve_flow_lpm": mean("mean_valve_flow") / LPM,
            "pump_flow_lpm": qp / LPM,
            "load_pressure_bar": pl / BAR,
            "valve_dissipation_w": mean("valve_dissipation"),
            "check_valve_dissipation_w": mean("check_valve_dissipation"),
            "volume_balance_error": self.volume_balance_error(),
            "steps": int(self.t.size - 1),
        }

    def volume_balance_error(self) -> float:
        """(int Qp dt - int Qvalve dt - int QL dt - dVc) / int Qp dt over the whole run."""
        c = self.params.circuit
        pumped = sum(cy.pump_flow * cy.duration for cy in self.cycles)
        out = sum((cy.mean_valve_flow + cy.mean_load_flow) * cy.duration for cy in self.cycles)
        stored = c.compliance * (self.pump_pressure[-1] - self.pump_pressure[0])
        return float((pumped - out - stored) / pumped)

    def columns(self) -> dict[str, np.ndarray]:
        """Return the time series in display units, keyed by CSV column name."""
        return {
            "t_s": self.t,
            "porting_area_mm2": self.porting_area * 1e6,
            "pump_pressure_bar": self.pump_pressure / BAR,
            "valve_flow_lpm": self.valve_flow / LPM,
            "load_flow_lpm": self.load_flow / LPM,
        }

    def write_csv(self, path: str | Path) -> None:
        """Write :meth:`columns` as CSV."""
        from pwmctl.output import write_columns_csv

        write_columns_csv(path, self.columns())

    def plot(self, fig: Any = None) -> Any:
        """Plot what Fig. 3.3 shows: porting area, pump pressure, valve flow and load flow against time."""
        from pwmctl.reports.figures import trajectory_figure

        return trajectory_figure(self, fig)


def check_run(params: ValveParams, duration: float, initial_pressure: float) -> float:
    """Check a recorded run's duration and initial pump pressure; return its length in cycles."""
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ParameterError(f"duration = {duration!r} s is not allowed; it must be a finite number > 0")
    cycles = duration / params.cycle_period
    if cycles > MAX_RECORDED_CYCLES:
        raise ParameterError(
            f"duration = {duration:g} s is {cycles:.3g} cycles; a recorded run allows at most "
            f"{MAX_RECORDED_CYCLES} cycles ({MAX_RECORDED_CYCLES * params.cycle_period:g} s here)"
        )
    if not (isinstance(initial_pressure, (int, float)) and math.isfinite(initial_pressure) and initial_pressure >= 0):
        raise ParameterError(f"initial_pressure_bar = {initial_pressure / BAR!r} is not allowed; it must be >= 0")
    return cycles


def simulate(
    params: ValveParams,
    duration: float,
    *,
    initial_pressure: float = 0.0,
    options: SolverOptions | None = None,
) -> Trajectory:
    """Integrate Eq. 3.22 from t = 0 (the start of a cycle) for ``duration`` seconds.

    Parameters
    ----------
    params
        Plant and operating point; the sleeve is still.
    duration
        Simulated time [s], > 0.
    initial_pressure
        Pump pressure at t = 0 [Pa], >= 0.
    options
        Solver tolerances.

    """
    options = options or SolverOptions()
    cycles = check_run(params, duration, initial_pressure)
    capacity = int(STEPS_PER_CYCLE_ESTIMATE * (cycles + 1))
    while True:
        status, _, _, stats, t, p, area, qv, ql, n = integrator.integrate(
            float(initial_pressure), 0.0, float(duration), *kernel_arguments(params), options.rtol, options.atol,
            capacity, options.max_steps,
        )
        if status != integrator.RECORD_FULL:
            break
        capacity *= 2
    if status != integrator.OK:
        raise SimulationError(f"{_STATUS_TEXT[status]} ({_describe(params)})")
    return Trajectory(
        t=t[:n].copy(),
        porting_area=area[:n].copy(),
        pump_pressure=p[:n].copy(),
        valve_flow=qv[:n].copy(),
        load_flow=ql[:n].copy(),
        cycle_table=stats[stats[:, integrator.DURATION] > 0],
        params=params,
        options=options,
    )
