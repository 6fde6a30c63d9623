"""FMI 2.0 co-simulation FMU of a C export: the controller as a block a simulation tool can run.

:func:`build_fmu` zips ``modelDescription.xml``, the sources (``pwmctl_ctrl.c``/``.h`` and the wrapper
``pwmctl_fmu.c``, plain C99) and ``binaries/<platform>/<modelIdentifier>.so``, compiled at build time with gcc
against the FMI 2.0 headers FMPy ships (``fmpy/c-code``; they are not copied into the FMU).

Variables (value references; the Real and the Integer ones do not overlap):

* Real inputs ``0 .. N_IN-1``: the step's ``in[]``, named after :attr:`CExport.inputs` (start 0);
* Real outputs ``N_IN .. N_IN+N_OUT-1``: the step's ``out[]``, named after :attr:`CExport.outputs`;
* Integer output ``N_IN+N_OUT``: ``status``, the bits the last step returned (:data:`controllers.base.STATUS_BITS`).

The outputs are ``discrete`` (they change only inside ``fmi2DoStep``) and have no direct feedthrough
(``dependencies=""``): setting an input never changes an output at the same communication point, so the FMU in a
loop with a plant makes no algebraic loop. They start (``initial="exact"``) at ``initial_outputs``: the outputs the
block holds at its exported state (:func:`operating_outputs`: a controller's last command, an estimator's flow), or
0 if none is given, and ``status`` at 0.

Timing. The controller is a sampled block of period ``Ts = PWMCTL_CTRL_SAMPLE_TIME``. Its sample instants are
``t_k = t_start + k Ts``, ``k = 1, 2, ...`` (``t_start`` from ``fmi2SetupExperiment``); ``t_start`` itself is the
operating point, where no step runs. ``fmi2DoStep(c, h)`` runs one controller step for each ``t_k`` in ``(c, c + h]``,
in order, each on the inputs as they were set before that ``fmi2DoStep`` (held over the interval); the outputs then
hold the last step's results until the next step. So:

* with ``h = Ts`` (the normal use, ``DefaultExperiment/stepSize``) each ``fmi2DoStep`` runs exactly one step, at its
  end: the inputs set at ``t_{k-1}`` give the outputs read at ``t_k``. To replay a pwmctl run, whose step ``k``
  reads the samples taken at ``t_k``, set sample ``k``'s inputs at ``t_{k-1}`` (as the tests do); in a
  co-simulation with a plant, the plant's output at ``t_{k-1}`` drives the command read at ``t_k``, one sample
  more delay than pwmctl's own loop (the price of no direct feedthrough);
* with ``h < Ts`` some ``fmi2DoStep`` calls run no step and the outputs are held (``h = Ts/2``: one step every
  second call, on the inputs set at the half-sample point before it);
* with ``h > Ts`` one call runs several steps on the same inputs, at most ``PWMCTL_FMU_MAX_STEPS_PER_CALL``
  (100,000; a ``-D`` at build time changes it): a longer step runs that many and returns ``fmi2Discard``, and
  ``fmi2GetRealStatus(fmi2LastSuccessfulTime)`` gives the last sample reached, from which a master may go on.

The sample count is an integer and ``t_k`` is compared with ``c + h`` to within ``tol = 1e-3 min(h, Ts)`` (plus
a few ulps of the time): a ``fmi2DoStep`` runs the samples with ``t_k`` in ``(c + tol, c + h + tol]``, so
floating-point communication points neither skip nor repeat a step (one that ends within ``tol`` before an
instant runs it there, at most a thousandth of a step early). ``c`` must continue from the
last communication point (within that tolerance) and ``c + h`` must not pass the stop time. Non-finite inputs
go to the step as they are: a NaN is a missing sample, which the step handles.

The instance lives in memory from the callbacks' ``allocateMemory`` (the step itself never allocates) and goes back
through ``freeMemory``. Arguments are checked (null pointers, unknown value references, setting an output, calls
out of order): the call returns ``fmi2Error`` with a message to the logger and changes nothing. Errors are logged
always; ``fmi2SetDebugLogging`` switches ``logEvents`` (one message per controller step). ``fmi2Reset`` puts the
state back at the exported operating point (``pwmctl_ctrl_init``). The state is plain data, so ``fmi2Get/SetFMUstate``
and (de)serialization are provided (the serialized state is for this FMU on this platform: it starts with the GUID).
A state given to ``fmi2SetFMUstate`` or ``fmi2DeSerializeFMUstate`` is checked before it is taken: its mode, times and
step count, finite outputs and the controller's own check (``pwmctl_ctrl_valid``); one this FMU cannot be in is
refused with ``fmi2Error``.
Input derivatives, output derivatives, directional derivatives and asynchronous steps are not: those calls
return ``fmi2Error``.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import uuid
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Sequence
from importlib.util import find_spec
from pathlib import Path
from typing import Any

from controllers.base import STATUS_BITS

from .c import CExport, ExportError
from .fmu_common import co_simulation_root, with_shared_functions
from .harness import STRICT_FLAGS

#: The headers :func:`build_fmu` compiles against, from FMPy's ``c-code`` folder.
FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
#: gcc flags of the shared library: the strict set of the C export, position independent, and only the fmi2*
#: functions exported (the controller's own functions stay hidden, so two FMUs in one process never mix).
SHARED_FLAGS = (*STRICT_FLAGS, "-fPIC", "-shared", "-fvisibility=hidden")
#: The base-unit exponents of the units the exports use (FMI 2.0 ``BaseUnit``).
BASE_UNITS: dict[str, dict[str, int]] = {
    "m": {"m": 1},
    "m3/s": {"m": 3, "s": -1},
    "Pa": {"kg": 1, "m": -1, "s": -2},
    "s": {"s": 1},
    "m/s": {"m": 1, "s": -1},
}
_FIXED_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # a fixed time stamp: the same controller gives the same .fmu bytes


class FmuError(ExportError):
    """The FMU cannot be built (FMPy's headers or gcc missing, gcc failed); the message says what to do."""


def fmi_headers(purpose: str = "--target fmu") -> Path:
    """Return FMPy's folder of FMI 2.0 headers (``fmpy/c-code``), or raise :class:`FmuError` naming ``purpose``."""
    spec = find_spec("fmpy")
    if spec is None or spec.origin is None:
        raise FmuError(f"{purpose} needs FMPy's FMI headers: pip install 'pwmctl[fmu]' (fmpy is not installed)")
    folder = Path(spec.origin).parent / "c-code"
    missing = [name for name in FMI_HEADERS if not (folder / name).is_file()]
    if missing:
        raise FmuError(f"{purpose} needs FMPy's FMI headers: {', '.join(missing)} not found in {folder}; "
                       "pip install 'pwmctl[fmu]'")
    return folder


def fmu_compiler(purpose: str = "--target fmu") -> str:
    """Return the path of gcc, which builds an FMU's binary, or raise :class:`FmuError` naming ``purpose``."""
    gcc = shutil.which("gcc")
    if gcc is None:
        raise FmuError(f"{purpose} compiles the FMU's binary with gcc, which was not found on PATH")
    return gcc


def host_platform() -> tuple[str, str]:
    """Return the FMU binaries folder and library suffix of this machine, as FMPy names them (``linux64``)."""
    if not sys.platform.startswith("linux"):
        raise FmuError(f"--target fmu builds Linux binaries only (this is {sys.platform})")
    try:
        import fmpy
    except Exception as exc:  # fmpy refuses some machines at import
        raise FmuError(f"--target fmu needs FMPy, which failed to import: {exc}") from None
    return str(fmpy.platform), str(fmpy.sharedLibraryExtension)


def operating_outputs(block: Any) -> tuple[float, ...]:
    """Return the output a block holds at its current state: a controller's last command, an estimator's flow."""
    if block.kind == "kalman":
        return (float(block.flow_estimate()),)
    name = {"mpc": "u_prev", "nmpc": "last_command"}.get(block.kind, "command")
    if name not in block.state_names:
        raise FmuError(f"a {block.kind!r} block has no {name!r} state to start the outputs from")
    return (float(block.state[block.state_names.index(name)]),)


def _initial(export: CExport, initial_outputs: Sequence[float] | None) -> tuple[float, ...]:
    if initial_outputs is None:
        return (0.0,) * len(export.outputs)
    values = tuple(float(v) for v in initial_outputs)
    if len(values) != len(export.outputs) or not all(math.isfinite(v) for v in values):
        raise FmuError(f"initial_outputs = {list(values)!r}: need {len(export.outputs)} finite value(s), "
                       f"one per output ({', '.join(s.name for s in export.outputs)})")
    return values


def model_description(export: CExport, model_name: str, guid: str, initial: Sequence[float]) -> str:
    """Return ``modelDescription.xml`` of the FMU (see the module docstring for the variables)."""
    root = co_simulation_root(model_name, guid, f"pwmctl {export.kind} block sampled every {export.sample_time!r} s"
                              + (f" ({export.solver})" if export.solver else ""), ("pwmctl_fmu.c", "pwmctl_ctrl.c"))
    units = ET.SubElement(root, "UnitDefinitions")
    for unit in dict.fromkeys(s.unit for s in (*export.inputs, *export.outputs)):
        element = ET.SubElement(units, "Unit", {"name": unit})
        if unit in BASE_UNITS:
            ET.SubElement(element, "BaseUnit", {k: str(v) for k, v in BASE_UNITS[unit].items()})
    cats = ET.SubElement(root, "LogCategories")
    for name, text in (("logEvents", "one message per controller step (off by default)"),
                       ("logStatusDiscard", "calls that returned fmi2Discard (always logged)"),
                       ("logStatusError", "calls that returned fmi2Error (always logged)")):
        ET.SubElement(cats, "Category", {"name": name, "description": text})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0.0", "stepSize": repr(float(export.sample_time))})
    variables = ET.SubElement(root, "ModelVariables")
    n_in, n_out = len(export.inputs), len(export.outputs)
    for vr, s in enumerate(export.inputs):
        v = ET.SubElement(variables, "ScalarVariable", {"name": s.name, "valueReference": str(vr),
                                                         "description": s.description, "causality": "input",
                                                         "variability": "continuous"})
        ET.SubElement(v, "Real", {"unit": s.unit, "start": "0.0"})
    for j, s in enumerate(export.outputs):
        v = ET.SubElement(variables, "ScalarVariable", {"name": s.name, "valueReference": str(n_in + j),
                                                         "description": s.description, "causality": "output",
                                                         "variability": "discrete", "initial": "exact"})
        ET.SubElement(v, "Real", {"unit": s.unit, "start": repr(float(initial[j]))})
    bits = ", ".join(f"{bit} {name}" for name, bit in STATUS_BITS.items())
    v = ET.SubElement(variables, "ScalarVariable", {
        "name": "status", "valueReference": str(n_in + n_out), "description": f"status bits of the last step "
        f"({bits}); 0 = OK", "causality": "output", "variability": "discrete", "initial": "exact"})
    ET.SubElement(v, "Integer", {"start": "0"})
    outputs = ET.SubElement(ET.SubElement(root, "ModelStructure"), "Outputs")
    for index in range(n_in + 1, n_in + n_out + 2):  # 1-based positions in ModelVariables; no direct feedthrough
        ET.SubElement(outputs, "Unknown", {"index": str(index), "dependencies": ""})
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def wrapper_source(export: CExport, guid: str, initial: Sequence[float]) -> str:
    """Return ``pwmctl_fmu.c``, the FMI 2.0 co-simulation functions around ``pwmctl_ctrl_step``."""
    return (with_shared_functions(_WRAPPER).replace("@GUID@", guid)
            .replace("@KIND@", export.kind)
            .replace("@INITIAL@", ", ".join(float(v).hex() for v in initial)))


def build_fmu(export: CExport, path: str | Path, *, model_name: str = "pwmctl_ctrl",
              initial_outputs: Sequence[float] | None = None) -> Path:
    """Build the FMI 2.0 co-simulation FMU of ``export`` at ``path``, all or nothing; return the path.

    Parameters
    ----------
    export
        The C export (:func:`pwmctl.export.c.generate_c`).
    path
        The ``.fmu`` file to write; replaced only once the FMU is complete.
    model_name
        Model name and ``modelIdentifier`` (a C identifier): the library is ``binaries/<platform>/<name>.so``.
    initial_outputs
        The outputs before the first step, one per output (:func:`operating_outputs` of the block); default 0.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    FmuError
        FMPy's headers or gcc are missing, gcc failed (its messages follow), or an argument is invalid.

    """
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", model_name):
        raise FmuError(f"model_name = {model_name!r}: must be a C identifier (it names the FMU's functions' library)")
    missing = {"pwmctl_ctrl.c", "pwmctl_ctrl.h"} - set(export.files)
    if missing:
        raise FmuError(f"the export has no {', '.join(sorted(missing))}")
    initial = _initial(export, initial_outputs)
    draft = {"modelDescription.xml": model_description(export, model_name, "@GUID@", initial),
             "sources/pwmctl_fmu.c": wrapper_source(export, "@GUID@", initial),
             **{f"sources/{name}": text for name, text in sorted(export.files.items())}}
    return package_fmu(draft, path, model_name=model_name, compile_sources=("pwmctl_fmu.c", "pwmctl_ctrl.c"))


def package_fmu(draft: dict[str, str], path: str | Path, *, model_name: str, compile_sources: Sequence[str],
                flags: Sequence[str] = ()) -> Path:
    """Give ``draft`` its GUID, compile its sources into the FMU's binary and zip it all at ``path``; return it.

    Parameters
    ----------
    draft
        ``{member name: text}``: ``modelDescription.xml`` and ``sources/*``, with ``@GUID@`` where the GUID goes.
    path
        The ``.fmu`` file to write; replaced only once the FMU is complete.
    model_name
        The ``modelIdentifier``: the library is ``binaries/<platform>/<model_name>.so``.
    compile_sources
        The ``sources/`` files gcc compiles (:data:`SHARED_FLAGS`, then ``flags``).
    flags
        More gcc flags.

    Raises
    ------
    FmuError
        FMPy's headers or gcc are missing, or gcc failed (its messages follow).

    """
    headers = fmi_headers()
    platform, suffix = host_platform()
    gcc = fmu_compiler()
    # The GUID: a name-based UUID of everything the FMU is made of, with the GUID itself left out.
    guid = "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, "pwmctl-fmu:" + "\0".join(
        f"{name}\0{text}" for name, text in draft.items()))) + "}"
    texts = {name: text.replace("@GUID@", guid) for name, text in draft.items()}
    path = Path(path)
    with tempfile.TemporaryDirectory(prefix="pwmctl-fmu-") as tmp:
        src = Path(tmp) / "sources"
        src.mkdir()
        for name, text in texts.items():
            if name.startswith("sources/"):
                (Path(tmp) / name).write_text(text)
        library = Path(tmp) / "binaries" / platform / f"{model_name}{suffix}"
        library.parent.mkdir(parents=True)
        cmd = [gcc, *SHARED_FLAGS, *flags, f"-I{headers}", f"-I{src}", "-o", str(library),
               *(str(src / name) for name in compile_sources), "-lm"]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0:
            raise FmuError(f"gcc failed to build {library.name} ({' '.join(cmd)}):\n{run.stderr.strip()}")
        members = {**texts, f"binaries/{platform}/{library.name}": library.read_bytes()}
        staged = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with zipfile.ZipFile(staged, "w", zipfile.ZIP_DEFLATED) as zf:
                for name, data in members.items():
                    info = zipfile.ZipInfo(name, date_time=_FIXED_ZIP_DATE)
                    info.compress_type = zipfile.ZIP_DEFLATED
                    info.external_attr = 0o644 << 16
                    zf.writestr(info, data)
            os.replace(staged, path)
        except BaseException:
            staged.unlink(missing_ok=True)
            raise
    return path


_WRAPPER = r'''/* pwmctl_fmu.c: FMI 2.0 co-simulation interface of a pwmctl @KIND@ block (generated). Plain C99.

   Value references: Real in[i] -> i, Real out[j] -> N_IN + j, Integer status -> N_IN + N_OUT.
   Timing: one pwmctl_ctrl_step at each sample instant t_k = t_start + k Ts (k >= 1) inside the interval
   (c, c + h] of fmi2DoStep(c, h), on the inputs set before that call; the outputs hold the last step's results.
   Build as a shared library against the FMI 2.0 headers, with the controller's own symbols hidden:
   gcc -std=c99 -Wall -Wextra -Werror -O2 -fPIC -shared -fvisibility=hidden -I<fmi2 headers>
       -o <modelIdentifier>.so pwmctl_fmu.c pwmctl_ctrl.c -lm */
#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"
#include "pwmctl_ctrl.h"

#define FMU_GUID "@GUID@"
#define N_IN PWMCTL_CTRL_N_IN
#define N_OUT PWMCTL_CTRL_N_OUT
#define VR_STATUS (N_IN + N_OUT)
#define TS PWMCTL_CTRL_SAMPLE_TIME
#define STATE_HEADER (sizeof FMU_GUID - 1) /* a serialized state starts with the GUID */
/* The most controller steps one fmi2DoStep runs: a longer step returns fmi2Discard at the last sample it reached
   (fmi2GetRealStatus(fmi2LastSuccessfulTime) gives it), so that one call's work is bounded. Build with
   -DPWMCTL_FMU_MAX_STEPS_PER_CALL=N to change it. */
#ifndef PWMCTL_FMU_MAX_STEPS_PER_CALL
#define PWMCTL_FMU_MAX_STEPS_PER_CALL 100000
#endif
#if PWMCTL_FMU_MAX_STEPS_PER_CALL < 1
#error "PWMCTL_FMU_MAX_STEPS_PER_CALL must be a whole number >= 1"
#endif
#define MAX_STEPS_PER_CALL ((long long)(PWMCTL_FMU_MAX_STEPS_PER_CALL))

static const double initial_out[N_OUT] = {@INITIAL@};

enum { MODE_INSTANTIATED = 1, MODE_INITIALIZATION = 2, MODE_STEP = 4, MODE_TERMINATED = 8 };
#define MODE_ANY (MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP | MODE_TERMINATED)

/* Everything that evolves: what fmi2GetFMUstate copies. Plain data, no pointers. */
typedef struct {
    pwmctl_ctrl_state ctrl;
    double in[N_IN];
    double out[N_OUT];
    double t_start;   /* [s] */
    double time;      /* [s], the last communication point */
    double stop_time; /* [s], if stop_defined */
    long long steps;  /* controller steps run since t_start: the last one was at t_start + steps Ts */
    int status;       /* the bits the last step returned */
    int stop_defined;
    int mode;
} fmu_dynamic;

typedef struct {
    fmu_dynamic d;
    fmi2CallbackFunctions cb;
    char *name;
    int log_events;
} fmu_instance;

#if defined(__GNUC__)
#define PRINTF_LIKE(f, a) __attribute__((format(printf, f, a)))
#else
#define PRINTF_LIKE(f, a)
#endif

static void fmu_log(const fmu_instance *m, fmi2Status status, const char *category, const char *fmt, ...)
    PRINTF_LIKE(4, 5);
static fmi2Status fail(const fmu_instance *m, const char *fmt, ...) PRINTF_LIKE(2, 3);

static void fmu_log(const fmu_instance *m, fmi2Status status, const char *category, const char *fmt, ...)
{
    char text[600], safe[1200];
    size_t i, j = 0;
    va_list ap;
    if (m == NULL || m->cb.logger == NULL) {
        return;
    }
    va_start(ap, fmt);
    vsnprintf(text, sizeof text, fmt, ap);
    va_end(ap);
    for (i = 0; text[i] != '\0' && j + 2 < sizeof safe; i++) { /* the logger takes a format: keep '%' literal */
        if (text[i] == '%') {
            safe[j++] = '%';
        }
        safe[j++] = text[i];
    }
    safe[j] = '\0';
    m->cb.logger(m->cb.componentEnvironment, m->name, status, category, safe);
}

static fmi2Status fail(const fmu_instance *m, const char *fmt, ...)
{
    char text[600];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(text, sizeof text, fmt, ap);
    va_end(ap);
    fmu_log(m, fmi2Error, "logStatusError", "%s", text);
    return fmi2Error;
}

static const char *mode_name(int mode)
{
    switch (mode) {
    case MODE_INSTANTIATED: return "the instantiated state";
    case MODE_INITIALIZATION: return "initialization mode";
    case MODE_STEP: return "step mode";
    default: return "the terminated state";
    }
}

/* The instance, or NULL (with an error logged) if c is NULL or the call is not allowed in its mode. */
static fmu_instance *instance(fmi2Component c, const char *function, int modes)
{
    fmu_instance *m = (fmu_instance *)c;
    if (m == NULL) {
        return NULL;
    }
    if (!(m->d.mode & modes)) {
        fail(m, "%s: not allowed in %s", function, mode_name(m->d.mode));
        return NULL;
    }
    return m;
}

static void restart(fmu_instance *m)
{
    int i;
    memset(&m->d, 0, sizeof m->d);
    pwmctl_ctrl_init(&m->d.ctrl);
    for (i = 0; i < N_IN; i++) {
        m->d.in[i] = 0.0;
    }
    for (i = 0; i < N_OUT; i++) {
        m->d.out[i] = initial_out[i];
    }
    m->d.mode = MODE_INSTANTIATED;
}

/* The slack on sample instants: a thousandth of the communication step (or of Ts, if smaller), plus a few ulps
   of the times. A master that accumulates t += h drifts by about one ulp of t per step: after 3e6 steps of
   Ts that is 2e-4 Ts, which a slack of 1e-9 Ts had let drop a sample (after 23148 steps at t = 386 s). */
static double slack(const fmu_instance *m, double t, double h)
{
    return 1e-3 * (h < TS ? h : TS) + 64.0 * DBL_EPSILON * (fabs(m->d.t_start) + fabs(t));
}

/* The slack of a state's step count, in samples (its time may end a step within the slack of an instant). */
static double slack_steps(const fmu_dynamic *d)
{
    return 1e-3 + 64.0 * DBL_EPSILON * (fabs(d->t_start) + fabs(d->time)) / TS;
}

/* Why d is not a state this FMU can be in, or NULL: what fmi2SetFMUstate and fmi2DeSerializeFMUstate check
   before they take a state from outside (the controller's own check is pwmctl_ctrl_valid). */
static const char *invalid_state(const fmu_dynamic *d)
{
    double elapsed;
    int i;
    if (d->mode != MODE_INSTANTIATED && d->mode != MODE_INITIALIZATION && d->mode != MODE_STEP
        && d->mode != MODE_TERMINATED) {
        return "its mode is none of this FMU's";
    }
    if (!isfinite(d->t_start) || !isfinite(d->time) || d->time < d->t_start) {
        return "its times are not finite, or its time is before its start time";
    }
    if ((d->stop_defined != 0 && d->stop_defined != 1) || (d->stop_defined && !isfinite(d->stop_time))) {
        return "its stop time is not a finite time";
    }
    /* fmi2DoStep leaves steps = floor((time - t_start + tol) / TS), tol within slack_steps samples; a Discard
       leaves time = t_start + steps TS. So steps is within [elapsed - 1, elapsed + slack], elapsed in samples. */
    elapsed = (d->time - d->t_start) / TS;
    if (d->steps < 0 || (double)d->steps > elapsed + slack_steps(d)
        || (double)d->steps < elapsed - 1.0 - slack_steps(d)) {
        return "its step count does not match its times";
    }
    if (d->status < 0 || d->status > 0xffff) {
        return "its status is not one the step returns";
    }
    for (i = 0; i < N_OUT; i++) {
        if (!isfinite(d->out[i])) {
            return "an output is not finite";
        }
    }
    if (!pwmctl_ctrl_valid(&d->ctrl)) {
        return "the controller's state is not one it can be in (pwmctl_ctrl_valid: a value not finite, a command "
               "off the stroke, a counter or flag out of range)";
    }
    return NULL;
}

@COMMON_FUNCTIONS@

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    fmu_instance probe, *m;
    size_t length;
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL) {
        return NULL;
    }
    memset(&probe, 0, sizeof probe); /* to log before the instance exists */
    probe.cb = *functions;
    probe.name = (char *)(instanceName != NULL ? instanceName : "");
    if (functions->allocateMemory == NULL || functions->freeMemory == NULL) {
        fail(&probe, "fmi2Instantiate: the callbacks allocateMemory and freeMemory are required");
        return NULL;
    }
    if (instanceName == NULL || instanceName[0] == '\0') {
        fail(&probe, "fmi2Instantiate: instanceName is NULL or empty");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        fail(&probe, "fmi2Instantiate: this FMU is for co-simulation only (fmuType = %d)", (int)fmuType);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, FMU_GUID) != 0) {
        fail(&probe, "fmi2Instantiate: GUID %s does not match this FMU's %s", fmuGUID ? fmuGUID : "(NULL)",
             FMU_GUID);
        return NULL;
    }
    m = (fmu_instance *)functions->allocateMemory(1, sizeof *m);
    length = strlen(instanceName) + 1;
    if (m == NULL || (m->name = (char *)functions->allocateMemory(length, 1)) == NULL) {
        if (m != NULL) {
            functions->freeMemory(m);
        }
        fail(&probe, "fmi2Instantiate: out of memory");
        return NULL;
    }
    memcpy(m->name, instanceName, length);
    m->cb = *functions;
    m->log_events = loggingOn ? 1 : 0;
    restart(m);
    return m;
}

void fmi2FreeInstance(fmi2Component c)
{
    fmu_instance *m = (fmu_instance *)c;
    fmi2CallbackFreeMemory release;
    if (m == NULL) {
        return;
    }
    release = m->cb.freeMemory;
    release(m->name);
    release(m);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    fmu_instance *m = instance(c, "fmi2SetupExperiment", MODE_INSTANTIATED);
    (void)toleranceDefined; /* a sampled block: nothing to solve to a tolerance */
    (void)tolerance;
    if (m == NULL) {
        return fmi2Error;
    }
    if (!isfinite(startTime) || (stopTimeDefined && !(stopTime >= startTime))) {
        return fail(m, "fmi2SetupExperiment: startTime = %g, stopTime = %g: need a finite start before the stop",
                    startTime, stopTime);
    }
    m->d.t_start = startTime;
    m->d.time = startTime;
    m->d.stop_defined = stopTimeDefined ? 1 : 0;
    m->d.stop_time = stopTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    fmu_instance *m = instance(c, "fmi2EnterInitializationMode", MODE_INSTANTIATED);
    if (m == NULL) {
        return fmi2Error;
    }
    m->d.mode = MODE_INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    fmu_instance *m = instance(c, "fmi2ExitInitializationMode", MODE_INITIALIZATION);
    if (m == NULL) {
        return fmi2Error;
    }
    m->d.time = m->d.t_start;
    m->d.steps = 0;
    m->d.mode = MODE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    fmu_instance *m = instance(c, "fmi2Terminate", MODE_INITIALIZATION | MODE_STEP);
    if (m == NULL) {
        return fmi2Error;
    }
    m->d.mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c)
{
    fmu_instance *m = instance(c, "fmi2Reset", MODE_ANY);
    if (m == NULL) {
        return fmi2Error;
    }
    restart(m);
    return fmi2OK;
}

/* --- values ----------------------------------------------------------------------------------------------- */

static fmi2Status check_arrays(const fmu_instance *m, const char *function, const fmi2ValueReference vr[],
                               size_t nvr, const void *value)
{
    if (nvr > 0 && (vr == NULL || value == NULL)) {
        return fail(m, "%s: vr or value is NULL with nvr = %lu", function, (unsigned long)nvr);
    }
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    fmu_instance *m = instance(c, "fmi2GetReal", MODE_ANY);
    size_t i;
    if (m == NULL || check_arrays(m, "fmi2GetReal", vr, nvr, value) != fmi2OK) {
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= (fmi2ValueReference)(N_IN + N_OUT)) {
            return fail(m, "fmi2GetReal: no Real variable has value reference %u (0 to %d)", (unsigned)vr[i],
                        N_IN + N_OUT - 1);
        }
    }
    for (i = 0; i < nvr; i++) {
        value[i] = vr[i] < N_IN ? m->d.in[vr[i]] : m->d.out[vr[i] - N_IN];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    fmu_instance *m = instance(c, "fmi2GetInteger", MODE_ANY);
    size_t i;
    if (m == NULL || check_arrays(m, "fmi2GetInteger", vr, nvr, value) != fmi2OK) {
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        if (vr[i] != VR_STATUS) {
            return fail(m, "fmi2GetInteger: no Integer variable has value reference %u (status is %d)",
                        (unsigned)vr[i], VR_STATUS);
        }
    }
    for (i = 0; i < nvr; i++) {
        value[i] = m->d.status;
    }
    return fmi2OK;
}

static fmi2Status none_of_type(fmi2Component c, const char *function, const fmi2ValueReference vr[], size_t nvr,
                               const void *value)
{
    fmu_instance *m = instance(c, function, MODE_ANY);
    if (m == NULL || check_arrays(m, function, vr, nvr, value) != fmi2OK) {
        return fmi2Error;
    }
    if (nvr > 0) {
        return fail(m, "%s: this FMU has no variable of that type (value reference %u)", function, (unsigned)vr[0]);
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    return none_of_type(c, "fmi2GetBoolean", vr, nvr, value);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    return none_of_type(c, "fmi2GetString", vr, nvr, value);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    fmu_instance *m = instance(c, "fmi2SetReal", MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP);
    size_t i;
    if (m == NULL || check_arrays(m, "fmi2SetReal", vr, nvr, value) != fmi2OK) {
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) { /* all checked before any is set */
        if (vr[i] >= (fmi2ValueReference)N_IN) {
            if (vr[i] < (fmi2ValueReference)(N_IN + N_OUT)) {
                return fail(m, "fmi2SetReal: value reference %u is an output; only the inputs 0 to %d can be set",
                            (unsigned)vr[i], N_IN - 1);
            }
            return fail(m, "fmi2SetReal: no Real variable has value reference %u (inputs are 0 to %d)",
                        (unsigned)vr[i], N_IN - 1);
        }
    }
    for (i = 0; i < nvr; i++) {
        m->d.in[vr[i]] = value[i]; /* NaN and infinities too: the step handles them */
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    fmu_instance *m = instance(c, "fmi2SetInteger", MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP);
    if (m == NULL || check_arrays(m, "fmi2SetInteger", vr, nvr, value) != fmi2OK) {
        return fmi2Error;
    }
    if (nvr > 0) {
        return fail(m, "fmi2SetInteger: value reference %u: the only Integer variable (%d, status) is an output",
                    (unsigned)vr[0], VR_STATUS);
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    return none_of_type(c, "fmi2SetBoolean", vr, nvr, value);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    return none_of_type(c, "fmi2SetString", vr, nvr, value);
}

@STATE_FUNCTIONS@

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    fmu_instance *m = instance(c, "fmi2DoStep", MODE_STEP);
    double end, tol, due;
    long long limit;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (m == NULL) {
        return fmi2Error;
    }
    end = currentCommunicationPoint + communicationStepSize;
    if (!isfinite(currentCommunicationPoint) || !isfinite(communicationStepSize) || !(communicationStepSize > 0.0)
        || !isfinite(end)) {
        return fail(m, "fmi2DoStep: currentCommunicationPoint = %g, communicationStepSize = %g: need finite "
                    "values and a step > 0", currentCommunicationPoint, communicationStepSize);
    }
    tol = slack(m, end, communicationStepSize);
    if (fabs(currentCommunicationPoint - m->d.time) > tol) {
        return fail(m, "fmi2DoStep: currentCommunicationPoint = %.17g s does not continue from the last "
                    "communication point, %.17g s", currentCommunicationPoint, m->d.time);
    }
    if (m->d.stop_defined && end > m->d.stop_time + tol) {
        return fail(m, "fmi2DoStep: the step to %.17g s passes the stop time, %.17g s", end, m->d.stop_time);
    }
    due = floor((end - m->d.t_start + tol) / TS); /* the last sample instant in (c, c + h] */
    if (!(due < 4.0e15)) {
        return fail(m, "fmi2DoStep: %.17g s is too far from the start for a sample count", end);
    }
    if (due - (double)m->d.steps > (double)MAX_STEPS_PER_CALL) {
        limit = m->d.steps + MAX_STEPS_PER_CALL;
    } else {
        limit = (long long)due;
    }
    while (m->d.steps < limit) {
        m->d.status = pwmctl_ctrl_step(&m->d.ctrl, m->d.in, m->d.out);
        m->d.steps += 1;
        if (m->log_events) {
            fmu_log(m, fmi2OK, "logEvents", "step %lld at t = %.17g s: out[0] = %.17g, status %d", m->d.steps,
                    m->d.t_start + (double)m->d.steps * TS, m->d.out[0], m->d.status);
        }
    }
    if ((double)limit < due) { /* bounded: the last sample reached is the last successful time */
        m->d.time = m->d.t_start + (double)m->d.steps * TS;
        fmu_log(m, fmi2Discard, "logStatusDiscard", "fmi2DoStep: a step of %.17g s needs %.0f controller steps; "
                "one call runs at most %lld: stopped at t = %.17g s (fmi2LastSuccessfulTime)", communicationStepSize,
                due - (double)(m->d.steps - MAX_STEPS_PER_CALL), MAX_STEPS_PER_CALL, m->d.time);
        return fmi2Discard;
    }
    m->d.time = end;
    return fmi2OK;
}

@STATUS_FUNCTIONS@
'''
