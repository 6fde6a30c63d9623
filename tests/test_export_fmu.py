"""FMI 2.0 co-simulation FMU of the C export: valid, step for step equal to the Python blocks, robust to misuse."""

import ctypes
import dataclasses
import json
import math
import shutil
import subprocess
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)
from fmpy.validation import validate_fmu

from controllers.base import ESTIMATOR_ONLY, HELD, block_from_dict
from pwmctl.closedloop.runner import run_scenario
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.export.c import ExportError, generate_c
from pwmctl.export.fmu import FmuError, build_fmu, operating_outputs
from pwmctl.export.verify import (
    TOLERANCE,
    largest_relative_difference,
    output_scale,
    replay,
    replayed_parts,
    tolerance_kind,
)

SCENARIOS = Path(__file__).parents[1] / "scenarios"
MEMBERS = {"modelDescription.xml", "sources/pwmctl_ctrl.c", "sources/pwmctl_ctrl.h", "sources/pwmctl_fmu.c",
           "binaries/linux64/pwmctl_ctrl.so"}


def closed_loop(name):
    s = load_scenario(SCENARIOS / name)
    return run_scenario(dataclasses.replace(s, duration=2.0))


@pytest.fixture(scope="module")
def runs():
    """One closed-loop run of each scenario: the PI and the MPC, both on the Kalman estimate; the NMPC; the
    gain-scheduled PI on the raw meter."""
    s = load_scenario(SCENARIOS / "setpoint-step.toml")
    scheduled = dataclasses.replace(s, duration=2.0, controller=dataclasses.replace(
        s.controller, kind="scheduled-pi", feedback="measurement"))
    return {"pi": closed_loop("setpoint-step.toml"), "mpc": closed_loop("setpoint-step-mpc.toml"),
            "nmpc": closed_loop("setpoint-step-nmpc.toml"), "scheduled": run_scenario(scheduled)}


def block_data(runs, name):
    """The block of ``name`` as the run started it, as data (so each use gets a fresh twin)."""
    if name == "estimator":
        return runs["pi"].controller_file["params"]["estimator"]
    return runs[name].controller_file


def recorded_rows(runs, name):
    """The inputs of steps 1..K of the run: [reference or last command, flow, pressure] per row."""
    parts = replayed_parts(runs[name if name in ("mpc", "nmpc", "scheduled") else "pi"])
    return parts["estimator" if name == "estimator" else "controller"][0]


def python_replay(data, rows):
    """Outputs and statuses of a fresh Python block on ``rows``."""
    return replay(block_from_dict(data), rows)


def within_tolerance(c_out, py_out, data):
    """The FMU's outputs agree with the Python block's as the C export must (pwmctl.export.verify)."""
    block = block_from_dict(data)
    worst = largest_relative_difference(c_out, py_out, output_scale(block))
    return worst <= TOLERANCE[tolerance_kind(block)], worst


@pytest.fixture(scope="module")
def fmus(runs, tmp_path_factory):
    """The five FMUs, built once: {name: (path, block data)}."""
    folder = tmp_path_factory.mktemp("fmu")
    built = {}
    for name in ("pi", "mpc", "nmpc", "scheduled", "estimator"):
        block = block_from_dict(block_data(runs, name))
        path = build_fmu(generate_c(block), folder / f"{name}.fmu", initial_outputs=operating_outputs(block))
        built[name] = (path, block_data(runs, name))
    return built


def piecewise_input(names, rows, t0, Ts):
    """Sample k's inputs (row k-1) held over [t_{k-1}, t_k]: the doStep that ends at t_k uses them."""
    K = len(rows)
    t = t0 + np.arange(K + 1) * Ts
    table = np.empty(2 * K, dtype=[("time", float), *((n, float) for n in names)])
    table["time"] = np.column_stack([t[:-1], t[1:]]).ravel()
    for j, n in enumerate(names):
        table[n] = np.repeat(rows[:, j], 2)
    return table


# --- the package -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["pi", "mpc", "nmpc", "scheduled", "estimator"])
def test_fmu_is_valid_and_holds_its_sources_and_binary(fmus, name):
    path, data = fmus[name]
    assert validate_fmu(str(path)) == []
    with zipfile.ZipFile(path) as zf:
        assert set(zf.namelist()) == MEMBERS
        assert "fmi2DoStep" in zf.read("sources/pwmctl_fmu.c").decode()
    md = fmpy.read_model_description(str(path), validate=True)
    export = generate_c(block_from_dict(data))
    assert md.fmiVersion == "2.0" and md.coSimulation.modelIdentifier == "pwmctl_ctrl"
    assert md.modelExchange is None and md.coSimulation.canHandleVariableCommunicationStepSize
    assert float(md.defaultExperiment.stepSize) == export.sample_time
    inputs = [v for v in md.modelVariables if v.causality == "input"]
    outputs = [v for v in md.modelVariables if v.causality == "output"]
    assert [(v.name, v.unit, v.valueReference, v.start) for v in inputs] == [
        (s.name, s.unit, i, "0.0") for i, s in enumerate(export.inputs)]
    assert [(v.name, v.type, v.valueReference, v.variability) for v in outputs] == [
        *((s.name, "Real", 3 + j, "discrete") for j, s in enumerate(export.outputs)),
        ("status", "Integer", 3 + len(export.outputs), "discrete")]
    assert float(outputs[0].start) == operating_outputs(block_from_dict(data))[0]
    assert all(u.dependencies == [] for u in md.outputs)  # no direct feedthrough: no algebraic loop with a plant


def test_fmu_exports_only_the_fmi_functions(fmus, tmp_path):
    nm = shutil.which("nm")
    assert nm is not None, "nm (binutils, beside gcc) is needed to list the library's symbols"
    with zipfile.ZipFile(fmus["mpc"][0]) as zf:
        zf.extract("binaries/linux64/pwmctl_ctrl.so", tmp_path)
    listing = subprocess.run([nm, "-D", "--defined-only", str(tmp_path / "binaries/linux64/pwmctl_ctrl.so")],
                             capture_output=True, text=True, check=True).stdout
    names = {line.split()[-1] for line in listing.splitlines() if line.strip()}
    for required in ("fmi2Instantiate", "fmi2DoStep", "fmi2Reset", "fmi2GetReal", "fmi2SetReal", "fmi2GetFMUstate",
                     "fmi2GetTypesPlatform", "fmi2GetStringStatus", "fmi2FreeInstance"):
        assert required in names
    assert {n for n in names if not n.startswith("fmi2")} == set()  # pwmctl_ctrl_step, mpc_qp* stay hidden


def test_same_controller_gives_the_same_fmu_sources_and_guid(fmus, tmp_path):
    path, data = fmus["pi"]
    block = block_from_dict(data)
    again = build_fmu(generate_c(block), tmp_path / "again.fmu", initial_outputs=operating_outputs(block))
    with zipfile.ZipFile(path) as a, zipfile.ZipFile(again) as b:
        for name in MEMBERS - {"binaries/linux64/pwmctl_ctrl.so"}:
            assert a.read(name) == b.read(name)
    other = build_fmu(generate_c(block), tmp_path / "other.fmu")  # outputs start at 0: another FMU
    assert fmpy.read_model_description(str(other)).guid != fmpy.read_model_description(str(path)).guid


# --- the replay --------------------------------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore:invalid value encountered in subtract:RuntimeWarning")  # FMPy's slope of a NaN
@pytest.mark.parametrize("inputs", ["recorded", "dropouts"])
@pytest.mark.parametrize("name", ["pi", "mpc", "nmpc", "scheduled", "estimator"])
def test_fmu_replays_the_python_block_step_for_step(fmus, runs, name, inputs):
    """fmpy.simulate_fmu at h = Ts: the output at t_k is step k's, on the inputs set at t_{k-1}."""
    path, data = fmus[name]
    rows = recorded_rows(runs, name)
    if inputs == "dropouts":  # missing samples reach the step as NaN
        rows[30:40, 1] = math.nan
        rows[55:58, 2] = math.nan
        rows[70, 1] = math.inf
    expected, statuses = python_replay(data, rows)
    if name != "estimator" and inputs == "recorded":
        assert np.array_equal(expected, runs[name].loop.samples["command"][1:])  # the twin is the run's controller
    md = fmpy.read_model_description(str(path))
    names = [v.name for v in md.modelVariables if v.causality == "input"]
    out_name = [v.name for v in md.modelVariables if v.causality == "output"][0]
    Ts = float(md.defaultExperiment.stepSize)
    t0 = 0.0
    result = fmpy.simulate_fmu(str(path), start_time=t0, stop_time=t0 + len(rows) * Ts, step_size=Ts,
                               output_interval=Ts, input=piecewise_input(names, rows, t0, Ts),
                               output=[out_name, "status"])
    assert len(result) == len(rows) + 1
    assert np.allclose(result["time"], t0 + np.arange(len(rows) + 1) * Ts, rtol=0, atol=1e-12)
    assert result[out_name][0] == operating_outputs(block_from_dict(data))[0] and result["status"][0] == 0
    ok, worst = within_tolerance(result[out_name][1:], expected, data)
    print(f"{name} {inputs}: largest relative difference {worst:.3g} over {len(rows)} steps")
    assert ok, worst
    assert np.array_equal(result["status"][1:], statuses)
    if inputs == "dropouts":
        missing = ~np.isfinite(rows[:, 1])
        # the NMPC's EKF is its own; the scheduled PI reads the raw meter
        bit = HELD if name in ("estimator", "nmpc", "scheduled") else ESTIMATOR_ONLY
        assert np.all(statuses[missing] & bit) and not np.any(statuses[~missing] & bit)


# --- the FMI calls, one by one -----------------------------------------------------------------------------------


class Calls:
    """Callbacks that record the FMU's log messages and count its allocations."""

    def __init__(self):
        self.messages = []
        self.live = {}
        libc = ctypes.CDLL(None)
        libc.calloc.restype, libc.calloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t, ctypes.c_size_t]
        libc.free.restype, libc.free.argtypes = None, [ctypes.c_void_p]

        def log(env, instance, status, category, message):
            self.messages.append((status, category.decode(), message.decode()))

        def allocate(n, size):
            p = libc.calloc(n, size)
            self.live[p] = n * size
            return p

        def release(p):
            self.live.pop(p, None)
            libc.free(p)

        self.callbacks = fmi2CallbackFunctions()
        self.callbacks.logger = fmi2CallbackLoggerTYPE(log)
        self.callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(allocate)
        self.callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(release)


def open_slave(path, tmp_path, calls=None):
    md = fmpy.read_model_description(str(path))
    unzipped = fmpy.extract(str(path), tmp_path / "unzipped")
    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName="under_test")
    slave.instantiate(callbacks=calls.callbacks if calls else None)
    return slave, md


def start(slave, t0):
    slave.setupExperiment(startTime=t0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()


def drive(slave, rows, t0, Ts, per_sample=1):
    """Set sample k's inputs before each doStep of the interval (t_{k-1}, t_k], ``per_sample`` doSteps of Ts/n.

    The communication time is accumulated (t += h), rounding and all, as a master does. Returns the outputs and
    statuses after every doStep.
    """
    h = Ts / per_sample
    t = t0
    out, status = [], []
    for row in rows:
        for _ in range(per_sample):
            slave.setReal([0, 1, 2], list(row))
            slave.doStep(t, h)
            t += h
            out.append(slave.getReal([3])[0])
            status.append(slave.getInteger([4])[0])
    return np.array(out), np.array(status)


def test_reset_brings_back_the_exported_operating_point(fmus, runs, tmp_path):
    path, data = fmus["pi"]
    rows = recorded_rows(runs, "pi")[:60]
    Ts = block_from_dict(data).sample_time
    calls = Calls()
    slave, _ = open_slave(path, tmp_path, calls)
    start(slave, 0.0)
    first, first_status = drive(slave, rows, 0.0, Ts)
    assert slave.getReal([3])[0] != operating_outputs(block_from_dict(data))[0]
    slave.reset()
    assert slave.getReal([0, 1, 2, 3]) == [0.0, 0.0, 0.0, operating_outputs(block_from_dict(data))[0]]
    start(slave, 0.0)
    second, second_status = drive(slave, rows, 0.0, Ts)
    assert np.array_equal(first, second) and np.array_equal(first_status, second_status)
    slave.terminate()
    slave.freeInstance()
    assert calls.live == {}  # everything allocated through allocateMemory went back through freeMemory
    assert not [m for m in calls.messages if m[1] == "logStatusError"]


def test_bad_calls_return_fmi2error_with_a_message_and_change_nothing(fmus, runs, tmp_path):
    path, data = fmus["pi"]
    rows = recorded_rows(runs, "pi")[:20]
    Ts = block_from_dict(data).sample_time
    calls = Calls()
    slave, _ = open_slave(path, tmp_path, calls)
    with pytest.raises(FMICallException):
        slave.doStep(0.0, Ts)  # before initialization
    start(slave, 0.0)
    bad = [(slave.getReal, ([99],)), (slave.getReal, ([0, 5],)), (slave.setReal, ([3], [0.01])),
           (slave.setReal, ([1, 7], [1.0, 2.0])), (slave.getInteger, ([0],)), (slave.setInteger, ([4], [1])),
           (slave.getBoolean, ([0],)), (slave.doStep, (1.0, Ts)), (slave.doStep, (0.0, -Ts)),
           (slave.doStep, (0.0, math.nan)), (slave.doStep, (0.0, 10.0 * Ts)),  # past the stop time below
           (slave.getDirectionalDerivative, ([3], [0], [1.0])), (slave.setRealInputDerivatives, ([0], [1], [1.0])),
           (slave.cancelStep, ())]
    slave_stop = 5 * Ts
    slave.reset()
    slave.setupExperiment(startTime=0.0, stopTime=slave_stop)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    for call, args in bad:
        before = len(calls.messages)
        with pytest.raises(FMICallException) as info:
            call(*args)
        assert info.value.status == 3  # fmi2Error, not a crash
        assert len(calls.messages) == before + 1 and calls.messages[-1][1] == "logStatusError"
    assert "99" in calls.messages[1][2] and "output" in calls.messages[3][2]
    assert slave.getReal([1]) == [0.0]  # the refused setReal([1, 7]) set nothing
    out, _ = drive(slave, rows[:5], 0.0, Ts)  # still works, as if nothing had happened
    assert within_tolerance(out, python_replay(data, rows[:5])[0], data)[0]
    slave.terminate()
    slave.freeInstance()
    assert calls.live == {}


def test_instantiate_refuses_another_guid(fmus, tmp_path):
    path, _ = fmus["estimator"]
    calls = Calls()
    md = fmpy.read_model_description(str(path))
    unzipped = fmpy.extract(str(path), tmp_path / "unzipped")
    slave = FMU2Slave(guid="{00000000-0000-0000-0000-000000000000}", unzipDirectory=unzipped,
                      modelIdentifier=md.coSimulation.modelIdentifier)
    with pytest.raises(Exception, match="instantiate"):
        slave.instantiate(callbacks=calls.callbacks)
    assert "GUID" in calls.messages[-1][2] and calls.live == {}
    slave.freeLibrary()


@pytest.mark.parametrize("per_sample", [2, 3])
def test_a_smaller_communication_step_holds_the_outputs_between_samples(fmus, runs, tmp_path, per_sample):
    """h = Ts/2 (Ts/3): one controller step every second (third) doStep, the same outputs at the sample instants."""
    path, data = fmus["pi"]
    rows = recorded_rows(runs, "pi")
    rows[40:44, 1] = math.nan
    Ts = block_from_dict(data).sample_time
    t0 = 1.25  # a start off zero: the sample instants are t0 + k Ts
    slave, _ = open_slave(path, tmp_path)
    start(slave, t0)
    fine, fine_status = drive(slave, rows, t0, Ts, per_sample=per_sample)
    slave.reset()
    start(slave, t0)
    coarse, coarse_status = drive(slave, rows, t0, Ts)
    slave.terminate()
    slave.freeInstance()
    fine, fine_status = fine.reshape(-1, per_sample), fine_status.reshape(-1, per_sample)
    held = np.concatenate([[operating_outputs(block_from_dict(data))[0]], coarse[:-1]])
    assert np.array_equal(fine[:, -1], coarse) and np.array_equal(fine_status[:, -1], coarse_status)
    for j in range(per_sample - 1):  # before the sample instant: the last step's output, held
        assert np.array_equal(fine[:, j], held)
    assert within_tolerance(coarse, python_replay(data, rows)[0], data)[0]


def test_a_longer_communication_step_runs_every_sample_inside_it(fmus, runs, tmp_path):
    path, data = fmus["estimator"]
    rows = np.repeat(recorded_rows(runs, "estimator")[::3][:30], 3, axis=0)  # each row held over three samples
    Ts = block_from_dict(data).sample_time
    slave, _ = open_slave(path, tmp_path)
    start(slave, 0.0)
    out = []
    for k in range(0, len(rows), 3):
        slave.setReal([0, 1, 2], list(rows[k]))
        slave.doStep(k * Ts, 3 * Ts)
        out.append(slave.getReal([3])[0])
    slave.terminate()
    slave.freeInstance()
    assert within_tolerance(np.array(out), python_replay(data, rows)[0][2::3], data)[0]


@pytest.mark.parametrize("per_sample", [1, 2])
def test_a_long_run_with_accumulated_time_neither_skips_nor_repeats_a_sample(fmus, runs, tmp_path, per_sample):
    """40000 doSteps with t += h, as a master accumulates it: exactly one controller step per sample, each at
    the doStep that ends on its instant (the accumulated drift reaches ~1e-5 of a step by then)."""
    path, data = fmus["pi"]
    Ts = block_from_dict(data).sample_time
    calls = Calls()
    slave, _ = open_slave(path, tmp_path, calls)
    slave.setDebugLogging(True, ["logEvents"])
    start(slave, 0.0)
    slave.setReal([0, 1, 2], list(recorded_rows(runs, "pi")[0]))
    h, t, ran = Ts / per_sample, 0.0, []
    for _ in range(40000):
        before = len(calls.messages)
        slave.doStep(t, h)
        t += h
        ran.append(sum(1 for m in calls.messages[before:] if m[1] == "logEvents"))
    slave.terminate()
    slave.freeInstance()
    expected = np.zeros(40000, dtype=int)
    expected[per_sample - 1::per_sample] = 1
    assert abs(t - 40000 * h) > 0  # the accumulated time did drift from k h
    np.testing.assert_array_equal(ran, expected)


def test_fmu_state_can_be_saved_restored_and_serialized(fmus, runs, tmp_path):
    path, data = fmus["mpc"]
    rows = recorded_rows(runs, "mpc")
    Ts = block_from_dict(data).sample_time
    slave, _ = open_slave(path, tmp_path)
    start(slave, 0.0)
    drive(slave, rows[:30], 0.0, Ts)
    state = slave.getFMUstate()
    blob = slave.serializeFMUstate(state)
    after, _ = drive(slave, rows[30:60], 30 * Ts, Ts)
    slave.setFMUstate(state)
    again, _ = drive(slave, rows[30:60], 30 * Ts, Ts)
    slave.reset()
    restored = slave.deSerializeFMUstate(blob)
    slave.setFMUstate(restored)
    third, _ = drive(slave, rows[30:60], 30 * Ts, Ts)
    with pytest.raises(FMICallException):
        slave.deSerializeFMUstate(blob[:-1])  # not a state of this FMU
    slave.freeFMUstate(state)
    slave.freeFMUstate(restored)
    slave.terminate()
    slave.freeInstance()
    assert np.array_equal(after, again) and np.array_equal(after, third)
    assert within_tolerance(after, python_replay(data, rows[:60])[0][30:], data)[0]


# --- the build's failures and the command line ---------------------------------------------------------------------


def test_build_fails_clearly_and_writes_nothing(fmus, monkeypatch, tmp_path):
    import pwmctl.export.fmu as fmu

    export = generate_c(block_from_dict(fmus["pi"][1]))
    target = tmp_path / "x.fmu"
    broken = dataclasses.replace(export, files={**export.files, "pwmctl_ctrl.c": "#error no controller here\n"})
    with pytest.raises(FmuError, match="gcc failed(.|\n)*no controller here"):
        build_fmu(broken, target)
    assert issubclass(FmuError, ExportError)
    with pytest.raises(FmuError, match="C identifier"):
        build_fmu(export, target, model_name="pwmctl-ctrl")
    with pytest.raises(FmuError, match="finite"):
        build_fmu(export, target, initial_outputs=[math.nan])
    monkeypatch.setattr(fmu.shutil, "which", lambda name: None)
    with pytest.raises(FmuError, match="gcc"):
        build_fmu(export, target)
    monkeypatch.setattr(fmu, "find_spec", lambda name: None)
    with pytest.raises(FmuError, match=r"pip install 'pwmctl\[fmu\]'"):
        build_fmu(export, target)
    assert list(tmp_path.iterdir()) == []


def test_cli_export_writes_the_fmu_or_refuses(fmus, runs, tmp_path, capsys, monkeypatch):
    from pwmctl.cli import main

    ctrl = tmp_path / "controller.json"
    ctrl.write_text(json.dumps(runs["pi"].controller_file))
    out = tmp_path / "fmu"
    assert main(["export", str(ctrl), "--target", "fmu", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [".pwmctl-outputs.json", "pwmctl_ctrl.fmu"]
    assert validate_fmu(str(out / "pwmctl_ctrl.fmu")) == []
    guid = fmpy.read_model_description(str(out / "pwmctl_ctrl.fmu")).guid
    assert guid == fmpy.read_model_description(str(fmus["pi"][0])).guid  # the same FMU as build_fmu's
    printed = capsys.readouterr().out
    assert len(printed.strip().splitlines()) == 1 and "pwmctl_ctrl.fmu" in printed

    assert main(["export", str(ctrl), "--target", "vhdl", "--out", str(tmp_path / "no")]) == 2
    err = capsys.readouterr().err
    assert "vhdl" in err and "fmu" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "no").exists()

    import pwmctl.export.fmu as fmu

    monkeypatch.setattr(fmu, "find_spec", lambda name: None)
    assert main(["export", str(ctrl), "--target", "fmu", "--out", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert "pwmctl_ctrl.fmu" in err and "pip install" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "none").exists()


def test_a_crafted_serialized_state_is_refused_and_changes_nothing(fmus, runs, tmp_path):
    """A blob with this FMU's GUID and size but a state the controller cannot be in is refused in one message."""
    import struct

    for name in ("pi", "mpc"):
        path, data = fmus[name]
        rows = recorded_rows(runs, name)[:20]
        Ts = block_from_dict(data).sample_time
        calls = Calls()
        slave, md = open_slave(path, tmp_path / name, calls)
        start(slave, 0.0)
        drive(slave, rows[:10], 0.0, Ts)
        blob = bytes(slave.serializeFMUstate(slave.getFMUstate()))
        header = len(md.guid)
        names = block_from_dict(data).state_names  # the C state holds the Python block's state, in its order
        command = header + 8 * names.index("law.u_prev" if name == "mpc" else "law.command")

        def with_double(offset, value, blob=blob):
            return blob[:offset] + struct.pack("d", value) + blob[offset + 8:]

        # fmu_dynamic ends with steps (8 bytes), status, stop_defined, mode (4 each) and 4 bytes of padding.
        crafted = {
            "a NaN in the controller's state": (with_double(header, math.nan), "the controller's state is not"),
            "a command 1 m off the stroke": (with_double(command, 1.0), "the controller's state is not"),
            "a mode of none": (blob[:-8] + struct.pack("i", 77) + blob[-4:], "its mode is none of this FMU's"),
            "a time before the start": (with_double(header + 8 * (len(names) + 5), -1.0), "before its start time"),
        }
        steps_at = header + 8 * (len(names) + 7)  # after in[3], out[1], t_start, time, stop_time
        steps = struct.unpack("q", blob[steps_at:steps_at + 8])[0]
        for what, count in (("a step count one ahead of its time", steps + 1),
                            ("a step count far behind its time", 0)):
            crafted[what] = (blob[:steps_at] + struct.pack("q", count) + blob[steps_at + 8:],
                             "its step count does not match its times")
        for what, (bad, why) in crafted.items():
            before = len(calls.messages)
            with pytest.raises(FMICallException):
                slave.deSerializeFMUstate(bad)
            message = calls.messages[-1][2]
            assert len(calls.messages) == before + 1 and "not a state of this FMU: " in message, (name, what)
            assert why in message, (name, what, message)
        after, _ = drive(slave, rows[10:20], 10 * Ts, Ts)  # the instance was never touched
        assert within_tolerance(after, python_replay(data, rows[:20])[0][10:], data)[0], name
        slave.terminate()
        slave.freeInstance()


def test_a_huge_communication_step_is_bounded_and_says_where_it_stopped(fmus, runs, tmp_path):
    """doStep(0, 1e9 s) would be 6e10 controller steps: it runs at most the bound and returns fmi2Discard."""
    import time

    from fmpy.fmi2 import fmi2LastSuccessfulTime

    path, data = fmus["mpc"]
    Ts = block_from_dict(data).sample_time
    calls = Calls()
    slave, _ = open_slave(path, tmp_path, calls)
    start(slave, 0.0)
    began = time.perf_counter()
    with pytest.raises(FMICallException) as info:
        slave.doStep(0.0, 1.0e9)
    spent = time.perf_counter() - began
    assert info.value.status == 2  # fmi2Discard: a part of the step was done
    reached = slave.getRealStatus(fmi2LastSuccessfulTime)
    assert reached == pytest.approx(100_000 * Ts, rel=1e-12)
    assert "one call runs at most 100000" in calls.messages[-1][2] and calls.messages[-1][1] == "logStatusDiscard"
    assert math.isfinite(slave.getReal([3])[0])
    slave.doStep(reached, Ts)  # and it goes on from there, one sample at a time
    assert slave.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(100_001 * Ts, rel=1e-12)
    slave.terminate()
    slave.freeInstance()
    assert spent < 120.0  # 1e5 MPC steps; unbounded, this call ran for hours
