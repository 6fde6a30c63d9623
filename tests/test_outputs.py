"""A folder of outputs is always one command's complete set: concurrency, kills, stale files, bad folders."""

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pwmctl.cli import main
from pwmctl.output import MANIFEST, OutputFolderError, check_output_folder, write_outputs


def writers(tag: str, names: list[str], delay: float = 0.0):
    def make(name):
        def write(path):
            if delay:
                time.sleep(delay)
            Path(path).write_text(f"{tag}:{name}")
        return write
    return {name: make(name) for name in names}


def visible(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))


def test_a_reused_folder_holds_only_the_new_set(tmp_path):
    out = tmp_path / "out"
    write_outputs(out, writers("A", ["metrics.json", "report.html", "timeseries.csv"]))
    write_outputs(out, writers("B", ["report.html", "sweep.csv"]))
    assert visible(out) == ["report.html", "sweep.csv"]  # nothing of the earlier set stays beside the new one
    assert all(p.read_text().startswith("B:") for p in out.iterdir() if not p.name.startswith("."))
    assert json.loads((out / MANIFEST).read_text())["files"] == ["report.html", "sweep.csv"]
    assert not list(tmp_path.glob(".out.*.partial"))  # no staging left beside it (the lock file may stay)


def test_concurrent_writers_never_mix_their_sets(tmp_path):
    out = tmp_path / "shared"
    names = ["a.csv", "b.json", "c.html", "d.png"]
    for trial in range(15):
        errors = []

        def run(tag, errors=errors, trial=trial):
            try:
                write_outputs(out, writers(f"{tag}{trial}", names, delay=0.002))
            except Exception as exc:  # noqa: BLE001 - collected and asserted below
                errors.append(exc)

        threads = [threading.Thread(target=run, args=(t,)) for t in "XYZ"]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors
        tags = {p.read_text().split(":")[0] for p in out.iterdir() if not p.name.startswith(".")}
        assert len(tags) == 1 and visible(out) == names, tags
    assert not list(tmp_path.glob(".shared.*.partial"))


def test_a_killed_writer_leaves_the_earlier_set_and_its_staging_is_cleaned_by_the_next_write(tmp_path):
    out = tmp_path / "out"
    write_outputs(out, writers("old", ["x.csv"]))
    code = ("import time, sys; from pathlib import Path; from pwmctl.output import write_outputs\n"
            "def slow(path):\n    Path(path).write_text('new'); print('writing', flush=True); time.sleep(60)\n"
            f"write_outputs({str(out)!r}, {{'x.csv': slow, 'y.csv': slow}})\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert visible(out) == ["x.csv"] and (out / "x.csv").read_text() == "old:x.csv"
    assert list(tmp_path.glob(".out.*.partial"))  # the killed run's staging
    (out / ".old-style.partial").write_text("left by an older pwmctl")
    write_outputs(out, writers("next", ["z.csv"]))  # any command's next write cleans it up
    assert not list(tmp_path.glob(".out.*.partial")) and not list(out.glob(".*.partial"))
    assert visible(out) == ["z.csv"]


def test_a_folder_with_someone_elses_files_is_refused_untouched(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    with pytest.raises(OutputFolderError, match="notes.txt"):
        write_outputs(out, writers("A", ["a.csv"]))
    assert visible(out) == ["notes.txt"] and (out / "notes.txt").read_text() == "keep"


@pytest.mark.parametrize("argv", [
    ["run", "setpoint-step", "--out", ""],
    ["simulate", "--out", ""],
    ["identify", "--out", ""],
])
def test_an_empty_out_is_refused(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert "give a folder name" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_the_folder_is_checked_before_the_work(tmp_path, capsys, monkeypatch):
    from pwmctl.identify import pipeline

    def never(*args, **kwargs):
        raise AssertionError("the identification ran although its output folder could not take its files")

    monkeypatch.setattr(pipeline, "identify", never)
    (tmp_path / "a_file").write_text("")
    assert main(["identify", "--out", str(tmp_path / "a_file")]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    assert main(["identify", "--out", str(tmp_path / "a_file" / "model")]) == 2  # cannot be created there
    assert "cannot create the output folder" in capsys.readouterr().err


def test_check_output_folder_accepts_new_empty_and_own_folders(tmp_path):
    assert check_output_folder(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    (tmp_path / "empty").mkdir()
    check_output_folder(tmp_path / "empty")
    write_outputs(tmp_path / "ours", writers("A", ["a.csv"]))
    check_output_folder(tmp_path / "ours")


def test_report_refuses_to_write_over_the_run_it_reads(tmp_path, capsys):
    run = tmp_path / "run"
    write_outputs(run, writers("A", ["timeseries.csv"]))
    assert main(["report", "--model", "m.json", "--controller", "c.json", "--run", str(run), "--out", str(run)]) == 2
    assert "is the --run folder" in capsys.readouterr().err
    assert visible(run) == ["timeseries.csv"]


def test_a_link_to_a_folder_is_written_through(tmp_path):
    real = tmp_path / "real"
    write_outputs(real, writers("A", ["a.csv"]))
    link = tmp_path / "link"
    link.symlink_to(real, target_is_directory=True)
    write_outputs(link, writers("B", ["b.csv"]))
    assert link.is_symlink() and visible(link) == ["b.csv"] and visible(real) == ["b.csv"]


def test_a_full_disk_names_the_file_and_leaves_nothing(tmp_path):
    import errno

    def full(path):
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OutputFolderError, match=r"out/metrics.json: cannot write it \(No space left on device\)"):
        write_outputs(tmp_path / "out", {"report.html": writers("A", ["report.html"])["report.html"],
                                         "metrics.json": full})
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.*.partial"))
