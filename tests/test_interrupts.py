"""Interruption is one line and exit 130 everywhere; a sweep's workers never outlive it."""

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from test_sweep import small_monte_carlo

PWMCTL = [sys.executable, "-m", "pwmctl"]


def _marked(mark: str) -> list[int]:
    """Pids of the processes whose environment carries ``mark`` (a command and everything it started)."""
    found = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if mark.encode() in (proc / "environ").read_bytes():
                    found.append(int(proc.name))
            except OSError:
                continue
    return found


def _user_signals() -> None:
    """In the child: Ctrl-C and TERM as a user's shell leaves them (the test runner's own may ignore SIGINT, and an
    ignored signal stays ignored across exec, so Python would not install its KeyboardInterrupt handler)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _start(argv, mark, **kwargs):
    env = {**os.environ, "PWMCTL_TEST_MARK": mark}
    return subprocess.Popen(PWMCTL + argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=_user_signals, **kwargs)


def _wait_gone(mark: str, seconds: float = 15.0) -> list[int]:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        left = [p for p in _marked(mark) if Path(f"/proc/{p}/stat").exists()
                and Path(f"/proc/{p}/stat").read_text().split()[2] != "Z"]
        if not left:
            return []
        time.sleep(0.2)
    return left


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_run_interrupted_is_one_line_and_130(tmp_path, sig):
    mark = uuid.uuid4().hex
    proc = _start(["run", "setpoint-step", "--out", str(tmp_path / "out")], mark)
    line = proc.stderr.readline()  # the first stage line: the command is at work
    assert "run setpoint-step:" in line or "compiling" in line, line
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "pwmctl run: interrupted; nothing written"
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_killed_sweep_leaves_no_process_behind(tmp_path, sig):
    path = small_monte_carlo(tmp_path, runs=8)
    mark = uuid.uuid4().hex
    proc = _start(["run", str(path), "--workers", "2"], mark, start_new_session=True)
    time.sleep(1.0)
    end = time.monotonic() + 60
    while len(_marked(mark)) < 3 and time.monotonic() < end:  # the command, the forkserver, the workers
        time.sleep(0.2)
    assert len(_marked(mark)) >= 3
    proc.send_signal(sig)
    proc.wait(timeout=60)
    if sig == signal.SIGTERM:
        assert proc.returncode == 130
    left = _wait_gone(mark)
    assert not left, f"still alive after the sweep was killed: {left}"


def test_term_inside_compiled_code_is_one_line_too():
    """A signal that lands inside the compiled kernel surfaces as a chain of SystemErrors: still one line, 130."""
    mark = uuid.uuid4().hex
    proc = _start(["cycle", "--preset", "omara-rig", "--shaft-rpm", "10"], mark)  # a long periodic search
    time.sleep(4.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert lines[-1] == "pwmctl cycle: interrupted; nothing written", err
    # Before it: only what the search said of its cost and progress (a slow search says so), no traceback.
    assert all(line.startswith(("pwmctl cycle: periodic search of the full plant: about",
                                "pwmctl cycle: Newton step")) for line in lines[:-1]), err
