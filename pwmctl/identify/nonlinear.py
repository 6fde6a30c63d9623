"""The nonlinear cycle-averaged model: tabulated from the thesis model, validated against the switched plant.

The model itself (its equations, its casadi functions, its file entry) is :mod:`controllers.nonlinear_model`;
here it is built from a plant's parameters and checked on records of the full switched plant where the linear
model is known to be poor: large sleeve steps across the envelope, and a sleeve step after the needle valve has
opened and the load pressure has fallen from about 88 to 55 bar.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import control
import numpy as np

from controllers.nonlinear_model import RK4_STEP, NonlinearModel
from pwmctl.identify.experiments import IdentificationPoint, settle_point
from pwmctl.identify.fitting import nrmse_fit
from pwmctl.params import BAR, LPM, MM, ParameterError, ValveParams
from pwmctl.rig import kernel
from pwmctl.rig.plant import delivered_flow, plant_constants

#: Grid of the delivered-flow table: positions over the stroke, pressures (geometric), pump speeds.
TABLE_POSITIONS = 41
TABLE_PRESSURES = 18
TABLE_SPEED_RATIOS = (0.7, 0.85, 1.0, 1.15, 1.3)


def table_pressures(params: ValveParams, n: int = TABLE_PRESSURES) -> np.ndarray:
    """Return the load-node pressures of the table [Pa].

    Geometric, from just above the precharge to where the needle, a quarter more closed than nominal, passes 1.3
    times the pump's flow.
    """
    k = plant_constants(params)
    load = params.load
    floor = max(load.precharge_pressure if load.accumulator_volume > 0 else 0.0,
                load.end_precharge_pressure if load.end_accumulator_volume > 0 else 0.0, 1.0 * BAR)
    top = (1.3 * k[kernel.PUMP_FLOW] / (k[kernel.NEEDLE_GAIN] * 0.75)) ** 2
    return np.geomspace(1.05 * floor, max(top, 4 * floor), n)


def nonlinear_model(params: ValveParams, *, operating_point: IdentificationPoint | None = None,
                    positions: int = TABLE_POSITIONS, pressures: int = TABLE_PRESSURES,
                    speed_ratios: Sequence[float] = TABLE_SPEED_RATIOS,
                    progress: Callable[[int, int], None] | None = None) -> NonlinearModel:
    """Tabulate the valve's mean delivered flow and collect the servo's and load line's constants.

    Parameters
    ----------
    params
        The plant (sleeve, load line; a pump drive gives the table its speed axis).
    operating_point
        The settled point the linear models were identified at (default: settle ``params``' own).
    positions, pressures, speed_ratios
        The table's grid: points over the stroke, pressures (:func:`table_pressures`), pump speeds over nominal.
    progress
        Called with (table entries done, total).

    """
    from pwmctl.valve.simulate import SolverOptions

    if params.load is None or params.sleeve is None:
        raise ParameterError("a nonlinear averaged model needs a plant with a sleeve and a load line "
                             "(the omara-rig preset has them)")
    point = operating_point or settle_point(params)
    k = plant_constants(params)
    x_grid = np.linspace(0.0, params.full_stroke, positions)
    p_grid = table_pressures(params, pressures)
    drive = params.drive
    n0 = drive.pump_speed if drive is not None else k[kernel.VALVE_SPEED]
    n_grid = n0 * np.asarray(speed_ratios, dtype=float) if drive is not None else np.array([n0])
    # rtol 1e-5: 0.5 ms a periodic state against 1.5 ms at 1e-6, and 4e-7 L/min from it, against the
    # interpolation's 0.02 L/min between grid points.
    options = SolverOptions(rtol=1e-5, atol=1e-3)
    flow = np.empty((x_grid.size, p_grid.size, n_grid.size))
    total, done = flow.size, 0
    for c, n in enumerate(n_grid):
        plant = params if drive is None else dataclasses.replace(params, drive=dataclasses.replace(drive,
                                                                                                   pump_speed=n))
        for b, pa in enumerate(p_grid):
            for a, x in enumerate(x_grid):
                flow[a, b, c] = max(delivered_flow(plant, float(x), float(pa), options), 0.0)
                done += 1
            if progress:
                progress(done, total)
    s = params.sleeve
    w = 2 * math.pi * s.servo_frequency
    load = params.load
    line_c = load.line_volume / params.circuit.bulk_modulus
    # The fastest modes: the servo's, and the line's inertance against its two nodes' compliances in series.
    a_c = kernel.node_compliance(point.load_pressure, k)
    b_c = kernel.end_volume_compliance(point.load_pressure, k)[1] if k[kernel.HAS_END] else math.inf
    series = a_c * b_c / (a_c + b_c) if math.isfinite(b_c) else a_c
    omega = max(w, 1.0 / math.sqrt(k[kernel.INERTANCE] * series))
    period = params.cycle_period
    substeps = max(4, math.ceil(period * omega / RK4_STEP))
    return NonlinearModel(
        sample_time=period, positions=x_grid, pressures=p_grid, speeds=n_grid, flow=flow,
        mass=s.mass, viscous_damping=s.viscous_damping, servo_kp=k[kernel.KP], servo_kd=k[kernel.KD],
        force_limit=s.force_limit, stroke=params.full_stroke,
        accumulator_volume=load.accumulator_volume, precharge_pressure=load.precharge_pressure,
        polytropic_exponent=load.polytropic_exponent, line_compliance=line_c,
        inertance=k[kernel.INERTANCE], needle_gain=k[kernel.NEEDLE_GAIN], needle_area=load.needle_valve_area,
        end_volume=load.end_accumulator_volume if k[kernel.HAS_END] else 0.0,
        end_precharge_pressure=load.end_precharge_pressure if k[kernel.HAS_END] else 0.0,
        end_compliance=k[kernel.C_END] if k[kernel.HAS_END] else 0.0,
        command0=point.command, flow0=point.load_flow, load_pressure0=point.load_pressure, pump_speed0=n0,
        substeps=substeps)


# ---------------------------------------------------------------------------------------------------------------
# Validation on the switched plant


def _switched_record(point: IdentificationPoint, commands: np.ndarray, needle_areas: np.ndarray
                     ) -> np.ndarray:
    """Mean load flow per cycle [m^3/s] from the point, the command and the needle opening held cycle by cycle."""
    out = np.empty(commands.size)
    st = point.state
    start = 0
    while start < commands.size:
        area = needle_areas[start]
        stop = start + int(np.argmax(needle_areas[start:] != area)) if np.any(needle_areas[start:] != area) \
            else commands.size
        p = dataclasses.replace(point.params, load=dataclasses.replace(point.params.load, needle_valve_area=area))
        k = plant_constants(p)
        status, st, means = kernel.run_cycles(st, np.ascontiguousarray(commands[start:stop]), k, 1e-2, 1.0, 10**9)
        if status != 0:
            from pwmctl.valve.simulate import SimulationError

            raise SimulationError("the switched plant failed during a validation record")
        out[start:stop] = means[:, 0]
        start = stop
    return out


def validation_records(params: ValveParams, model: NonlinearModel, linear: Any, *,
                       step_mm: float = 2.0, factors: Sequence[float] = (2.5, 3.5, 4.5),
                       progress: Callable[[int, int], None] | None = None) -> list[dict[str, Any]]:
    """Fit of the nonlinear and the linear model on records of the switched plant.

    Records: sleeve steps of +-``step_mm`` from settled points at the sleeve ``factors`` (3 s each, the step at
    0.5 s); and the load-disturbance record: the needle valve opening 0.8 -> 1.0 mm^2 (as the shipped scenario;
    scaled to the plant's nominal opening) at 0.5 s with the sleeve held, then a sleeve step of -1 mm at 4 s,
    to 8 s. The linear model is driven by the sleeve's deviation and offset by the record's flow just before its
    step (it has no needle input); the nonlinear model is given the needle opening and runs the whole record.
    A fit is 100 (1 - |y - y_model| / |y - mean y|) over the window after the step, where the models differ.
    ``linear`` is the linear model's discrete form at the cycle rate (a python-control system, m -> m^3/s).
    """
    T = params.cycle_period
    records = []
    cases: list[tuple[str, float, float, float]] = []  # name, factor, sleeve step [m], needle ratio
    for X in factors:
        for sign in (1, -1):
            cases.append((f"step {sign * step_mm:+g} mm at X = {X:g}", X, sign * step_mm * MM, 1.0))
    cases.append(("load disturbance: needle x1.25 at 0.5 s, step -1 mm at 4 s", params.operating.sleeve_factor,
                  -1.0 * MM, 1.25))
    for i, (name, X, step, needle_ratio) in enumerate(cases):
        x0 = X * params.geometry.diamond_diagonal / 2
        x_step = min(max(x0 + step, 0.0), params.full_stroke)
        point = settle_point(params, x0, settle=4.0)
        area0 = params.load.needle_valve_area
        if needle_ratio == 1.0:
            n, at = round(3.0 / T), round(0.5 / T)
            areas = np.full(n, area0)
        else:
            n, at = round(8.0 / T), round(4.0 / T)
            areas = np.where(np.arange(n) >= round(0.5 / T), area0 * needle_ratio, area0)
        u = np.where(np.arange(n) >= at, x_step, x0)
        y = _switched_record(point, u, areas)
        z0 = model.steady_state(x0, needle_area=area0)
        # The model starts at its own steady state: the table's flow at x0 differs from the plant's by its
        # interpolation error; that offset is removed, so the fit shows the dynamics.
        z0_flow = model.needle_flow(z0[2] * BAR if not model.has_end_node else z0[4] * BAR)
        pp = np.column_stack([areas / model.needle_area, np.ones(n), np.zeros(n)])
        _, y_nl = model.simulate(u, z0, pp)
        y_nl = y_nl - z0_flow + point.load_flow
        _, y_red = model.simulate(u, z0, pp, reduced=True)
        y_red = y_red - z0_flow + point.load_flow
        before = y[at - 1]
        y_lin = before + np.asarray(control.forced_response(linear, U=u - x0).outputs).ravel()
        window = slice(at, n)
        records.append({
            "name": name, "sleeve_position_mm": x0 / MM, "step_mm": (x_step - x0) / MM,
            "needle_area_mm2": [area0 / MM**2, float(areas[-1]) / MM**2],
            "load_pressure_bar": point.load_pressure / BAR,
            "fit_nonlinear_percent": nrmse_fit(y[window], y_nl[window]),
            "fit_linear_percent": nrmse_fit(y[window], y_lin[window]),
            "fit_reduced_percent": nrmse_fit(y[window], y_red[window]),
            "final_error_nonlinear_lpm": float(y_nl[-1] - y[-1]) / LPM,
            "final_error_linear_lpm": float(y_lin[-1] - y[-1]) / LPM,
            "t": np.arange(1, n + 1) * T, "u": u, "y": y, "y_nonlinear": y_nl, "y_linear": y_lin, "y_reduced": y_red,
        })
        if progress:
            progress(i + 1, len(cases))
    return records


def table_check(params: ValveParams, model: NonlinearModel, samples: int = 12, seed: int = 0
                ) -> dict[str, float]:
    """Largest error of the table's interpolant against the thesis model at random points inside the grid."""
    from pwmctl.valve.simulate import SolverOptions

    rng = np.random.default_rng(seed)
    tight = SolverOptions(rtol=1e-6, atol=1e-3)
    worst = 0.0
    for _ in range(samples):
        x = rng.uniform(model.positions[1], model.positions[-2])
        pa = math.exp(rng.uniform(math.log(model.pressures[1]), math.log(model.pressures[-2])))
        worst = max(worst, abs(model.delivered_flow(x, pa) - max(delivered_flow(params, x, pa, tight), 0.0)))
    return {"max_interpolation_error_lpm": worst / LPM, "points": samples, "seed": seed}
