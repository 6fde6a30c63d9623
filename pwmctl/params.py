"""Frozen, self-validating parameter sets and the named presets.

Every field is stored in SI. Each field declares, in its metadata, the unit in which it is shown to a user
(``params`` listing, ``--set`` overrides, error messages) and the range it may take. The name a user sees
carries that unit: ``geometry.shaft_diameter_mm``, ``circuit.pump_flow_lpm``, ``operating.load_pressure_bar``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

BAR = 1.0e5  # Pa
LPM = 1.0e-3 / 60.0  # m^3/s per L/min
RPM = 2.0 * math.pi / 60.0  # rad/s per rev/min
MM = 1.0e-3  # m
CC = 1.0e-6  # m^3
MM3_PER_BAR = 1.0e-9 / BAR  # m^3/Pa per mm^3/bar
BAR_PER_LPM = BAR / LPM  # Pa s/m^3 per bar/(L/min)

# The display units a field may declare: suffix of the user-facing name, factor to SI.
UNITS: dict[str, tuple[str, float]] = {
    "m": ("m", 1.0),
    "mm": ("mm", MM),
    "cc": ("cc", CC),
    "bar": ("bar", BAR),
    "lpm": ("L/min", LPM),
    "rpm": ("rpm", RPM),
    "pa": ("Pa", 1.0),
    "kg_m3": ("kg/m^3", 1.0),
    "bar_per_lpm": ("bar/(L/min)", BAR_PER_LPM),
    "": ("-", 1.0),
}


class ParameterError(ValueError):
    """A parameter has a value outside what it allows; the message names the parameter, value and range."""


def _param(
    default: float,
    unit: str,
    doc: str,
    *,
    low: float = 0.0,
    high: float = math.inf,
    low_open: bool = True,
    high_open: bool = False,
    integer: bool = False,
) -> Any:
    """Declare a parameter field: its display unit, its docstring and its allowed range (in SI)."""
    return field(
        default=default,
        metadata={
            "unit": unit,
            "doc": doc,
            "low": low,
            "high": high,
            "low_open": low_open,
            "high_open": high_open,
            "integer": integer,
        },
    )


def display_name(name: str, unit: str) -> str:
    """Name a field as a user sees it: the SI field name with its display unit appended."""
    return f"{name}_{unit}" if unit else name


def _range_text(meta: Mapping[str, Any]) -> str:
    scale = UNITS[meta["unit"]][1]
    lo, hi = meta["low"] / scale, meta["high"] / scale
    left = "(" if meta["low_open"] else "["
    right = ")" if meta["high_open"] or math.isinf(hi) else "]"
    kind = "an integer in " if meta["integer"] else ""
    return f"{kind}{left}{lo:g}, {hi:g}{right} {UNITS[meta['unit']][0]}".rstrip(" -")


def _check_value(owner: str, name: str, value: Any, meta: Mapping[str, Any], high: float | None = None) -> None:
    unit = meta["unit"]
    scale = UNITS[unit][1]
    label = f"{owner}.{display_name(name, unit)}"
    if high is not None:
        meta = {**meta, "high": high}
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f"{label} = {value!r} is not a number; allowed: {_range_text(meta)}")
    shown = value / scale
    if not math.isfinite(value):
        raise ParameterError(f"{label} = {shown!r} is not finite; allowed: {_range_text(meta)}")
    if meta["integer"] and value != int(value):
        raise ParameterError(f"{label} = {shown:g} is not a whole number; allowed: {_range_text(meta)}")
    lo, hi = meta["low"], meta["high"]
    below = value <= lo if meta["low_open"] else value < lo
    above = value >= hi if meta["high_open"] else value > hi
    if below or above:
        raise ParameterError(f"{label} = {shown:g} is outside the allowed range {_range_text(meta)}")


def _validate_fields(obj: Any, owner: str) -> None:
    for f in dataclasses.fields(obj):
        _check_value(owner, f.name, getattr(obj, f.name), f.metadata)


# The porting travel per cycle over the literal pi*D/cycles_per_revolution, fitted by `pwmctl calibrate` to
# Fig. 3.3 alone (X = 3.5, PL = 65 bar, 1800 rpm, C = V/beta, D = 19.05 mm: QL/QP = 36.23 %). See README.
OMARA1992_PORTING_TRAVEL_FACTOR = 1.555788


@dataclass(frozen=True)
class ValveGeometry:
    """Porting geometry of the shaft and modulation sleeve (§3, Eqs. 3.1 and 3.12-3.21).

    The sleeve's two helical edges are at +-45 deg, so moving the sleeve by x shifts each edge by x around the
    shaft and the porting window in each cycle is 2x long (in porting travel). The window must fit in the
    travel of one cycle, which sets the porting range of the sleeve factor X = 2x/d.
    """

    shaft_diameter: float = _param(19.05 * MM, "mm", "valve shaft diameter D (§3)")
    diamond_side: float = _param(5.81 * MM, "mm", "side W of each of the two diamond-shaped holes (§3)")
    porting_travel_factor: float = _param(
        OMARA1992_PORTING_TRAVEL_FACTOR,
        "",
        "porting travel per cycle (v*T) over the literal pi*D/cycles_per_revolution; calibrated",
    )
    cycles_per_revolution: int = _param(
        2, "", "porting cycles per shaft revolution (two diamond holes)", low=1, low_open=False, integer=True
    )

    def __post_init__(self) -> None:
        _validate_fields(self, "geometry")

    @property
    def diamond_diagonal(self) -> float:
        """Diagonal d = W*sqrt(2) of a diamond hole, along the direction of travel [m]."""
        return self.diamond_side * math.sqrt(2.0)

    @property
    def literal_travel_per_cycle(self) -> float:
        """Shaft surface travel in one cycle from the literal kinematics, pi*D/cycles_per_revolution [m]."""
        return math.pi * self.shaft_diameter / self.cycles_per_revolution

    @property
    def porting_travel_per_cycle(self) -> float:
        """Effective porting travel v*T in one cycle [m]; scales with D and does not depend on speed."""
        return self.porting_travel_factor * self.literal_travel_per_cycle

    @property
    def max_sleeve_factor(self) -> float:
        """Largest sleeve factor X = 2x/d whose porting window (2x long) fits in one cycle."""
        return self.porting_travel_per_cycle / self.diamond_diagonal

    def sleeve_position(self, sleeve_factor: float) -> float:
        """Sleeve position x = X*d/2 [m] for a sleeve (modulation) factor X."""
        return sleeve_factor * self.diamond_diagonal / 2.0


@dataclass(frozen=True)
class Circuit:
    """The hydraulic circuit of Fig. 3.2 and §3.2: pump, compliant volume, bleed orifice and check valve."""

    pump_flow: float = _param(12.0 * LPM, "lpm", "pump flow Qp, constant (§3.2)")
    pump_volume: float = _param(26.0 * CC, "cc", "volume V of pump body, valve chamber and tubes (§3.1)")
    bulk_modulus: float = _param(1.5e9, "bar", "effective bulk modulus beta (§3.1)")
    compliance_scale: float = _param(1.0, "", "multiplies the compliance C = V/beta (Fig. 3.6 doubles it)")
    discharge_coefficient: float = _param(0.7, "", "orifice flow coefficient Cd (§3.2)", high=1.0)
    check_valve_resistance: float = _param(
        0.05 * BAR_PER_LPM, "bar_per_lpm", "check valve resistance Rc0 when open (§3.2)"
    )
    oil_density: float = _param(800.0, "kg_m3", "oil density rho (§3.2)")

    def __post_init__(self) -> None:
        _validate_fields(self, "circuit")

    @property
    def compliance(self) -> float:
        """Hydraulic compliance C = V/beta * compliance_scale [m^3/Pa] (§3.1: 1.73 mm^3/bar)."""
        return self.pump_volume / self.bulk_modulus * self.compliance_scale


@dataclass(frozen=True)
class OperatingPoint:
    """Sleeve factor, load pressure and valve shaft speed of one operating point."""

    sleeve_factor: float = _param(3.5, "", "sleeve (modulation) factor X = 2x/d", low_open=False)
    load_pressure: float = _param(65.0 * BAR, "bar", "load pressure PL, held constant (§3.1)", low_open=False)
    shaft_speed: float = _param(1800.0 * RPM, "rpm", "valve shaft speed n")

    def __post_init__(self) -> None:
        _validate_fields(self, "operating")


@dataclass(frozen=True)
class ValveParams:
    """A complete parameter set of the thesis model (Eq. 3.22) at one operating point."""

    geometry: ValveGeometry = field(default_factory=ValveGeometry)
    circuit: Circuit = field(default_factory=Circuit)
    operating: OperatingPoint = field(default_factory=OperatingPoint)

    def __post_init__(self) -> None:
        for name, kind in (("geometry", ValveGeometry), ("circuit", Circuit), ("operating", OperatingPoint)):
            if not isinstance(getattr(self, name), kind):
                raise ParameterError(f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        meta = next(f for f in dataclasses.fields(OperatingPoint) if f.name == "sleeve_factor").metadata
        _check_value(
            "operating", "sleeve_factor", self.operating.sleeve_factor, meta, high=self.geometry.max_sleeve_factor
        )

    @property
    def cycle_period(self) -> float:
        """Porting cycle period T = 2*pi/(n*cycles_per_revolution) [s]."""
        return 2.0 * math.pi / (self.operating.shaft_speed * self.geometry.cycles_per_revolution)

    @property
    def sleeve_position(self) -> float:
        """Sleeve position x [m] of the operating point."""
        return self.geometry.sleeve_position(self.operating.sleeve_factor)

    def with_operating(self, **changes: float) -> ValveParams:
        """Return a copy with the operating point changed (SI field names)."""
        return dataclasses.replace(self, operating=dataclasses.replace(self.operating, **changes))


PRESETS: dict[str, ValveParams] = {
    "omara1992": ValveParams(),
}


def preset(name: str) -> ValveParams:
    """Return the named parameter preset.

    Parameters
    ----------
    name
        One of ``PRESETS``.

    """
    try:
        return PRESETS[name]
    except KeyError:
        raise ParameterError(f"preset = {name!r} is unknown; allowed: {', '.join(sorted(PRESETS))}") from None


def iter_parameters(params: Any, prefix: str = "") -> Iterator[tuple[str, float, str, str]]:
    """Yield (display name, value in display unit, unit, doc) for every field, recursively."""
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if dataclasses.is_dataclass(value):
            yield from iter_parameters(value, f"{prefix}{f.name}.")
            continue
        unit = f.metadata.get("unit", "")
        label, scale = UNITS[unit]
        yield f"{prefix}{display_name(f.name, unit)}", value / scale, label, f.metadata.get("doc", "")


def with_overrides(params: ValveParams, overrides: Mapping[str, float]) -> ValveParams:
    """Return a copy of ``params`` with fields replaced, by user-facing dotted names with units.

    Parameters
    ----------
    params
        The parameter set to start from.
    overrides
        ``{"geometry.shaft_diameter_mm": 38.1, "circuit.compliance_scale": 2}``; values in the named unit.

    Raises
    ------
    ParameterError
        For an unknown name or a value outside its range.

    """
    known = {name for name, *_ in iter_parameters(params)}
    grouped: dict[str, dict[str, float]] = {}
    for key, value in overrides.items():
        if key not in known:
            raise ParameterError(f"parameter {key!r} is unknown; see `pwmctl params` for the names")
        group, name = key.split(".", 1)
        sub = getattr(params, group)
        fld = next(f for f in dataclasses.fields(sub) if display_name(f.name, f.metadata["unit"]) == name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"{key} = {value!r} is not a number")
        si = value * UNITS[fld.metadata["unit"]][1]
        if not math.isfinite(si):
            _check_value(group, fld.name, si, fld.metadata)  # raises: names the field, the value and the range
        grouped.setdefault(group, {})[fld.name] = int(si) if fld.metadata["integer"] and si == int(si) else si
    changes = {group: dataclasses.replace(getattr(params, group), **fields) for group, fields in grouped.items()}
    return dataclasses.replace(params, **changes)
