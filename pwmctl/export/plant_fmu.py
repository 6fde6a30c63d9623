"""FMI 2.0 co-simulation FMU of the full switched plant: the plant C (:mod:`pwmctl.export.plant_c`) as a block.

:func:`build_plant_fmu` zips ``modelDescription.xml``, the sources (``pwmctl_plant.c``/``.h`` and the wrapper
``pwmctl_plant_fmu.c``, :mod:`pwmctl.export.plant_fmu_wrapper`) and ``binaries/<platform>/<modelIdentifier>.so``,
compiled with gcc against FMPy's FMI 2.0 headers (:func:`pwmctl.export.fmu.fmi_headers`) with the controller FMU's
flags and the plant's (``-pedantic -ffp-contract=off``: the kernel's rounding), as the controller FMU is built
(:func:`pwmctl.export.fmu.package_fmu`).

Variables (value references; the Real and the Integer ones do not overlap):

* Real inputs ``0 .. 3`` (discrete: held over a communication step): ``sleeve_command`` [m] (start: the preset's
  sleeve position), ``valve_speed`` [rad/s], ``pump_speed`` [rad/s], ``needle_valve_area`` [m2] (start 0: the
  preset's), the fields of ``pwmctl_plant_inputs``;
* Real outputs ``4 .. 8``: ``load_flow`` [m3/s], ``load_pressure`` [Pa], ``pump_pressure`` [Pa],
  ``sleeve_position`` [m] at the communication point, and ``last_cycle_mean_load_flow`` [m3/s], the mean load flow
  of the last PWM cycle completed (0 before one is); ``initial="calculated"`` (the periodic start's), no direct
  feedthrough (they change only in ``fmi2DoStep``);
* Integer output ``9``: ``status``, what the last ``pwmctl_plant_advance`` returned (:data:`STATUS`; 0 before any);
* fixed parameters: Real ``10`` ``rtol``, ``11`` ``atol`` [Pa], Integer ``12`` ``max_steps`` (the replay's by
  default), Real ``13`` ``fixed_step`` [s] (0, the default: the kernel's adaptive steps; > 0: the plant C's fixed
  steps), set before ``fmi2ExitInitializationMode``.
* Real outputs ``14 .. 34`` (:data:`REAL_OUTPUTS`): the last step's sums (``advance_duration``,
  ``advance_load_volume``, ``advance_int_*``: a master's interval means are sums / duration, as run_loop's), the
  last completed and the open PWM cycle's duration, load volume, load and pump energy and load-flow extremes, and
  each sensor's latest sample time and noise-free filtered value; Integer outputs ``35 .. 39``
  (:data:`INTEGER_OUTPUTS`): ``cycles_completed``, ``last_cycle_index``, ``open_cycle_index`` and the sensors'
  cumulative sample counts;
* fixed Real parameters ``40 .. 45`` (:data:`SENSOR_PARAMETERS`): each sensor's bandwidth [Hz] (0: off),
  high-pass time constant [s] (0: none) and sample rate [Hz]; start values from ``build_plant_fmu``'s sensors
  (default the preset's); a value not finite or negative is refused by ``fmi2SetReal``, a sensor on with a rate
  of 0 by ``fmi2ExitInitializationMode``;
* fixed Real parameters ``46 .. 53``: each sensor's reading, ``flow_sensor_noise_std``, ``_quantization``,
  ``_range_min``, ``_range_max`` [m3/s], then ``pressure_sensor_*`` [Pa] (start values the sensors'
  ``noise_std``, ``quantization``, ``range_min``, ``range_max``); a noise or quantization not finite or
  negative, a range end not finite, is refused by ``fmi2SetReal``, a range with min >= max by
  ``fmi2ExitInitializationMode``;
* Real outputs ``54``, ``55`` (:data:`READING_OUTPUTS`): ``flow_sensor_reading`` [m3/s],
  ``pressure_sensor_reading`` [Pa], the latest sample as the transducer reads it, clip(quantize(filtered +
  noise_std z)), z a standard normal of the sensor's own xoshiro256** generator (one a sample;
  :mod:`pwmctl.export.plant_c_sensors`); its sequence is not numpy's ``default_rng(seed).standard_normal``, so
  pwmctl's co-simulation master (:mod:`pwmctl.export.cosim`) reads ``*_filtered`` and draws its noise itself, to
  match ``pwmctl run`` sample for sample;
* Integer fixed parameter ``56`` ``sensor_seed`` (start ``build_plant_fmu``'s ``sensor_seed``, default 0): the
  flow sensor's generator is seeded (splitmix64) from it, the pressure sensor's from it + 1, both as 64-bit
  integers (a negative seed sign-extended), when initialization ends. The generators' states are part of the FMU
  state: a state got or deserialized and set again gives the same readings after it.

Timing. ``fmi2DoStep(c, h)`` makes one ``pwmctl_plant_advance`` call to ``c + h`` with the inputs as set, as
:func:`pwmctl.rig.replay.replay_commands` makes one call per held command (so a run with the communication points
at a command history's hold ends is that replay, bit for bit). The plant's time is the FMU's less the start time
of ``fmi2SetupExperiment``, at which the plant is at its periodic start. ``c`` must continue from the last
communication point (within a thousandth of ``h``) and ``c + h`` must not pass the stop time.

A call the plant refuses or fails on leaves it as it was (the C guarantees it) and returns ``fmi2Error`` with a
message naming the status and the inputs (``BAD_INPUT``: a non-finite input, a command off the stroke, a speed or
a needle out of range); ``TOO_MANY_STEPS`` returns ``fmi2Discard`` (``fmi2LastSuccessfulTime`` is ``c``). Either
way the FMU goes on: set good inputs and call ``fmi2DoStep(c, h)`` again. Argument checks, logging (``logEvents``:
one message per advance), ``fmi2Reset`` (back to the periodic start and the start values) and the FMU state
functions are the controller FMU's (:mod:`pwmctl.export.fmu`); the state is plain data (the plant's ``cycle_log``
stays NULL), checked before it is taken (modes, times, the plant's time, finite numbers, usable tolerances).
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pwmctl.params import ValveParams
from pwmctl.rig.sensors import PUMP_PRESSURE_TRANSDUCER, TURBINE_FLOW_METER, SensorParams

from .fmu import BASE_UNITS, FmuError, package_fmu
from .fmu_common import co_simulation_root, with_shared_functions
from .plant_c import (
    DEFAULT_ATOL,
    DEFAULT_MAX_STEPS,
    DEFAULT_RTOL,
    PLANT_FLAGS,
    STATUS,
    PlantExportError,
    periodic_start,
    plant_c_sources,
)
from .plant_fmu_wrapper import PLANT_WRAPPER

#: The base-unit exponents of the plant FMU's units (FMI 2.0 ``BaseUnit``; "1": dimensionless).
PLANT_UNITS: dict[str, dict[str, int]] = {**BASE_UNITS, "rad/s": {"rad": 1, "s": -1}, "m2": {"m": 2}, "1": {},
                                          "m3": {"m": 3}, "J": {"kg": 1, "m": 2, "s": -2},
                                          "Pa.s": {"kg": 1, "m": -1, "s": -1}, "m.s": {"m": 1, "s": 1},
                                          "Hz": {"s": -1}}
#: (name, unit, description) of the Real inputs (value references 0..3), in ``pwmctl_plant_inputs`` order.
INPUTS = (
    ("sleeve_command", "m", "sleeve position command, within [0, the stroke]"),
    ("valve_speed", "rad/s", "valve shaft speed; 0: the preset's"),
    ("pump_speed", "rad/s", "pump shaft speed (a plant with a pump drive); 0: the preset's"),
    ("needle_valve_area", "m2", "needle valve opening (a plant with a load line); 0: the preset's"),
)
#: (name, unit, description) of the Real outputs (value references 4..8).
OUTPUTS = (
    ("load_flow", "m3/s", "flow through the needle valve"),
    ("load_pressure", "Pa", "load pressure (the needle valve's inlet)"),
    ("pump_pressure", "Pa", "pump pressure"),
    ("sleeve_position", "m", "sleeve position"),
    ("last_cycle_mean_load_flow", "m3/s", "mean load flow over the last completed PWM cycle (0 before one is)"),
)
VR_STATUS, VR_RTOL, VR_ATOL, VR_MAX_STEPS, VR_FIXED_STEP = 9, 10, 11, 12, 13
#: Real outputs from 14 on: (name, unit, description, the value in the C: a field of the last OK advance's
#: pwmctl_plant_outputs ``o``, zero before the first but for the indices, -1).
REAL_OUTPUTS = (
    ("advance_duration", "s", "integrated time of the last step (its sums over it: interval means)", "o->duration"),
    ("advance_load_volume", "m3", "int load flow dt over the last step", "o->load_volume"),
    ("advance_int_pump_pressure", "Pa.s", "int pump pressure dt over the last step", "o->int_pump_pressure"),
    ("advance_int_load_pressure", "Pa.s", "int load pressure dt over the last step", "o->int_load_pressure"),
    ("advance_int_sleeve_position", "m.s", "int sleeve position dt over the last step", "o->int_sleeve_position"),
    ("last_cycle_duration", "s", "integrated time of the last completed PWM cycle", "o->last_cycle_duration"),
    ("last_cycle_load_volume", "m3", "int load flow dt over the last completed cycle", "o->last_cycle_load_volume"),
    ("last_cycle_load_energy", "J", "int load pressure * load flow dt over the last completed cycle",
     "o->last_cycle_load_energy"),
    ("last_cycle_pump_energy", "J", "int pump flow * pump pressure dt over the last completed cycle",
     "o->last_cycle_pump_energy"),
    ("last_cycle_load_flow_max", "m3/s", "largest load flow at a stage of the last completed cycle",
     "o->last_cycle_load_flow_max"),
    ("last_cycle_load_flow_min", "m3/s", "smallest load flow at a stage of the last completed cycle",
     "o->last_cycle_load_flow_min"),
    ("open_cycle_duration", "s", "integrated time of the cycle in progress, so far", "o->open_cycle_duration"),
    ("open_cycle_load_volume", "m3", "int load flow dt over the cycle in progress, so far",
     "o->open_cycle_load_volume"),
    ("open_cycle_load_energy", "J", "int load pressure * load flow dt over the cycle in progress, so far",
     "o->open_cycle_load_energy"),
    ("open_cycle_pump_energy", "J", "int pump flow * pump pressure dt over the cycle in progress, so far",
     "o->open_cycle_pump_energy"),
    ("open_cycle_load_flow_max", "m3/s", "largest load flow at a stage of the cycle in progress (-1e300: none)",
     "o->open_cycle_load_flow_max"),
    ("open_cycle_load_flow_min", "m3/s", "smallest load flow at a stage of the cycle in progress (1e300: none)",
     "o->open_cycle_load_flow_min"),
    ("flow_sensor_sample_time", "s", "time k/sample_rate of the flow sensor's latest sample (0: none)",
     "o->flow_sensor_sample_time"),
    ("flow_sensor_filtered", "m3/s", "the flow sensor's latest sample, filtered, before noise and quantization",
     "o->flow_sensor_filtered"),
    ("pressure_sensor_sample_time", "s", "time k/sample_rate of the pressure sensor's latest sample (0: none)",
     "o->pressure_sensor_sample_time"),
    ("pressure_sensor_filtered", "Pa", "the pump-pressure sensor's latest sample, filtered, before noise",
     "o->pressure_sensor_filtered"),
)
VR_FIRST_REAL_OUTPUT = 14
#: Integer outputs after them: (name, description, the value in the C).
INTEGER_OUTPUTS = (
    ("cycles_completed", "PWM cycles completed since the start", "o->cycles_completed"),
    ("last_cycle_index", "index of the last completed cycle (-1: none yet)", "o->last_cycle_index"),
    ("open_cycle_index", "index of the cycle in progress (-1: none)", "o->open_cycle_index"),
    ("flow_sensor_samples", "samples the flow sensor has taken since the start (0: off)", "o->flow_sensor_samples"),
    ("pressure_sensor_samples", "samples the pump-pressure sensor has taken since the start (0: off)",
     "o->pressure_sensor_samples"),
)
VR_FIRST_INTEGER_OUTPUT = VR_FIRST_REAL_OUTPUT + len(REAL_OUTPUTS)
#: Fixed Real parameters after them: (name, unit, description, sensor, field of pwmctl_plant_sensor).
SENSOR_PARAMETERS = (
    ("flow_sensor_bandwidth", "Hz", "flow sensor's low-pass bandwidth (0: the sensor is off)", "flow", "bandwidth"),
    ("flow_sensor_highpass_time_constant", "s", "flow sensor's high-pass time constant (0: none)", "flow",
     "highpass_time_constant"),
    ("flow_sensor_sample_rate", "Hz", "flow sensor's sample rate: samples at k/rate", "flow", "sample_rate"),
    ("pressure_sensor_bandwidth", "Hz", "pump-pressure sensor's low-pass bandwidth (0: the sensor is off)",
     "pressure", "bandwidth"),
    ("pressure_sensor_highpass_time_constant", "s", "pump-pressure sensor's high-pass time constant (0: none)",
     "pressure", "highpass_time_constant"),
    ("pressure_sensor_sample_rate", "Hz", "pump-pressure sensor's sample rate: samples at k/rate", "pressure",
     "sample_rate"),
    # The transducers' readings (value references 46 .. 53): noise, quantization, range.
    ("flow_sensor_noise_std", "m3/s", "flow sensor's white noise, standard deviation (0: none)", "flow",
     "noise_std"),
    ("flow_sensor_quantization", "m3/s", "flow sensor's quantization step (0: none)", "flow", "quantization"),
    ("flow_sensor_range_min", "m3/s", "lower end of the flow sensor's range (saturation)", "flow", "range_min"),
    ("flow_sensor_range_max", "m3/s", "upper end of the flow sensor's range (saturation)", "flow", "range_max"),
    ("pressure_sensor_noise_std", "Pa", "pump-pressure sensor's white noise, standard deviation (0: none)",
     "pressure", "noise_std"),
    ("pressure_sensor_quantization", "Pa", "pump-pressure sensor's quantization step (0: none)", "pressure",
     "quantization"),
    ("pressure_sensor_range_min", "Pa", "lower end of the pump-pressure sensor's range (saturation)", "pressure",
     "range_min"),
    ("pressure_sensor_range_max", "Pa", "upper end of the pump-pressure sensor's range (saturation)", "pressure",
     "range_max"),
)
VR_FIRST_SENSOR = VR_FIRST_INTEGER_OUTPUT + len(INTEGER_OUTPUTS)
#: Real outputs after the sensor parameters: (name, unit, description, the value in the C).
READING_OUTPUTS = (
    ("flow_sensor_reading", "m3/s", "the flow sensor's latest sample as the transducer reads it: filtered + noise, "
     "quantized, clipped to the range (the FMU's own generator, not numpy's; 0: none)", "o->flow_sensor_reading"),
    ("pressure_sensor_reading", "Pa", "the pump-pressure sensor's latest sample as the transducer reads it "
     "(0: none)", "o->pressure_sensor_reading"),
)
VR_FIRST_READING_OUTPUT = VR_FIRST_SENSOR + len(SENSOR_PARAMETERS)
#: The Integer fixed parameter after them: the seed of the sensors' generators (flow: seed, pressure: seed + 1).
VR_SENSOR_SEED = VR_FIRST_READING_OUTPUT + len(READING_OUTPUTS)
SOURCES = ("pwmctl_plant_fmu.c", "pwmctl_plant.c")


def sensor_starts(flow_sensor: SensorParams | None, pressure_sensor: SensorParams | None) -> tuple[float, ...]:
    """Return the sensor parameters' start values: of the sensors given, or of the preset's default ones."""
    flow = TURBINE_FLOW_METER if flow_sensor is None else flow_sensor
    pressure = PUMP_PRESSURE_TRANSDUCER if pressure_sensor is None else pressure_sensor
    for name, sensor in (("flow_sensor", flow), ("pressure_sensor", pressure)):
        if not isinstance(sensor, SensorParams):
            raise FmuError(f"{name} must be a SensorParams, got {type(sensor).__name__}")
    return tuple(float(getattr(flow if which == "flow" else pressure, field))
                 for _, _, _, which, field in SENSOR_PARAMETERS)


def model_description(params: ValveParams, model_name: str, guid: str,
                      sensors: Sequence[float] | None = None, sensor_seed: int = 0) -> str:
    """Return the plant FMU's ``modelDescription.xml`` (see the module docstring for the variables).

    ``sensors``: the sensor parameters' start values (:func:`sensor_starts`; None: the default sensors');
    ``sensor_seed``: ``sensor_seed``'s start value.
    """
    sensors = sensor_starts(None, None) if sensors is None else tuple(sensors)
    root = co_simulation_root(model_name, guid, f"pwmctl full switched plant (PWM cycle {params.cycle_period!r} s, "
                              f"stroke {params.full_stroke!r} m), from its periodic state", SOURCES)
    units = ET.SubElement(root, "UnitDefinitions")
    more = [("", u, "") for _, u, *_ in (*REAL_OUTPUTS, *SENSOR_PARAMETERS, *READING_OUTPUTS)]
    for unit in dict.fromkeys(u for _, u, _ in (*INPUTS, *OUTPUTS, ("", "1", ""), ("", "Pa", ""), ("", "s", ""),
                                                *more)):
        ET.SubElement(ET.SubElement(units, "Unit", {"name": unit}), "BaseUnit",
                      {k: str(v) for k, v in PLANT_UNITS[unit].items()})
    cats = ET.SubElement(root, "LogCategories")
    for name, text in (("logEvents", "one message per plant advance (off by default)"),
                       ("logStatusDiscard", "calls that returned fmi2Discard (always logged)"),
                       ("logStatusError", "calls that returned fmi2Error (always logged)")):
        ET.SubElement(cats, "Category", {"name": name, "description": text})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0.0", "stepSize": repr(float(params.cycle_period))})
    variables = ET.SubElement(root, "ModelVariables")

    def variable(name: str, vr: int, description: str, causality: str, variability: str, kind: str,
                 attributes: dict[str, str], initial: str | None = None) -> None:
        fields = {"name": name, "valueReference": str(vr), "description": description, "causality": causality,
                  "variability": variability}
        if initial is not None:
            fields["initial"] = initial
        ET.SubElement(ET.SubElement(variables, "ScalarVariable", fields), kind, attributes)

    starts = (float(params.sleeve_position), 0.0, 0.0, 0.0)
    for vr, ((name, unit, text), start) in enumerate(zip(INPUTS, starts, strict=True)):
        variable(name, vr, text, "input", "discrete", "Real", {"unit": unit, "start": repr(start)})
    for j, (name, unit, text) in enumerate(OUTPUTS):
        variable(name, len(INPUTS) + j, text, "output", "continuous", "Real", {"unit": unit}, "calculated")
    codes = ", ".join(f"{code} {name}" for name, code in STATUS.items())
    variable("status", VR_STATUS, f"status of the last advance ({codes})", "output", "discrete", "Integer",
             {}, "calculated")
    variable("rtol", VR_RTOL, "the solver's relative tolerance", "parameter", "fixed", "Real",
             {"unit": "1", "start": repr(DEFAULT_RTOL)}, "exact")
    variable("atol", VR_ATOL, "the solver's absolute pressure tolerance", "parameter", "fixed", "Real",
             {"unit": "Pa", "start": repr(DEFAULT_ATOL)}, "exact")
    variable("max_steps", VR_MAX_STEPS, "most accepted steps in one advance (more: TOO_MANY_STEPS, fmi2Discard)",
             "parameter", "fixed", "Integer", {"start": str(DEFAULT_MAX_STEPS)}, "exact")
    variable("fixed_step", VR_FIXED_STEP, "0: adaptive steps (the kernel's); > 0: steps of this length without "
             "error control, ended early at the porting breakpoints and events", "parameter", "fixed", "Real",
             {"unit": "s", "start": "0.0"}, "exact")
    for j, (name, unit, text, _) in enumerate(REAL_OUTPUTS):
        variable(name, VR_FIRST_REAL_OUTPUT + j, text, "output", "discrete", "Real", {"unit": unit}, "calculated")
    for j, (name, text, _) in enumerate(INTEGER_OUTPUTS):
        variable(name, VR_FIRST_INTEGER_OUTPUT + j, text, "output", "discrete", "Integer", {}, "calculated")
    for j, ((name, unit, text, _, _), start) in enumerate(zip(SENSOR_PARAMETERS, sensors, strict=True)):
        variable(name, VR_FIRST_SENSOR + j, text, "parameter", "fixed", "Real",
                 {"unit": unit, "start": repr(float(start))}, "exact")
    for j, (name, unit, text, _) in enumerate(READING_OUTPUTS):
        variable(name, VR_FIRST_READING_OUTPUT + j, text, "output", "discrete", "Real", {"unit": unit},
                 "calculated")
    variable("sensor_seed", VR_SENSOR_SEED, "seed of the sensors' noise generators (xoshiro256** through "
             "splitmix64): the flow sensor's from it, the pressure sensor's from it + 1", "parameter", "fixed",
             "Integer", {"start": str(sensor_seed)}, "exact")
    structure = ET.SubElement(root, "ModelStructure")
    positions = [i + 1 for i, v in enumerate(variables) if v.get("causality") == "output"]  # 1-based
    for section in ("Outputs", "InitialUnknowns"):
        element = ET.SubElement(structure, section)
        for index in positions:
            ET.SubElement(element, "Unknown", {"index": str(index), "dependencies": ""})
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def wrapper_source(params: ValveParams, guid: str, sensors: Sequence[float] | None = None,
                   sensor_seed: int = 0) -> str:
    """Return ``pwmctl_plant_fmu.c``, the FMI 2.0 co-simulation functions around ``pwmctl_plant_advance``."""
    sensors = sensor_starts(None, None) if sensors is None else tuple(sensors)
    cases = "".join(f'    case PWMCTL_PLANT_{name}: return "{name}";\n' for name in STATUS)
    real = "".join(f"        case {VR_FIRST_REAL_OUTPUT + j}: value[i] = {expr}; break;\n"
                   for j, (*_, expr) in enumerate(REAL_OUTPUTS))
    real += "".join(f"        case {VR_FIRST_READING_OUTPUT + j}: value[i] = {expr}; break;\n"
                    for j, (*_, expr) in enumerate(READING_OUTPUTS))
    signed = ", ".join("1" if field.startswith("range_") else "0" for *_, field in SENSOR_PARAMETERS)
    integer = "".join(f"    case {VR_FIRST_INTEGER_OUTPUT + j}: return to_integer({expr});\n"
                      for j, (*_, expr) in enumerate(INTEGER_OUTPUTS))
    slots = "".join(f"    case {VR_FIRST_SENSOR + j}: return &s->{which}_sensor.{field};\n"
                    for j, (_, _, _, which, field) in enumerate(SENSOR_PARAMETERS))
    names = ", ".join(f'"{name}"' for name, *_ in SENSOR_PARAMETERS)
    starts = ", ".join(float(v).hex() for v in sensors)
    return (with_shared_functions(PLANT_WRAPPER).replace("@GUID@", guid).replace("@STATUS_CASES@", cases)
            .replace("@REAL_OUTPUT_CASES@", real).replace("@INTEGER_OUTPUT_CASES@", integer)
            .replace("@SENSOR_SLOTS@", slots).replace("@SENSOR_NAMES@", names).replace("@SENSOR_STARTS@", starts)
            .replace("@VR_FIRST_REAL_OUTPUT@", str(VR_FIRST_REAL_OUTPUT))
            .replace("@VR_FIRST_INTEGER_OUTPUT@", str(VR_FIRST_INTEGER_OUTPUT))
            .replace("@VR_FIRST_SENSOR@", str(VR_FIRST_SENSOR))
            .replace("@N_SENSOR_PARAMETERS@", str(len(SENSOR_PARAMETERS))).replace("@SENSOR_SIGNED@", signed)
            .replace("@VR_FIRST_READING_OUTPUT@", str(VR_FIRST_READING_OUTPUT))
            .replace("@N_READING_OUTPUTS@", str(len(READING_OUTPUTS)))
            .replace("@VR_SENSOR_SEED@", str(VR_SENSOR_SEED)).replace("@SEED_START@", str(sensor_seed))
            .replace("@SLEEVE_START@", float(params.sleeve_position).hex())
            .replace("@STROKE@", float(params.full_stroke).hex())
            .replace("@MAX_STATUS@", str(max(STATUS.values()))))


def build_plant_fmu(params: ValveParams, path: str | Path, *, model_name: str = "pwmctl_plant",
                    periodic_state: Sequence[float] | None = None, flow_sensor: SensorParams | None = None,
                    pressure_sensor: SensorParams | None = None, sensor_seed: int = 0) -> Path:
    """Build the FMI 2.0 co-simulation FMU of the full plant ``params`` at ``path``, all or nothing; return it.

    Parameters
    ----------
    params
        The plant (as :func:`pwmctl.export.plant_c.plant_c_sources` takes it).
    path
        The ``.fmu`` file to write; replaced only once the FMU is complete.
    model_name
        Model name and ``modelIdentifier`` (a C identifier): the library is ``binaries/<platform>/<name>.so``.
    periodic_state
        The start (a kernel state vector); None: :func:`pwmctl.export.plant_c.periodic_start` of ``params``, the
        periodic state at the preset's sleeve position, which is ``sleeve_command``'s start.
    flow_sensor, pressure_sensor
        The start values of the sensor parameters (bandwidth, high-pass time constant, sample rate, and the
        reading's noise, quantization and range); None: :data:`pwmctl.rig.sensors.TURBINE_FLOW_METER` and
        :data:`pwmctl.rig.sensors.PUMP_PRESSURE_TRANSDUCER`.
    sensor_seed
        The start value of ``sensor_seed`` (an FMI Integer: within [-2**31, 2**31 - 1]): the flow sensor's
        generator from it, the pressure sensor's from it + 1. The readings' noise is the FMU's generator's, not
        numpy's: ``pwmctl cosim`` draws its own from the filtered values, as ``pwmctl run`` does.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    FmuError
        FMPy's headers or gcc are missing, gcc failed (its messages follow), or the plant cannot be exported.

    """
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", model_name):
        raise FmuError(f"model_name = {model_name!r}: must be a C identifier (it names the FMU's functions' library)")
    if not (math.isfinite(params.sleeve_position) and math.isfinite(params.full_stroke)):
        raise FmuError("the plant's sleeve position and stroke must be finite")
    try:
        start = periodic_start(params) if periodic_state is None else np.asarray(periodic_state, dtype=float)
        sources = plant_c_sources(params, periodic_state=start)
    except PlantExportError as exc:
        raise FmuError(f"the plant cannot be exported: {exc}") from None
    sensors = sensor_starts(flow_sensor, pressure_sensor)
    if isinstance(sensor_seed, bool) or not isinstance(sensor_seed, (int, np.integer)) \
            or not -2**31 <= int(sensor_seed) < 2**31:
        raise FmuError(f"sensor_seed = {sensor_seed!r}: must be an integer within [-2**31, 2**31 - 1] (an FMI "
                       "Integer)")
    seed = int(sensor_seed)
    draft = {"modelDescription.xml": model_description(params, model_name, "@GUID@", sensors, seed),
             "sources/pwmctl_plant_fmu.c": wrapper_source(params, "@GUID@", sensors, seed),
             **{f"sources/{name}": text for name, text in sorted(sources.items())}}
    return package_fmu(draft, path, model_name=model_name, compile_sources=SOURCES, flags=PLANT_FLAGS)
