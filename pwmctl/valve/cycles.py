"""Cycle statistics: mean flows, QL/QP, efficiency (Eq. 3.23), dissipation (Eq. 2.7), ripple."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pwmctl.params import BAR, LPM, ValveParams
from pwmctl.valve import integrator


@dataclass(frozen=True)
class CycleStats:
    """Statistics of one porting cycle (SI units).

    ``converged`` and ``iterations`` describe the periodic-steady-state search where the cycle came from one;
    for a cycle of a transient run they are True and 0.
    """

    duration: float
    pump_flow: float
    load_pressure: float
    mean_valve_flow: float
    mean_load_flow: float
    mean_pump_pressure: float
    max_pump_pressure: float
    min_pump_pressure: float
    max_load_flow: float
    min_load_flow: float
    valve_dissipation: float
    check_valve_dissipation: float
    pressure_start: float
    pressure_end: float
    volume_balance_error: float
    steps: int
    rejected_steps: int
    check_valve_events: int
    iterations: int = 0
    periodic_residual: float = 0.0
    converged: bool = True

    @property
    def load_flow_ratio(self) -> float:
        """QL/QP: mean load flow over pump flow, as a fraction."""
        return self.mean_load_flow / self.pump_flow

    @property
    def efficiency(self) -> float:
        """Eq. 3.23: PL * int QL dt / (Qp * int Pp dt), as a fraction."""
        if self.mean_pump_pressure <= 0.0:
            return 0.0
        return self.load_pressure * self.mean_load_flow / (self.pump_flow * self.mean_pump_pressure)

    @property
    def pump_power(self) -> float:
        """Mean hydraulic power delivered by the pump, Qp * mean(Pp) [W]."""
        return self.pump_flow * self.mean_pump_pressure

    @property
    def load_power(self) -> float:
        """Mean power delivered to the load, PL * mean(QL) [W]."""
        return self.load_pressure * self.mean_load_flow

    @property
    def pressure_ripple(self) -> float:
        """Peak-to-peak pump pressure over the cycle [Pa]."""
        return self.max_pump_pressure - self.min_pump_pressure

    @classmethod
    def from_row(
        cls,
        row: np.ndarray,
        params: ValveParams,
        *,
        iterations: int = 0,
        residual: float = 0.0,
        converged: bool = True,
    ) -> CycleStats:
        """Build from one row of the integrator's per-cycle statistics."""
        duration = float(row[integrator.DURATION])
        qp = params.circuit.pump_flow
        pumped = qp * duration
        stored = params.circuit.compliance * (row[integrator.P_END] - row[integrator.P_START])
        balance = pumped - row[integrator.INT_VALVE_FLOW] - row[integrator.INT_LOAD_FLOW] - stored
        return cls(
            duration=duration,
            pump_flow=qp,
            load_pressure=params.operating.load_pressure,
            mean_valve_flow=float(row[integrator.INT_VALVE_FLOW] / duration),
            mean_load_flow=float(row[integrator.INT_LOAD_FLOW] / duration),
            mean_pump_pressure=float(row[integrator.INT_PUMP_PRESSURE] / duration),
            max_pump_pressure=float(row[integrator.P_MAX]),
            min_pump_pressure=float(row[integrator.P_MIN]),
            max_load_flow=float(row[integrator.LOAD_FLOW_MAX]),
            min_load_flow=float(row[integrator.LOAD_FLOW_MIN]),
            valve_dissipation=float(row[integrator.INT_VALVE_POWER] / duration),
            check_valve_dissipation=float(row[integrator.INT_CHECK_POWER] / duration),
            pressure_start=float(row[integrator.P_START]),
            pressure_end=float(row[integrator.P_END]),
            volume_balance_error=float(balance / pumped),
            steps=int(row[integrator.STEPS]),
            rejected_steps=int(row[integrator.REJECTED]),
            check_valve_events=int(row[integrator.EVENTS]),
            iterations=int(iterations),
            periodic_residual=float(residual),
            converged=bool(converged),
        )

    def to_dict(self) -> dict[str, Any]:
        """Return the statistics with display units in the key names (the CLI's JSON vocabulary)."""
        return {
            "load_flow_ratio": self.load_flow_ratio,
            "efficiency": self.efficiency,
            "mean_pump_pressure_bar": self.mean_pump_pressure / BAR,
            "max_pump_pressure_bar": self.max_pump_pressure / BAR,
            "min_pump_pressure_bar": self.min_pump_pressure / BAR,
            "pressure_ripple_bar": self.pressure_ripple / BAR,
            "mean_load_flow_lpm": self.mean_load_flow / LPM,
            "mean_valve_flow_lpm": self.mean_valve_flow / LPM,
            "pump_flow_lpm": self.pump_flow / LPM,
            "load_flow_ripple_lpm": (self.max_load_flow - self.min_load_flow) / LPM,
            "load_pressure_bar": self.load_pressure / BAR,
            "pump_power_w": self.pump_power,
            "load_power_w": self.load_power,
            "valve_dissipation_w": self.valve_dissipation,
            "check_valve_dissipation_w": self.check_valve_dissipation,
            "cycle_period_ms": self.duration * 1e3,
            "volume_balance_error": self.volume_balance_error,
            "steps": self.steps,
            "rejected_steps": self.rejected_steps,
            "check_valve_events": self.check_valve_events,
            "periodic_iterations": self.iterations,
            "periodic_residual_bar": self.periodic_residual / BAR,
            "converged": self.converged,
        }
