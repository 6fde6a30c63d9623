"""C99 export of every kind of block: compiled strictly and with sanitizers, and step for step equal to Python.

The proof of equality replays every shipped scenario's closed-loop run (against the switched plant) through the
compiled step: the scenario's controller as shipped (a law on the estimator), its estimator alone and its law
alone, each on the inputs it saw in the run (an NMPC, whose EKF is its own, as a whole). PID and MPC on the raw
measurement, and the MPC with a gain schedule, are replayed on runs of their own. PI/PID and the estimator must
agree to 1e-9 (relative), the MPC and the NMPC to 1e-6; the statuses must be the same.
"""

import ctypes
import dataclasses
import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controllers.base import ESTIMATOR_ONLY, FALLBACK, HELD, OUTLIER, RATE_LIMITED, SATURATED, block_from_dict
from pwmctl.closedloop.runner import run_scenario
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.export.c import SUPPORTED, ExportError, generate_c
from pwmctl.export.harness import build_harness, compile_flags, write_sources
from pwmctl.export.verify import (
    TOLERANCE,
    blocks_of,
    largest_relative_difference,
    output_scale,
    pid_of,
    replay,
    replayed_parts,
    stress_inputs,
    tolerance_kind,
)
from pwmctl.params import ParameterError

SCENARIOS = Path(__file__).parents[1] / "scenarios"
SHIPPED = sorted(p.name for p in SCENARIOS.glob("*.toml"))


@pytest.fixture(scope="session", autouse=True)
def need_gcc():
    if shutil.which("gcc") is None:
        pytest.fail("gcc is needed for the C export tests")


def check_equal(block, rows, expected, statuses, directory, sanitize=False):
    harness = build_harness(generate_c(block), directory, sanitize=sanitize)
    c_out, c_status = harness.replay(rows)
    kind = tolerance_kind(block)
    worst = largest_relative_difference(c_out[:, 0], expected, output_scale(block))
    assert worst <= TOLERANCE[kind], f"{block.kind}/{kind}: largest relative difference {worst:.3g}"
    np.testing.assert_array_equal(c_status, statuses)
    if block.kind in ("pi", "pid", "scheduled-pi", "scheduled-pid"):
        # hexadecimal constants and the Python step's order: not one bit differs (the scheduled law's pow is
        # the same libm's on both sides)
        np.testing.assert_array_equal(c_out[:, 0], expected)
    return worst


@pytest.fixture(scope="module", params=SHIPPED)
def shipped_run(request):
    result = run_scenario(load_scenario(SCENARIOS / request.param))
    return request.param, result, replayed_parts(result)


def test_every_shipped_scenario_runs_a_block_the_export_handles(shipped_run):
    name, result, _ = shipped_run
    assert result.controller_file["kind"] in SUPPORTED, name


def scheduled_variants(file):
    """A scheduled PI's file and three variants: a derivative at every knot, no feedforward, one knot."""
    law = file["params"]["law"] if file["kind"] == "estimated" else file
    variants = {"scheduled-pi": law}
    pid = json.loads(json.dumps(law))
    pid["kind"] = "scheduled-pid"
    pid["params"]["schedule_kd"] = [0.02 * kp for kp in pid["params"]["schedule_kp"]]
    pid["params"].pop("tracking_time", None)
    variants["scheduled-pid"] = pid
    plain = json.loads(json.dumps(law))
    plain["params"]["feedforward"] = False
    variants["no-feedforward"] = plain
    one = json.loads(json.dumps(law))
    for key in ("schedule_pressure", "schedule_kp", "schedule_ki", "schedule_kd"):
        one["params"][key] = one["params"][key][len(one["params"][key]) // 2:][:1]
    variants["one-knot"] = one
    return variants


@pytest.fixture(scope="module")
def scheduled_runs():
    """The scheduled PI on the raw meter through sensor-dropout's dropout and outlier; on the estimate through
    load-disturbance's needle change."""
    out = {}
    for name, feedback in (("sensor-dropout.toml", "measurement"), ("load-disturbance.toml", "estimate")):
        out[name] = run_variant(name, kind="scheduled-pi", feedback=feedback)
    return out


@pytest.mark.parametrize("name", ["sensor-dropout.toml", "load-disturbance.toml"])
def test_c_equals_python_for_the_scheduled_pi_in_the_loop(scheduled_runs, name, tmp_path):
    result = scheduled_runs[name]
    expected = replayed_parts(result)
    assert set(expected) == ({"controller"} if name.startswith("sensor") else {"controller", "estimator", "law"})
    for part, (rows, out, statuses) in expected.items():
        block = blocks_of(result.controller_file)[part]
        check_equal(block, rows, out, statuses, tmp_path / part)
    if name.startswith("sensor"):
        assert np.bitwise_or.reduce(expected["controller"][2]) & HELD  # the dropout's branch was run


@pytest.mark.parametrize("variant", ["scheduled-pi", "scheduled-pid", "no-feedforward", "one-knot"])
def test_scheduled_limits_missing_samples_and_the_observers_range_agree(scheduled_runs, variant, tmp_path):
    """Ten stress sequences (big reference steps, missing samples, outliers five times the flow): the rate and
    stroke limits, the missing-sample branch and the observer's clip at both ends of its range are all run."""
    data = scheduled_variants(scheduled_runs["sensor-dropout.toml"].controller_file)[variant]
    block = block_from_dict(data)
    low, high = block.static_map.pressure_low, block.static_map.pressure_high
    bits, pressures = 0, []
    # Ten stress sequences, then a meter stuck at five times the flow and one stuck at zero (the observer's
    # pressure driven to each end of its range).
    stuck = [np.column_stack([np.full(300, 8e-5), np.full(300, q), np.full(300, 8e6)]) for q in (4e-4, 0.0)]
    for seed, rows in enumerate([stress_inputs(8e-5, 8e6, seed=seed) for seed in range(10)] + stuck):
        twin = block_from_dict(data)
        out, statuses = [], []
        for r, flow, pressure in rows:
            out.append(twin.step(r, [flow, pressure]))
            statuses.append(twin.status)
            pressures.append(twin.state[4])
        check_equal(block, rows, np.array(out), np.array(statuses), tmp_path / str(seed))
        bits |= np.bitwise_or.reduce(statuses)
    assert bits & SATURATED and bits & RATE_LIMITED and bits & HELD, bits
    assert min(pressures) == low and max(pressures) == high


@pytest.mark.parametrize("part", ["controller", "estimator", "law"])
def test_c_equals_python_on_every_shipped_scenario(shipped_run, part, tmp_path):
    name, result, expected = shipped_run
    if part not in expected:  # an NMPC carries its own EKF: the controller is the whole of it
        assert result.controller_file["kind"] == "nmpc", f"{name}: a shipped scenario without an estimator"
        return
    rows, out, statuses = expected[part]
    block = blocks_of(result.controller_file)[part]
    check_equal(block, rows, out, statuses, tmp_path)


def test_c_equals_python_under_address_and_undefined_sanitizers(shipped_run, tmp_path):
    _, result, expected = shipped_run
    rows, out, statuses = expected["controller"]
    check_equal(blocks_of(result.controller_file)["controller"], rows, out, statuses, tmp_path, sanitize=True)


def run_variant(name, **controller):
    s = load_scenario(SCENARIOS / name)
    mpc = controller.pop("mpc", None)
    spec = dataclasses.replace(s.controller, **controller)
    if mpc:
        spec = dataclasses.replace(spec, mpc=dataclasses.replace(spec.mpc, **mpc))
    return run_scenario(dataclasses.replace(s, controller=spec))


@pytest.mark.parametrize("variant", [
    {"kind": "pid", "feedback": "measurement"},
    {"kind": "mpc", "feedback": "measurement"},
    {"kind": "mpc", "feedback": "estimate", "mpc": {"gain_schedule": True}},
], ids=["pid-on-measurement", "mpc-on-measurement", "mpc-gain-schedule"])
def test_c_equals_python_for_the_other_kinds(variant, tmp_path):
    result = run_variant("setpoint-step.toml", **dict(variant))
    expected = replayed_parts(result)
    for part, (rows, out, statuses) in expected.items():
        block = blocks_of(result.controller_file)[part]
        check_equal(block, rows, out, statuses, tmp_path / part)
    if variant.get("mpc"):
        law = blocks_of(result.controller_file)["law"]
        assert law.gain_schedule and law.model.schedule_position.size


@pytest.fixture(scope="module")
def mpc_file():
    run = run_scenario(dataclasses.replace(load_scenario(SCENARIOS / "setpoint-step-mpc.toml"), duration=0.5))
    return run.controller_file


SLOW_RATE = {"rate_limit": 0.05, "horizon": 80, "move_weight": 0.01, "reference_time_constant": 0.0}
LIGHT_MOVES = {"move_weight": 1e-3, "reference_time_constant": 0.0}


@pytest.mark.parametrize("tuning", [{}, {"max_iter": 1}, SLOW_RATE, LIGHT_MOVES],
                         ids=["shipped", "solvers-fail", "slow-rate", "light-move-weight"])
def test_mpc_limits_and_fallback_paths_agree(mpc_file, tuning, tmp_path):
    """Constraints active on ten stress sequences; tunings on which qrqp fails and the dense solver takes over
    (a slow rate limit, a light move weight); both solvers failing (one iteration allowed): the plan fallback,
    then the PI. Also the law on the estimator, on the same sequences."""
    data = json.loads(json.dumps(mpc_file))
    data["params"]["law"]["params"].update(tuning)
    max_iter = tuning.get("max_iter", 100)
    if tuning.get("horizon"):  # the law's state has the shipped shape; a new horizon starts at its reset
        for key in ("state", "state_names"):
            data["params"]["law"].pop(key)
        data["state"] = (block_from_dict(data["params"]["law"]).state.tolist()
                         + data["state"][len(mpc_file["params"]["law"]["state"]):])
    for part in ("law", "controller"):
        part_data = data["params"]["law"] if part == "law" else data
        block = block_from_dict(part_data)
        law = block.law if part == "controller" else block
        harness = build_harness(generate_c(block), tmp_path / part)
        bits = 0
        for seed in range(10):
            rows = stress_inputs(law.model.flow0, 8e6, seed=seed)
            out, statuses = replay(block_from_dict(part_data), rows)
            c_out, c_status = harness.replay(rows)
            worst = largest_relative_difference(c_out[:, 0], out, output_scale(block))
            assert worst <= TOLERANCE["mpc"], (part, seed, worst)
            np.testing.assert_array_equal(c_status, statuses, err_msg=f"{part}, seed {seed}")
            bits |= np.bitwise_or.reduce(statuses)
        assert bits & SATURATED and bits & RATE_LIMITED
        assert bool(bits & FALLBACK) == (max_iter == 1)
    if tuning in (SLOW_RATE, LIGHT_MOVES):  # qrqp failed on these, and the dense solver took the steps over
        law = block_from_dict(data["params"]["law"])
        dense = 0
        for r, flow, pressure in stress_inputs(law.model.flow0, 8e6, seed=0):
            law.step(r, [flow, pressure])
            dense += "dense_qp" in law.info
        assert dense > 0


@pytest.fixture(scope="module")
def nmpc_file():
    run = run_scenario(dataclasses.replace(load_scenario(SCENARIOS / "setpoint-step-nmpc.toml"), duration=0.5))
    return run.controller_file


def well_conditioned_steps(data, rows, out, tolerance):
    """How many leading steps of ``rows`` the Python NMPC itself reproduces (``out``), its start perturbed by
    1e-13 up and down.

    Past that step no two implementations can agree: the controller's own rounding decides. (On open-loop stress
    sequences the EKF, fed flows that do not follow the commands, can be driven below the accumulator's
    precharge, where the model's compliance switches 7000-fold and the plan follows the rounding.) One direction
    is not enough: on an AMD EPYC's OpenBLAS, reference-path seed 9 reproduces itself to step 248 perturbed up and
    only to step 233 perturbed down, at an outlier the gate rejects, and the C parts from Python there.
    """
    scale = output_scale(block_from_dict(data))
    first = len(rows)
    for sign in (1, -1):
        twin = block_from_dict(data)
        twin.state[:3] *= 1 + sign * 1e-13
        perturbed, _ = replay(twin, rows)
        apart = np.abs(perturbed - out) / np.maximum(np.abs(out), 1e-9 * scale) > tolerance / 10
        if apart.any():
            first = min(first, int(np.argmax(apart)))
    return first


#: The pump-pressure channel fused as pwmctl run fuses it (the rig's AC-coupled transducer).
FUSED = {"pressure_variance": (5.0e5) ** 2, "highpass_time_constant": 5.0}


@pytest.mark.parametrize("tuning", [{}, {"reference_time_constant": 0.1}, {"rate_limit": 0.05, "horizon": 12},
                                    {"move_weight": 1e-3}, {"outlier_sigma": 2.0}, FUSED],
                         ids=["shipped", "reference-path", "slow-rate", "light-moves", "tight-gate", "pressure"])
def test_nmpc_limits_outliers_and_line_search_agree(nmpc_file, tuning, tmp_path):
    """The NMPC on ten open-loop stress sequences (reference steps across the range, missing references and
    samples, outliers), in tunings that bind the rate and take the line search and the outlier rules: C and Python
    agree over every step on which the Python controller agrees with itself (see well_conditioned_steps), and
    that is nearly all of them."""
    data = json.loads(json.dumps(nmpc_file))
    data["params"].update(tuning)
    for key in ("state", "state_names"):  # a new tuning starts at its own reset, at the shipped operating point
        data.pop(key)
    block = block_from_dict(data)
    command = nmpc_file["state"][nmpc_file["state_names"].index("last_command")]
    block.reset(command, [block.model.flow0, math.nan])
    data = block.to_dict()
    harness = build_harness(generate_c(block), tmp_path)
    bits, compared, total, searches = 0, 0, 0, []
    for seed in range(10):
        rows = stress_inputs(block.model.flow0, 8e6, seed=seed)
        python = block_from_dict(data)
        if seed == 0:  # count the line searches on the way
            cost = python._cost
            python._cost = lambda *args, cost=cost: searches.append(1) or cost(*args)
        out, statuses = replay(python, rows)
        c_out, c_status = harness.replay(rows)
        k = well_conditioned_steps(data, rows, out, TOLERANCE["nmpc"])
        worst = largest_relative_difference(c_out[:k, 0], out[:k], output_scale(block))
        assert worst <= TOLERANCE["nmpc"], (seed, k, worst)
        np.testing.assert_array_equal(c_status[:k], statuses[:k], err_msg=f"seed {seed}")
        assert np.all(np.isfinite(c_out)) and np.all(c_out >= block.stroke_min) and np.all(c_out <= block.stroke_max)
        bits |= np.bitwise_or.reduce(statuses[:k])
        compared, total = compared + k, total + len(rows)
    assert compared >= 0.9 * total, f"only {compared} of {total} steps are well conditioned"
    assert bits & SATURATED and bits & RATE_LIMITED and bits & HELD and bits & OUTLIER, bits
    assert searches, "the line search was not taken"


@pytest.mark.parametrize("name", ["setpoint-step.toml", "load-disturbance.toml", "sensor-dropout.toml"])
def test_nmpc_in_closed_loop_on_the_other_scenarios_agrees(name, tmp_path):
    """The NMPC in place of each scenario's controller, against the switched plant: dropouts, the load change
    and the step, replayed through the C."""
    s = load_scenario(SCENARIOS / name)
    nmpc = load_scenario(SCENARIOS / "setpoint-step-nmpc.toml").controller
    result = run_scenario(dataclasses.replace(s, controller=nmpc))
    rows, out, statuses = replayed_parts(result)["controller"]
    block = blocks_of(result.controller_file)["controller"]
    assert block.kind == "nmpc"
    # sensor-dropout's estimator reads both sensors: there the NMPC's EKF fuses the pump pressure too
    assert block.fuses_pressure == (name == "sensor-dropout.toml")
    check_equal(block, rows, out, statuses, tmp_path)


def test_mpc_solves_are_short_at_the_limits(mpc_file):
    """In positions (stroke limits as bounds), no solve of the stress sequences fails or needs many iterations:
    written in moves, qrqp cycled to max_iter on singular steps at the stroke limits."""
    mpc = block_from_dict(mpc_file["params"]["law"])
    iterations = []
    for seed in range(10):
        for r, flow, pressure in stress_inputs(mpc.model.flow0, 8e6, seed=seed):
            mpc.step(r, [flow, pressure])
            assert not mpc.status & FALLBACK, seed
            if "iterations" in mpc.info:
                iterations.append(mpc.info["iterations"])
    assert max(iterations) <= 20 and np.median(iterations) <= 12


def test_pid_and_estimator_limits_and_outliers_agree(dropout_run, tmp_path):
    result, _ = dropout_run
    law = pid_of(result.controller_file["params"]["law"])
    est_file = result.controller_file["params"]["estimator"]
    for name, data in (("pid", law), ("kalman", est_file)):
        block = block_from_dict(data)
        rows = stress_inputs(8e-5, 8e6)
        if name == "kalman":  # the estimator's first input is the command applied: around the operating point
            rows[:, 0] = block.model.command0 * (0.5 + rows[:, 0] / 1.6e-4)
        out, statuses = replay(block_from_dict(data), rows)
        check_equal(block, rows, out, statuses, tmp_path / name)
        bits = np.bitwise_or.reduce(statuses)
        assert bits & (OUTLIER if name == "kalman" else SATURATED | RATE_LIMITED), (name, bits)


# --- the header's contract, and ctypes ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dropout_run():
    result = run_scenario(load_scenario(SCENARIOS / "sensor-dropout.toml"))
    return result, replayed_parts(result)


def test_header_declares_the_api_with_units(dropout_run):
    result, _ = dropout_run
    for block in blocks_of(result.controller_file).values():
        export = generate_c(block)
        h = export.files["pwmctl_ctrl.h"]
        for text in ("void pwmctl_ctrl_init(pwmctl_ctrl_state *s);",
                     "int pwmctl_ctrl_step(pwmctl_ctrl_state *s, const double *in, double *out);",
                     f"#define PWMCTL_CTRL_N_IN {len(export.inputs)}",
                     f"#define PWMCTL_CTRL_N_OUT {len(export.outputs)}",
                     f"#define PWMCTL_CTRL_SAMPLE_TIME {block.sample_time.hex()}",
                     "#define PWMCTL_STATUS_OK 0", "#define PWMCTL_STATUS_SATURATED 1",
                     "#define PWMCTL_STATUS_ESTIMATOR_ONLY 32", "#define PWMCTL_STATUS_FALLBACK 8"):
            assert text in h, (block.kind, text)
        for signal in export.inputs + export.outputs:
            assert f"[{signal.unit}]" in h and signal.name.upper() in h
        c = export.files["pwmctl_ctrl.c"]
        assert "malloc" not in c and "calloc" not in c and "free(" not in c


def test_only_the_api_is_global_and_no_data_is_mutable(dropout_run, mpc_file, nmpc_file, tmp_path):
    """nm of each kind's object: pwmctl_ctrl_init and _step are its only global symbols (casadi's solver and
    model functions included), and it holds no writable data (.data or .bss, static or not): no mutable global
    state."""
    result, _ = dropout_run
    blocks = {**blocks_of(result.controller_file), "mpc-estimated": block_from_dict(mpc_file),
              "nmpc": block_from_dict(nmpc_file)}
    for name, block in blocks.items():
        folder = write_sources(generate_c(block), tmp_path / name)
        obj = folder / "ctrl.o"
        subprocess.run(["gcc", *compile_flags(), "-c", str(folder / "pwmctl_ctrl.c"), "-o", str(obj)], check=True,
                       capture_output=True, text=True)
        symbols = [line.split()[-2:] for line in subprocess.run(["nm", "--defined-only", str(obj)],
                                                               capture_output=True, text=True).stdout.splitlines()]
        api = ["pwmctl_ctrl_init", "pwmctl_ctrl_step", "pwmctl_ctrl_valid"]
        assert sorted(n for t, n in symbols if t.isupper()) == api, name
        assert not [n for t, n in symbols if t in "DdBbGgSs"], (name, symbols)


def test_ctypes_step_equals_the_harness(dropout_run, tmp_path):
    """The compiled code as a shared library, as a HIL rig would link it, steps exactly as the harness does."""
    result, expected = dropout_run
    block = blocks_of(result.controller_file)["controller"]
    export = generate_c(block)
    write_sources(export, tmp_path)
    (tmp_path / "size.c").write_text('#include <stddef.h>\n#include "pwmctl_ctrl.h"\n'
                                     "size_t state_size(void) { return sizeof(pwmctl_ctrl_state); }\n")
    lib = tmp_path / "libctrl.so"
    subprocess.run(["gcc", *compile_flags(), "-shared", "-fPIC", "-o", str(lib), str(tmp_path / "pwmctl_ctrl.c"),
                    str(tmp_path / "size.c"), "-lm"], check=True, capture_output=True, text=True)
    so = ctypes.CDLL(str(lib))
    so.state_size.restype = ctypes.c_size_t
    state = ctypes.create_string_buffer(so.state_size())
    so.pwmctl_ctrl_init(state)
    inp = (ctypes.c_double * 3)()
    out = (ctypes.c_double * 1)()
    rows, commands, statuses = expected["controller"]
    for (r, flow, pressure), command, status in zip(rows, commands, statuses):
        inp[0], inp[1], inp[2] = r, flow, pressure
        assert so.pwmctl_ctrl_step(state, inp, out) == status
        assert abs(out[0] - command) <= 1e-9 * abs(command)
    assert np.isnan(rows[:, 1]).any() and (statuses & ESTIMATOR_ONLY).any()  # the dropout was replayed


# --- property-based fuzzing under the sanitizers -------------------------------------------------------------------

SPECIALS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -5e-324, 0.0, -0.0, 1e-300, 2.0 ** 1023]


def channel(typical):
    return st.one_of(st.sampled_from(SPECIALS), st.floats(-3 * typical, 3 * typical),
                     st.just(typical), st.just(-typical), st.floats(allow_nan=True, allow_infinity=True))


@pytest.fixture(scope="module")
def fuzz_targets(tmp_path_factory, dropout_run, mpc_file, nmpc_file, scheduled_runs):
    """ASan + UBSan harnesses for every kind: PI, PID, the scheduled PI/PID, MPC, NMPC, the estimator (both
    channels), laws on it."""
    result, _ = dropout_run
    blocks = dict(blocks_of(result.controller_file))
    blocks["nmpc"] = block_from_dict(nmpc_file)
    fused = json.loads(json.dumps(nmpc_file))
    fused["params"].update(FUSED)
    blocks["nmpc-pressure"] = block_from_dict(fused)
    blocks["mpc-estimated"] = block_from_dict(mpc_file)
    blocks["mpc"] = block_from_dict(mpc_file["params"]["law"])
    blocks["pid"] = block_from_dict(pid_of(result.controller_file["params"]["law"], 0.01))
    for name, data in scheduled_variants(scheduled_runs["sensor-dropout.toml"].controller_file).items():
        blocks[name] = block_from_dict(data)
    root = tmp_path_factory.mktemp("fuzz")
    return {name: (block, build_harness(generate_c(block), root / name, sanitize=True))
            for name, block in blocks.items()}


def limits(block):
    law = block.law if block.kind == "estimated" else block
    return law.stroke_min, law.stroke_max, law.rate_limit * law.sample_time


@pytest.mark.parametrize("name", ["controller", "estimator", "law", "pid", "mpc", "mpc-estimated", "nmpc",
                                  "nmpc-pressure", "scheduled-pi", "scheduled-pid", "no-feedforward", "one-knot"])
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzzed_inputs_never_crash_never_leave_the_limits(fuzz_targets, name, data):
    block, harness = fuzz_targets[name]
    flow0 = 8e-5
    first = channel(0.005) if block.kind == "kalman" else channel(flow0)
    rows = np.array(data.draw(st.lists(st.tuples(first, channel(flow0), channel(8e6)), min_size=1, max_size=40)))
    out, status = harness.replay(rows)  # raises on a sanitizer report, a crash or any stderr
    assert np.all(np.isfinite(out))
    if block.kind == "kalman":
        return
    lo, hi, step = limits(block)
    command = out[:, 0]
    assert np.all((command >= lo) & (command <= hi))
    last = {"mpc": "u_prev", "nmpc": "last_command", "scheduled-pi": "command", "scheduled-pid": "command"
            }.get(block.kind)
    first = block.state[block.state_names.index(last)] if last else block.state[-1]
    previous = np.concatenate([[first], command[:-1]])
    assert np.all(np.abs(command - previous) <= step * (1 + 1e-9))
    missing_reference = ~np.isfinite(rows[:, 0])
    assert np.all(status[missing_reference] & HELD)
    if block.kind == "estimated":
        assert np.all((status & ESTIMATOR_ONLY).astype(bool) == ~np.isfinite(rows[:, 1]))
    else:
        assert np.all(status[~np.isfinite(rows[:, 1])] & HELD)


def plausible(typical):
    """A sample: anywhere within three times its typical size, either sign, or missing (NaN, +-inf)."""
    return st.one_of(st.floats(-3 * typical, 3 * typical), st.sampled_from([math.nan, math.inf, -math.inf]))


@pytest.mark.parametrize("name", ["controller", "estimator", "law", "pid", "mpc", "mpc-estimated", "nmpc",
                                  "nmpc-pressure", "scheduled-pi", "scheduled-pid", "no-feedforward", "one-knot"])
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzzed_plausible_inputs_give_the_python_outputs(fuzz_targets, name, data):
    """Random sequences within the signals' ranges, with missing samples: C and Python agree step for step."""
    block, harness = fuzz_targets[name]
    first = plausible(block.model.command0) if block.kind == "kalman" else plausible(8e-5)
    rows = np.array(data.draw(st.lists(st.tuples(first, plausible(8e-5), plausible(8e6)), min_size=1,
                                       max_size=40)))
    out, statuses = replay(block_from_dict(block.to_dict()), rows)
    c_out, c_status = harness.replay(rows)
    assert largest_relative_difference(c_out[:, 0], out, output_scale(block)) <= TOLERANCE[tolerance_kind(block)]
    np.testing.assert_array_equal(c_status, statuses)


# --- the command line --------------------------------------------------------------------------------------------


def test_cli_export_writes_the_two_files(dropout_run, tmp_path, capsys):
    from pwmctl.cli import main

    result, _ = dropout_run
    ctrl = tmp_path / "controller.json"
    ctrl.write_text(json.dumps(result.controller_file))
    assert main(["export", str(ctrl), "--target", "c", "--out", str(tmp_path / "c")]) == 0
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == [".pwmctl-outputs.json", "pwmctl_ctrl.c",
                                                                   "pwmctl_ctrl.h"]
    assert (tmp_path / "c" / "pwmctl_ctrl.c").read_text() == generate_c(block_from_dict(result.controller_file)
                                                                        ).files["pwmctl_ctrl.c"]


@pytest.mark.parametrize("feedback", ["measurement", "estimate"])
def test_a_scheduled_controller_file_exports_from_a_fresh_process(feedback, tmp_path):
    """The scheduled kinds register themselves when a file is read: a new process knows them (it did not)."""
    import sys

    s = load_scenario(SCENARIOS / "setpoint-step.toml")
    spec = dataclasses.replace(s.controller, kind="scheduled-pi", feedback=feedback)
    file = run_scenario(dataclasses.replace(s, duration=0.6, controller=spec)).controller_file
    ctrl = tmp_path / "controller.json"
    ctrl.write_text(json.dumps(file))
    done = subprocess.run([sys.executable, "-m", "pwmctl", "export", str(ctrl), "--target", "c", "--out",
                           str(tmp_path / "c")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "c" / "pwmctl_ctrl.c").read_text() == generate_c(block_from_dict(file)).files["pwmctl_ctrl.c"]


def test_cli_export_refuses_a_bad_file_and_writes_nothing(tmp_path, capsys):
    from pwmctl.cli import main

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"kind": "lqr", "params": {}}))
    assert main(["export", str(bad), "--target", "c", "--out", str(tmp_path / "no")]) == 2
    err = capsys.readouterr().err
    assert "bad.json" in err and "'lqr'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "no").exists()


def _command_off_stroke(f):
    f["state"][-1] = 1.0


def _law_command_off_stroke(f):
    f["params"]["law"]["state"][-1] = 1.0


def _nan_state(f):
    f["state"][0] = math.nan


def _short_schedule(f):
    model = f["params"]["estimator"]["params"]["model"]
    assert len(model["schedule_gain_m3_s_per_m"]) > 1
    model["schedule_gain_m3_s_per_m"] = model["schedule_gain_m3_s_per_m"][:-1]


@pytest.mark.parametrize("edit, words", [
    (_command_off_stroke, ["estimated.state.command = 1.0 m", "within the stroke"]),
    (_law_command_off_stroke, ["pi.state.command = 1.0 m", "within the stroke"]),
    (_nan_state, ["estimated.state", "= nan", "finite"]),
    (_short_schedule, ["schedule_position_m has", "one length"]),
], ids=["command-off-the-stroke", "law-command-off-the-stroke", "nan-state", "schedule-lengths"])
def test_cli_export_refuses_a_state_or_model_it_cannot_honour(dropout_run, tmp_path, capsys, edit, words):
    """The step promises a command within the stroke and reads the schedule by index: such files are refused."""
    from pwmctl.cli import main

    result, _ = dropout_run
    data = json.loads(json.dumps(result.controller_file))
    edit(data)
    bad = tmp_path / "edited.json"
    bad.write_text(json.dumps(data))
    assert main(["export", str(bad), "--target", "c", "--out", str(tmp_path / "no")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "edited.json" in err, err
    for w in words:
        assert w in err, err
    assert not (tmp_path / "no").exists()


def test_cli_export_to_an_impossible_folder_says_which(dropout_run, tmp_path, capsys):
    from pwmctl.cli import main

    result, _ = dropout_run
    ctrl = tmp_path / "controller.json"
    ctrl.write_text(json.dumps(result.controller_file))
    (tmp_path / "a_file").write_text("")
    assert main(["export", str(ctrl), "--out", str(tmp_path / "a_file" / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot create the output folder" in err and "a_file" in err, err


def test_generate_c_refuses_what_is_not_a_block():
    with pytest.raises(ExportError, match="handles pi, pid, scheduled-pi, scheduled-pid, kalman, mpc, nmpc, estimated"):
        generate_c(object())


def test_the_header_states_the_limits_and_the_stack_a_step_needs(dropout_run):
    import re

    result, _ = dropout_run
    block = block_from_dict(result.controller_file)
    header = generate_c(block).files["pwmctl_ctrl.h"]
    law = block.law
    for name, value in (("STROKE_MIN", law.stroke_min), ("STROKE_MAX", law.stroke_max),
                        ("RATE_LIMIT", law.rate_limit)):
        m = re.search(rf"#define PWMCTL_CTRL_{name} (\S+) ", header)
        assert m and float.fromhex(m.group(1)) == value, name
    stack = int(re.search(r"#define PWMCTL_CTRL_STACK_BYTES (\d+)", header).group(1))
    assert 256 < stack < 16384  # the shipped PI on the estimate: a few kB


def test_a_model_of_unreasonable_order_is_refused():
    from controllers.model import MAX_ORDER, LinearModel

    n = MAX_ORDER + 1
    with pytest.raises(ParameterError, match=f"order {n} exceeds {MAX_ORDER}"):
        LinearModel(A=np.eye(n) * 0.5, B=np.ones(n), C=np.ones(n), D=0.0, sample_time=1 / 60, command0=0.01,
                    flow0=1e-4, load_pressure0=8e6, schedule_position=np.zeros(0), schedule_gain=np.zeros(0))


def test_a_noise_free_estimator_starts_valid_and_hostile_noise_is_refused(tmp_path):
    """model_noise = 0 is allowed: its steady covariance has zero (not -1e-17) variances, which the C accepts."""
    from controllers.base import ControllerError
    from controllers.kalman import KalmanFlowEstimator
    from controllers.model import load_linear_model
    from pwmctl.closedloop.builtin import builtin_model

    model = load_linear_model(builtin_model("omara-rig"))
    est = KalmanFlowEstimator(model, flow_time_constant=0.02, flow_variance=1e-12, model_noise=0.0)
    assert np.all(np.diag(est.state[model.order + 4:].reshape(-1)[: (model.order + 4) ** 2]
                          .reshape(model.order + 4, -1)) >= 0.0)
    harness = build_harness(generate_c(est), tmp_path / "noise-free")
    rows = np.column_stack([np.full(50, model.command0), np.full(50, model.flow0), np.full(50, np.nan)])
    harness.replay(rows)  # raises if pwmctl_ctrl_valid refuses the initial state or any state after it
    for key, value in (("flow_variance", 1e300), ("disturbance_rate", 1e100), ("model_noise", 1e200)):
        with pytest.raises(ControllerError, match="noise level|steady-state covariance|must be"):
            KalmanFlowEstimator(model, **{"flow_time_constant": 0.02, "flow_variance": 1e-12, key: value})


@pytest.mark.parametrize("fused", [False, True], ids=["meter", "meter-and-pressure"])
def test_the_nmpc_state_check_is_the_same_in_c_and_python(nmpc_file, fused, tmp_path):
    """pwmctl_ctrl_valid and NMPCController.state_problem accept and refuse the same states: the shipped one, and
    each of its entries set in turn to NaN, to a huge value, below and above its bounds."""
    data = json.loads(json.dumps(nmpc_file))
    if fused:
        data["params"].update(FUSED)
    block = block_from_dict(data)
    folder = write_sources(generate_c(block), tmp_path)
    lib = folder / "ctrl.so"
    subprocess.run(["gcc", *compile_flags(), "-shared", "-fPIC", str(folder / "pwmctl_ctrl.c"), "-o", str(lib),
                    "-lm"], check=True, capture_output=True, text=True)
    so = ctypes.CDLL(str(lib))
    n = len(block.state_names)
    checked, refused = 0, 0
    for i, name in enumerate(block.state_names):
        for value in (math.nan, 1e300, -1e300, -1e-3, block.stroke_max * 1.5, 0.5, 11.0):
            state = block.state.copy()
            state[i] = value
            python_ok = block.state_problem(state) == ""
            c_ok = bool(so.pwmctl_ctrl_valid((ctypes.c_double * n)(*state)))
            assert c_ok == python_ok, (name, value)
            checked, refused = checked + 1, refused + (not python_ok)
    assert so.pwmctl_ctrl_valid((ctypes.c_double * n)(*block.state)) == 1
    assert refused > n  # every entry is refused as NaN at least, and the bounded ones beyond their bounds
