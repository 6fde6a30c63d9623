"""What every command shares: its one-line errors, the plant options, progress on stderr, units at the edge."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from pwmctl.params import (
    BAR,
    MM,
    RPM,
    UNITS,
    Circuit,
    OperatingPoint,
    ParameterError,
    ValveGeometry,
    ValveParams,
    field_metadata,
    preset,
    with_overrides,
)

#: What ``pwmctl export --target`` writes, and the FMU's model name.
EXPORT_TARGETS = ("c", "fmu")


FMU_MODEL_NAME = "pwmctl_ctrl"


class CliError(Exception):
    """A user error that the CLI reports in one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not usage + message
        self.exit(2, f"{self.prog}: error: {message}\n")


class _SubParser(_Parser):
    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(**kwargs)


def _parse_number(text: str, *, integer: bool = False, finite: bool = True) -> float:
    """Read a number as given on the command line; refuse values beyond a float, and (``finite``) NaN and inf."""
    stripped = text.strip()
    try:
        value = float(stripped)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    written_inf = stripped.lstrip("+-").lower() in ("inf", "infinity")
    if math.isinf(value) and not written_inf:
        raise argparse.ArgumentTypeError(f"{text!r} is too large for a number")
    if not finite:
        return value
    if math.isnan(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number")
    if math.isinf(value):
        raise argparse.ArgumentTypeError(f"{text!r} is infinite")
    if integer:
        if value != int(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number")
        return int(value)
    return value


def _number(low: float = -math.inf, high: float = math.inf, unit: str = "", *, low_open: bool = False,
            high_open: bool = False, integer: bool = False) -> Callable[[str], float]:
    """Make an argparse ``type``: a finite number in a range (given in the flag's own unit), refused in one line.

    argparse prefixes the flag: ``argument --duration: '1e9' is outside the allowed range (0, 3600] s``.
    """
    left, right = "(" if low_open else "[", ")" if high_open or math.isinf(high) else "]"
    bounded = math.isfinite(low) or math.isfinite(high)
    span = f"{left}{low:g}, {high:g}{right} {unit}".rstrip()
    allowed = f"; allowed: {'a whole number in ' if integer else ''}{span}" if bounded else ""

    def parse(text: str) -> float:
        try:
            value = _parse_number(text, integer=integer)
        except argparse.ArgumentTypeError as exc:
            raise argparse.ArgumentTypeError(f"{exc}{allowed}") from None
        below = value <= low if low_open else value < low
        above = value >= high if high_open else value > high
        if below or above:
            raise argparse.ArgumentTypeError(f"{text} is outside the allowed range {span}")
        return value

    return parse


def _sleeve_factor(text: str) -> float:
    """Read ``--sleeve-factor``: its range is the plant's porting range, checked with the plant (NaN included)."""
    return _parse_number(text, finite=False)  # NaN and inf go on to params, whose message gives this plant's range


def _field_number(kind: type, name: str) -> Callable[[str], float]:
    """Make an argparse ``type`` for a flag that sets a parameter field: its range, in its display unit."""
    meta = field_metadata(kind, name)
    label, scale = UNITS[meta["unit"]]
    return _number(meta["low"] / scale, meta["high"] / scale, label if meta["unit"] else "",
                   low_open=meta["low_open"], high_open=meta["high_open"], integer=meta["integer"])


def _number_list(low: float = -math.inf, high: float = math.inf, unit: str = "", *,
                 low_open: bool = False) -> Callable[[str], list[float]]:
    """Make an argparse ``type``: a comma-separated list of numbers, each checked as :func:`_number` checks one."""
    one = _number(low, high, unit, low_open=low_open)

    def parse(text: str) -> list[float]:
        values = [one(v) for v in text.split(",") if v.strip()]
        if not values:
            raise argparse.ArgumentTypeError("the list is empty")
        return values

    return parse


def _assignment(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r} is not of the form dotted.name=value")
    try:
        return name.strip(), _parse_number(value)
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"{name.strip()} = {exc}") from None


def _plant_options(p: argparse.ArgumentParser, *, operating: bool = True, default_preset: str = "omara1992",
                   rtol: bool = False) -> None:
    """Add the options that choose the plant; ``rtol`` only where the command's integrator takes it."""
    from pwmctl.params import PRESETS

    base = preset(default_preset)
    o = base.operating
    p.add_argument("--preset", default=default_preset, metavar="NAME",
                   help=f"parameter preset: {', '.join(sorted(PRESETS))} (default: {default_preset}); or a preset "
                   "file, FILE.toml, as pwmctl calibrate writes")
    if operating:
        p.add_argument("--sleeve-factor", type=_sleeve_factor, help="sleeve (modulation) factor X = 2x/d (default: the "
                       f"preset's, {o.sleeve_factor:g} in {default_preset})")
        p.add_argument("--load-pressure-bar", type=_field_number(OperatingPoint, "load_pressure"),
                       help="load pressure PL [bar] (default: the preset's, "
                       f"{o.load_pressure / BAR:g} in {default_preset})")
        p.add_argument("--shaft-rpm", type=_field_number(OperatingPoint, "shaft_speed"),
                       help="valve shaft speed [rpm]; the pump flow stays as preset "
                       f"(default: the preset's, {o.shaft_speed / RPM:g} in {default_preset})")
    p.add_argument("--compliance-scale", type=_field_number(Circuit, "compliance_scale"),
                   help="multiplies the compliance C = V/beta (default 1)")
    p.add_argument("--shaft-diameter-mm", type=_field_number(ValveGeometry, "shaft_diameter"),
                   help="valve shaft diameter D [mm] (default: the preset's, "
                   f"{base.geometry.shaft_diameter / MM:g} in {default_preset})")
    p.add_argument("--set", dest="overrides", action="append", type=_assignment, default=[], metavar="NAME=VALUE",
                   help="override any parameter by its listed name, e.g. circuit.pump_flow_lpm=13.32 "
                   "(`pwmctl params` lists them)")
    if rtol:
        p.add_argument("--rtol", type=_number(1e-13, 0.1),
                       help="integrator relative tolerance, in [1e-13, 0.1] (default 1e-2; "
                       "1e-6 for the full plant's periodic state)")


def _params_from(args: argparse.Namespace) -> ValveParams:
    overrides: dict[str, float] = dict(args.overrides)
    named = {
        "operating.sleeve_factor": getattr(args, "sleeve_factor", None),
        "operating.load_pressure_bar": getattr(args, "load_pressure_bar", None),
        "operating.shaft_speed_rpm": getattr(args, "shaft_rpm", None),
        "circuit.compliance_scale": args.compliance_scale,
        "geometry.shaft_diameter_mm": args.shaft_diameter_mm,
    }
    overrides.update({k: v for k, v in named.items() if v is not None})
    return with_overrides(preset(args.preset), overrides)


def _thesis_params(args: argparse.Namespace) -> ValveParams:
    """Parameters for the commands that use the thesis model (Eq. 3.22 alone): refuse extended presets."""
    params = _params_from(args)
    if params.extended:
        names = [n for n in ("sleeve", "load", "drive") if getattr(params, n) is not None]
        raise CliError(f"preset {args.preset!r} has the extensions {', '.join(names)}; `pwmctl {args.command}` "
                       "uses the thesis model, so run the full plant with `pwmctl simulate` instead")
    return params


def _options_from(args: argparse.Namespace) -> Any:
    from pwmctl.valve.simulate import SolverOptions

    if args.rtol is None:
        return SolverOptions()
    try:
        return SolverOptions(rtol=args.rtol)
    except ParameterError:
        raise CliError(f"--rtol {args.rtol!r}: must be a number in [1e-13, 0.1]") from None


def _announce_compilation(quiet: bool = False, full_plant: bool = True) -> None:
    """Say so on stderr when this run will first compile the simulator (once per install, about half a minute)."""
    if quiet:
        return
    from pwmctl.rig.kernel import kernels_compiled

    if not kernels_compiled(full_plant):
        about = "about 30 s" if full_plant else "about 10 s"
        print(f"pwmctl: first run after install: compiling the simulator's kernels for this machine ({about}, "
              "once; numba keeps them in its cache)", file=sys.stderr, flush=True)


def _print_json(obj: Any) -> None:
    from pwmctl.output import readable

    print(json.dumps(readable(obj), indent=2, allow_nan=False))


def _operating_dict(params: ValveParams) -> dict[str, float]:
    o, g = params.operating, params.geometry
    return {
        "sleeve_factor": o.sleeve_factor,
        "load_pressure_bar": o.load_pressure / BAR,
        "shaft_speed_rpm": o.shaft_speed / RPM,
        "compliance_mm3_per_bar": params.circuit.compliance * BAR * 1e9,
        "shaft_diameter_mm": g.shaft_diameter / MM,
        "porting_travel_per_cycle_mm": g.porting_travel_per_cycle / MM,
        "max_sleeve_factor": g.max_sleeve_factor,
    }


def _duration_text(seconds: float) -> str:
    """Write a wall time as a user reads it: 45 s, 12 min, 3.5 h."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class _Progress:
    """A progress bar on stderr: redrawn in place on a terminal, a few lines in a log.

    In a log: the last line, and a line at each new tenth once ``LOG_EVERY_S`` have passed since the previous one
    (a quick stage writes one line).
    Past the first tenth it gives the time left at the rate so far, so that a long job says what it will cost.
    """

    LOG_EVERY_S = 5.0

    def __init__(self, label: str, enabled: bool = True, clock: Callable[[], float] = time.perf_counter) -> None:
        self.label = label
        self.enabled = enabled
        self.clock = clock
        self.start = clock()
        self.tty = sys.stderr.isatty()
        self.logged = 0  # the last tenth written to a log
        self.logged_at = self.start
        self.parallel = 0  # a sweep's runs at a time (start_sweep); 0: not a sweep
        self.estimated = False

    def start_sweep(self, runs: int, parallel: int, executor: str, simulated_s: float) -> None:
        """Say what a sweep asks for, before its first run; its first finished wave then gives the cost."""
        self.parallel, self.start = parallel, self.clock()
        if self.enabled:
            sys.stderr.write(f"{self.label}: {runs} runs of {simulated_s:g} s simulated, {parallel} at a time on "
                             f"{executor}; the first runs give the time it will take\n")
            sys.stderr.flush()

    def _estimate(self, done: int, total: int, elapsed: float) -> None:
        """At the first finished run: the whole sweep's time at that pace, in waves of ``parallel`` runs."""
        waves = -(-total // self.parallel)
        wall = elapsed * waves
        if self.tty:
            sys.stderr.write("\r")
        sys.stderr.write(f"{self.label}: the first run took {elapsed:.1f} s: about {_duration_text(wall)} for all "
                         f"{total} runs ({waves} waves of {self.parallel})\n")
        self.estimated = True

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        now = self.clock()
        if self.parallel and not self.estimated and 0 < done < total:
            self._estimate(done, total, now - self.start)
        tenth = int(10 * done / total)
        due = tenth > self.logged and now - self.logged_at >= self.LOG_EVERY_S
        if not (self.tty or done == total or due):
            return
        self.logged, self.logged_at = tenth, now
        elapsed = now - self.start
        left = ""
        if 0 < done < total and done >= max(1, total // 10):
            left = f", about {elapsed * (total - done) / done:.0f} s left"
        if self.tty:
            width = 30
            filled = int(width * done / total)
            end = "\n" if done == total else ""
            sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} "
                             f"points, {elapsed:.1f} s{left}    {end}")
        else:
            sys.stderr.write(f"{self.label} {done}/{total} points, {elapsed:.1f} s{left}\n")
        sys.stderr.flush()


class _Stages:
    """Progress of a command's stages on stderr, on a terminal and in a log alike.

    A line per finished stage with its wall time; bars for the stages that count points; on a terminal the
    running stage is named as it starts.
    """

    def __init__(self, label: str, enabled: bool = True, bars: Sequence[str] = ()) -> None:
        self.label, self.enabled, self.bar_stages = label, enabled, set(bars)
        self.tty = sys.stderr.isatty()
        self.bars: dict[str, _Progress] = {}
        self.started: dict[str, float] = {}
        self.mark = time.perf_counter()  # when the last stage finished: where a stage first seen done began

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        if stage in self.bar_stages:
            self.bars.setdefault(stage, _Progress(f"{self.label}: {stage}"))(done, total)
            self.mark = time.perf_counter()
            return
        now = time.perf_counter()
        if stage not in self.started:
            self.started[stage] = now if done < total else self.mark
            if self.tty and done < total:
                sys.stderr.write(f"\r{self.label}: {stage} ...")
                sys.stderr.flush()
        if done == total:
            back = "\r" if self.tty else ""
            sys.stderr.write(f"{back}{self.label}: {stage} {now - self.started[stage]:.1f} s\n")
            sys.stderr.flush()
            self.mark = now


def _scenario_file(text: str) -> Path:
    """Return a scenario file's path, or the file of the built-in scenario of that name (``setpoint-step``)."""
    from pwmctl.closedloop.builtin import builtin_scenario

    path = Path(text)
    if path.exists() or path.suffix == ".toml" or "/" in text:
        return path
    return builtin_scenario(text)
