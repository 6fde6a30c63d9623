"""C99 export of PI/PID: compiled strictly and with sanitizers, step for step equal to the Python controller."""

import ctypes
import dataclasses
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from controllers.base import HELD, block_from_dict
from pwmctl.export.c import generate_c
from pwmctl.runner import run_scenario
from pwmctl.scenario import load_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-ffp-contract=off"]


class State(ctypes.Structure):
    _fields_ = [(n, ctypes.c_double) for n in ("integral", "derivative", "derivative_input", "command")]


def compile_controller(block, directory, extra=()):
    if shutil.which("gcc") is None:
        pytest.fail("gcc is needed for the C export tests")
    for name, text in generate_c(block).files.items():
        (directory / name).write_text(text)
    lib = directory / "libctrl.so"
    subprocess.run(["gcc", *STRICT, *extra, "-shared", "-fPIC", "-o", str(lib), str(directory / "pwmctl_ctrl.c")],
                   check=True, capture_output=True, text=True)
    so = ctypes.CDLL(str(lib))
    so.pwmctl_ctrl_step.restype = ctypes.c_int
    so.pwmctl_ctrl_step.argtypes = [ctypes.POINTER(State), ctypes.POINTER(ctypes.c_double),
                                    ctypes.POINTER(ctypes.c_double)]
    return so


@pytest.fixture(scope="module", params=["pi", "pid"])
def closed_loop(request):
    """A closed-loop run against the switched plant, with the law on the raw measurement (so the block is it)."""
    s = load_scenario(SCENARIOS / "setpoint-step.toml")
    s = dataclasses.replace(s, duration=2.0, controller=dataclasses.replace(
        s.controller, kind=request.param, feedback="measurement"))
    return run_scenario(s)


def test_c_step_equals_the_python_step_on_a_closed_loop_run(closed_loop, tmp_path):
    block = block_from_dict(closed_loop.controller_file)
    so = compile_controller(block, tmp_path)
    state = State()
    so.pwmctl_ctrl_init(ctypes.byref(state))
    twin = block_from_dict(closed_loop.controller_file)
    s = closed_loop.loop.samples
    inp = (ctypes.c_double * 3)()
    out = (ctypes.c_double * 1)()
    worst = 0.0
    for i in range(1, len(s["t"])):
        inp[0], inp[1], inp[2] = s["reference"][i], s["flow_measured"][i], s["pressure_measured"][i]
        status = so.pwmctl_ctrl_step(ctypes.byref(state), inp, out)
        u = twin.step(s["reference"][i], [s["flow_measured"][i], s["pressure_measured"][i]])
        assert status == twin.status
        assert u == s["command"][i]  # the Python block is the run's controller
        worst = max(worst, abs(out[0] - u) / max(abs(u), 1e-12))
    assert worst <= 1e-9
    assert worst == 0.0  # hexadecimal constants and the same order of operations: bit for bit


def test_c_step_survives_adversarial_inputs_under_sanitizers(closed_loop, tmp_path):
    block = block_from_dict(closed_loop.controller_file)
    so = compile_controller(block, tmp_path, extra=["-fsanitize=undefined", "-fno-sanitize-recover=all"])
    state = State()
    so.pwmctl_ctrl_init(ctypes.byref(state))
    rng = np.random.default_rng(11)
    specials = [math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0]
    inp = (ctypes.c_double * 3)()
    out = (ctypes.c_double * 1)()
    for _ in range(5000):
        for j in range(3):
            inp[j] = float(rng.choice(specials)) if rng.random() < 0.3 else float(rng.normal(0, 1e-4))
        status = so.pwmctl_ctrl_step(ctypes.byref(state), inp, out)
        assert math.isfinite(out[0]) and block.stroke_min <= out[0] <= block.stroke_max
        if not (math.isfinite(inp[0]) and math.isfinite(inp[1])):
            assert status == HELD
    assert all(math.isfinite(getattr(state, n)) for n, _ in State._fields_)


def test_address_sanitizer_build_runs_the_step(closed_loop, tmp_path):
    """ASan needs its runtime first in the process; a small executable harness runs it instead of ctypes."""
    block = block_from_dict(closed_loop.controller_file)
    for name, text in generate_c(block).files.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "main.c").write_text('''#include <stdio.h>
#include <math.h>
#include "pwmctl_ctrl.h"
int main(void) {
    pwmctl_ctrl_state s; double in[PWMCTL_CTRL_N_IN] = {8e-5, 7.5e-5, 8e6}; double out[PWMCTL_CTRL_N_OUT];
    int k, status = 0;
    pwmctl_ctrl_init(&s);
    for (k = 0; k < 1000; k++) {
        in[1] = (k % 7 == 0) ? NAN : 7.5e-5 + 1e-6 * (k % 13);
        status |= pwmctl_ctrl_step(&s, in, out);
    }
    printf("%.17g %d\\n", out[0], status);
    return 0;
}
''')
    exe = tmp_path / "harness"
    subprocess.run(["gcc", *STRICT, "-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-o", str(exe),
                    str(tmp_path / "main.c"), str(tmp_path / "pwmctl_ctrl.c"), "-lm"], check=True,
                   capture_output=True, text=True)
    run = subprocess.run([str(exe)], capture_output=True, text=True, check=True)
    value, status = run.stdout.split()
    assert block.stroke_min <= float(value) <= block.stroke_max and int(status) & HELD
    assert run.stderr == ""


def test_cli_export_writes_the_two_files_or_refuses(closed_loop, tmp_path, capsys):
    import json

    from pwmctl.cli import main

    ctrl = tmp_path / "controller.json"
    ctrl.write_text(json.dumps(closed_loop.controller_file))
    assert main(["export", str(ctrl), "--target", "c", "--out", str(tmp_path / "c")]) == 0
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["pwmctl_ctrl.c", "pwmctl_ctrl.h"]
