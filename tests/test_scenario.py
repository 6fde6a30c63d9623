import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pwmctl.closedloop.rules import ScenarioError, _shown
from pwmctl.closedloop.scenario import (
    DEG,
    ControllerSpec,
    Disturbance,
    MPCSpec,
    Reference,
    ReferenceRamp,
    ReferenceStep,
    TuningSpec,
)
from pwmctl.closedloop.scenario_file import load_scenario, scenario_from_dict, scenario_to_dict
from pwmctl.params import BAR, LPM, MM, RPM, UNITS, ParameterError, preset

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
SHIPPED = sorted(p.stem for p in SCENARIOS.glob("*.toml"))

BASE = """\
name = "t"
duration_s = 3.0
seed = 1

[plant]
preset = "omara-rig"

[model]
file = "models/m.json"

[controller]
kind = "pi"
feedback = "estimate"

[controller.tuning]
max_sensitivity = 1.4

[estimator]
enabled = true
sensors = ["flow"]

[reference]
initial_lpm = 4.5
steps = [{ at_s = 0.5, to_lpm = 5.5 }, { at_s = 1.0, to_lpm = 5.0 }]
"""


def write(tmp_path, text, name="case.toml"):
    (tmp_path / "models").mkdir(exist_ok=True)
    (tmp_path / "models" / "m.json").write_text("{}")
    path = tmp_path / name
    path.write_text(text)
    return path


# --- shipped files ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load_and_round_trip(name):
    path = SCENARIOS / f"{name}.toml"
    s = load_scenario(path)
    assert s.name == name and s.preset == "omara-rig"
    assert s.model_path == (SCENARIOS / "models" / "omara-rig.json").resolve()
    kind = name.rsplit("-", 1)[-1] if name.endswith(("-mpc", "-nmpc")) else "pi"
    assert s.controller.kind == kind
    # The NMPC reads the meter through its own EKF (it models the meter's lag); the others the linear estimate.
    assert s.controller.feedback == ("measurement" if kind == "nmpc" else "estimate") and s.estimator.enabled
    assert 0 < s.duration <= 600
    assert all(0 < s.reference.value(t) < s.params.pump_flow for t in np.linspace(0, s.duration, 50))
    again = scenario_from_dict(scenario_to_dict(s), path)
    assert again == s


def test_shipped_scenarios_say_what_they_specify():
    step = load_scenario(SCENARIOS / "setpoint-step.toml")
    assert step.duration == 3.0 and step.estimator.sensors == ("flow",)
    assert step.reference.value(0.49) == pytest.approx(4.5 * LPM)
    assert step.reference.value(0.5) == pytest.approx(5.5 * LPM)

    load = load_scenario(SCENARIOS / "load-disturbance.toml")
    assert load.params.load.needle_valve_area == pytest.approx(0.8e-6)
    (d,) = load.disturbances
    assert (d.kind, d.start, d.end, d.sensor) == ("needle", 1.0, 1.0, None)
    assert d.value == pytest.approx(1.0e-6)

    speed = load_scenario(SCENARIOS / "shaft-speed-change.toml")
    (d,) = speed.disturbances
    assert speed.params.drive.pump_speed == pytest.approx(1800 * RPM)
    assert d.kind == "pump_speed" and d.value == pytest.approx(1600 * RPM)

    drop = load_scenario(SCENARIOS / "sensor-dropout.toml")
    assert drop.estimator.sensors == ("flow", "pressure")
    dropout, outlier = drop.disturbances
    assert (dropout.kind, dropout.sensor, dropout.start, dropout.end) == ("dropout", "flow", 0.8, 1.3)
    assert (outlier.kind, outlier.sensor, outlier.start) == ("outlier", "flow", 2.0)
    assert outlier.value == pytest.approx(3.0 * LPM)


# --- conversion and round trip ---------------------------------------------------------------------------------

FULL = BASE.replace('feedback = "estimate"', """feedback = "measurement"
sample_time_s = 0.05
stroke_min_mm = 2.0
stroke_max_mm = 22.5
rate_limit_mm_per_s = 250""").replace("max_sensitivity = 1.4", """method = "loop-shaping"
max_sensitivity = 1.6
phase_margin_deg = 55.5
crossover_hz = 2.3
setpoint_weight = 0.7
derivative_weight = 0.3
derivative_filter = 8

[controller.mpc]
horizon = 30
control_horizon = 5
output_weight = 2.0
move_weight = 0.1
gain_schedule = true
max_iter = 50""").replace('preset = "omara-rig"', """preset = "omara-rig"
set = { "load.accumulator_volume_cc" = 300.0, "circuit.compliance_scale" = 2, drive.pump_speed_rpm = 1700 }""")
FULL = FULL.replace('kind = "pi"', 'kind = "pid"').replace('sensors = ["flow"]', """sensors = ["pressure", "flow"]
disturbance_rate_lpm_per_s = 0.3
outlier_sigma = 4""") + """ramps = [{ start_s = 1.5, end_s = 2.0, to_lpm = 4.2 },
         { start_s = 2.0, end_s = 2.4, to_lpm = 6.1 }]

[sensors.flow]
noise_std_lpm = 0.05
bandwidth_hz = 12

[sensors.pressure]
noise_std_bar = 0.2
highpass_time_constant = 2.5

[[disturbances]]
kind = "needle"
at_s = 0.7
needle_valve_area_mm2 = 0.9

[[disturbances]]
kind = "pump_speed"
at_s = 1.1
pump_speed_rpm = 1650

[[disturbances]]
kind = "valve_speed"
at_s = 1.2
valve_speed_rpm = 1750

[[disturbances]]
kind = "dropout"
sensor = "pressure"
start_s = 0.8
end_s = 1.3

[[disturbances]]
kind = "outlier"
sensor = "pressure"
at_s = 2.0
offset_bar = -4.5

[[disturbances]]
kind = "noise"
sensor = "flow"
start_s = 2.1
end_s = 3.0
noise_std_lpm = 0.4
"""


def test_every_key_converts_to_si_and_round_trips(tmp_path):
    s = load_scenario(write(tmp_path, FULL))
    c, t, m, e = s.controller, s.controller.tuning, s.controller.mpc, s.estimator
    assert (c.kind, c.feedback, c.sample_time) == ("pid", "measurement", 0.05)  # three PWM cycles
    assert c.stroke_min == pytest.approx(2 * MM) and c.stroke_max == pytest.approx(22.5 * MM)
    assert c.rate_limit == pytest.approx(0.25)
    assert t.method == "loop-shaping" and t.phase_margin == pytest.approx(math.radians(55.5))
    assert (t.max_sensitivity, t.crossover_frequency, t.setpoint_weight, t.derivative_weight) == (1.6, 2.3, 0.7, 0.3)
    assert t.derivative_filter == 8.0 and isinstance(t.derivative_filter, float)
    assert (m.horizon, m.control_horizon, m.output_weight, m.move_weight, m.gain_schedule, m.max_iter) == (
        30, 5, 2.0, 0.1, True, 50)
    assert e.sensors == ("pressure", "flow") and e.disturbance_rate == pytest.approx(0.3 * LPM)
    assert s.overrides == {"load.accumulator_volume_cc": 300.0, "circuit.compliance_scale": 2.0,
                           "drive.pump_speed_rpm": 1700.0}
    assert s.params.load.accumulator_volume == pytest.approx(300e-6)
    assert s.params.drive.pump_speed == pytest.approx(1700 * RPM)
    assert s.flow_sensor.noise_std == pytest.approx(0.05 * LPM) and s.flow_sensor.bandwidth == 12.0
    assert s.pressure_sensor.noise_std == pytest.approx(0.2e5) and s.pressure_sensor.highpass_time_constant == 2.5
    assert [d.kind for d in s.disturbances] == ["needle", "pump_speed", "valve_speed", "dropout", "outlier", "noise"]
    assert s.disturbances[4].value == pytest.approx(-4.5e5) and s.disturbances[4].end == 2.0
    assert s.disturbances[3].value == 0.0 and s.disturbances[5].sensor == "flow"
    d = scenario_to_dict(s)
    assert d["controller"]["tuning"]["phase_margin_deg"] == 55.5
    assert d["reference"]["ramps"][1] == {"start_s": 2.0, "end_s": 2.4, "to_lpm": 6.1}
    assert d["sensors"] == {"flow": {"bandwidth_hz": 12.0, "noise_std_lpm": 0.05},
                            "pressure": {"noise_std_bar": 0.2, "highpass_time_constant": 2.5}}
    assert d["disturbances"][4] == {"kind": "outlier", "sensor": "pressure", "at_s": 2.0, "offset_bar": -4.5}
    assert scenario_from_dict(d, s.path) == s


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False),
       st.sampled_from([LPM, BAR, RPM, MM, DEG, UNITS["mm2"][1], UNITS["cc"][1]]))
def test_display_values_convert_back_to_the_same_si_bits(display, scale):
    si = display * scale  # what loading does
    shown = _shown(si, scale)
    assert shown * scale == si
    assert abs(shown - display) <= 4 * math.ulp(display) + 1e-300


def test_display_values_are_the_short_ones_written():
    assert _shown(5.5 * LPM, LPM) == 5.5 and repr(_shown(0.05 * BAR, BAR)) == "0.05"
    assert _shown(60.0 * DEG, DEG) == 60.0 and _shown(1.0e-6, UNITS["mm2"][1]) == 1.0


def test_defaults_and_name_from_the_file_stem(tmp_path):
    s = load_scenario(write(tmp_path, BASE.replace('name = "t"\n', ""), "my-case.toml"))
    assert s.name == "my-case" and s.description == ""
    assert s.controller.sample_time is None and s.controller.stroke_min is None and s.controller.stroke_max is None
    assert s.controller.rate_limit == pytest.approx(0.4)
    assert s.controller.tuning == TuningSpec() and s.controller.mpc == MPCSpec()
    assert s.controller.tuning.phase_margin == pytest.approx(math.pi / 3)
    assert s.params == preset("omara-rig") and s.overrides == {}
    assert s.disturbances == () and s.reference.ramps == ()


def test_plant_set_accepts_sub_tables(tmp_path):
    text = BASE.replace('preset = "omara-rig"', 'preset = "omara-rig"\n\n[plant.set.load]\naccumulator_volume_cc = 200')
    s = load_scenario(write(tmp_path, text))
    assert s.overrides == {"load.accumulator_volume_cc": 200.0}
    assert s.params.load.accumulator_volume == pytest.approx(200e-6)


def test_scenario_from_dict_does_not_need_a_toml_file(tmp_path):
    write(tmp_path, BASE)
    data = {"duration_s": 2, "plant": {"preset": "omara-rig"}, "model": {"file": "models/m.json"},
            "controller": {"kind": "mpc", "feedback": "measurement"}, "estimator": {"enabled": False},
            "reference": {"initial_lpm": 5}}
    s = scenario_from_dict(data, tmp_path / "virtual.toml")
    assert s.name == "virtual" and s.duration == 2.0 and s.reference.initial == pytest.approx(5 * LPM)
    assert scenario_from_dict(scenario_to_dict(s), s.path) == s


# --- the reference ---------------------------------------------------------------------------------------------


def test_reference_steps_jump_at_their_time():
    r = Reference(initial=4.0, steps=(ReferenceStep(0.5, 5.0), ReferenceStep(1.0, 3.0)))
    assert [r.value(t) for t in (-1.0, 0.0, 0.4999, 0.5, 0.9, 1.0, 9.0)] == [4, 4, 4, 5, 5, 3, 3]


def test_reference_ramps_are_linear_from_the_value_at_their_start_and_continuous():
    r = Reference(initial=4.0, steps=(ReferenceStep(0.5, 5.0), ReferenceStep(3.0, 2.0)),
                  ramps=(ReferenceRamp(1.0, 2.0, 7.0), ReferenceRamp(2.0, 3.0, 6.0)))
    assert r.value(0.9) == 5.0
    assert r.value(1.0) == 5.0 and r.value(1.5) == pytest.approx(6.0) and r.value(2.0) == 7.0
    assert r.value(2.5) == pytest.approx(6.5) and r.value(2.999) == pytest.approx(6.001)
    assert r.value(3.0) == 2.0  # a step at a ramp's end applies after it
    eps = 1e-9
    for t in (1.0, 2.0):  # continuous at the ramps' ends
        assert r.value(t - eps) == pytest.approx(r.value(t), abs=1e-6)
        assert r.value(t + eps) == pytest.approx(r.value(t), abs=1e-6)


def test_a_ramp_starting_at_a_step_starts_from_the_stepped_value():
    r = Reference(initial=4.0, steps=(ReferenceStep(1.0, 5.0),), ramps=(ReferenceRamp(1.0, 2.0, 6.0),))
    assert r.value(0.99) == 4.0 and r.value(1.0) == 5.0 and r.value(1.5) == pytest.approx(5.5)


def test_reference_values_match_value_on_arrays():
    r = Reference(initial=4.0, steps=(ReferenceStep(0.5, 5.0),), ramps=(ReferenceRamp(1.0, 2.0, 3.0),))
    t = np.linspace(-0.5, 3.0, 71)
    v = r.values(t)
    assert v.shape == t.shape
    np.testing.assert_array_equal(v, [r.value(float(x)) for x in t])
    assert r.values(np.zeros((2, 3))).shape == (2, 3)


@pytest.mark.parametrize(
    "build, text",
    [
        (lambda: Reference(4.0, steps=(ReferenceStep(1.0, 5.0), ReferenceStep(0.5, 4.0))),
         "steps[1].at_s = 0.5: must be after steps[0].at_s = 1.0"),
        (lambda: Reference(4.0, ramps=(ReferenceRamp(0.0, 2.0, 5.0), ReferenceRamp(1.0, 3.0, 4.0))),
         "ramps[1].start_s = 1.0: must be at or after ramps[0].end_s = 2.0"),
        (lambda: ReferenceRamp(2.0, 1.0, 5.0), "end_s = 1.0: must be after start_s = 2.0"),
        (lambda: Reference(-1.0), "initial_lpm = "),
        (lambda: Disturbance("dropout", 1.0, 1.0, 0.0, "flow"), "end_s = 1.0: must be after start_s = 1.0"),
        (lambda: Disturbance("needle", 1.0, 1.0, 1e-6, "flow"), 'sensor = "flow": not allowed for kind = "needle"'),
        (lambda: Disturbance("wind", 1.0, 1.0, 1.0), 'kind = "wind": must be one of "needle"'),
        (lambda: MPCSpec(horizon=10, control_horizon=11), "control_horizon = 11: must be an integer in [1, 10]"),
        (lambda: ControllerSpec("pi", stroke_min=0.01, stroke_max=0.005), "stroke_min_mm = 10.0: must be"),
        (lambda: ControllerSpec("pi", sample_time=0.1, tuning=TuningSpec(crossover_frequency=6.0)),
         "tuning.crossover_hz = 6.0: must be a number in (0, 5) Hz"),
    ],
)
def test_dataclasses_validate_themselves(build, text):
    with pytest.raises(ScenarioError) as err:
        build()
    assert text in str(err.value)
    assert isinstance(err.value, ParameterError)


# --- bad inputs ------------------------------------------------------------------------------------------------

DROPOUT = '\n[[disturbances]]\nkind = "dropout"\nsensor = "flow"\nstart_s = {}\nend_s = {}\n'


def needle(at="1.0", area="1.0"):
    return f'\n[[disturbances]]\nkind = "needle"\nat_s = {at}\nneedle_valve_area_mm2 = {area}\n'


# (id, edits: (text to replace or None to append, new text) or a list of them, fragments the message must contain)
BAD = [
    ("unknown-top-key", 'seed = 1', 'seed = 1\ndurration_s = 3',
     ["unknown key durration_s", "allowed: name, description, duration_s, seed, plant"]),
    ("unknown-nested", 'feedback = "estimate"', 'feedback = "estimate"\ntunning = 1',
     ["unknown key controller.tunning", "allowed: kind, feedback, sample_time_s, stroke_min_mm"]),
    ("unknown-deeper", "max_sensitivity = 1.4", "max_sensitivty = 1.4",
     ["unknown key controller.tuning.max_sensitivty",
      "allowed: method, max_sensitivity, max_complementary_sensitivity, phase_margin_deg"]),
    ("unknown-in-step", "{ at_s = 1.0, to_lpm = 5.0 }", "{ at = 1.0, to_lpm = 5.0 }",
     ["unknown key reference.steps[1].at", "allowed: at_s, to_lpm"]),
    ("wrong-type-string", "{ at_s = 1.0, to_lpm = 5.0 }", '{ at_s = "a", to_lpm = 5.0 }',
     ['reference.steps[1].at_s = "a"', "must be a number >= 0 s"]),
    ("wrong-type-choice", 'kind = "pi"', "kind = 3", ["controller.kind = 3",
     'must be one of "pi", "pid", "scheduled-pi", "scheduled-pid", "mpc", "nmpc"']),
    ("wrong-type-table", "[controller.tuning]\nmax_sensitivity = 1.4", 'tuning = "fast"',
     ['controller.tuning = "fast"', "must be a table"]),
    ("wrong-type-array", "initial_lpm = 4.5", "initial_lpm = 4.5\nramps = 3",
     ["reference.ramps = 3", "must be an array of tables"]),
    ("out-of-range", "max_sensitivity = 1.4", "max_sensitivity = 0.9",
     ["controller.tuning.max_sensitivity = 0.9", "must be a number in (1, 4]"]),
    ("out-of-range-duration", "duration_s = 3.0", "duration_s = 601",
     ["duration_s = 601", "must be a number in (0, 600] s"]),
    ("not-finite", "initial_lpm = 4.5", "initial_lpm = nan",
     ["reference.initial_lpm = nan", "must be a number > 0 L/min"]),
    ("bool-as-number", "duration_s = 3.0", "duration_s = true",
     ["duration_s = true", "must be a number in (0, 600] s"]),
    ("float-as-integer", "max_sensitivity = 1.4", "max_sensitivity = 1.4\n\n[controller.mpc]\nhorizon = 40.5",
     ["controller.mpc.horizon = 40.5", "must be an integer in [2, 400]"]),
    ("negative-seed", "seed = 1", "seed = -1", ["seed = -1", "must be an integer >= 0"]),
    ("bad-sensor-list", 'sensors = ["flow"]', 'sensors = ["flow", "flow"]',
     ['estimator.sensors = ["flow", "flow"]', 'distinct names from "flow", "pressure"']),
    ("empty-sensor-list", 'sensors = ["flow"]', "sensors = []",
     ["estimator.sensors = []", "a non-empty array"]),
    ("missing-required-key", "initial_lpm = 4.5\n", "",
     ["missing key reference.initial_lpm", "required: a number > 0 L/min"]),
    ("missing-required-kind", 'kind = "pi"\n', "", ["missing key controller.kind",
     'one of "pi", "pid", "scheduled-pi", "scheduled-pid", "mpc", "nmpc"']),
    ("missing-section", '[model]\nfile = "models/m.json"\n', "", ["missing key model", "required: a table with file"]),
    ("bad-preset", 'preset = "omara-rig"', 'preset = "omara"',
     ['plant.preset = "omara"', 'must be one of "omara-rig", "omara1992"']),
    ("missing-model-file", 'file = "models/m.json"', 'file = "models/nope.json"',
     ['model.file = "models/nope.json"', "no such file", "models/nope.json"]),
    ("invalid-toml", "seed = 1", "seed = = 1", ["line 3: invalid TOML (", "column"]),
    ("invalid-toml-table", "[estimator]", "[estimator", ["line 18: invalid TOML (", "column 11"]),
    ("unsorted-steps", "{ at_s = 1.0, to_lpm = 5.0 }", "{ at_s = 0.3, to_lpm = 5.0 }",
     ["reference.steps[1].at_s = 0.3", "must be after steps[0].at_s = 0.5"]),
    ("ramp-end-before-start", None, "ramps = [{ start_s = 2.0, end_s = 1.5, to_lpm = 5.0 }]",
     ["reference.ramps[0].end_s = 1.5", "must be after start_s = 2.0"]),
    ("overlapping-ramps", None, "ramps = [{ start_s = 1.5, end_s = 2.5, to_lpm = 5.0 }, "
     "{ start_s = 2.0, end_s = 2.8, to_lpm = 4.0 }]",
     ["reference.ramps[1].start_s = 2.0", "must be at or after ramps[0].end_s = 2.5", "not overlapping"]),
    ("step-inside-ramp", None, "ramps = [{ start_s = 0.8, end_s = 1.5, to_lpm = 5.0 }]",
     ["reference.steps[1].at_s = 1.0", "must not fall inside ramps[0]"]),
    ("dropout-end-before-start", None, DROPOUT.format(1.3, 0.8),
     ["disturbances[0].end_s = 0.8", "must be after start_s = 1.3"]),
    ("dropout-empty-window", None, DROPOUT.format(1.0, 1.0),
     ["disturbances[0].end_s = 1.0", "must be after start_s = 1.0"]),
    ("disturbance-beyond-duration", None, needle(at="5.0"),
     ["disturbances[0].at_s = 5.0", "must be a number in [0, 3] s (within duration_s)"]),
    ("dropout-beyond-duration", None, DROPOUT.format(2.0, 3.5),
     ["disturbances[0].end_s = 3.5", "in [0, 3] s"]),
    ("step-beyond-duration", "{ at_s = 1.0, to_lpm = 5.0 }", "{ at_s = 4.0, to_lpm = 5.0 }",
     ["reference.steps[1].at_s = 4.0", "must be a number in [0, 3] s"]),
    ("reference-above-pump-flow", "to_lpm = 5.5", "to_lpm = 14",
     ["reference.steps[0].to_lpm = 14.0", "must be a number in (0, 13.32) L/min", "pump flow"]),
    ("reference-above-slowed-pump", None, '\n[[disturbances]]\nkind = "pump_speed"\nat_s = 1.0\n'
     "pump_speed_rpm = 700\n", ["reference.steps[0].to_lpm = 5.5", "(0, 5.18) L/min",
                                "disturbances[0].pump_speed_rpm"]),
    ("estimate-without-estimator", "enabled = true", "enabled = false",
     ['controller.feedback = "estimate"', "needs estimator.enabled = true", '"measurement"']),
    ("pump-speed-without-drive", [('preset = "omara-rig"', 'preset = "omara1992"'),
                                  (None, '\n[[disturbances]]\nkind = "pump_speed"\nat_s = 1\npump_speed_rpm = 1500\n')],
     ['disturbances[0].kind = "pump_speed"', "needs a pump drive", "no drive extension",
      'allowed here: "valve_speed", "dropout"']),
    ("needle-without-load", [('preset = "omara-rig"', 'preset = "omara1992"'), (None, needle())],
     ['disturbances[0].kind = "needle"', "needs a load line", "no load extension"]),
    ("unknown-disturbance-kind", None, '\n[[disturbances]]\nkind = "wind"\nat_s = 1\n',
     ['disturbances[0].kind = "wind"', 'must be one of "needle", "pump_speed"']),
    ("disturbance-key-of-other-sensor", None,
     '\n[[disturbances]]\nkind = "outlier"\nsensor = "flow"\nat_s = 1\noffset_bar = 3\n',
     ["unknown key disturbances[0].offset_bar", 'allowed for kind = "outlier", sensor = "flow": kind, sensor, '
      "at_s, offset_lpm"]),
    ("disturbance-missing-value", None, '\n[[disturbances]]\nkind = "needle"\nat_s = 1\n',
     ["missing key disturbances[0].needle_valve_area_mm2", "a number in (0, 1000] mm^2"]),
    ("disturbance-bad-value", None, needle(area="0"),
     ["disturbances[0].needle_valve_area_mm2 = 0", "must be a number in (0, 1000] mm^2"]),
    ("disturbance-bad-sensor", None, '\n[[disturbances]]\nkind = "dropout"\nsensor = "level"\n',
     ['disturbances[0].sensor = "level"', 'must be one of "flow", "pressure"']),
    ("zero-outlier", None, '\n[[disturbances]]\nkind = "outlier"\nsensor = "flow"\nat_s = 1\noffset_lpm = 0\n',
     ["disturbances[0].offset_lpm = 0", "a nonzero number in [-200, 200] L/min"]),
    ("disturbances-not-array", None, '\n[disturbances]\nkind = "needle"\n',
     ["disturbances = {", "must be an array of tables"]),
    ("plant-set-bad-name", 'preset = "omara-rig"', 'preset = "omara-rig"\nset = { "load.accumulator_volume" = 3 }',
     ['unknown key plant.set."load.accumulator_volume"', "allowed in load: accumulator_volume_cc"]),
    ("plant-set-bad-group", 'preset = "omara-rig"', 'preset = "omara-rig"\nset = { "pump.flow_lpm" = 3 }',
     ['unknown key plant.set."pump.flow_lpm"', "allowed: names in geometry, circuit, operating, sleeve, load"]),
    ("plant-set-no-extension", 'preset = "omara-rig"\n',
     'preset = "omara1992"\nset = { "load.accumulator_volume_cc" = 3 }\n',
     ['unknown key plant.set."load.accumulator_volume_cc"', 'plant.preset = "omara1992" has no load extension']),
    ("plant-set-bad-value", 'preset = "omara-rig"', 'preset = "omara-rig"\nset = { "load.accumulator_volume_cc" = -1 }',
     ['plant.set."load.accumulator_volume_cc" = -1', "must be a number in [0, 100000] cc"]),
    ("plant-set-not-a-number", 'preset = "omara-rig"', 'preset = "omara-rig"\nset = { "circuit.pump_flow_lpm" = "x" }',
     ['plant.set."circuit.pump_flow_lpm" = "x"', "must be a number in [0.001, 10000] L/min"]),
    ("plant-set-cross-field", 'preset = "omara-rig"', 'preset = "omara-rig"\nset = { "operating.sleeve_factor" = 7 }',
     ["plant.set: ", "operating.sleeve_factor = 7", "allowed range"]),
    ("sensor-unknown-key", None, "\n[sensors.flow]\nnoise_std = 0.1\n",
     ["unknown key sensors.flow.noise_std", "allowed: bandwidth_hz, noise_std_lpm"]),
    ("sensor-bad-value", None, "\n[sensors.pressure]\nnoise_std_bar = -1\n",
     ["sensors.pressure.noise_std_bar = -1", "must be a number in [0, 10000] bar"]),
    ("sensor-unknown-sensor", None, "\n[sensors.level]\nnoise_std = 0.1\n",
     ["unknown key sensors.level", "allowed: flow, pressure"]),
    ("sensor-range-inverted", None, "\n[sensors.flow]\nrange_min_lpm = 30\n",
     ["sensors.flow: ", "range_min_lpm = 30 must be below", "range_max_lpm = 20"]),
    ("stroke-beyond-full-stroke", 'feedback = "estimate"', 'feedback = "estimate"\nstroke_max_mm = 30.0',
     ["controller.stroke_max_mm = 30.0", "must be a number in (0, 23.2774] mm (the plant's full stroke)"]),
    ("stroke-min-above-max", 'feedback = "estimate"', 'feedback = "estimate"\nstroke_min_mm = 12\nstroke_max_mm = 10',
     ["controller.stroke_min_mm = 12.0", "must be a number in [0, 10) mm (below stroke_max_mm)"]),
    ("crossover-above-nyquist", "max_sensitivity = 1.4", "crossover_hz = 30",
     ["controller.tuning.crossover_hz = 30.0", "must be a number in (0, 30) Hz", "Nyquist"]),
    ("crossover-above-nyquist-of-sample-time",
     [('feedback = "estimate"', 'feedback = "estimate"\nsample_time_s = 0.05'),
      ("max_sensitivity = 1.4", "crossover_hz = 12")],
     ["controller.tuning.crossover_hz = 12.0", "(0, 10) Hz", "1/(2*sample_time_s)"]),
    ("control-horizon-above-horizon", "max_sensitivity = 1.4",
     "max_sensitivity = 1.4\n\n[controller.mpc]\nhorizon = 10\ncontrol_horizon = 12",
     ["controller.mpc.control_horizon = 12", "must be an integer in [1, 10] (at most horizon)"]),
    ("sample-time-beyond-duration", [('feedback = "estimate"', 'feedback = "estimate"\nsample_time_s = 4'),
                                     ("max_sensitivity = 1.4", "crossover_hz = 0.1")],
     ["controller.sample_time_s = 4.0", "(0, 3] s (at most duration_s)"]),
]


def _case_text(edits):
    text = BASE
    edits = edits if isinstance(edits, list) else [edits]
    for old, new in edits:
        if old is None:
            text += new
        else:
            assert old in text, old
            text = text.replace(old, new, 1)
    return text


BAD = [(c[0], (c[1], c[2]), c[3]) if len(c) == 4 else c for c in BAD]


@pytest.mark.parametrize("case_id, edits, fragments", BAD, ids=[c[0] for c in BAD])
def test_bad_input_names_file_key_value_and_what_is_allowed(tmp_path, case_id, edits, fragments):
    path = write(tmp_path, _case_text(edits), f"{case_id}.toml")
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    message = str(err.value)
    assert message.startswith(f"{path}: "), message
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    assert err.value.__traceback__ is not None and isinstance(err.value, ParameterError)


def test_missing_model_file_names_the_resolved_path(tmp_path):
    path = write(tmp_path, BASE.replace("models/m.json", "other/m.json"))
    with pytest.raises(ScenarioError, match="no such file") as err:
        load_scenario(path)
    assert str((tmp_path / "other" / "m.json").resolve()) in str(err.value)


def test_unreadable_and_non_utf8_files(tmp_path):
    with pytest.raises(ScenarioError, match=r"nope\.toml: cannot read"):
        load_scenario(tmp_path / "nope.toml")
    path = tmp_path / "bad.toml"
    path.write_bytes(b'name = "t"\ndescription = "\xff"\n')
    with pytest.raises(ScenarioError, match=r"bad\.toml: line 2: invalid TOML \(not UTF-8"):
        load_scenario(path)


def test_non_table_data_and_inconsistent_programmatic_scenarios(tmp_path):
    with pytest.raises(ScenarioError, match="x.toml: must be a table"):
        scenario_from_dict([1, 2], tmp_path / "x.toml")
    s = load_scenario(write(tmp_path, BASE))
    with pytest.raises(ScenarioError, match=r"case\.toml: params: must be plant\.preset"):
        dataclasses.replace(s, params=preset("omara1992"))
    with pytest.raises(ScenarioError, match=r"case\.toml: reference\.steps\[1\]\.at_s = 9\.0"):
        dataclasses.replace(s, reference=Reference(s.reference.initial, steps=(ReferenceStep(0.5, 5 * LPM),
                                                                                 ReferenceStep(9.0, 5 * LPM))))


def _reference_by_events(ref, t):
    """The reference applied event by event (the former implementation): the twin to check the binary search."""
    t = np.asarray(t, dtype=float)
    v = np.full(t.shape, ref.initial)
    events = [(s.at, 0, s) for s in ref.steps] + [(r.start, 1, r) for r in ref.ramps]
    current = ref.initial
    for _, _, ev in sorted(events, key=lambda e: (e[0], e[1])):
        if hasattr(ev, "at"):
            v = np.where(t >= ev.at, ev.value, v)
        else:
            frac = np.clip((t - ev.start) / (ev.end - ev.start), 0.0, 1.0)
            ramp = np.where(t >= ev.end, ev.value, current + (ev.value - current) * frac)
            v = np.where(t >= ev.start, ramp, v)
        current = ev.value
    return v


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.floats(0.05, 1.0), st.floats(0.05, 1.0), st.floats(1.0, 9.0)),
                min_size=0, max_size=12),
       st.floats(1.0, 9.0))
def test_reference_binary_search_equals_the_events_applied_in_order(parts, initial):
    from pwmctl.closedloop.scenario import Reference, ReferenceRamp, ReferenceStep
    from pwmctl.params import LPM

    steps, ramps, at = [], [], 0.0
    for is_step, gap, length, value in parts:
        at += gap
        if is_step:
            steps.append(ReferenceStep(at=at, value=value * LPM))
        else:
            ramps.append(ReferenceRamp(start=at, end=at + length, value=value * LPM))
            at += length
    ref = Reference(initial=initial * LPM, steps=tuple(steps), ramps=tuple(ramps))
    t = np.r_[np.linspace(-1.0, at + 1.0, 997), [s.at for s in steps], [r.start for r in ramps],
              [r.end for r in ramps]]
    np.testing.assert_array_equal(ref.values(t), _reference_by_events(ref, t))  # to the bit


def test_a_reference_with_ten_thousand_steps_is_cheap_per_call():
    from pwmctl.closedloop.scenario import Reference, ReferenceStep
    from pwmctl.params import LPM

    steps = tuple(ReferenceStep(at=0.01 * (k + 1), value=(4.0 + (k % 3)) * LPM) for k in range(10_000))
    ref = Reference(initial=4.5 * LPM, steps=steps)
    t = np.linspace(0.0, 101.0, 5000)
    v = ref.values(t)
    k = np.clip(np.floor(t / 0.01 + 1e-9).astype(int) - 1, -1, 9999)
    expected = np.where(k < 0, 4.5, 4.0 + (k % 3)) * LPM
    np.testing.assert_allclose(v[np.abs(t / 0.01 - np.round(t / 0.01)) > 1e-6],
                               expected[np.abs(t / 0.01 - np.round(t / 0.01)) > 1e-6])
    assert ref._segments()[0].size == 10_001  # built once: the knots, not a loop over the steps per call
