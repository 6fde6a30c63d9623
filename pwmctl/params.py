"""Frozen, self-validating parameter sets and the named presets.

Every field is stored in SI. Each field declares, in its metadata, the unit in which it is shown to a user
(``params`` listing, ``--set`` overrides, error messages) and the range it may take. The name a user sees
carries that unit: ``geometry.shaft_diameter_mm``, ``circuit.pump_flow_lpm``, ``operating.load_pressure_bar``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Iterator, Mapping, Sequence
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
    "kg": ("kg", 1.0),
    "n": ("N", 1.0),
    "n_per_mm": ("N/mm", 1.0e3),
    "n_s_per_m": ("N s/m", 1.0),
    "hz": ("Hz", 1.0),
    "cc_per_rev": ("cc/rev", CC / (2.0 * math.pi)),  # stored per radian
    "lpm_per_bar": ("(L/min)/bar", LPM / BAR),
    "mm2": ("mm^2", 1.0e-6),
    "mm2_per_s": ("mm^2/s", 1.0e-6),  # kinematic viscosity: 1 mm^2/s = 1 cSt
    "": ("-", 1.0),
}


class ParameterError(ValueError):
    """A parameter has a value outside what it allows; the message names the parameter, value and range."""


# The range a quantity of each display unit may take when its field gives none, in that unit: the smallest
# positive value and the largest magnitude. These are wide (a 1 km line, 10,000 bar, 100,000 rpm), but finite:
# a value beyond them is a typo or an attack, and past them the arithmetic of the model overflows or underflows
# (a 1e308 mm shaft gives an infinite porting travel; a 1e-300 rpm shaft an infinite cycle period).
PLAUSIBLE: dict[str, tuple[float, float]] = {
    "m": (1.0e-3, 1.0e3),
    "mm": (1.0e-3, 1.0e3),
    "cc": (1.0e-3, 1.0e5),
    "bar": (1.0e-3, 1.0e4),
    "lpm": (1.0e-3, 1.0e4),
    "rpm": (1.0, 1.0e5),
    "pa": (1.0e-3, 1.0e12),
    "kg_m3": (1.0, 1.0e5),
    "bar_per_lpm": (1.0e-9, 1.0e6),
    "kg": (1.0e-6, 1.0e3),
    "n": (1.0e-6, 1.0e7),
    "n_per_mm": (1.0e-6, 1.0e9),
    "n_s_per_m": (1.0e-6, 1.0e7),
    "hz": (1.0e-3, 1.0e6),
    "cc_per_rev": (1.0e-3, 1.0e4),
    "lpm_per_bar": (1.0e-12, 10.0),
    "mm2": (1.0e-6, 1.0e3),
    "mm2_per_s": (1.0e-2, 1.0e5),
    "": (1.0e-9, 1.0e12),
}


def _param(
    default: float,
    unit: str,
    doc: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = True,
    high_open: bool = False,
    integer: bool = False,
) -> Any:
    """Declare a parameter field: its display unit, its docstring and its allowed range (in SI).

    Without ``low``, a field is positive: at or above the unit's smallest plausible value (``PLAUSIBLE``), or at
    or above 0 with ``low_open=False`` (the value may be 0). Without ``high``, it is at most the unit's largest
    plausible value; a ``low`` of -inf is minus that. Every range is finite, so that no accepted value overflows
    the model's arithmetic.
    """
    smallest, largest = (bound * UNITS[unit][1] for bound in PLAUSIBLE[unit])
    if low is None:
        low, low_open = (smallest, False) if low_open else (0.0, False)
    elif math.isinf(low):
        low, low_open = -largest, False
    if high is None:
        high = largest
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


_LARGEST_INT = int(1.0e300)


def _shortened_int(value: int) -> str:
    """Write a huge integer short (Python refuses str() beyond 4300 digits): its sign, size and leading digits."""
    digits = int(value.bit_length() * 0.30103) + 1
    if digits > 4000:
        return f"{'-' if value < 0 else ''}an integer of about {digits} digits"
    text = str(value)
    return text if len(text) <= 40 else f"{text[:20]}...({len(text)} digits)"


def _check_value(owner: str, name: str, value: Any, meta: Mapping[str, Any], high: float | None = None, *,
                 label: str | None = None) -> None:
    unit = meta["unit"]
    scale = UNITS[unit][1]
    label = label or f"{owner}.{display_name(name, unit)}"
    if high is not None:
        meta = {**meta, "high": high}
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f"{label} = {value!r} is not a number; allowed: {_range_text(meta)}")
    if isinstance(value, int) and abs(value) > _LARGEST_INT:  # beyond a float: no arithmetic may see it
        raise ParameterError(f"{label} = {_shortened_int(value)} is too large; allowed: {_range_text(meta)}")
    shown = value / scale
    if math.isfinite(value) and not math.isfinite(shown):  # finite as given (in SI), beyond a float in its unit
        raise ParameterError(f"{label} = {value!r} (SI) is far outside the allowed range {_range_text(meta)}")
    if not math.isfinite(value):
        raise ParameterError(f"{label} = {shown!r} is not finite; allowed: {_range_text(meta)}")
    if meta["integer"] and value != int(value):
        raise ParameterError(f"{label} = {shown:g} is not a whole number; allowed: {_range_text(meta)}")
    lo, hi = meta["low"], meta["high"]
    below = value <= lo if meta["low_open"] else value < lo
    above = value >= hi if meta["high_open"] else value > hi
    if below or above:
        raise ParameterError(f"{label} = {shown:g} is outside the allowed range {_range_text(meta)}")


def field_metadata(kind: type, name: str) -> Mapping[str, Any]:
    """Return the metadata (unit, doc, range) of field ``name`` of the parameter class ``kind``."""
    return next(f for f in dataclasses.fields(kind) if f.name == name).metadata


def check_field(kind: type, name: str, value: Any, *, label: str) -> None:
    """Check one value (SI) against the range of field ``name`` of the parameter class ``kind``.

    The one check of a field's value for inputs that are not yet a parameter set (a study's list of speeds).

    Raises
    ------
    ParameterError
        Naming ``label``, the value as given (in the field's display unit) and the range.

    """
    _check_value(kind.__name__, name, value, field_metadata(kind, name), label=label)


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
        low=0.1,
        high=20.0,  # the upper end of `pwmctl calibrate`'s search
    )
    cycles_per_revolution: int = _param(
        2, "", "porting cycles per shaft revolution (two diamond holes)", low=1, low_open=False, high=64,
        integer=True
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
    bulk_modulus: float = _param(1.5e9, "bar", "effective bulk modulus beta (§3.1)", low=1.0 * BAR,
                                 high=1.0e5 * BAR)
    compliance_scale: float = _param(1.0, "", "multiplies the compliance C = V/beta (Fig. 3.6 doubles it)",
                                     low=1.0e-3, high=1.0e3)
    discharge_coefficient: float = _param(0.7, "", "orifice flow coefficient Cd (§3.2)", low=0.01, high=1.0)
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
class Sleeve:
    """Axial dynamics of the modulation sleeve and its actuator (an extension of the thesis model).

    The actuator is a force actuator under a local position loop: it applies
    F = clip(m*w^2*(x_c - x) - (2*zeta*w*m - b)*v, -F_max, F_max), where x_c is the position command saturated
    to the stroke [0, x_max] and x_max = S/2 is the porting range (the window fills the cycle). With the force
    limit off the sleeve is a second-order servo of natural frequency ``servo_frequency`` and damping
    ``servo_damping``; the force limit bounds its acceleration and so its speed over a stroke. End stops at 0 and
    x_max are stiff spring-dampers that act only in contact. Flow forces on the sleeve are neglected.
    All values are assumed (the thesis gives none; see README).
    """

    mass: float = _param(0.1, "kg", "sleeve mass m (steel sleeve of Fig. 4.2, about 30 x 20 x 30 mm; assumed)")
    viscous_damping: float = _param(2.0, "n_s_per_m", "viscous damping b of the sleeve in its bore (assumed)",
                                    low_open=False)
    servo_frequency: float = _param(40.0, "hz", "natural frequency of the position loop (assumed)")
    servo_damping: float = _param(0.7, "", "damping ratio of the position loop (assumed)", low=0.01,
                                   high=100.0)
    force_limit: float = _param(60.0, "n", "actuator force limit F_max (assumed)")
    stop_stiffness: float = _param(2.0e6, "n_per_mm", "end-stop contact stiffness (assumed)")
    stop_damping: float = _param(400.0, "n_s_per_m", "end-stop contact damping (assumed)", low_open=False)

    def __post_init__(self) -> None:
        _validate_fields(self, "sleeve")


@dataclass(frozen=True)
class LoadLine:
    """The load side of the check valve, whose pressure is a state (Fig. 4.5).

    A gas-charged accumulator and the line's compliance at the node after the check valve, the line's fluid
    inertance, and a needle-valve orifice to tank; optionally a second accumulator at the needle valve's end of
    the line, which makes the line a pi filter (compliance, inertance, compliance).

    The accumulator's gas follows p*V^n = const; below its precharge the bladder rests on the port and the node
    has only the line's compliance.
    """

    accumulator_volume: float = _param(250.0 * CC, "cc", "accumulator (gas) volume V0 (Fig. 4.5: 250 cc)",
                                       low_open=False)
    precharge_pressure: float = _param(10.0 * BAR, "bar", "accumulator precharge p0 (assumed: below the working range)")
    polytropic_exponent: float = _param(1.4, "", "polytropic exponent n of the gas (adiabatic nitrogen)",
                                        low=1.0, low_open=False, high=1.7)
    line_volume: float = _param(40.0 * CC, "cc", "oil volume of the load line (1/2 in tube, about 0.5 m; assumed)")
    line_length: float = _param(0.5, "m", "length of the line from the accumulator to the needle valve (assumed)")
    line_diameter: float = _param(10.0 * MM, "mm", "inner diameter of that line (1/2 in tube)")
    needle_valve_area: float = _param(0.8 * 1.0e-6, "mm2", "needle valve opening area (assumed; about 65 bar at "
                                      "a third of the pump flow)")
    needle_discharge_coefficient: float = _param(0.7, "", "needle valve flow coefficient", low=0.01,
                                                  high=1.0)
    end_accumulator_volume: float = _param(0.0, "cc", "accumulator at the needle valve's end of the line "
                                           "(0: none; the rig's 125 cc, position assumed)", low_open=False)
    end_precharge_pressure: float = _param(10.0 * BAR, "bar", "its precharge (assumed, as the other)")
    end_volume: float = _param(5.0 * CC, "cc", "oil volume at the needle valve's end, with that accumulator "
                               "(assumed)")
    line_friction: int = _param(0, "", "line friction: 0 none (the lossless lumped line), 1 steady (laminar, "
                                "Hagen-Poiseuille, blended to Blasius above Re 2300), 2 steady and frequency-"
                                "dependent (Trikha's approximation of Zielke's laminar weighting function)",
                                low_open=False, high=2, integer=True)
    oil_viscosity: float = _param(32.0e-6, "mm2_per_s", "kinematic viscosity of the oil (ISO VG 32 at 40 deg C: "
                                  "32 mm^2/s = 32 cSt)")
    accumulator_ports: int = _param(0, "", "1: each accumulator joins its node through a port with laminar and "
                                    "turbulent loss and inertance (geometry below); 0: no port loss",
                                    low_open=False, high=1, integer=True)
    accumulator_port_diameter: float = _param(8.0 * MM, "mm", "bore of the 250 cc accumulator's port (assumed: "
                                              "a 1/2 in BSP fluid port)")
    accumulator_port_length: float = _param(30.0 * MM, "mm", "length of that port, poppet seat to the node "
                                            "(assumed)")
    end_accumulator_port_diameter: float = _param(8.0 * MM, "mm", "bore of the end accumulator's port (assumed, "
                                                  "as the other)")
    end_accumulator_port_length: float = _param(30.0 * MM, "mm", "length of that port (assumed)")
    port_loss_coefficient: float = _param(1.5, "", "turbulent loss coefficient K of each port, dp = K rho v^2/2 "
                                          "(a sudden contraction and expansion: 0.5 + 1)", low_open=False,
                                          high=100.0)
    line_segments: int = _param(1, "", "lumped segments of the line: 1 (its oil at the check valve's node, its "
                                "inertance and friction in one piece) or up to 8 pi segments, whose higher modes "
                                "the one lacks", low=1, low_open=False, high=8, integer=True)
    check_valve_node_volume: float = _param(5.0 * CC, "cc", "with segments, the oil at the check valve's outlet "
                                            "where the 250 cc accumulator tees in, beside its half segment "
                                            "(assumed, as the end's)")

    def __post_init__(self) -> None:
        _validate_fields(self, "load")
        if self.line_segments > 1 and self.end_accumulator_volume == 0.0:
            raise ParameterError(f"load.line_segments = {self.line_segments}: a segmented line needs its end node, "
                                 "the end accumulator's (load.end_accumulator_volume_cc > 0, as the omara-rig "
                                 "preset has); give 1 segment without it")

    def line_inertance(self, density: float) -> float:
        """Fluid inertance rho*L/A of the line [kg/m^4]."""
        return density * self.line_length / (math.pi * self.line_diameter**2 / 4.0)

    @property
    def lossless(self) -> bool:
        """True when the line has no friction, the accumulators no port and the line one segment (before issue 19)."""
        return self.line_friction == 0 and self.accumulator_ports == 0 and self.line_segments == 1


@dataclass(frozen=True)
class PumpDrive:
    """Fixed-displacement pump on a shaft whose speed is an input (an extension of the thesis model).

    With ``valve_on_pump_shaft`` = 1 the valve shaft turns with the pump (two cycles per revolution); with 0 it
    has its own motor (as on the rig) at ``operating.shaft_speed_rpm``.
    """

    displacement: float = _param(6.6 * CC / (2.0 * math.pi), "cc_per_rev", "pump displacement (§3.1: 6.6 cc/rev)")
    pump_speed: float = _param(1800.0 * RPM, "rpm", "pump shaft speed")
    leakage_coefficient: float = _param(0.0, "lpm_per_bar", "laminar leakage, Q_leak = k*Pp", low_open=False)
    valve_on_pump_shaft: int = _param(0, "", "1: valve shaft on the pump shaft; 0: its own motor", low_open=False,
                                      high=1, integer=True)

    def __post_init__(self) -> None:
        _validate_fields(self, "drive")

    def pump_flow(self, pressure: float = 0.0) -> float:
        """Delivered flow D*n - k*Pp [m^3/s]."""
        return self.displacement * self.pump_speed - self.leakage_coefficient * pressure


@dataclass(frozen=True)
class ValveParams:
    """A complete parameter set of the thesis model (Eq. 3.22) at one operating point."""

    geometry: ValveGeometry = field(default_factory=ValveGeometry)
    circuit: Circuit = field(default_factory=Circuit)
    operating: OperatingPoint = field(default_factory=OperatingPoint)
    sleeve: Sleeve | None = None
    load: LoadLine | None = None
    drive: PumpDrive | None = None

    def __post_init__(self) -> None:
        for name, kind in (("geometry", ValveGeometry), ("circuit", Circuit), ("operating", OperatingPoint)):
            if not isinstance(getattr(self, name), kind):
                raise ParameterError(f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        for name, kind in (("sleeve", Sleeve), ("load", LoadLine), ("drive", PumpDrive)):
            value = getattr(self, name)
            if value is not None and not isinstance(value, kind):
                raise ParameterError(f"{name} must be a {kind.__name__} or None, got {type(value).__name__}")
        meta = field_metadata(OperatingPoint, "sleeve_factor")
        _check_value(
            "operating", "sleeve_factor", self.operating.sleeve_factor, meta, high=self.geometry.max_sleeve_factor
        )

    @property
    def extended(self) -> bool:
        """True when any extension of the thesis model (sleeve, load line, pump drive) is present."""
        return self.sleeve is not None or self.load is not None or self.drive is not None

    @property
    def valve_shaft_speed(self) -> float:
        """Speed of the valve shaft [rad/s]: the pump's when it drives the valve, else the operating speed."""
        if self.drive is not None and self.drive.valve_on_pump_shaft:
            return self.drive.pump_speed
        return self.operating.shaft_speed

    @property
    def cycle_period(self) -> float:
        """Porting cycle period T = 2*pi/(n*cycles_per_revolution) [s] at the valve shaft speed."""
        return 2.0 * math.pi / (self.valve_shaft_speed * self.geometry.cycles_per_revolution)

    @property
    def pump_flow(self) -> float:
        """Pump flow at zero pressure [m^3/s]: the circuit's constant Qp, or D*n with a pump drive."""
        return self.circuit.pump_flow if self.drive is None else self.drive.pump_flow(0.0)

    @property
    def sleeve_position(self) -> float:
        """Sleeve position x [m] of the operating point."""
        return self.geometry.sleeve_position(self.operating.sleeve_factor)

    @property
    def full_stroke(self) -> float:
        """Largest sleeve position [m]: half the porting travel per cycle (the port then stays open all cycle)."""
        return 0.5 * self.geometry.porting_travel_per_cycle

    def with_operating(self, **changes: float) -> ValveParams:
        """Return a copy with the operating point changed (SI field names)."""
        return dataclasses.replace(self, operating=dataclasses.replace(self.operating, **changes))


# The rig of Fig. 4.5. Given there: a 13.32 L/min gear pump, a 250 cc accumulator at the load, a needle valve,
# the valve shaft on its own variable-speed motor. Assumed (no values in the thesis): the pump's 1800 rpm and
# so its 7.4 cc/rev, the accumulator precharge, the line, the needle opening, the sleeve and its actuator.
# The rig's geometry, compliance and check valve are those of the analysed system (§3).
OMARA_RIG = ValveParams(
    circuit=Circuit(pump_flow=13.32 * LPM),
    sleeve=Sleeve(),
    load=LoadLine(end_accumulator_volume=125.0 * CC),
    drive=PumpDrive(displacement=13.32 * LPM / (1800.0 * RPM), pump_speed=1800.0 * RPM, valve_on_pump_shaft=0),
)

PRESETS: dict[str, ValveParams] = {
    "omara1992": ValveParams(),
    "omara-rig": OMARA_RIG,
}


def is_preset_file(name: str) -> bool:
    """Whether ``name`` names a preset file (a path ending in .toml) rather than one of ``PRESETS``."""
    return name not in PRESETS and str(name).lower().endswith(".toml")


def read_preset_file(path: str) -> tuple[str, dict[str, float]]:
    """Read a preset file: its base preset's name and its overrides (``pwmctl params`` names, display units).

    A preset file (``pwmctl calibrate`` writes them) is TOML::

        preset = "omara-rig"
        [set]
        "load.needle_valve_area_mm2" = 0.92

    Raises
    ------
    ParameterError
        Naming the file and the key, the value and what is allowed.

    """
    import tomllib

    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as e:
        raise ParameterError(f"preset file {path}: cannot read it ({e.strerror or e})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ParameterError(f"preset file {path}: not TOML ({e})") from None
    unknown = sorted(set(data) - {"preset", "set"})
    if unknown:
        raise ParameterError(f"preset file {path}: key {unknown[0]!r} is not one a preset file has (allowed: "
                             "preset, set)")
    base = data.get("preset")
    if base not in PRESETS:
        raise ParameterError(f"preset file {path}: preset = {base!r}: must be one of {', '.join(sorted(PRESETS))}")
    table = data.get("set", {})
    if not isinstance(table, dict):
        raise ParameterError(f"preset file {path}: set must be a table of NAME = VALUE")
    overrides: dict[str, float] = {}

    def flatten(prefix: str, node: Mapping[str, Any]) -> None:  # "load.x" = 1 or [set.load] x = 1 alike
        for key, value in node.items():
            name = f"{prefix}{key}"
            if isinstance(value, dict):
                flatten(f"{name}.", value)
            elif isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(f"preset file {path}: set.{name} = {value!r}: must be a number")
            else:
                overrides[name] = value

    flatten("", table)
    return base, overrides


def preset(name: str) -> ValveParams:
    """Return the named parameter preset, or the plant of a preset file.

    Parameters
    ----------
    name
        One of ``PRESETS``, or the path of a preset file (``*.toml``, :func:`read_preset_file`).

    """
    if is_preset_file(name):
        base, overrides = read_preset_file(name)
        try:
            return with_overrides(PRESETS[base], overrides)
        except ParameterError as e:
            raise ParameterError(f"preset file {name}: {e}") from None
    try:
        return PRESETS[name]
    except KeyError:
        raise ParameterError(f"preset = {name!r} is unknown; allowed: {', '.join(sorted(PRESETS))} or a preset "
                             "file (*.toml, as pwmctl calibrate writes)") from None


def write_preset_file(path: str, base: str, overrides: Mapping[str, float], *, comments: Sequence[str] = (),
                      notes: Mapping[str, str] | None = None) -> None:
    """Write a preset file: ``comments`` as its header lines, then ``base`` and the overrides.

    ``notes`` are comments written after a value, by name.
    """
    import json

    if base not in PRESETS:
        raise ParameterError(f"preset = {base!r}: a preset file's base must be one of {', '.join(sorted(PRESETS))}")
    lines = [f"# {c}" for c in comments]
    lines += [f"preset = {json.dumps(base)}", "", "[set]"]
    for key, value in overrides.items():
        note = (notes or {}).get(key)
        lines.append(f"{json.dumps(key)} = {float(value)!r}" + (f"  # {note}" if note else ""))
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def iter_parameters(params: Any, prefix: str = "") -> Iterator[tuple[str, float, str, str]]:
    """Yield (display name, value in display unit, unit, doc) for every field, recursively."""
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if value is None:
            continue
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
            group = key.split(".", 1)[0]
            if group in ("sleeve", "load", "drive") and getattr(params, group, None) is None:
                raise ParameterError(f"parameter {key!r} is unknown: this preset has no {group} extension "
                                     "(the omara-rig preset has them all)")
            close = difflib.get_close_matches(key, sorted(known), n=3, cutoff=0.6)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ParameterError(f"parameter {key!r} is unknown{hint} (`pwmctl params` lists the names)")
        group, name = key.split(".", 1)
        sub = getattr(params, group)
        fld = next(f for f in dataclasses.fields(sub) if display_name(f.name, f.metadata["unit"]) == name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"{key} = {value!r} is not a number")
        if isinstance(value, int) and abs(value) > _LARGEST_INT:
            raise ParameterError(f"{key} = {_shortened_int(value)} is too large; allowed: "
                                 f"{_range_text(fld.metadata)}")
        si = value * UNITS[fld.metadata["unit"]][1]
        if math.isfinite(value) and not math.isfinite(si):  # the value as given, not its overflowed SI
            raise ParameterError(f"{key} = {value!r} is too large (it overflows in SI); allowed: "
                                 f"{_range_text(fld.metadata)}")
        if not math.isfinite(si):  # raises: names the field, the value and the range (the sleeve's is the porting's)
            high = params.geometry.max_sleeve_factor if key == "operating.sleeve_factor" else None
            _check_value(group, fld.name, si, fld.metadata, high=high)
        grouped.setdefault(group, {})[fld.name] = int(si) if fld.metadata["integer"] and si == int(si) else si
    if "sleeve_factor" in grouped.get("operating", {}):
        # Its real range is the porting range of this geometry (overridden or not), not the field's [0, inf).
        geometry = dataclasses.replace(params.geometry, **grouped.get("geometry", {}))
        meta = field_metadata(OperatingPoint, "sleeve_factor")
        _check_value("operating", "sleeve_factor", grouped["operating"]["sleeve_factor"], meta,
                     high=geometry.max_sleeve_factor)
    changes = {group: dataclasses.replace(getattr(params, group), **fields) for group, fields in grouped.items()}
    result = dataclasses.replace(params, **changes)
    _refuse_overrides_without_effect(result, overrides)
    return result


def _refuse_overrides_without_effect(params: ValveParams, overrides: Mapping[str, float]) -> None:
    """Refuse an override that this plant ignores: the user meant something the model will not do."""
    drive = params.drive
    if drive is None:
        return
    if "circuit.pump_flow_lpm" in overrides:
        raise ParameterError(
            f"circuit.pump_flow_lpm = {overrides['circuit.pump_flow_lpm']!r}: has no effect on this plant, whose "
            "pump flow is its drive's (drive.displacement_cc_per_rev x drive.pump_speed_rpm); set those instead")
    if drive.valve_on_pump_shaft and "operating.shaft_speed_rpm" in overrides:
        raise ParameterError(
            f"operating.shaft_speed_rpm = {overrides['operating.shaft_speed_rpm']!r}: has no effect on this plant, "
            "whose valve shaft turns with the pump (drive.valve_on_pump_shaft = 1); set drive.pump_speed_rpm")
