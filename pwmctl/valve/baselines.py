"""The classical flow-control systems of Chapter 2 (Eqs. 2.1-2.6), as baselines for the PWM valve.

All three assume a square-law orifice and a constant pump flow. Efficiency is load power over pump power.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def orifice_flow(area: ArrayLike, pressure_drop: ArrayLike, discharge_coefficient: float,
                 density: float) -> NDArray[np.float64]:
    """Square-law orifice flow Cd*A*sqrt(2*dP/rho) [m^3/s] (Eqs. 2.1 and 2.4); zero for dP <= 0."""
    dp = np.maximum(np.asarray(pressure_drop, dtype=float), 0.0)
    return discharge_coefficient * np.asarray(area, dtype=float) * np.sqrt(2.0 * dp / density)


def meter_in_load_flow(area: ArrayLike, pump_pressure: float, load_pressure: ArrayLike,
                       discharge_coefficient: float, density: float) -> NDArray[np.float64]:
    """Eq. 2.1: load flow of a meter-in valve of area A between pump and load pressure."""
    return orifice_flow(area, np.asarray(pump_pressure) - np.asarray(load_pressure), discharge_coefficient, density)


def meter_in_efficiency(load_flow_ratio: ArrayLike, load_pressure: ArrayLike,
                        pump_pressure: float) -> NDArray[np.float64]:
    """Eq. 2.2: eta = PL*QL/(PP*QP), with the pump at the relief pressure PP."""
    return np.asarray(load_pressure, dtype=float) * np.asarray(load_flow_ratio, dtype=float) / pump_pressure


def bleed_off_load_flow(area: ArrayLike, pump_flow: float, pump_pressure: ArrayLike,
                        discharge_coefficient: float, density: float) -> NDArray[np.float64]:
    """Eqs. 2.3-2.4: QL = QP - Cd*A*sqrt(2*PP/rho), with PP = PL for a bleed-off system.

    Where the valve alone would pass more than the pump delivers, the pump pressure falls below PL and no flow
    reaches the load: QL is clipped at zero.
    """
    return np.maximum(pump_flow - orifice_flow(area, pump_pressure, discharge_coefficient, density), 0.0)


def bleed_off_efficiency(load_flow_ratio: ArrayLike) -> NDArray[np.float64]:
    """Eq. 2.5: eta = QL/QP (pump pressure equals load pressure)."""
    return np.asarray(load_flow_ratio, dtype=float).copy()


def pressure_centering_efficiency(load_pressure: ArrayLike, pump_pressure: float) -> NDArray[np.float64]:
    """Eq. 2.6: eta = PL/PP for a pressure-centering pump with meter-in control, whatever the flow."""
    return np.asarray(load_pressure, dtype=float) / pump_pressure
