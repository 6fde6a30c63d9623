"""Writing result files as sets (all or nothing, never mixed with another run's), and reading JSON files back."""

from __future__ import annotations

import contextlib
import csv
import math
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.params import BAR, LPM, MM, RPM

#: The file in every output folder that names its set: which command wrote which files. A folder holds one
#: command's complete set; the next write replaces exactly the files it names, never anything else.
MANIFEST = ".pwmctl-outputs.json"


class OutputFolderError(OSError):
    """An output folder that cannot take a set of outputs: the message names it and says why."""


def _owner_alive(name: str) -> bool:
    """Whether the process whose pid is in a staging name (``.OUT.PID.xxxx.partial``) is still running."""
    parts = name.split(".")
    try:
        pid = int(parts[-3])
    except (IndexError, ValueError):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _own_files(out: Path) -> set[str] | None:
    """Return the names of an earlier pwmctl set in ``out`` (its manifest's), or None where it holds others too."""
    import json

    names = {p.name for p in out.iterdir()}
    ours: set[str] = set()
    if MANIFEST in names:
        try:
            ours = set(json.loads((out / MANIFEST).read_text())["files"]) | {MANIFEST}
        except (OSError, ValueError, KeyError, TypeError):
            return None
    leftovers = {n for n in names if n.startswith(".") and n.endswith(".partial")}  # an older pwmctl's staging
    return names if names <= ours | leftovers else None


def _shortened(text: str) -> str:
    return repr(text if len(text) <= 80 else text[:60] + "..." + text[-17:])


def path_problem(path: str | Path, *, room: int = 0) -> str | None:
    """Say why ``path`` is not one this filesystem can hold (with ``room`` bytes to spare in its last name), or None."""
    text = os.fspath(path)
    if not isinstance(text, str):
        text = os.fsdecode(text)
    if "\0" in text:
        return "a path cannot hold a NUL character"
    try:
        raw = os.fsencode(text)
    except UnicodeError:
        return f"holds characters this filesystem's names cannot encode ({sys.getfilesystemencoding()})"
    name_max, path_max = 255, 4096
    with contextlib.suppress(OSError, ValueError, AttributeError):
        name_max = os.pathconf("/", "PC_NAME_MAX")
        path_max = os.pathconf("/", "PC_PATH_MAX")
    parts = raw.rstrip(b"/").split(b"/")
    longest = max((len(part) for part in parts), default=0)
    if longest > name_max:
        return f"a name in it is {longest} bytes long; this filesystem allows at most {name_max}"
    if room and parts and len(parts[-1]) > name_max - room:
        return (f"its last name is {len(parts[-1])} bytes long; an output folder's may be at most {name_max - room} "
                f"(its staging folder beside it adds {room})")
    if len(raw) + room >= path_max:
        return f"is {len(raw)} bytes long; this filesystem allows paths of fewer than {path_max - room} here"
    return None


#: Bytes a staging name adds to an output folder's name (``.NAME.PID.XXXXXXXX.partial``, ``.replaced.partial``).
STAGING_ROOM = 40


def check_path(path: str | Path, what: str, *, room: int = 0) -> Path:
    """Check that ``path`` is one this filesystem can hold, before it is used; return it as a Path.

    The one check of every path a user gives (a flag, a scenario's ``model.file``): a NUL byte, a name that
    cannot be encoded, a component longer than the filesystem's NAME_MAX or a path longer than its PATH_MAX
    are refused in one line naming ``what`` (``--out``, ``model.file``).

    Raises
    ------
    OutputFolderError
        Naming ``what``, the path (shortened) and why.

    """
    text = os.fspath(path)
    if not isinstance(text, str):
        text = os.fsdecode(text)
    why = path_problem(text, room=room)
    if why is not None:
        raise OutputFolderError(f"{what} {_shortened(text)}: {why}")
    return Path(text)


def _probe_writable(folder: Path, name: str) -> str | None:
    """Create and remove a folder in ``folder``: return why that failed, or None (access() misses /proc, FUSE).

    The probe is named as a staging folder of ``name`` (``.NAME.PID.probe.partial``): if this process dies before
    it is removed, the next write beside it removes it, as it does a dead writer's staging.
    """
    probe = folder / f".{name}.{os.getpid()}.probe.partial"
    try:
        probe.mkdir()
    except FileExistsError:
        pass
    except OSError as exc:
        return exc.strerror or str(exc)
    try:
        probe.rmdir()
    except OSError:
        pass  # removed by the next write beside it
    return None


def check_output_folder(directory: str | Path, *, option: str = "--out") -> Path:
    """Check, before any work, that ``directory`` can take a set of outputs; return it as a Path.

    It must be a non-empty path; if it exists it must be a folder that is empty or holds only an earlier pwmctl
    set (named by its manifest), which the new set will replace; where it does not exist, its nearest existing
    parent must be a writable folder.
    """
    text = str(directory)
    if not text.strip():
        raise OutputFolderError(f"{option} {text!r}: give a folder name (an empty name would write into the "
                                "current folder)")
    out = check_path(directory, option, room=STAGING_ROOM)
    if out.exists():
        if not out.is_dir():
            raise OutputFolderError(f"{option} {text!r} exists and is not a directory")
        if _own_files(out) is None:
            foreign = sorted(p.name for p in out.iterdir())[:5]
            raise OutputFolderError(f"{option} {text!r} holds files that no pwmctl command wrote there "
                                    f"({', '.join(foreign)}{', ...' if len(foreign) == 5 else ''}): give a new or "
                                    "empty folder (a folder of outputs holds one command's set, and nothing else)")
        why = _probe_writable(out.resolve().parent, out.name) if os.access(out, os.W_OK | os.X_OK) else "not writable"
        if why:
            raise OutputFolderError(f"{option} {text!r}: the folder (or the one it is in) is not writable ({why})")
        return out
    ancestor = out.resolve().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    why = _probe_writable(ancestor, out.name) if ancestor.is_dir() else "not a folder"
    if why:
        raise OutputFolderError(f"{option} {text!r}: cannot create the output folder: {str(ancestor)!r} is not a "
                                f"writable folder ({why})")
    return out


@contextlib.contextmanager
def _publishing(parent: Path, name: str) -> Any:
    """Hold the output folder's lock while a set is published into it (two writers publish one after the other)."""
    import fcntl

    with open(parent / f".{name}.lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def write_outputs(directory: str | Path, writers: Mapping[str, Callable[[str], None]],
                  command: str = "") -> list[Path]:
    """Write the files of ``writers`` as one set in ``directory``: all of them or none, never mixed with another's.

    The files are written into a private staging folder beside ``directory`` and published together: the staging
    folder takes the place of ``directory`` (a rename) under a lock, so that a reader, another run writing to the
    same folder, or a kill at any moment sees an earlier complete set, this complete set, or no folder, and never
    a mixture. A folder that holds only an earlier pwmctl set is replaced by the new set; one that holds anything
    else is refused (:func:`check_output_folder`). Staging folders left by a killed process are removed on the next
    write beside them, by any command.

    Parameters
    ----------
    directory
        Output folder; created if missing.
    writers
        ``{file name: function(path)}``; each function writes its file at the path it is given.
    command
        What wrote the set, for its manifest (``MANIFEST``).

    Returns
    -------
    list of Path
        The files written.

    """
    import json
    import shutil
    import tempfile
    import time

    out = check_output_folder(directory)
    if out.is_symlink():  # publish into the folder the link names; the link stays as it is
        out = Path(os.path.realpath(out))
    parent = out.resolve().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputFolderError(f"cannot create the output folder {str(out)!r} ({exc.strerror or exc})") from None
    for stale in parent.glob(f".{out.name}.*.partial"):  # a killed writer's staging, or its replaced set
        if not _owner_alive(stale.name):
            shutil.rmtree(stale, ignore_errors=True)
    if out.is_dir():
        for stale in out.glob(".*.partial"):  # what an older pwmctl left inside the folder itself
            if stale.is_dir() and not stale.is_symlink():
                shutil.rmtree(stale, ignore_errors=True)
            else:
                stale.unlink(missing_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.{os.getpid()}.", suffix=".partial", dir=parent))
    try:
        for name, write in writers.items():
            if not name or "/" in name or name.startswith(".") or name == MANIFEST:
                raise ValueError(f"output file name {name!r}: must be a plain, visible file name")
            try:
                write(str(stage / name))
            except OSError as exc:  # a full disk, a quota: name the file the user asked for, not the staging
                raise OutputFolderError(f"{out / name}: cannot write it ({exc.strerror or exc})") from None
        manifest = {"files": sorted(writers), "command": command, "pid": os.getpid(),
                    "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        (stage / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        with _publishing(parent, out.name):
            if out.exists():
                if not out.is_dir() or _own_files(out) is None:  # changed since the check: someone else's now
                    check_output_folder(out)
                old = parent / f".{out.name}.{os.getpid()}.replaced.partial"
                os.rename(out, old)
                os.rename(stage, out)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return [out / name for name in writers]


def json_ready(obj: Any) -> Any:
    """Return ``obj`` as JSON-ready data, recursively through dicts, lists and tuples.

    Numpy scalars become Python numbers, NaN and infinities None (null), paths and mapping keys text.
    """
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def readable(obj: Any) -> Any:
    """Return ``obj`` as :func:`json_ready` does, with each float as a person writes it.

    That is 15 significant digits (``50`` rather than ``49.99999999999999``, the last bits of a unit conversion)
    and no ``-0``.

    For reports of results (metrics, summaries, tables). Never for files a program reads back to the bit: a
    controller or a model file keeps every digit.
    """
    obj = json_ready(obj)
    if isinstance(obj, dict):
        return {k: readable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [readable(v) for v in obj]
    if isinstance(obj, float):
        return float(f"{obj:.15g}") + 0.0  # + 0.0 turns -0.0 into 0.0
    return obj


#: The record format: what a rig's logger writes (``pwmctl simulate --command`` writes ``measured.csv`` in it,
#: :mod:`pwmctl.rig.replay`) and identification reads (:mod:`pwmctl.identify.record`): each column's SI scale and
#: meaning. An empty field is a missing sample.
RECORD_COLUMNS: dict[str, tuple[float, str]] = {
    "time_s": (1.0, "sample time [s]"),
    "sleeve_command_mm": (MM, "sleeve position command [mm]"),
    "load_flow_measured_lpm": (LPM, "turbine meter's load flow [L/min]"),
    "pump_pressure_measured_bar": (BAR, "pump-pressure transducer's reading [bar]"),
    "valve_speed_rpm": (RPM, "valve shaft speed [rpm]"),
}


def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as JSON, its floats as :func:`readable` gives them (a summary, a plan)."""
    import json

    with open(path, "w") as fh:
        json.dump(readable(data), fh, indent=2, allow_nan=False)


def read_csv_table(path: str | Path, error: type[Exception], *, not_text: str = ""
                   ) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """Read a CSV a user gives: return its header (names stripped) and each row's fields with its line number.

    Blank lines and ``#`` comments are skipped and a byte-order mark is read past (a spreadsheet's CSV starts
    with one); line numbers are the file's own. An empty file gives no header and no rows. ``error`` is raised,
    naming the file, for one that cannot be read, is not UTF-8 (``not_text`` is added to say what it should be)
    or has a row whose fields are not the header's in number.
    """
    file = str(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            lines = [(i + 1, line) for i, line in enumerate(fh.read().splitlines())
                     if line.strip() and not line.lstrip().startswith("#")]
    except UnicodeDecodeError as e:
        raise error(f"{file}: not UTF-8 text ({e.reason}){not_text}") from None
    except OSError as e:
        raise error(f"{file}: cannot read it ({e.strerror or e})") from None
    if not lines:
        return [], []
    rows = list(csv.reader([text for _, text in lines]))
    header = [h.strip() for h in rows[0]]
    body = []
    for (line_no, _), fields in zip(lines[1:], rows[1:], strict=True):
        if len(fields) != len(header):
            raise error(f"{file}: line {line_no} has {len(fields)} fields; the header has {len(header)}")
        body.append((line_no, fields))
    return header, body


def write_columns_csv(path: str | Path, columns: Mapping[str, Any], *, exact: bool = False,
                      empty_nan: bool = False) -> None:
    """Write equal-length columns as CSV, the column names as the header, values with 10 significant digits.

    ``exact``: each value as its shortest exact repr (a file read back gives the same doubles). ``empty_nan``: NaN
    as an empty field (the record format's missing sample), not ``nan``.
    """

    def text(v: Any) -> str:
        v = float(v)
        if empty_nan and math.isnan(v):
            return ""
        return repr(v) if exact else f"{v:.10g}"

    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(list(columns))
        for row in zip(*columns.values()):
            writer.writerow([text(v) for v in row])


def read_json(path: str | Path, what: str) -> Any:
    """Read a JSON file that a user gives (a controller, a model); every problem is one ParameterError naming it.

    The one JSON reader of the package: unreadable, not UTF-8, not JSON, or nested deeper than Python's parser
    recurses (a crafted file of 100000 brackets) are all refused the same way.
    """
    import json

    from pwmctl.params import ParameterError

    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except RecursionError:
        raise ParameterError(f"{path}: cannot read a {what} (nested too deeply to be one)") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ParameterError(f"{path}: cannot read a {what} ({exc})") from None
