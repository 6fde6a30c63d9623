"""casadi functions compiled to machine code once per machine, and loaded from a cache after that.

casadi evaluates an SX function in its virtual machine, about 15 ns an instruction; the same function generated
as C (casadi's code generator) and compiled with ``-O2`` runs several times faster. An NMPC step spends its time
there, so :func:`compiled` generates the C, compiles it into a shared library named by the SHA-256 of its source
and loads it with ``casadi.external``. A second process finds the library and only loads it.

The cache is ``$PWMCTL_CACHE_DIR`` or ``~/.cache/pwmctl/casadi``. A library is compiled into a temporary name
and renamed into place, so two processes compiling the same function at once, or one killed while compiling,
never leave a half-written library under the final name; a library that does not load (another machine's, on a
shared home) is compiled again. A compile killed outright leaves its temporary ``.gen-*`` folder behind (only disk).
Without a C compiler (``$CC``, else ``cc``), or when
compiling fails, the function is used as it is, in the virtual machine: slower, the same numbers.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

#: Set to "0" to never compile (the virtual machine only).
ENVIRONMENT_SWITCH = "PWMCTL_COMPILE"


def cache_dir() -> Path:
    """Return the folder the compiled libraries are kept in."""
    given = os.environ.get("PWMCTL_CACHE_DIR")
    return Path(given) if given else Path.home() / ".cache" / "pwmctl" / "casadi"


def _compiler() -> str | None:
    cc = os.environ.get("CC", "cc")
    return shutil.which(cc)


def compiled(function: ca.Function) -> ca.Function:
    """Return ``function`` compiled (from the cache, or compiled now); the function itself where that fails."""
    if os.environ.get(ENVIRONMENT_SWITCH, "1") == "0":
        return function
    cc = _compiler()
    if cc is None:
        return function
    name = function.name()
    try:
        folder = cache_dir()
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder, prefix=".gen-") as work:
            generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            generator.add(function)
            source = Path(generator.generate(work + os.sep))  # into the temporary folder, no chdir
            # The library depends on the source, casadi, the compiler and the machine: a shared home folder
            # may hold another machine's libraries.
            key = b"|".join([source.read_bytes(), ca.__version__.encode(), cc.encode(),
                             platform.machine().encode(), platform.system().encode()])
            library = folder / f"{name}-{hashlib.sha256(key).hexdigest()[:24]}.so"
            for attempt in range(2):
                if not library.exists() or attempt == 1:
                    partial = Path(work) / f"{name}-{attempt}.so"
                    subprocess.run([cc, "-O2", "-fPIC", "-shared", str(source), "-o", str(partial), "-lm"],
                                   check=True, capture_output=True, timeout=300)
                    os.replace(partial, library)  # atomic: a library under its final name is always whole
                try:
                    return ca.external(name, str(library))
                except RuntimeError:
                    if attempt == 1:
                        raise  # a library it has just compiled does not load: use the function as it is
    except (OSError, subprocess.SubprocessError, RuntimeError):
        return function


class Buffered:
    """A casadi function called through its :meth:`casadi.Function.buffer`: dense inputs and outputs in numpy arrays.

    A plain call converts every argument and result (about 70 us for the NMPC's functions, more than some of them
    take to run); the buffer binds fixed arrays once, and a call is a copy in, a trigger and a copy out (about
    1 us). The outputs are returned as fresh arrays of the function's shapes; the numbers are the plain call's.
    """

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self._inputs = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self._outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        sparse = [f"input {i}" for i in range(function.n_in()) if function.nnz_in(i) != function.numel_in(i)]
        sparse += [f"output {i}" for i in range(function.n_out()) if function.nnz_out(i) != function.numel_out(i)]
        if sparse:
            raise ValueError(f"{function.name()}: {', '.join(sparse)} sparse; Buffered needs dense arguments")
        self._shapes = [(function.size1_out(i), function.size2_out(i)) for i in range(function.n_out())]
        self._buffer, self._trigger = function.buffer()
        for i, array in enumerate(self._inputs):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate(self._outputs):
            self._buffer.set_res(i, memoryview(array))

    def __call__(self, *args: object) -> np.ndarray | tuple[np.ndarray, ...]:
        """Evaluate at ``args`` (numbers or arrays of the inputs' shapes); return the outputs as 2-D arrays.

        One output is returned alone, as casadi does.
        """
        for array, value in zip(self._inputs, args):
            array[:] = np.ravel(np.asarray(value, dtype=float), order="F")
        self._trigger()
        out = tuple(o.reshape(cols, rows).T.copy() for o, (rows, cols) in zip(self._outputs, self._shapes))
        return out[0] if len(out) == 1 else out


def buffered(function: ca.Function) -> Buffered | ca.Function:
    """Return ``function`` behind a :class:`Buffered` call; the function itself where casadi has no buffer."""
    if not hasattr(function, "buffer"):
        return function
    try:
        return Buffered(function)
    except (ValueError, RuntimeError, TypeError):
        return function
