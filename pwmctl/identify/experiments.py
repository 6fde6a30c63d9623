"""Experiments on the switched plant, cycle by cycle: settled operating points, static sweeps, steps, PRBS, AC sweeps.

Everything runs on the full switched plant (:mod:`pwmctl.rig.kernel`), as a rig engineer would: the command is
held over each PWM cycle (a zero-order hold at the cycle rate, as a sampled controller applies it) and the
output is the mean load flow over each cycle. That cycle-synchronous average removes the switching ripple
exactly, so every experiment yields one input and one output sample per cycle.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pwmctl.params import BAR, LPM, MM, ParameterError, ValveParams
from pwmctl.rig import kernel
from pwmctl.rig.plant import initial_state, plant_constants, steady_load_pressure

# ---------------------------------------------------------------------------------------------------------------
# Running the switched plant cycle by cycle


@dataclass(frozen=True)
class IdentificationPoint:
    """An operating point of the switched plant, settled, from which experiments start.

    Attributes
    ----------
    params
        Plant, with ``operating.load_pressure`` at the steady load pressure of this point.
    state
        Full-plant state at the start of a cycle after settling.
    command
        Sleeve position command of the point [m].
    load_flow
        Mean load flow at the point [m^3/s] (over the last second of settling).
    load_pressure
        Mean load pressure [Pa].
    period
        PWM cycle period [s].

    """

    params: ValveParams
    state: np.ndarray
    command: float
    load_flow: float
    load_pressure: float
    period: float


class BelowPrechargeError(ParameterError):
    """The steady load pressure is below an accumulator's precharge: the accumulator is empty there."""


def _run(point_params: ValveParams, state: np.ndarray, commands: np.ndarray, rtol: float = 1e-2
         ) -> tuple[np.ndarray, np.ndarray]:
    k = plant_constants(point_params)
    status, end, means = kernel.run_cycles(state, np.ascontiguousarray(commands, dtype=float), k, rtol, 1.0, 10**9)
    if status != 0:
        from pwmctl.valve.simulate import _STATUS_TEXT, SimulationError

        raise SimulationError(f"the switched plant failed during an experiment: {_STATUS_TEXT[status]}")
    return end, means


def settle_point(params: ValveParams, sleeve_position: float | None = None, *, settle: float = 3.0
                 ) -> IdentificationPoint:
    """Bring the switched plant to a steady operating point and return it.

    The load pressure starts at the value where the valve's mean delivered flow equals the needle valve's
    (:func:`pwmctl.rig.plant.steady_load_pressure`), then the full plant runs ``settle`` seconds.
    """
    if params.load is None:
        raise ParameterError("identification needs a plant with a load line (the omara-rig preset has one)")
    x = params.sleeve_position if sleeve_position is None else sleeve_position
    g = params.geometry
    p = dataclasses.replace(params, operating=dataclasses.replace(
        params.operating, sleeve_factor=2 * x / g.diamond_diagonal))
    pl = steady_load_pressure(p)
    load = p.load
    precharge = max(load.precharge_pressure if load.accumulator_volume > 0 else 0.0,
                    load.end_precharge_pressure if load.end_accumulator_volume > 0 else 0.0)
    if pl < precharge:
        # With the accumulator empty the load node keeps only the line's oil; its fast mode with the line's
        # inertance makes the ideal check valve chatter, a different plant from the one identified here.
        raise BelowPrechargeError(f"steady load pressure {pl / BAR:.1f} bar at X = {p.operating.sleeve_factor:.2f} is "
                             f"below the accumulator precharge {precharge / BAR:g} bar")
    p = dataclasses.replace(p, operating=dataclasses.replace(p.operating, load_pressure=pl))
    period = p.cycle_period
    n = max(2, round(settle / period))
    end, means = _run(p, initial_state(p), np.full(n, x))
    last = means[-round(1.0 / period):]
    return IdentificationPoint(params=p, state=end, command=x, load_flow=float(last[:, 0].mean()),
                               load_pressure=float(last[:, 1].mean()), period=period)


def respond(point: IdentificationPoint, commands: np.ndarray) -> np.ndarray:
    """Mean load flow of each cycle [m^3/s] while ``commands`` [m] are held cycle by cycle from the point."""
    return _run(point.params, point.state, commands)[1][:, 0]


# ---------------------------------------------------------------------------------------------------------------
# Experiments


def settled_envelope(params: ValveParams, sleeve_factors: Sequence[float], needle_areas: Sequence[float], settle: float
              ) -> Any:
    """Yield (needle area, sleeve factor, settled point or None below the precharge) over the envelope."""
    for area in needle_areas:
        p = dataclasses.replace(params, load=dataclasses.replace(params.load, needle_valve_area=area))
        for X in sleeve_factors:
            try:
                yield area, X, settle_point(p, X * p.geometry.diamond_diagonal / 2, settle=settle)
            except BelowPrechargeError:
                yield area, X, None


def static_sweep(params: ValveParams, sleeve_factors: Sequence[float], needle_areas: Sequence[float],
                 progress: Callable[[int, int], None] | None = None) -> list[dict[str, float]]:
    """Steady mean load flow against sleeve position at several loads (needle-valve openings [m^2])."""
    rows = []
    total = len(sleeve_factors) * len(needle_areas)
    for area, X, pt in settled_envelope(params, sleeve_factors, needle_areas, settle=2.0):
        rows.append({"needle_area_mm2": area / MM**2, "sleeve_factor": X,
                     "sleeve_position_mm": X * params.geometry.diamond_diagonal / 2 / MM,
                     "load_flow_lpm": math.nan if pt is None else pt.load_flow / LPM,
                     "load_pressure_bar": math.nan if pt is None else pt.load_pressure / BAR})
        if progress:
            progress(len(rows), total)
    return rows


def step_test(point: IdentificationPoint, amplitude: float, *, before: float = 0.5, after: float = 20.0
              ) -> dict[str, Any]:
    """Step the sleeve command by ``amplitude`` [m] from a settled point; return gain, delay, time constant."""
    nb, na = round(before / point.period), round(after / point.period)
    u = np.r_[np.full(nb, point.command), np.full(na, point.command + amplitude)]
    y = respond(point, u)
    y0 = y[:nb].mean()
    final = y[-round(2.0 / point.period):].mean()
    gain = (final - y0) / amplitude
    dy = (y[nb:] - y0) / (final - y0)
    crossed = np.nonzero(dy >= 0.632)[0]
    started = np.nonzero(dy >= 0.02)[0]
    return {
        "sleeve_position_mm": point.command / MM,
        "amplitude_mm": amplitude / MM,
        "load_pressure_bar": point.load_pressure / BAR,
        "gain_lpm_per_mm": gain * MM / LPM,
        "time_constant_s": float(crossed[0] * point.period) if crossed.size else math.nan,
        "apparent_delay_s": float(started[0] * point.period) if started.size else math.nan,
        "u": u - point.command,
        "y": y - y0,
    }


def prbs(n: int, clock: int, seed: int) -> np.ndarray:
    """Return a random +-1 sequence, n samples long, that switches only at multiples of ``clock`` samples."""
    rng = np.random.default_rng(seed)
    levels = rng.choice([-1.0, 1.0], size=math.ceil(n / clock))
    return np.repeat(levels, clock)[:n]


def ac_sweep(point: IdentificationPoint, frequencies: Sequence[float], amplitude: float, *, settle: float = 20.0,
             min_window: float = 5.0, progress: Callable[[int, int], None] | None = None) -> list[dict[str, float]]:
    """Frequency response by single-sine tests, one per frequency, with cycle-synchronous averaging.

    The sine is held cycle by cycle (the controller's zero-order hold). After ``settle`` seconds the response
    is projected on the excitation over a whole number of periods (at least two, and at least ``min_window``
    seconds). The coherence is the magnitude-squared coherence across those periods (1: all of the output at
    that frequency is linear response to the input); ``magnitude_sigma`` is the standard error of the magnitude
    from the residual after removing the sinusoid.
    """
    T = point.period
    out = []
    for i, f in enumerate(frequencies):
        if not 0 < f < 0.5 / T:
            raise ParameterError(f"frequency {f:g} Hz is outside (0, {0.5 / T:g}) Hz, the PWM Nyquist band")
        # A whole number of periods in a whole number of cycles: choose the cycle count, adjust the frequency.
        # Both even, so that the window splits into at least two segments of whole periods and whole cycles.
        periods = 2 * math.ceil(max(2, min_window * f) / 2)
        n_meas = 2 * max(1, round(periods / (2 * f * T)))
        f_used = periods / (n_meas * T)
        if not f_used < 0.5 / T:
            raise ParameterError(f"frequency {f:g} Hz is too close to the PWM Nyquist frequency {0.5 / T:g} Hz")
        n_settle = round(settle / T)
        k = np.arange(n_settle + n_meas)
        u = amplitude * np.sin(2 * math.pi * f_used * k * T)
        y = respond(point, point.command + u)
        um, ym = u[n_settle:], y[n_settle:] - y[n_settle:].mean()
        basis = np.exp(-2j * math.pi * f_used * np.arange(n_meas) * T)
        U = um @ basis
        Y = ym @ basis
        H = Y / U
        # Residual after removing the fitted sinusoid (and the mean): the part of y not explained at f.
        model = np.real((Y * 2 / n_meas) * np.conj(basis))
        residual = ym - model
        sigma = float(np.sqrt(np.mean(residual**2) * 2 / n_meas)) / amplitude
        segments = math.gcd(n_meas, periods)  # each segment: whole periods in whole cycles
        seg = n_meas // segments
        Us = np.array([um[j * seg:(j + 1) * seg] @ basis[:seg] for j in range(segments)])
        Ys = np.array([ym[j * seg:(j + 1) * seg] @ basis[:seg] for j in range(segments)])
        coherence = float(abs(np.sum(np.conj(Us) * Ys)) ** 2 / (np.sum(abs(Us) ** 2) * np.sum(abs(Ys) ** 2)))
        out.append({"frequency_hz": f_used, "response": complex(H), "coherence": coherence,
                    "magnitude_sigma": sigma})
        if progress:
            progress(i + 1, len(frequencies))
    return out
