"""FMI 2.0 co-simulation FMU of the full plant: valid, equal to the plant C and the kernel call for call, robust.

The FMU makes one ``pwmctl_plant_advance`` per ``fmi2DoStep``, so a run of FMPy's is the C harness (and the
numba kernel, :func:`kernel_replay`) driven with the same holds: the tests expect bit-identity and allow 1e-9
relative. The three builds (the FMU, the harness, the CLI's FMU) run at once in the module fixture: gcc takes
most of the time.
"""

import math
import zipfile
from concurrent.futures import ThreadPoolExecutor

import fmpy
import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import fmi2LastSuccessfulTime
from fmpy.validation import validate_fmu
from test_export_fmu import Calls, open_slave, start

from pwmctl.export.fmu import FmuError
from pwmctl.export.plant_c import DEFAULT_MAX_STEPS, STATUS, periodic_start, plant_c_sources
from pwmctl.export.plant_fmu import (
    INTEGER_OUTPUTS,
    OUTPUTS,
    READING_OUTPUTS,
    REAL_OUTPUTS,
    SENSOR_PARAMETERS,
    VR_FIXED_STEP,
    VR_MAX_STEPS,
    VR_RTOL,
    VR_SENSOR_SEED,
    VR_STATUS,
    build_plant_fmu,
    sensor_starts,
)
from pwmctl.export.plant_harness import build_plant_harness, kernel_replay
from pwmctl.params import MM, RPM, preset

RIG = preset("omara-rig")
THESIS = preset("omara1992")
TOLERANCE = 1e-9
OUT_NAMES = [name for name, _, _ in OUTPUTS]
OUT_VRS = list(range(4, 4 + len(OUTPUTS)))
MEMBERS = {"modelDescription.xml", "sources/pwmctl_plant.c", "sources/pwmctl_plant.h",
           "sources/pwmctl_plant_fmu.c", "binaries/linux64/pwmctl_plant.so"}
LEVELS = (9.0 * MM, 11.0 * MM, 13.4 * MM, 15.0 * MM)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The FMU, the C harness and ``pwmctl export-plant --target fmu``'s folder, built at once."""
    from pwmctl.cli import main

    folder = tmp_path_factory.mktemp("plant_fmu")
    x0 = periodic_start(RIG)
    with ThreadPoolExecutor(3) as pool:
        fmu = pool.submit(build_plant_fmu, RIG, folder / "rig.fmu", periodic_state=x0)
        harness = pool.submit(build_plant_harness, plant_c_sources(RIG, periodic_state=x0), folder / "harness")
        cli = pool.submit(main, ["export-plant", "--preset", "omara-rig", "--target", "fmu", "--out",
                                 str(folder / "cli")])
        return {"fmu": fmu.result(), "harness": harness.result(), "cli": (cli.result(), folder / "cli"), "x0": x0}


def prbs_commands(steps, seed=3):
    """A PRBS-like sleeve command per communication step: holds of 3 to 15 steps at random levels [m]."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < steps:
        out += [float(rng.choice(LEVELS))] * int(rng.integers(3, 16))
    return np.array(out[:steps])


def held_input(commands, h):
    """FMPy's input table: command k held over [k h, (k + 1) h], the speeds and needle the preset's."""
    t = np.arange(len(commands) + 1) * h
    names = ("sleeve_command", "valve_speed", "pump_speed", "needle_valve_area")
    table = np.zeros(2 * len(commands), dtype=[("time", float), *((n, float) for n in names)])
    table["time"] = np.column_stack([t[:-1], t[1:]]).ravel()
    table["sleeve_command"] = np.repeat(commands, 2)  # the others 0: the preset's
    return table


def relative(a, b):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def drive(slave, commands, t, h):
    """Set each command and doStep(t, h), t accumulated; return the outputs and statuses after each step."""
    out, status = [], []
    for command in commands:
        slave.setReal([0], [float(command)])
        slave.doStep(t, h)
        t += h
        out.append(slave.getReal(OUT_VRS))
        status.append(slave.getInteger([VR_STATUS])[0])
    return np.array(out), np.array(status)


def test_fmu_is_valid_and_every_real_variable_has_a_unit(built):
    path = built["fmu"]
    assert validate_fmu(str(path)) == []
    with zipfile.ZipFile(path) as zf:
        assert set(zf.namelist()) == MEMBERS
    md = fmpy.read_model_description(str(path), validate=True)
    assert md.coSimulation.modelIdentifier == "pwmctl_plant" and md.coSimulation.canGetAndSetFMUstate
    assert float(md.defaultExperiment.stepSize) == RIG.cycle_period
    units = {u.name for u in md.unitDefinitions}
    variables = {v.name: v for v in md.modelVariables}
    assert all(v.unit in units for v in md.modelVariables if v.type == "Real")
    assert [(n, variables[n].unit, variables[n].causality) for n in ("sleeve_command", "valve_speed", "pump_speed",
                                                                      "needle_valve_area")] == [
        ("sleeve_command", "m", "input"), ("valve_speed", "rad/s", "input"), ("pump_speed", "rad/s", "input"),
        ("needle_valve_area", "m2", "input")]
    assert float(variables["sleeve_command"].start) == RIG.sleeve_position
    assert [v.name for v in md.modelVariables if v.causality == "output"] == [
        *OUT_NAMES, "status", *(name for name, *_ in REAL_OUTPUTS), *(name for name, *_ in INTEGER_OUTPUTS),
        *(name for name, *_ in READING_OUTPUTS)]
    assert [variables[name].unit for name, *_ in READING_OUTPUTS] == ["m3/s", "Pa"]
    assert variables["sensor_seed"].type == "Integer" and variables["sensor_seed"].start == "0"
    assert variables["sensor_seed"].valueReference == VR_SENSOR_SEED == 56
    assert [variables[n].valueReference for n in ("flow_sensor_noise_std", "pressure_sensor_range_max",
                                                  "flow_sensor_reading", "pressure_sensor_reading")] == [46, 53, 54, 55]
    assert [variables[name].unit for name, *_ in REAL_OUTPUTS] == [unit for _, unit, *_ in REAL_OUTPUTS]
    assert all(variables[name].type == "Integer" for name, *_ in INTEGER_OUTPUTS)
    assert [(variables[name].causality, variables[name].variability, float(variables[name].start))
            for name, *_ in SENSOR_PARAMETERS] == [("parameter", "fixed", v) for v in sensor_starts(None, None)]
    assert [variables[n].unit for n in OUT_NAMES] == ["m3/s", "Pa", "Pa", "m", "m3/s"]
    assert variables["status"].type == "Integer" and variables["max_steps"].start == str(DEFAULT_MAX_STEPS)
    assert all(u.dependencies == [] for u in md.outputs)  # no direct feedthrough


@pytest.mark.parametrize("fraction", [1, 2])
def test_fmpy_simulation_is_the_plant_c_and_the_kernel_call_for_call(built, fraction):
    """fmpy.simulate_fmu over a 2 s PRBS command on omara-rig, a doStep of a PWM cycle or half of one."""
    h = RIG.cycle_period / fraction
    steps = int(round(2.0 / h))
    commands = prbs_commands(steps)
    result = fmpy.simulate_fmu(str(built["fmu"]), start_time=0.0, stop_time=steps * h, step_size=h,
                               output_interval=h, input=held_input(commands, h),
                               output=[*OUT_NAMES, "status", "sleeve_command"])
    assert len(result) == steps + 1
    t = result["time"]
    assert np.array_equal(result["sleeve_command"][1:], commands)  # the command each doStep held
    rows = np.column_stack([t[:-1] + (t[1:] - t[:-1]), commands, np.full(steps, float(DEFAULT_MAX_STEPS))])
    c = built["harness"].run(built["x0"], rows)
    py = kernel_replay(RIG, built["x0"], rows)
    assert np.all(c.status == 0) and np.all(py.status == 0) and np.all(result["status"] == 0)
    worst_c = max(relative(result[n][1:], c.outputs[n]) for n in OUT_NAMES)
    worst_py = max(relative(result[n][1:], py.outputs[n]) for n in OUT_NAMES[:4])
    print(f"h = T/{fraction}: {steps} steps, largest relative difference FMU - C {worst_c:.3g}, "
          f"FMU - kernel {worst_py:.3g}")
    assert worst_c <= TOLERANCE and worst_py <= TOLERANCE
    assert np.ptp(result["last_cycle_mean_load_flow"][-steps // 2:]) > 0.05 * np.mean(result["load_flow"])


def test_fmu_state_round_trip_and_serialization(built, tmp_path):
    h = RIG.cycle_period
    commands = prbs_commands(80, seed=5)
    calls = Calls()
    slave, _ = open_slave(built["fmu"], tmp_path, calls)
    start(slave, 0.0)
    drive(slave, commands[:40], 0.0, h)
    state = slave.getFMUstate()
    blob = slave.serializeFMUstate(state)
    after, _ = drive(slave, commands[40:], 40 * h, h)
    slave.setFMUstate(state)
    again, _ = drive(slave, commands[40:], 40 * h, h)
    slave.reset()
    restored = slave.deSerializeFMUstate(blob)
    slave.setFMUstate(restored)
    third, _ = drive(slave, commands[40:], 40 * h, h)
    spoiled = bytearray(blob)
    spoiled[-8:] = b"\xff" * 8  # the tail of the state: not one of this FMU's
    with pytest.raises(FMICallException):
        slave.deSerializeFMUstate(blob[:-1])
    with pytest.raises(FMICallException):
        slave.deSerializeFMUstate(bytes(spoiled))
    assert "mode" in calls.messages[-1][2]
    slave.freeFMUstate(state)
    slave.freeFMUstate(restored)
    slave.terminate()
    slave.freeInstance()
    assert np.array_equal(after, again) and np.array_equal(after, third)
    assert calls.live == {}


def test_hostile_calls_return_fmi2error_with_a_message_and_the_fmu_goes_on(built, tmp_path):
    h = RIG.cycle_period
    calls = Calls()
    slave, _ = open_slave(built["fmu"], tmp_path, calls)
    with pytest.raises(FMICallException):
        slave.doStep(0.0, h)  # before initialization
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    first = slave.getReal(OUT_VRS)
    assert first[0] > 0 and first[3] == pytest.approx(RIG.sleeve_position, rel=1e-3)
    good = [12.0 * MM, 12.0 * MM, 10.0 * MM]

    def refused(call, *args, status=3):
        before = len(calls.messages)
        with pytest.raises(FMICallException) as info:
            call(*args)
        assert info.value.status == status
        assert len(calls.messages) == before + 1
        return calls.messages[-1][2]

    for bad in (math.nan, math.inf, -1e-3, 1.01 * RIG.full_stroke):
        slave.setReal([0], [bad])
        message = refused(slave.doStep, 0.0, h)
        assert "BAD_INPUT" in message and "sleeve_command" in message, message
        assert slave.getInteger([VR_STATUS]) == [STATUS["BAD_INPUT"]]
        assert slave.getReal(OUT_VRS) == first  # the plant is left as it was
    assert "output" in refused(slave.setReal, [4], [1.0])
    assert "99" in refused(slave.setReal, [99], [1.0])
    assert "99" in refused(slave.getReal, [99])
    assert "status" in refused(slave.setInteger, [VR_STATUS], [0])
    assert "fixed parameter" in refused(slave.setReal, [VR_RTOL], [1e-3])
    assert "fixed parameter" in refused(slave.setReal, [VR_FIXED_STEP], [1e-3])
    assert "continue" in refused(slave.doStep, 1.0, h)
    assert "step > 0" in refused(slave.doStep, 0.0, -h)
    assert refused(slave.setFMUstate, None)
    out, status = drive(slave, good, 0.0, h)  # after the refusals: as if none had happened
    slave.reset()
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    assert slave.getReal(OUT_VRS) == first and slave.getReal([0]) == [RIG.sleeve_position]
    fresh, fresh_status = drive(slave, good, 0.0, h)
    assert np.array_equal(out, fresh) and np.all(status == 0) and np.all(fresh_status == 0)
    # a step budget too small: fmi2Discard, the plant stays at the last communication point
    slave.reset()
    assert "fixed_step = -1" in refused(slave.setReal, [VR_FIXED_STEP], [-1.0])
    assert "max_steps = 0" in refused(slave.setInteger, [VR_MAX_STEPS], [0])
    slave.setInteger([VR_MAX_STEPS], [1])
    start(slave, 0.0)
    slave.setReal([0], [good[0]])
    message = refused(slave.doStep, 0.0, h, status=2)
    assert "TOO_MANY_STEPS" in message and slave.getRealStatus(fmi2LastSuccessfulTime) == 0.0
    assert slave.getInteger([VR_STATUS]) == [STATUS["TOO_MANY_STEPS"]] and slave.getReal(OUT_VRS) == first
    slave.terminate()
    slave.freeInstance()
    assert calls.live == {}
    assert all(m[1] in ("logStatusError", "logStatusDiscard") for m in calls.messages)


def test_cli_export_plant_writes_the_fmu_or_refuses(built, tmp_path, capsys, monkeypatch):
    from pwmctl.cli import main

    code, out = built["cli"]
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == [".pwmctl-outputs.json", "pwmctl_plant.fmu"]
    assert validate_fmu(str(out / "pwmctl_plant.fmu")) == []
    guid = fmpy.read_model_description(str(out / "pwmctl_plant.fmu")).guid
    assert guid == fmpy.read_model_description(str(built["fmu"])).guid  # the same FMU as build_plant_fmu's

    import pwmctl.export.fmu as fmu

    monkeypatch.setattr(fmu, "find_spec", lambda name: None)
    assert main(["export-plant", "--target", "fmu", "--out", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert "pwmctl_plant.fmu" in err and "pip install" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "none").exists()
    with pytest.raises(FmuError, match="C identifier"):
        build_plant_fmu(RIG, tmp_path / "x.fmu", model_name="pwmctl-plant")
    assert list(tmp_path.iterdir()) == []


def slave_run(slave, rows):
    """doStep from each row's start to its end (rows of ROW_COLUMNS) with its inputs; the outputs after each."""
    t, out = 0.0, []
    for t_end, command, _, valve_speed, pump_speed, needle in rows:
        slave.setReal([0, 1, 2, 3], [command, valve_speed, pump_speed, needle])
        slave.doStep(t, t_end - t)
        t = t_end
        out.append(slave.getReal(OUT_VRS))
    return np.array(out)


def test_speed_and_needle_inputs_are_the_plant_cs(built, tmp_path):
    """The valve and pump speeds and the needle valve, as inputs, change the plant as the C's inputs do."""
    n, h = 60, RIG.cycle_period
    rows = np.zeros((n, 6))
    rows[:, 0] = h * np.arange(1, n + 1)
    rows[:, 1] = prbs_commands(n, seed=11)
    rows[:, 2] = float(DEFAULT_MAX_STEPS)
    rows[n // 4:n // 2, 3] = 1700 * RPM
    rows[n // 3:2 * n // 3, 4] = 1600 * RPM
    rows[n // 2:, 5] = 1.0e-6
    slave, _ = open_slave(built["fmu"], tmp_path)
    start(slave, 0.0)
    fmu_out = slave_run(slave, rows)
    slave.terminate()
    slave.freeInstance()
    c = built["harness"].run(built["x0"], rows)
    assert np.all(c.status == 0)
    assert max(relative(fmu_out[:, j], c.outputs[name]) for j, name in enumerate(OUT_NAMES)) <= TOLERANCE


def test_the_thesis_plant_as_an_fmu_is_its_c(tmp_path):
    """omara1992 (ideal sleeve, no load line, no pump drive): a pump speed is refused, the sleeve follows."""
    x0 = periodic_start(THESIS)
    with ThreadPoolExecutor(2) as pool:
        fmu = pool.submit(build_plant_fmu, THESIS, tmp_path / "thesis.fmu", model_name="thesis")
        harness = pool.submit(build_plant_harness, plant_c_sources(THESIS, periodic_state=x0), tmp_path / "c")
        path, harness = fmu.result(), harness.result()
    assert validate_fmu(str(path)) == []
    n = 40
    rows = np.zeros((n, 6))
    rows[:, 0] = THESIS.cycle_period * np.arange(1, n + 1)
    rows[:, 1] = prbs_commands(n, seed=13)
    rows[:, 2] = float(DEFAULT_MAX_STEPS)
    calls = Calls()
    slave, _ = open_slave(path, tmp_path, calls)
    start(slave, 0.0)
    fmu_out = slave_run(slave, rows)
    c = harness.run(x0, rows)
    assert np.all(c.status == 0)
    assert max(relative(fmu_out[:, j], c.outputs[name]) for j, name in enumerate(OUT_NAMES)) <= TOLERANCE
    assert np.array_equal(fmu_out[:, 3], rows[:, 1])  # the ideal sleeve is at its command
    slave.setReal([2], [1600 * RPM])  # no pump drive
    with pytest.raises(FMICallException):
        slave.doStep(rows[-1, 0], THESIS.cycle_period)
    assert "BAD_INPUT" in calls.messages[-1][2] and "pump_speed = " in calls.messages[-1][2]
    slave.terminate()
    slave.freeInstance()
    assert calls.live == {}


DRIVER_C = r'''/* Calls the plant FMU's functions directly, hostile ones too, under AddressSanitizer and UBSan. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"

static long live = 0;
static long errors = 0;

static void *allocate(size_t n, size_t size)
{
    void *p = calloc(n, size);
    live += p != NULL;
    return p;
}

static void release(void *p)
{
    live -= p != NULL;
    free(p);
}

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...)
{
    (void)env;
    (void)name;
    (void)category;
    (void)message;
    errors += status == fmi2Error;
}

#define CHECK(cond) do { if (!(cond)) { fprintf(stderr, "line %d: %s\n", __LINE__, #cond); return 1; } } while (0)

static int run(fmi2Component c, double *t, double h, int n, double *out)
{
    const fmi2ValueReference in[1] = {0}, outs[5] = {4, 5, 6, 7, 8};
    int k;
    for (k = 0; k < n; k++) {
        const double x = (k / 5) % 2 ? 0.009 : 0.013;
        if (fmi2SetReal(c, in, 1, &x) != fmi2OK || fmi2DoStep(c, *t, h, fmi2True) != fmi2OK) {
            return 0;
        }
        *t += h;
    }
    return fmi2GetReal(c, outs, 5, out) == fmi2OK;
}

int main(int argc, char **argv)
{
    fmi2CallbackFunctions cb = {logger, allocate, release, NULL, NULL};
    const fmi2ValueReference in[1] = {0}, outs[5] = {4, 5, 6, 7, 8};
    double h, stroke, t = 0.0, ref[5], out[5], saved_t, bad[4];
    fmi2Component c;
    fmi2FMUstate s = NULL, s2 = NULL;
    fmi2Byte *blob;
    size_t size, i;
    long taken = 0;
    int k;
    if (argc != 4) {
        return 2;
    }
    h = atof(argv[2]);
    stroke = atof(argv[3]);
    bad[0] = strtod("nan", NULL);
    bad[1] = INFINITY;
    bad[2] = -1e-3;
    bad[3] = 1.01 * stroke;
    CHECK(fmi2Instantiate("asan", fmi2CoSimulation, argv[1], "", NULL, fmi2False, fmi2False) == NULL);
    CHECK(fmi2Instantiate("asan", fmi2CoSimulation, "{nope}", "", &cb, fmi2False, fmi2False) == NULL);
    c = fmi2Instantiate("asan", fmi2CoSimulation, argv[1], "", &cb, fmi2False, fmi2False);
    CHECK(c != NULL);
    CHECK(fmi2DoStep(NULL, 0.0, h, fmi2True) == fmi2Error);
    CHECK(fmi2DoStep(c, 0.0, h, fmi2True) == fmi2Error);
    CHECK(fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) == fmi2OK);
    CHECK(fmi2EnterInitializationMode(c) == fmi2OK && fmi2ExitInitializationMode(c) == fmi2OK);
    CHECK(fmi2GetReal(c, NULL, 1, out) == fmi2Error && fmi2GetReal(c, outs, 1, NULL) == fmi2Error);
    CHECK(fmi2SetReal(c, outs, 1, ref) == fmi2Error && fmi2SetDebugLogging(c, fmi2True, 1, NULL) == fmi2Error);
    CHECK(fmi2GetFMUstate(c, NULL) == fmi2Error && fmi2SetFMUstate(c, NULL) == fmi2Error);
    CHECK(run(c, &t, h, 30, out));
    for (k = 0; k < 4; k++) {
        CHECK(fmi2SetReal(c, in, 1, &bad[k]) == fmi2OK && fmi2DoStep(c, t, h, fmi2True) == fmi2Error);
        CHECK(fmi2GetReal(c, outs, 5, ref) == fmi2OK && memcmp(ref, out, sizeof out) == 0);
    }
    CHECK(fmi2GetFMUstate(c, &s) == fmi2OK && fmi2SerializedFMUstateSize(c, s, &size) == fmi2OK);
    blob = (fmi2Byte *)malloc(size);
    CHECK(blob != NULL && fmi2SerializeFMUstate(c, s, blob, size) == fmi2OK);
    CHECK(fmi2SerializeFMUstate(c, s, blob, size - 1) == fmi2Error);
    saved_t = t;
    CHECK(run(c, &t, h, 10, ref));
    CHECK(fmi2SetFMUstate(c, s) == fmi2OK);
    t = saved_t;
    CHECK(run(c, &t, h, 10, out) && memcmp(ref, out, sizeof out) == 0);
    CHECK(fmi2DeSerializeFMUstate(c, blob, size - 1, &s2) == fmi2Error);
    for (i = 0; i < size; i++) { /* every byte spoiled in turn: refused, or a state this FMU can be in */
        blob[i] ^= 0x5a;
        if (fmi2DeSerializeFMUstate(c, blob, size, &s2) == fmi2OK) {
            CHECK(fmi2SetFMUstate(c, s2) == fmi2OK);
            taken++;
        }
        blob[i] ^= 0x5a;
    }
    CHECK(fmi2SetFMUstate(c, s) == fmi2OK);
    t = saved_t;
    CHECK(run(c, &t, h, 10, out) && memcmp(ref, out, sizeof out) == 0);
    CHECK(fmi2Reset(c) == fmi2OK && fmi2GetReal(c, outs, 5, out) == fmi2OK);
    CHECK(fmi2FreeFMUstate(c, &s) == fmi2OK && fmi2FreeFMUstate(c, &s2) == fmi2OK && s == NULL);
    free(blob);
    fmi2FreeInstance(c);
    CHECK(live == 0);
    printf("%ld %lu %ld\n", errors, (unsigned long)size, taken);
    return 0;
}
'''


def test_the_fmu_sources_under_the_sanitizers(built, tmp_path):
    """The FMU's own sources and a driver calling its functions, hostile calls and spoiled states too, with
    AddressSanitizer and UBSan: no fault, every allocation freed, every spoiled serialized state refused or taken
    as one the FMU can be in."""
    import shutil
    import subprocess

    from pwmctl.export.fmu import fmi_headers
    from pwmctl.export.harness import compile_flags
    from pwmctl.export.plant_c import PLANT_FLAGS

    with zipfile.ZipFile(built["fmu"]) as zf:
        zf.extractall(tmp_path)
    src = tmp_path / "sources"
    (src / "driver.c").write_text(DRIVER_C)
    exe = tmp_path / "driver"
    subprocess.run([shutil.which("gcc"), *compile_flags(True), *PLANT_FLAGS, f"-I{fmi_headers()}", f"-I{src}",
                    "-o", str(exe), str(src / "driver.c"), str(src / "pwmctl_plant_fmu.c"),
                    str(src / "pwmctl_plant.c"), "-lm"], check=True, capture_output=True)
    guid = fmpy.read_model_description(str(built["fmu"])).guid
    done = subprocess.run([str(exe), guid, repr(RIG.cycle_period), repr(RIG.full_stroke)], capture_output=True,
                          text=True)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    errors, size, taken = map(int, done.stdout.split())
    print(f"{errors} errors logged; {taken} of {size} spoiled serialized states taken")
    assert errors >= 12 and 0 < taken < size  # some bytes are padding or a number's low bits: still a state


def test_only_the_fmi_functions_are_exported_and_the_solver_settings_are_parameters(built, tmp_path):
    """The plant's own functions stay hidden; rtol, atol and fixed_step set as start values are the C's."""
    import shutil
    import subprocess

    with zipfile.ZipFile(built["fmu"]) as zf:
        zf.extract("binaries/linux64/pwmctl_plant.so", tmp_path)
    listing = subprocess.run([shutil.which("nm"), "-D", "--defined-only",
                              str(tmp_path / "binaries/linux64/pwmctl_plant.so")],
                             capture_output=True, text=True, check=True).stdout
    names = {line.split()[-1] for line in listing.splitlines() if line.strip()}
    assert names and all(n.startswith("fmi2") for n in names), sorted(names)
    h, steps = RIG.cycle_period, 30
    commands = prbs_commands(steps, seed=17)
    result = fmpy.simulate_fmu(str(built["fmu"]), start_time=0.0, stop_time=steps * h, step_size=h,
                               output_interval=h, input=held_input(commands, h), output=OUT_NAMES,
                               start_values={"rtol": 1e-3, "atol": 0.5})
    t = result["time"]
    rows = np.column_stack([t[:-1] + (t[1:] - t[:-1]), commands, np.full(steps, float(DEFAULT_MAX_STEPS))])
    tight = built["harness"].run(built["x0"], rows, rtol=1e-3, atol=0.5)
    loose = built["harness"].run(built["x0"], rows)
    assert max(relative(result[n][1:], tight.outputs[n]) for n in OUT_NAMES) <= TOLERANCE
    assert max(relative(result[n][1:], loose.outputs[n]) for n in OUT_NAMES) > TOLERANCE  # it is the tolerance
    fixed = fmpy.simulate_fmu(str(built["fmu"]), start_time=0.0, stop_time=steps * h, step_size=h,
                              output_interval=h, input=held_input(commands, h), output=OUT_NAMES,
                              start_values={"fixed_step": h / 20})
    assert np.array_equal(fixed["time"], t)
    c_fixed = built["harness"].run(built["x0"], rows, fixed_step=h / 20)
    assert max(relative(fixed[n][1:], c_fixed.outputs[n]) for n in OUT_NAMES) <= TOLERANCE
    assert max(relative(fixed[n][1:], loose.outputs[n]) for n in OUT_NAMES) > TOLERANCE
