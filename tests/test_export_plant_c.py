"""C99 export of the full switched plant (issue: the plant for the HIL rig as C): the same command history through
the compiled C and through the numba kernel, driven as the replay drives it, and hostile calls under ASan+UBSan.

The C keeps the kernel's order of operations and is built with -ffp-contract=off; numba's njit does not use
fastmath, so the two take the same steps. The tests hold states, outputs and cycle means to 1e-9 relative (on
this machine they agree to the last bit: the same glibc pow on both sides) and the C's volume balance to 1e-12 of
the pumped volume (the kernel's own reaches about 1e-14 over the 3 s history).
"""

import dataclasses
import inspect
import math
import re
import shutil
import subprocess

import numpy as np
import pytest

from pwmctl.export.plant_c import (
    DEFAULT_MAX_STEPS,
    DEFAULT_RTOL,
    OUTPUT_FIELDS,
    STATUS,
    PlantExportError,
    periodic_start,
    plant_c_sources,
)
from pwmctl.export.plant_harness import build_plant_harness, full_rows, kernel_replay
from pwmctl.params import MM, RPM, preset
from pwmctl.rig import kernel
from pwmctl.rig.plant import initial_state, plant_constants
from pwmctl.rig.replay import replay_commands

RIG = preset("omara-rig")
THESIS = preset("omara1992")
TOLERANCE = 1e-9
BALANCE = 1e-12
BAD = STATUS["BAD_INPUT"]


@pytest.fixture(scope="session", autouse=True)
def need_gcc():
    if shutil.which("gcc") is None:
        pytest.fail("gcc is needed for the plant export tests")


def prbs_rows(params, duration=3.0, seed=7, levels=(9.0 * MM, 11.0 * MM, 13.4 * MM, 15.0 * MM)):
    """A PRBS-like history: holds of 50-300 ms at random levels [m], none ending on a PWM cycle boundary."""
    rng = np.random.default_rng(seed)
    period = params.cycle_period
    times = np.cumsum(rng.uniform(0.05, 0.3, int(2 * duration / 0.05)))
    times = np.append(times[times < duration - 0.05], duration)
    times = (np.floor(times / period) + rng.uniform(0.05, 0.95, times.size)) * period  # inside a cycle
    phase = times / period % 1.0
    assert np.all((phase > 0.02) & (phase < 0.98)), "a hold ends on a cycle boundary"
    commands = rng.choice(levels, times.size)
    return np.column_stack([times, commands, np.full(times.size, float(DEFAULT_MAX_STEPS))])


def relative(a, b):
    """Largest |a - b| / max(|b|, tiny) over the arrays (0 where both are 0)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = np.maximum(np.abs(b), 1e-300)
    return float(np.max(np.abs(a - b) / scale)) if a.size else 0.0


def balance(run):
    """Pumped - leaked - bled - delivered - stored since the start, after each call, over the run's pumped volume.

    (Over the volume pumped by then, a call of 1e-12 s would show the stored volumes' round-off, 1e-20 m^3, as a
    large fraction of its 1e-16 m^3.)
    """
    o = run.outputs
    return (o["pumped_volume"] - o["leaked_volume"] - o["valve_volume"] - o["delivered_volume"]
            - o["stored_volume"]) / o["pumped_volume"][-1]


def check_agree(c, py):
    """States, outputs and completed cycles of the C run ``c`` equal the kernel's ``py``."""
    assert np.all(c.status == 0) and np.all(py.status == 0)
    assert relative(c.state, py.state) <= TOLERANCE
    for name, _, _ in OUTPUT_FIELDS:
        if name in ("cycles_completed", "last_cycle_index", "last_cycle_mean_load_flow") or name.startswith(
                ("last_cycle_", "open_cycle_", "flow_sensor_", "pressure_sensor_")):
            continue  # the C's own bookkeeping: checked through the cycle log below
        assert relative(c.outputs[name], py.outputs[name]) <= TOLERANCE, name
    assert c.cycles.shape == py.cycles.shape
    assert relative(c.cycles, py.cycles) <= TOLERANCE
    assert np.array_equal(c.outputs["cycles_completed"][-1], len(c.cycles))
    assert c.outputs["last_cycle_mean_load_flow"][-1] == c.cycles[-1, 2]
    assert np.max(np.abs(balance(c))) <= BALANCE


@pytest.fixture(scope="module")
def rig_start():
    return periodic_start(RIG)


@pytest.fixture(scope="module")
def rig_harness(tmp_path_factory):
    return build_plant_harness(plant_c_sources(RIG), tmp_path_factory.mktemp("rig"))


def test_the_rig_from_its_periodic_state_agrees_with_the_kernel(rig_start, rig_harness):
    """omara-rig (sleeve, load line with the end accumulator, pump drive): a 3 s PRBS history.

    Its levels include the stroke's ends, where the servo force saturates and the sleeve overshoots onto its
    stops.
    """
    rows = prbs_rows(RIG, levels=(0.0, 9.0 * MM, 11.0 * MM, 13.4 * MM, 15.0 * MM, RIG.full_stroke))
    c = rig_harness.run(rig_start, rows)
    py = kernel_replay(RIG, rig_start, rows)
    check_agree(c, py)
    assert len(c.cycles) >= 170  # 60 Hz over 3 s: every cycle but the open last one
    assert np.ptp(c.cycles[:, 2]) > 0.1 * np.mean(c.cycles[:, 2])  # the history moves the load flow
    assert np.max(np.abs(balance(py))) <= BALANCE


def test_speed_and_needle_changes_agree_with_the_kernel(rig_start, rig_harness):
    """A replay's rows may change the valve and pump speeds and the needle valve: so may a call's inputs."""
    rows = full_rows(prbs_rows(RIG, duration=2.0, seed=9))
    n = len(rows)
    assert n >= 8
    rows[n // 4:n // 2, 3] = 1700 * RPM  # the valve's own motor slows
    rows[n // 3:2 * n // 3, 4] = 1600 * RPM  # the pump slows: less flow
    rows[n // 2:, 5] = 1.0e-6  # the needle opens from 0.8 to 1 mm^2
    c = rig_harness.run(rig_start, rows)
    check_agree(c, kernel_replay(RIG, rig_start, rows))
    assert np.ptp(c.cycles[:, 1]) > 0.05 * RIG.cycle_period  # the slower valve's cycles are longer


@pytest.mark.parametrize("friction", [1, 2])
def test_the_rig_with_line_friction_agrees_with_the_kernel(friction, tmp_path):
    """The line's steady friction, and with it Trikha's frequency-dependent states (issue 19): the same history
    through the C and the kernel, from the frictional plant's periodic state, to the same tolerance."""
    params = dataclasses.replace(RIG, load=dataclasses.replace(RIG.load, line_friction=friction))
    start = periodic_start(params)
    assert np.any(start[kernel.S_Y1:kernel.S_Y3 + 1]) == (friction == 2)
    harness = build_plant_harness(plant_c_sources(params), tmp_path)
    rows = prbs_rows(params, duration=2.0, seed=11)
    c = harness.run(start, rows)
    py = kernel_replay(params, start, rows)
    check_agree(c, py)
    if friction == 2:
        assert np.all(np.any(c.state[:, kernel.S_Y1:kernel.S_Y3 + 1] != 0.0, axis=1))  # the states are carried


def test_the_thesis_plant_agrees_with_the_kernel(tmp_path):
    """omara1992: ideal sleeve, constant load pressure (no line), constant pump flow: Eq. 3.22 alone."""
    rows = prbs_rows(THESIS, duration=2.0, seed=3)
    start = periodic_start(THESIS, rows[0, 1])  # as the replay starts: periodic at the first command
    harness = build_plant_harness(plant_c_sources(THESIS), tmp_path)
    c = harness.run(start, rows)
    check_agree(c, kernel_replay(THESIS, start, rows))
    np.testing.assert_array_equal(c.state[:, kernel.S_X], rows[:, 1])  # the ideal sleeve is at its command
    # no pump drive, no load line: a pump speed or a needle is refused, as the replay refuses its column
    refused = harness.run(start, [[0.01, 11 * MM, 1e8, 0.0, 1600 * RPM, 0.0], [0.01, 11 * MM, 1e8, 0.0, 0.0, 1e-6],
                                  [0.01, 11 * MM, 1e8, 1700 * RPM, 0.0, 0.0]])
    np.testing.assert_array_equal(refused.status, [BAD, BAD, 0])


def test_a_line_without_the_end_accumulator_agrees_from_rest(tmp_path):
    """The 2x2 stage Newton (needle valve at the line's end): omara-rig without its end accumulator, from rest."""
    plant = dataclasses.replace(RIG, load=dataclasses.replace(RIG.load, end_accumulator_volume=0.0))
    assert plant_constants(plant)[kernel.HAS_END] == 0.0
    start = initial_state(plant, pump_pressure=plant.operating.load_pressure)
    rows = prbs_rows(plant, duration=1.0, seed=5)
    c = build_plant_harness(plant_c_sources(plant), tmp_path).run(start, rows)
    check_agree(c, kernel_replay(plant, start, rows))


def hostile_rows(t, stroke):
    """Calls that must be refused (BAD_INPUT) at time t, and one that must run out of steps."""
    n = float(DEFAULT_MAX_STEPS)
    return [
        ([t + 0.01, math.nan, n], BAD), ([t + 0.01, math.inf, n], BAD), ([t + 0.01, -math.inf, n], BAD),
        ([math.nan, 11 * MM, n], BAD), ([math.inf, 11 * MM, n], BAD), ([t - 0.01, 11 * MM, n], BAD),
        ([t + 0.01, 1.0, n], BAD), ([t + 0.01, -1e-3, n], BAD), ([t + 0.01, stroke * (1 + 1e-12), n], BAD),
        ([t + 0.01, 11 * MM, n, math.nan, 0.0, 0.0], BAD), ([t + 0.01, 11 * MM, n, -1.0, 0.0, 0.0], BAD),
        ([t + 0.01, 11 * MM, n, 0.0, 1e5, 0.0], BAD), ([t + 0.01, 11 * MM, n, 0.0, math.inf, 0.0], BAD),
        ([t + 0.01, 11 * MM, n, 0.0, 0.0, 1.0], BAD), ([t + 0.01, 11 * MM, n, 0.0, 0.0, -1e-6], BAD),
        ([t + 1e6, 11 * MM, 1000.0], STATUS["TOO_MANY_STEPS"]),
    ]


#: Both sensors on under the sanitizers: 100 Hz, the pressure one with a high-pass.
ASAN_SENSORS = (8.0, 0.0, 100.0, 5000.0, 0.05, 100.0)
#: And their readings: noise, quantization, a range that clips, a seed with its high bit set.
ASAN_READINGS = (1e-5, 1e-6, -1e-4, 1e-3, 5, 2e4, 1e3, -1e5, 1e8, 2**63 + 7)


@pytest.fixture(scope="module")
def asan_harness(tmp_path_factory):
    return build_plant_harness(plant_c_sources(RIG), tmp_path_factory.mktemp("asan"), sanitize=True)


def test_hostile_calls_under_the_sanitizers_leave_the_state_as_it_was(rig_start, asan_harness):
    """ASan+UBSan: the rig's history with refused calls between holds, the stroke's ends and a zero-length call.

    Every refused call returns its status, leaves the state struct byte for byte as it was, and the run goes on
    to the kernel's numbers as if they had not been made.
    """
    harness = asan_harness
    stroke = RIG.full_stroke
    good = prbs_rows(RIG, duration=1.5, seed=11)
    good[3, 1], good[5, 1] = 0.0, stroke  # the stroke's ends are commands the replay allows
    good = np.insert(good, 4, good[3], axis=0)  # t_end equal to the state's time: an empty call
    rows, expected, is_good = [], [], []
    for i, row in enumerate(full_rows(good)):
        rows.append(row)
        expected.append(0)
        is_good.append(True)
        if i in (2, 6):
            for bad, status in hostile_rows(row[0], stroke):
                rows.append(full_rows(bad)[0])
                expected.append(status)
                is_good.append(False)
    rows = np.array(rows)
    is_good = np.array(is_good)
    c = harness.run(rig_start, rows, sensors=ASAN_SENSORS, readings=ASAN_READINGS)
    np.testing.assert_array_equal(c.status, expected)
    assert c.outputs["flow_sensor_samples"][-1] == math.floor(100.0 * c.t[-1] + 1e-9) + 1
    assert not c.changed.any()
    assert np.all(np.isfinite(c.state))
    # a refused call's state is the one before it
    for i in np.nonzero(~is_good)[0]:
        np.testing.assert_array_equal(c.state[i], c.state[i - 1])
        assert c.t[i] == c.t[i - 1]
    # NULL pointers (init, advance, get_state) and a spoiled state struct: refused, the state untouched
    np.testing.assert_array_equal(c.null_checks, [BAD] * 9 + [1.0] + [BAD] * 14 + [1.0])
    py = kernel_replay(RIG, rig_start, good)
    assert relative(c.state[is_good], py.state) <= TOLERANCE
    assert relative(c.outputs["load_flow"][is_good], py.outputs["load_flow"]) <= TOLERANCE
    assert relative(c.cycles, py.cycles) <= TOLERANCE


def test_random_rows_under_the_sanitizers_agree_with_the_kernel(rig_start, asan_harness):
    """300 calls of random lengths (down to 1e-12 s), commands (the stroke's ends among them), speeds and needles."""
    rng = np.random.default_rng(2)
    n = 300
    dt = np.where(rng.random(n) < 0.3, 10 ** rng.uniform(-12, -4, n), rng.uniform(1e-4, 0.05, n))
    command = rng.uniform(0, RIG.full_stroke, n)
    command[rng.random(n) < 0.1] = 0.0
    command[rng.random(n) < 0.1] = RIG.full_stroke

    def sometimes(low, high):
        return np.where(rng.random(n) < 0.3, rng.uniform(low, high, n), 0.0)

    rows = np.column_stack([np.cumsum(dt), command, np.full(n, 1e7), sometimes(600 * RPM, 3000 * RPM),
                            sometimes(600 * RPM, 3000 * RPM), sometimes(0.3e-6, 2e-6)])
    c = asan_harness.run(rig_start, rows, sensors=ASAN_SENSORS, readings=ASAN_READINGS)
    check_agree(c, kernel_replay(RIG, rig_start, rows))
    assert c.outputs["pressure_sensor_samples"][-1] == math.floor(100.0 * c.t[-1] + 1e-9) + 1
    assert all(np.all(np.isfinite(c.outputs[f"{p}_sensor_filtered"])) for p in ("flow", "pressure"))
    assert all(np.all(np.isfinite(c.outputs[f"{p}_sensor_reading"])) for p in ("flow", "pressure"))
    assert np.any(c.outputs["flow_sensor_reading"] != c.outputs["flow_sensor_filtered"])  # the noise is on


def test_a_step_too_small_is_the_kernels_status_and_leaves_the_state(rig_start, asan_harness):
    """With tolerances no step can meet, the kernel gives up (STEP_TOO_SMALL); the C says so and keeps its state."""
    rows = [[0.01, 11 * MM, 1e8], [0.02, 11 * MM, 1e8]]
    c = asan_harness.run(rig_start, rows, rtol=1e-300, atol=1e-300)
    py = kernel_replay(RIG, rig_start, rows, rtol=1e-300, atol=1e-300)
    np.testing.assert_array_equal(py.status, [STATUS["STEP_TOO_SMALL"]])
    np.testing.assert_array_equal(c.status, [STATUS["STEP_TOO_SMALL"]] * 2)
    np.testing.assert_array_equal(c.state, [rig_start[:kernel.N_C_STATE]] * 2)
    assert not c.changed.any()


def test_the_constants_read_back_exactly_and_a_periodic_start_is_compiled_in(rig_start):
    files = plant_c_sources(RIG, periodic_state=rig_start)
    source = files["pwmctl_plant.c"]

    def array(name):
        body = re.search(rf"static const double {name}\[\d+\] = \{{(.*?)\}};", source, re.S).group(1)
        return np.array([float(v) for v in body.replace("\n", " ").split(",")])

    # the constants and states the C has: the lossless plant's and the friction's (0 here: issue 19)
    np.testing.assert_array_equal(array("K_PRESET"), plant_constants(RIG)[:kernel.N_C_CONST])
    assert not np.any(plant_constants(RIG)[kernel.N_LOSSLESS_CONST:])
    np.testing.assert_array_equal(array("PERIODIC_STATE"), rig_start[:kernel.N_C_STATE])
    assert "pwmctl_plant_init_periodic" in files["pwmctl_plant.h"]
    assert "load.accumulator_volume_cc = 250" in source  # the preset's parameters, in the comment
    assert "pwmctl_plant_init_periodic" not in plant_c_sources(RIG)["pwmctl_plant.h"]
    with pytest.raises(PlantExportError, match="finite"):
        plant_c_sources(RIG, periodic_state=np.full(kernel.N_STATE, math.nan))
    with pytest.raises(PlantExportError, match="numbers"):
        plant_c_sources(RIG, periodic_state=rig_start[:3])


def test_the_defaults_are_the_replays():
    parameters = inspect.signature(replay_commands).parameters
    assert parameters["rtol"].default == DEFAULT_RTOL
    assert parameters["max_steps"].default == DEFAULT_MAX_STEPS
    assert "integrate_full(st, a, b, xc, k, rtol, 1.0," in inspect.getsource(replay_commands)  # its atol [Pa]


def test_only_the_api_is_global_and_no_data_is_mutable(tmp_path):
    """Several plants may run in one program, on several threads: all the C's data is per state or const."""
    for name, text in plant_c_sources(RIG).items():
        (tmp_path / name).write_text(text)
    obj = tmp_path / "pwmctl_plant.o"
    subprocess.run(["gcc", "-std=c99", "-O2", "-c", "-o", str(obj), str(tmp_path / "pwmctl_plant.c")], check=True)
    symbols = [line.split() for line in subprocess.run(["nm", str(obj)], capture_output=True, text=True,
                                                       check=True).stdout.splitlines()]
    defined = {s[-1]: s[-2] for s in symbols if len(s) == 3}
    assert {n for n, kind in defined.items() if kind.isupper()} == {
        "pwmctl_plant_init", "pwmctl_plant_get_state", "pwmctl_plant_advance", "pwmctl_plant_set_sensor",
        "pwmctl_plant_set_sensor_reading"}
    assert not [n for n, kind in defined.items() if kind in "dDbB"]


def test_the_command_line_writes_the_plant_from_its_periodic_state(tmp_path, capsys):
    """pwmctl export-plant: the C, its header and plant.json; the start compiled in is the replay's periodic state,
    and held there the C's cycle means stay put (the start is periodic)."""
    import json

    from pwmctl.cli import main

    out = tmp_path / "plant"
    assert main(["export-plant", "--preset", "omara-rig", "--out", str(out)]) == 0
    assert "pwmctl_plant_init_periodic" in capsys.readouterr().out
    assert {p.name for p in out.iterdir()} >= {"pwmctl_plant.c", "pwmctl_plant.h", "plant.json"}
    interface = json.loads((out / "plant.json").read_text())
    header = (out / "pwmctl_plant.h").read_text()
    for name, code in interface["status"].items():
        assert f"#define PWMCTL_PLANT_{name} {code}" in header
    assert "int pwmctl_plant_init_periodic(pwmctl_plant_state *s);" in header
    start = np.array(interface["periodic_state"])
    np.testing.assert_allclose(start, periodic_start(RIG), rtol=1e-12, atol=0.0)
    sources = {name: (out / name).read_text() for name in ("pwmctl_plant.c", "pwmctl_plant.h")}
    harness = build_plant_harness(sources, tmp_path / "build")
    period = RIG.cycle_period
    rows = np.column_stack([period * np.arange(1, 41), np.full(40, RIG.sleeve_position),
                            np.full(40, float(DEFAULT_MAX_STEPS))])
    run = harness.run(start, rows)
    assert np.all(run.status == STATUS["OK"])
    flows = run.cycles[:, 2]  # the cycles' mean load flow
    assert flows.size >= 39 and np.ptp(flows) <= 1e-3 * abs(flows.mean()), flows


@pytest.mark.parametrize("argv, named", [
    (["--target", "nosuch"], "--target nosuch"),
    (["--set", "load.needle_valve_area_mm2=-1"], "load.needle_valve_area_mm2 = -1"),
    (["--preset", "nosuch"], "nosuch"),
])
def test_bad_export_plant_arguments_are_one_line_and_write_nothing(tmp_path, capsys, argv, named):
    from pwmctl.cli import main

    out = tmp_path / "plant"
    assert main(["export-plant", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0], err
    assert not out.exists()


def test_fixed_steps_bound_the_steps_per_cycle_and_converge_to_the_adaptive_solution(rig_start, rig_harness):
    """The fixed-step option: at most N + a few steps a cycle (the breakpoints and events end steps early), volumes
    balanced to round-off, and the cycle means converging on the adaptive ones at rtol 1e-6 as T/N shrinks (on
    this history T/20 is within 0.2 %, T/100 within 0.01 %: benchmarks/bench_plant_c.py)."""
    rows = prbs_rows(RIG, duration=2.0)
    reference = rig_harness.run(rig_start, rows, rtol=1e-6, atol=1e-3)
    assert np.all(reference.status == 0)
    period = RIG.cycle_period
    errors = {}
    for n in (20, 100):
        run = rig_harness.run(rig_start, rows, fixed_step=period / n)
        assert np.all(run.status == 0)
        assert np.max(np.abs(balance(run))) <= BALANCE
        calls = np.diff(np.r_[0.0, rows[:, 0]]) / period  # the cycles each call spans (the holds end inside one)
        assert np.all(run.outputs["steps"] <= (n + 12) * (np.ceil(calls) + 1)), n
        m = min(run.cycles.shape[0], reference.cycles.shape[0])
        errors[n] = np.max(np.abs(run.cycles[:m, 2] - reference.cycles[:m, 2])) / np.mean(reference.cycles[:m, 2])
    assert errors[20] < 5e-3 and errors[100] < 5e-4 and errors[100] < errors[20] / 4, errors
    bad = rig_harness.run(rig_start, rows[:3], fixed_step=-1.0)  # a state no init makes: refused, left as it was
    assert np.all(bad.status == BAD) and not bad.changed.any()


@pytest.mark.parametrize("name", ["setpoint-step", "setpoint-step-mpc", "setpoint-step-nmpc", "load-disturbance",
                                  "load-disturbance-nmpc", "sensor-dropout", "shaft-speed-change"])
def test_a_shipped_scenarios_command_history_agrees_with_the_kernel(name, tmp_path, rig_harness):
    """The sleeve commands a closed-loop run gave (pwmctl run), with the scenario's needle and pump-speed steps,
    through the C and the kernel: the same states, cycle means and volumes. Every shipped scenario but the Monte
    Carlo study, whose 200 plants are drawn around the same preset and driven through the same calls."""
    from pwmctl.cli import main
    from pwmctl.closedloop.builtin import builtin_scenario as scenario_path
    from pwmctl.closedloop.loop import PLANT_DISTURBANCES
    from pwmctl.closedloop.scenario_file import load_scenario
    from pwmctl.export.plant_harness import scenario_rows

    scenario = load_scenario(scenario_path(name))
    assert main(["run", str(scenario_path(name)), "--out", str(tmp_path / "run"), "--quiet", "--no-limit"]) == 0
    table = np.genfromtxt(tmp_path / "run" / "timeseries.csv", delimiter=",", names=True)
    rows = scenario_rows(scenario, table["time_s"], table["sleeve_command_mm"] * MM)
    assert rows.shape[0] >= scenario.duration / RIG.cycle_period - 1
    params = scenario.params
    harness = rig_harness if params == RIG else build_plant_harness(plant_c_sources(params), tmp_path / "c")
    start = periodic_start(params, float(rows[0, 1]))
    c, py = harness.run(start, rows), kernel_replay(params, start, rows)
    check_agree(c, py)
    if any(d.kind in PLANT_DISTURBANCES for d in scenario.disturbances):  # in the rows (a sensor's is not)
        assert np.any(rows[:, 3:] != 0.0)
