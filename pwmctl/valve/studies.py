"""The parameter studies of §3.2 (Figs. 3.4, 3.5, 3.6, 3.9, 3.10) as tables, computed in one parallel sweep."""

from __future__ import annotations

import csv
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pwmctl.params import (
    BAR,
    MM,
    RPM,
    Circuit,
    OperatingPoint,
    ParameterError,
    ValveGeometry,
    ValveParams,
    check_field,
)
from pwmctl.valve.baselines import bleed_off_efficiency, meter_in_efficiency, pressure_centering_efficiency
from pwmctl.valve.cycles import CycleStats
from pwmctl.valve.simulate import SolverOptions, periodic_sweep

DEFAULT_LOAD_PRESSURES = (5.0 * BAR, 20.0 * BAR, 65.0 * BAR, 100.0 * BAR, 140.0 * BAR)
DEFAULT_SHAFT_SPEEDS = (900.0 * RPM, 1800.0 * RPM, 3600.0 * RPM, 7200.0 * RPM, 14400.0 * RPM)
DEFAULT_DIAMETERS = (19.05 * MM, 38.1 * MM)
DEFAULT_COMPLIANCE_SCALES = (1.0, 2.0)
#: The most sleeve positions, and values per list, that a map takes (its cost grows as their product).
MAX_POSITIONS = 1001


@dataclass(frozen=True)
class StudyResult:
    """One study as a table: one row per operating point, display units in the column names.

    Attributes
    ----------
    name
        File stem, e.g. ``fig3_4_load_flow``.
    title
        What the study shows.
    series
        The column that distinguishes the curves.
    rows
        The table.

    """

    name: str
    title: str
    series: str
    rows: list[dict[str, float]] = field(default_factory=list)

    def column(self, key: str) -> np.ndarray:
        """One column as an array."""
        return np.array([row[key] for row in self.rows], dtype=float)

    def curves(self) -> dict[float, list[dict[str, float]]]:
        """Rows grouped by the series column, in order of first appearance."""
        out: dict[float, list[dict[str, float]]] = {}
        for row in self.rows:
            out.setdefault(row[self.series], []).append(row)
        return out

    def write_csv(self, path: str | Path) -> None:
        """Write the table as CSV."""
        keys = list(self.rows[0])
        with open(path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=keys)
            writer.writeheader()
            for row in self.rows:
                writer.writerow({k: f"{v:.10g}" for k, v in row.items()})


def _variant(base: ValveParams, *, load_pressure: float, position: float, shaft_speed: float | None = None,
             compliance_scale: float | None = None, shaft_diameter: float | None = None) -> ValveParams:
    geometry = base.geometry
    if shaft_diameter is not None:
        geometry = dataclasses.replace(geometry, shaft_diameter=shaft_diameter)
    circuit = base.circuit
    if compliance_scale is not None:
        circuit = dataclasses.replace(circuit, compliance_scale=compliance_scale)
    operating = dataclasses.replace(
        base.operating,
        load_pressure=load_pressure,
        sleeve_factor=position * geometry.max_sleeve_factor,
        shaft_speed=base.operating.shaft_speed if shaft_speed is None else shaft_speed,
    )
    return ValveParams(geometry=geometry, circuit=circuit, operating=operating)


def _row(p: ValveParams, stats: CycleStats, position: float) -> dict[str, float]:
    return {
        "load_pressure_bar": p.operating.load_pressure / BAR,
        "normalized_sleeve_position": position,
        "sleeve_factor": p.operating.sleeve_factor,
        "shaft_speed_rpm": p.operating.shaft_speed / RPM,
        "compliance_scale": p.circuit.compliance_scale,
        "shaft_diameter_mm": p.geometry.shaft_diameter / MM,
        "load_flow_ratio": stats.load_flow_ratio,
        "efficiency": stats.efficiency,
        "mean_pump_pressure_bar": stats.mean_pump_pressure / BAR,
        "pressure_ripple_bar": stats.pressure_ripple / BAR,
    }


def map_studies(
    base: ValveParams,
    *,
    positions: int = 21,
    load_pressures: Sequence[float] = DEFAULT_LOAD_PRESSURES,
    shaft_speeds: Sequence[float] = DEFAULT_SHAFT_SPEEDS,
    compliance_scales: Sequence[float] = DEFAULT_COMPLIANCE_SCALES,
    shaft_diameters: Sequence[float] = DEFAULT_DIAMETERS,
    speed_study_pressure: float = 65.0 * BAR,
    relief_pressure: float | None = None,
    options: SolverOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, StudyResult]:
    """Compute the studies of §3.2 around ``base``, sharing every operating point they have in common.

    Sleeve positions are normalized: 0 is X = 0 (the valve never opens) and 1 is the largest X whose window
    fits in a cycle. Every study uses ``positions`` evenly spaced positions.

    Parameters
    ----------
    base
        Plant and the operating point whose speed, compliance and diameter are the nominal ones.
    positions
        Number of normalized sleeve positions, >= 2.
    load_pressures
        Load pressures [Pa] of Figs. 3.4, 3.5, 3.6 and 3.10.
    shaft_speeds
        Shaft speeds [rad/s] of Fig. 3.9, at ``speed_study_pressure``.
    compliance_scales
        Compliance multipliers of Fig. 3.6.
    shaft_diameters
        Shaft diameters [m] of Fig. 3.10.
    speed_study_pressure
        Load pressure of Fig. 3.9 [Pa] (65 bar in the thesis).
    relief_pressure
        Pump pressure of the meter-in and pressure-centering baselines [Pa]; default: the highest load
        pressure plus 10 bar.
    options
        Solver tolerances.
    progress
        ``progress(done, total)`` callback.

    Returns
    -------
    dict
        ``fig3_4_load_flow``, ``fig3_5_efficiency``, ``fig3_6_compliance``, ``fig3_9_shaft_speed``,
        ``fig3_10_shaft_diameter``.

    """
    if isinstance(positions, bool) or not isinstance(positions, int) or not 2 <= positions <= MAX_POSITIONS:
        raise ParameterError(f"positions = {positions!r} is not allowed; it must be a whole number in "
                             f"[2, {MAX_POSITIONS}]")
    # Each list is checked against the range of the parameter it sets, in one place (params.check_field).
    for label, values, kind, name in (("load_pressures_bar", load_pressures, OperatingPoint, "load_pressure"),
                                      ("shaft_speeds_rpm", shaft_speeds, OperatingPoint, "shaft_speed"),
                                      ("compliance_scales", compliance_scales, Circuit, "compliance_scale"),
                                      ("shaft_diameters_mm", shaft_diameters, ValveGeometry, "shaft_diameter")):
        if len(values) == 0:
            raise ParameterError(f"{label} is empty; give at least one value")
        if len(values) > MAX_POSITIONS:
            raise ParameterError(f"{label} holds {len(values)} values; at most {MAX_POSITIONS} are allowed")
        for i, v in enumerate(values):
            check_field(kind, name, v, label=f"{label}[{i}]")
    top = max(load_pressures)
    if relief_pressure is not None:
        check_field(OperatingPoint, "load_pressure", relief_pressure, label="relief_pressure_bar")
    relief = top + 10.0 * BAR if relief_pressure is None else relief_pressure
    if relief < top:
        raise ParameterError(
            f"relief_pressure_bar = {relief / BAR:g} is below the highest load pressure {top / BAR:g} bar"
        )
    grid = np.linspace(0.0, 1.0, positions)
    plans: dict[str, list[tuple[ValveParams, float]]] = {"load": [], "compliance": [], "speed": [], "diameter": []}
    for pl in load_pressures:
        for z in grid:
            plans["load"].append((_variant(base, load_pressure=pl, position=z), z))
    for scale in compliance_scales:
        for pl in load_pressures:
            for z in grid:
                plans["compliance"].append((_variant(base, load_pressure=pl, position=z, compliance_scale=scale), z))
    for n in shaft_speeds:
        for z in grid:
            plans["speed"].append((_variant(base, load_pressure=speed_study_pressure, position=z, shaft_speed=n), z))
    for dia in shaft_diameters:
        for pl in load_pressures:
            for z in grid:
                plans["diameter"].append((_variant(base, load_pressure=pl, position=z, shaft_diameter=dia), z))
    unique = list(dict.fromkeys(p for plan in plans.values() for p, _ in plan))
    stats = dict(zip(unique, periodic_sweep(unique, options, progress=progress)))

    def rows(plan: str) -> list[dict[str, float]]:
        return [_row(p, stats[p], z) for p, z in plans[plan]]

    load_rows = rows("load")
    efficiency_rows = []
    for row in load_rows:
        pl = row["load_pressure_bar"] * BAR
        efficiency_rows.append({
            **row,
            "bleed_off_efficiency": float(bleed_off_efficiency(row["load_flow_ratio"])),
            "meter_in_efficiency": float(meter_in_efficiency(row["load_flow_ratio"], pl, relief)),
            "pressure_centering_efficiency": float(pressure_centering_efficiency(pl, relief)),
            "relief_pressure_bar": relief / BAR,
        })
    speed_rows = [{**row, "bleed_off_efficiency": float(bleed_off_efficiency(row["load_flow_ratio"]))}
                  for row in rows("speed")]
    return {
        "fig3_4_load_flow": StudyResult(
            "fig3_4_load_flow", "Normalized load flow against normalized sleeve position (Fig. 3.4)",
            "load_pressure_bar", load_rows),
        "fig3_5_efficiency": StudyResult(
            "fig3_5_efficiency", "Efficiency against QL/QP, with the Chapter 2 baselines (Fig. 3.5)",
            "load_pressure_bar", efficiency_rows),
        "fig3_6_compliance": StudyResult(
            "fig3_6_compliance", "Effect of the compliance on the efficiency (Fig. 3.6)",
            "compliance_scale", rows("compliance")),
        "fig3_9_shaft_speed": StudyResult(
            "fig3_9_shaft_speed",
            f"Effect of valve shaft speed on the efficiency at {speed_study_pressure / BAR:g} bar (Fig. 3.9)",
            "shaft_speed_rpm", speed_rows),
        "fig3_10_shaft_diameter": StudyResult(
            "fig3_10_shaft_diameter", "Effect of valve shaft diameter on the efficiency (Fig. 3.10)",
            "shaft_diameter_mm", rows("diameter")),
    }

