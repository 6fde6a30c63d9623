"""Writing result files all-or-nothing: every file goes to a temporary name first and is renamed at the end."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np


def write_outputs(directory: str | Path, writers: Mapping[str, Callable[[str], None]]) -> list[Path]:
    """Write each file of ``writers`` into ``directory``; on any failure, leave none of them behind.

    Parameters
    ----------
    directory
        Output folder; created if missing.
    writers
        ``{file name: function(path)}``; each function writes its file at the path it is given.

    Returns
    -------
    list of Path
        The files written.

    """
    out = Path(directory)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {str(out)!r} exists and is not a directory")
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"cannot create the output folder {str(out)!r} ({exc.strerror or exc})") from None
    staged: list[tuple[Path, Path]] = []
    try:
        for name, write in writers.items():
            final = out / name
            temp = out / f".{name}.partial"
            staged.append((temp, final))
            write(str(temp))
        for temp, final in staged:
            os.replace(temp, final)
    except BaseException:
        for temp, _ in staged:
            temp.unlink(missing_ok=True)
        if created and not any(out.iterdir()):
            out.rmdir()
        raise
    return [final for _, final in staged]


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


def write_columns_csv(path: str | Path, columns: Mapping[str, Any]) -> None:
    """Write equal-length columns as CSV, the column names as the header, values with 10 significant digits."""
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(list(columns))
        for row in zip(*columns.values()):
            writer.writerow([f"{v:.10g}" for v in row])
