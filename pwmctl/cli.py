"""The ``pwmctl`` command: a thin layer over the Python API. Units appear only here, in the option names."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from pwmctl.params import BAR, MM, RPM, ParameterError, ValveParams, iter_parameters, preset, with_overrides

#: What ``pwmctl export --target`` writes, and the FMU's model name.
EXPORT_TARGETS = ("c", "fmu")
FMU_MODEL_NAME = "pwmctl_ctrl"


#: Examples shown by ``pwmctl COMMAND --help``.
EXAMPLES: dict[str, tuple[str, ...]] = {
    "cycle": (
        "pwmctl cycle --sleeve-factor 3.5 --load-pressure-bar 65 --shaft-rpm 1800",
        "pwmctl cycle --preset omara-rig --json",
    ),
    "simulate": (
        "pwmctl simulate --duration 0.05 --out out/fig3-3",
        "pwmctl simulate --preset omara-rig --duration 2 --json",
    ),
    "map": (
        "pwmctl map --out out/maps",
        "pwmctl map --positions 11 --load-pressures-bar 20,65 --out out/quick",
    ),
    "calibrate": (
        "pwmctl calibrate --sleeve-factor 3.5 --load-pressure-bar 65 --shaft-rpm 1800 --load-flow-ratio 0.3623",
    ),
    "study": (
        "pwmctl study accumulator --json",
        "pwmctl study accumulator --volumes-cc 125,250,500 --out out/acc",
    ),
    "identify": (
        "pwmctl identify --out out/model",
        "pwmctl identify --set load.needle_valve_area_mm2=1.0 --out out/m2",
    ),
    "run": (
        "pwmctl run scenarios/setpoint-step.toml --out out/step",
        "pwmctl run scenarios/load-disturbance.toml --controller mpc --json",
    ),
    "report": (
        "pwmctl report --scenario scenarios/setpoint-step.toml --out out/loop",
        "pwmctl report --model M.json --controller out/step/controller.json --run out/step --out out/loop",
    ),
    "export": (
        "pwmctl export out/step/controller.json --out out/c",
        "pwmctl export out/step/controller.json --target fmu --out out/fmu",
    ),
    "scenario": (
        "pwmctl scenario list",
        "pwmctl scenario new my-step --from setpoint-step",
        "pwmctl scenario check my-step.toml",
        "pwmctl scenario schema > pwmctl-scenario.schema.json",
    ),
    "params": (
        "pwmctl params",
        "pwmctl params --preset omara-rig --json",
    ),
}


def _examples(command: str) -> str:
    return "examples:\n" + "".join(f"  {line}\n" for line in EXAMPLES[command])


class CliError(Exception):
    """A user error that the CLI reports in one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not usage + message
        self.exit(2, f"{self.prog}: error: {message}\n")


class _SubParser(_Parser):
    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(**kwargs)


def _float_list(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None
    if not values:
        raise argparse.ArgumentTypeError("the list is empty")
    return values


def _assignment(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r} is not of the form dotted.name=value")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name.strip()} = {value!r} is not a number") from None


def _plant_options(p: argparse.ArgumentParser, *, operating: bool = True, default_preset: str = "omara1992",
                   rtol: bool = False) -> None:
    """Add the options that choose the plant; ``rtol`` only where the command's integrator takes it."""
    from pwmctl.params import PRESETS

    base = preset(default_preset)
    o = base.operating
    p.add_argument("--preset", default=default_preset, metavar="NAME",
                   help=f"parameter preset: {', '.join(sorted(PRESETS))} (default: {default_preset})")
    if operating:
        p.add_argument("--sleeve-factor", type=float, help="sleeve (modulation) factor X = 2x/d (default: the "
                       f"preset's, {o.sleeve_factor:g} in {default_preset})")
        p.add_argument("--load-pressure-bar", type=float, help="load pressure PL [bar] (default: the preset's, "
                       f"{o.load_pressure / BAR:g} in {default_preset})")
        p.add_argument("--shaft-rpm", type=float, help="valve shaft speed [rpm]; the pump flow stays as preset "
                       f"(default: the preset's, {o.shaft_speed / RPM:g} in {default_preset})")
    p.add_argument("--compliance-scale", type=float, help="multiplies the compliance C = V/beta (default 1)")
    p.add_argument("--shaft-diameter-mm", type=float, help="valve shaft diameter D [mm] (default: the preset's, "
                   f"{base.geometry.shaft_diameter / MM:g} in {default_preset})")
    p.add_argument("--set", dest="overrides", action="append", type=_assignment, default=[], metavar="NAME=VALUE",
                   help="override any parameter by its listed name, e.g. circuit.pump_flow_lpm=13.32 "
                   "(`pwmctl params` lists them)")
    if rtol:
        p.add_argument("--rtol", type=float, help="integrator relative tolerance, in [1e-13, 0.1] (default 1e-2; "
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


def _cmd_cycle(args: argparse.Namespace) -> None:
    from pwmctl.valve.simulate import periodic_steady_state

    params = _params_from(args)
    _announce_compilation(full_plant=params.extended)
    if params.extended:
        from pwmctl.rig.plant import periodic_full

        result = periodic_full(params) if args.rtol is None else periodic_full(params, rtol=_options_from(args).rtol)
        if args.json:
            _print_json({**result, "operating_point": _operating_dict(params)})
            return
        print(f"Periodic steady state of the full plant ({args.preset}): load flow "
              f"{result['mean_load_flow_lpm']:.3f} L/min (ripple {result['load_flow_ripple_lpm']:.4f} L/min p-p) at "
              f"{result['mean_load_pressure_bar']:.2f} bar, QL/QP = {100 * result['load_flow_ratio']:.2f} %, "
              f"efficiency {100 * result['efficiency']:.2f} %, after {result['periodic_iterations']} Newton steps")
        return
    stats = periodic_steady_state(params, _options_from(args))
    if args.json:
        _print_json({**stats.to_dict(), "operating_point": _operating_dict(params)})
        return
    d = stats.to_dict()
    o = params.operating
    print(f"Periodic steady state at X = {o.sleeve_factor:g}, PL = {o.load_pressure / BAR:g} bar, "
          f"{o.shaft_speed / RPM:g} rpm ({args.preset}):")
    print(f"  load flow      QL/QP = {100 * d['load_flow_ratio']:.2f} %  ({d['mean_load_flow_lpm']:.3f} L/min)")
    print(f"  efficiency     eta   = {100 * d['efficiency']:.2f} %  (Eq. 3.23)")
    print(f"  pump pressure  mean {d['mean_pump_pressure_bar']:.2f} bar, "
          f"{d['min_pump_pressure_bar']:.3f} to {d['max_pump_pressure_bar']:.2f} bar")
    print(f"  dissipation    valve {d['valve_dissipation_w']:.1f} W, "
          f"check valve {d['check_valve_dissipation_w']:.1f} W")
    print(f"  solver         {d['steps']} steps, periodic after {d['periodic_iterations']} cycle map(s)")


def _cmd_simulate(args: argparse.Namespace) -> None:
    from pwmctl.output import write_outputs
    from pwmctl.valve.simulate import simulate

    if (args.out is None) == (not args.json):
        raise CliError("give exactly one of --out DIR or --json")
    params = _params_from(args)
    _announce_compilation(full_plant=params.extended)
    if params.extended:
        from pwmctl.rig.plant import simulate_full

        periodic = args.start == "periodic"
        if periodic and args.initial_pressure_bar:
            raise CliError("--initial-pressure-bar is for --start rest; a periodic start takes its own state")
        traj = simulate_full(params, args.duration, initial_pressure=args.initial_pressure_bar * BAR,
                             options=_options_from(args), periodic_start=periodic)
        window = 1.0 if args.duration >= 1.5 else None
        summary = {**traj.summary(window=window), "start": args.start, "operating_point": _operating_dict(params)}
        plot = lambda path: save_figure(traj.plot(window=window), path)  # noqa: E731 - the same window
    else:
        if args.start != "rest":
            raise CliError(f"--start {args.start}: the thesis model starts from rest (a preset without extensions "
                           "becomes periodic within the first cycle; `pwmctl cycle` gives that state)")
        traj = simulate(params, args.duration, initial_pressure=args.initial_pressure_bar * BAR,
                        options=_options_from(args))
        summary = {**traj.summary(), "operating_point": _operating_dict(params)}
        plot = lambda path: save_figure(traj.plot(), path)  # noqa: E731
    if args.json:
        _print_json(summary)
        return
    from pwmctl.reports.figures import save_figure  # only when writing: matplotlib is slow to import

    def write_summary(path: str) -> None:
        from pwmctl.output import readable

        with open(path, "w") as fh:
            json.dump(readable(summary), fh, indent=2, allow_nan=False)

    files = write_outputs(args.out, {
        "timeseries.csv": traj.write_csv,
        "timeseries.png": plot,
        "summary.json": write_summary,
    })
    where = (f" over t = {summary['averaged_from_s']:.3g}-{summary['averaged_to_s']:.3g} s"
             if "averaged_from_s" in summary else "")
    print(f"QL/QP = {100 * summary['load_flow_ratio']:.2f} %, efficiency = {100 * summary['efficiency']:.2f} %{where}; "
          f"wrote {', '.join(str(f) for f in files)}")


class _Progress:
    """A progress bar on stderr: redrawn in place on a terminal, one closing line otherwise."""

    def __init__(self, label: str, enabled: bool = True) -> None:
        self.label = label
        self.enabled = enabled
        self.start = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        if self.tty or done == total:
            width = 30
            filled = int(width * done / total)
            elapsed = time.perf_counter() - self.start
            end = "\n" if done == total else ""
            sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} "
                             f"points, {elapsed:.1f} s{end}")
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


def _cmd_map(args: argparse.Namespace) -> None:
    from pwmctl.output import write_outputs
    from pwmctl.reports.figures import save_figure, study_figure
    from pwmctl.valve.studies import map_studies

    params = _thesis_params(args)
    _announce_compilation(args.quiet, full_plant=False)
    results = map_studies(
        params,
        positions=args.positions,
        load_pressures=[v * BAR for v in args.load_pressures_bar],
        shaft_speeds=[v * RPM for v in args.shaft_speeds_rpm],
        shaft_diameters=[v * MM for v in args.shaft_diameters_mm],
        relief_pressure=None if args.relief_pressure_bar is None else args.relief_pressure_bar * BAR,
        options=_options_from(args),
        progress=_Progress("map", enabled=not args.quiet),
    )
    writers = {}
    for name, result in results.items():
        writers[f"{name}.csv"] = result.write_csv
        writers[f"{name}.png"] = (lambda r: lambda path: save_figure(study_figure(r), path))(result)
    files = write_outputs(args.out, writers)
    print(f"wrote {len(files)} files to {args.out}")


def _cmd_calibrate(args: argparse.Namespace) -> None:
    from pwmctl.valve.calibrate import calibrate_porting_travel

    # The factor is what is fitted: start from one long enough to admit the requested sleeve factor.
    overrides = [*args.overrides, ("geometry.porting_travel_factor", 20.0)]
    base = _thesis_params(argparse.Namespace(**{**vars(args), "overrides": overrides}))
    result = calibrate_porting_travel(base, args.load_flow_ratio)
    out = {
        "porting_travel_factor": result.porting_travel_factor,
        "porting_travel_per_cycle_mm": result.porting_travel_per_cycle / MM,
        "literal_travel_per_cycle_mm": result.literal_travel_per_cycle / MM,
        "target_load_flow_ratio": result.target_load_flow_ratio,
        "achieved_load_flow_ratio": result.achieved_load_flow_ratio,
        "efficiency": result.efficiency,
        "evaluations": result.evaluations,
        "operating_point": _operating_dict(result.params),
    }
    if args.json:
        _print_json(out)
        return
    print(f"porting_travel_factor = {out['porting_travel_factor']:.7g}: v*T = "
          f"{out['porting_travel_per_cycle_mm']:.4f} mm per cycle against the literal pi*D/2 = "
          f"{out['literal_travel_per_cycle_mm']:.4f} mm")
    print(f"QL/QP = {100 * out['achieved_load_flow_ratio']:.4f} % (target {100 * args.load_flow_ratio:.4f} %), "
          f"efficiency {100 * out['efficiency']:.2f} %; use it with "
          f"--set geometry.porting_travel_factor={out['porting_travel_factor']:.7g}")


def _cmd_study(args: argparse.Namespace) -> None:
    from pwmctl.rig.plant import accumulator_study

    _announce_compilation(args.quiet)
    if not args.json and args.out is None:
        raise CliError("give --json to print the rows, or --out DIR for CSV and PNG")
    params = _params_from(args)
    volumes = [v * 1e-6 for v in args.volumes_cc]
    rows = accumulator_study(params, volumes,
                             progress=_Progress("accumulator study", enabled=not args.quiet and not args.json))
    if args.json:
        _print_json(rows)
        return
    import csv

    from pwmctl.output import readable, write_outputs
    from pwmctl.reports.figures import accumulator_figure, save_figure

    def write_csv(path: str) -> None:
        with open(path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(readable(rows))

    files = write_outputs(args.out, {"accumulator.csv": write_csv,
                                     "accumulator.png": lambda path: save_figure(accumulator_figure(rows), path)})
    print(f"wrote {', '.join(str(f) for f in files)}")


def _cmd_identify(args: argparse.Namespace) -> None:
    from pwmctl.identify.pipeline import identify

    _announce_compilation(args.quiet)
    params = _params_from(args)
    progress = _Stages("identify", enabled=not args.quiet, bars=("static sweep", "step tests", "AC sweep"))
    result = identify(params, progress=progress)
    files = result.write(args.out)
    q = result.quality
    print(f"{result.model.name}: validation fit {result.validation['fit_percent']:.1f} %, "
          f"sweep error up to {q['max_magnitude_error_db']:.1f} dB / {q['max_phase_error_deg']:.0f} deg in "
          f"{q['band_hz'][0]:g}-{q['band_hz'][1]:g} Hz; wrote {len(files)} files to {args.out}")


def _cmd_params(args: argparse.Namespace) -> None:
    params = _params_from(args)
    rows = list(iter_parameters(params))
    if args.json:
        _print_json({name: {"value": value, "unit": unit, "doc": doc} for name, value, unit, doc in rows})
        return
    width = max(len(r[0]) for r in rows)
    for name, value, unit, doc in rows:
        print(f"{name:<{width}}  {value:<12.7g} {unit:<12} {doc}")
    g = params.geometry
    print(f"# derived: compliance {params.circuit.compliance * BAR * 1e9:.4g} mm^3/bar, porting travel per cycle "
          f"{g.porting_travel_per_cycle / MM:.4g} mm, max sleeve factor {g.max_sleeve_factor:.4g}, "
          f"cycle period {params.cycle_period * 1e3:.4g} ms")


def _scenario_file(text: str) -> Path:
    """Return a scenario file's path, or the file of the built-in scenario of that name (``setpoint-step``)."""
    from pwmctl.closedloop.builtin import builtin_scenario

    path = Path(text)
    if path.exists() or path.suffix == ".toml" or "/" in text:
        return path
    return builtin_scenario(text)


def _cmd_scenario(args: argparse.Namespace) -> None:
    from pwmctl.closedloop.builtin import builtin_scenario, builtin_scenarios
    from pwmctl.closedloop.scenario_file import load_scenario

    if args.action == "list":
        for name in builtin_scenarios():
            s = load_scenario(builtin_scenario(name))
            print(f"{name:<24} {s.description}")
        return
    if args.action == "schema":
        from pwmctl.closedloop.scenario_schema import scenario_schema

        _print_json(scenario_schema())
        return
    if args.action == "check":
        if args.name is None:
            raise CliError("scenario check FILE: give the scenario file to check")
        s = load_scenario(_scenario_file(args.name))
        model = f"built-in model {s.model_builtin}" if s.model_builtin else f"model {s.model_path}"
        kinds = ", ".join(d.kind for d in s.disturbances) or "none"
        study = f"; a {s.sweep.mode} study of {len(s.sweep.parameters)} parameters" if s.sweep else ""
        print(f"{s.path}: ok: {s.name}, {s.duration:g} s, {s.controller.kind} on the {s.controller.feedback}, "
              f"plant {s.preset} ({len(s.overrides)} overrides), {model}, {len(s.reference.steps)} steps, "
              f"{len(s.reference.ramps)} ramps, disturbances: {kinds}{study}")
        return
    # new
    import re

    if args.name is None or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", args.name):
        raise CliError(f"scenario new NAME: NAME = {args.name!r}: must be a file stem of letters, digits, '_', '-', "
                       "'.' (e.g. my-step)")
    source = builtin_scenario(args.source)
    target = Path(args.out) if args.out else Path(f"{args.name}.toml")
    if target.is_dir():
        target = target / f"{args.name}.toml"
    if target.exists():
        raise CliError(f"{target}: exists; scenario new does not overwrite (give another NAME or --out)")
    from pwmctl.closedloop.scenario_file import KEYS_HELP

    text = source.read_text()
    lines = text.splitlines()
    body = [line for line in lines if not line.startswith("name = ")]
    header = [f"# {args.name}: made by `pwmctl scenario new {args.name} --from {args.source}`. Check it with",
              f"# `pwmctl scenario check {target.name}`; run it with `pwmctl run {target.name}`.",
              "# Every key a scenario may hold (defaults in brackets; * marks a required key):", "#"]
    header += [f"#   {line}" if line.strip() else "#" for line in KEYS_HELP.splitlines()]
    out = "\n".join([*header, "", f'name = "{args.name}"', *body]) + "\n"
    from pwmctl.closedloop.scenario_file import scenario_from_text

    scenario_from_text(out, target)  # the template must be a valid scenario where it is written
    from pwmctl.output import write_outputs

    def write(path: str) -> None:
        Path(path).write_text(out)

    folder = target.parent if str(target.parent) else Path(".")
    write_outputs(folder, {target.name: write})
    print(f"wrote {target} (from the built-in {args.source}); check it with `pwmctl scenario check {target}`")


def _cmd_run(args: argparse.Namespace) -> int | None:
    import dataclasses

    from pwmctl.closedloop.runner import run_scenario
    from pwmctl.closedloop.scenario_file import load_scenario
    from pwmctl.output import json_ready, readable, write_outputs
    from pwmctl.reports.scenario import write_scenario_report

    if args.out and Path(args.out).exists() and not Path(args.out).is_dir():
        raise CliError(f"--out {args.out!r} exists and is not a directory")
    scenario = load_scenario(_scenario_file(args.scenario))
    _announce_compilation(args.quiet)
    changes = {k: v for k, v in (("kind", args.controller), ("feedback", args.feedback)) if v is not None}
    if changes:
        spec = dataclasses.replace(scenario.controller, **changes)
        if spec.feedback == "estimate" and not scenario.estimator.enabled:
            raise CliError(f"--feedback estimate: {args.scenario} has estimator.enabled = false")
        scenario = dataclasses.replace(scenario, controller=spec)
    if scenario.sweep is not None:  # a sweep or Monte Carlo study: pwmctl/sweep.py
        return _cmd_sweep(args, scenario)
    for flag, value in (("--workers", args.workers), ("--scheduler", args.scheduler)):
        if value is not None:
            raise CliError(f"{flag} {value}: {args.scenario} has no [sweep] table; {flag} is for sweeps")
    progress = _Stages(f"run {scenario.name}", enabled=not args.quiet, bars=("closed loop",))
    result = run_scenario(scenario, progress=progress)
    m = result.metrics

    def write_json(obj: object, exact: bool) -> Callable[[str], None]:
        def write(path: str) -> None:
            with open(path, "w") as fh:
                json.dump(json_ready(obj) if exact else readable(obj), fh, indent=1, allow_nan=False)
                fh.write("\n")
        return write

    if args.out:
        progress("report", 0, 1)
        files = write_outputs(args.out, {"timeseries.csv": result.loop.write_csv,
                                         "metrics.json": write_json(m, exact=False),
                                         "controller.json": write_json(result.controller_file, exact=True),
                                         "report.html": lambda path: write_scenario_report(result, path)})
        progress("report", 1, 1)
    if args.json:
        _print_json(m)
        return

    def fmt(label: str, key: str, unit: str, source: dict | None = None) -> str:
        v = (m if source is None else source).get(key)
        return f"{label} {'-' if v is None else f'{v:.3g}'} {unit}".rstrip()

    parts = []
    if scenario.reference.steps:  # a run without a reference step has no step response to describe
        settling = "never" if m.get("settling_time_s") is None else f"{m['settling_time_s']:.3g} s"
        parts += [fmt("rise", "rise_time_s", "s"), fmt("overshoot", "overshoot_pct", "%"),
                  f"settling (2 %) {settling}"]
    parts += [fmt("steady-state error", "steady_state_error_pct", "%"), fmt("IAE", "iae", "(L/min) s"),
              fmt("ripple", "load_flow_ripple_lpm", "L/min"), fmt("efficiency", "efficiency", "")]
    for d in m.get("disturbances", []):
        parts.append(f"{d['kind']} at {d['at_s']:g} s: " + fmt("peak error", "peak_error_lpm", "L/min", d) + ", "
                     + fmt("recovery", "recovery_time_s", "s", d))
    if "solve_time_median_ms" in m:
        parts.append(f"solve time median {m['solve_time_median_ms']:.3g} ms, max {m['solve_time_max_ms']:.3g} ms")
    where = f"; wrote {len(files)} files to {args.out}" if args.out else ""
    print(f"{scenario.name} ({m['controller']} on the {m['feedback']}): " + ", ".join(parts) + where)


# --- pwmctl run on a scenario with a [sweep] table (added with pwmctl/sweep.py) ------------------------------

def _cmd_sweep(args: argparse.Namespace, scenario: Any) -> int:
    """Run a scenario's sweep (local processes or a Dask cluster); write sweep.csv, sweep.json and two PNGs."""
    import importlib.util
    import signal

    from pwmctl.closedloop.executors import ExecutorError, run_sweep

    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers {args.workers}: must be an integer >= 1")
    if args.scheduler is not None:
        if args.workers is not None:
            raise CliError("--workers is for local processes; with --scheduler the cluster's workers run the sweep")
        if importlib.util.find_spec("distributed") is None:
            raise CliError(f"--scheduler {args.scheduler}: dask.distributed is not installed "
                           "(pip install 'pwmctl[dask]')")
    bar = _Progress(f"sweep {scenario.name}", enabled=not args.quiet and not args.json)
    try:
        result = run_sweep(scenario, scheduler=args.scheduler, workers=args.workers, progress=bar)
    except KeyboardInterrupt:
        print("pwmctl run: interrupted before the first run finished; nothing written", file=sys.stderr)
        return 130
    except (ImportError, ExecutorError) as exc:
        raise CliError(str(exc)) from None
    if result.interrupted and bar.enabled and bar.tty:
        sys.stderr.write("\n")
    if result.interrupted and result.completed == 0:
        print("pwmctl run: interrupted before the first run finished; nothing written", file=sys.stderr)
        return 130
    files: list[Path] = []
    if args.out:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the writing short
        try:
            files = result.write(args.out)
        finally:
            signal.signal(signal.SIGINT, previous)
    s = result.summary()
    if args.json:
        _print_json(s)
    else:
        r = s["robustness"]
        parts = [f"{s['completed']}/{s['requested']} runs ({s['failed']} failed) in {s['wall_time_s']:.1f} s on "
                 f"{s['executor']}"]
        if r["all"]["fraction"] is not None:
            each = ", ".join(f"{name} {c['met']}" for name, c in r.items() if name != "all")
            parts.append(f"meets the spec on {r['all']['met']}/{r['all']['of']} ({100 * r['all']['fraction']:.1f} %; "
                         f"{each})")
        worst = []
        for key, label, unit in (("overshoot_pct", "overshoot", "%"), ("steady_state_error_pct",
                                                                       "steady-state error", "%"),
                                 ("settling_time_s", "settling", "s")):
            w = (s["metrics"].get(key) or {}).get("worst")
            if w is not None:
                value = "never" if w["value"] is None else f"{w['value']:.3g} {unit}"
                worst.append(f"{label} {value} (run {w['index']})")
        if worst:
            parts.append("worst: " + ", ".join(worst))
        where = f"; wrote {len(files)} files to {args.out}" if files else ""
        print(f"{scenario.name}: " + "; ".join(parts) + where)
    if result.interrupted:
        kept = f", written to {args.out}" if files else ""
        print(f"pwmctl run: interrupted: kept the {result.completed} of {result.requested} runs that had "
              f"finished{kept}", file=sys.stderr)
        return 130
    if s["completed"] and s["failed"] == s["completed"]:
        first = next((row["error"] for row in result.rows if row.get("error")), "")
        print(f"pwmctl run: error: every one of the {s['completed']} runs failed (the first: {first})",
              file=sys.stderr)
        return 1
    return 0

# --- end of pwmctl run on a sweep ---------------------------------------------------------------------------


# --- pwmctl report (linear analysis of a controller; added with pwmctl/linear_report.py) ---------------------

def _cmd_report(args: argparse.Namespace) -> None:
    from controllers.base import load_controller
    from controllers.model import load_linear_model
    from pwmctl.closedloop.scenario_file import load_scenario
    from pwmctl.reports.linear import write_loop_report
    from pwmctl.reports.loop_analysis import (
        analyze_loop,
        describe_controller,
        load_ac_sweep,
        load_run_step,
        run_on_scenario,
        run_step_from_loop,
    )

    if args.meter_lag_ms is not None and not args.meter_lag_ms >= 0:
        raise CliError(f"--meter-lag-ms {args.meter_lag_ms:g}: must be a number >= 0")
    scenario = load_scenario(_scenario_file(args.scenario)) if args.scenario else None
    if scenario is None and (args.model is None or args.controller is None):
        raise CliError("give --model and --controller, or --scenario (which designs its controller on its model)")
    model_path = args.model if args.model is not None else scenario.model_path
    model = load_linear_model(model_path)
    if args.controller is not None:
        controller = load_controller(args.controller)
        if controller.kind == "kalman":
            raise CliError(f"--controller {args.controller}: kind 'kalman' is an estimator, not a controller "
                           "(give a pi, pid, mpc or estimated controller file)")
    else:  # straight from the scenario: its design, reset at its initial operating point
        from pwmctl.closedloop.runner import design_controller, initial_point

        design = design_controller(scenario)
        point = initial_point(scenario, design.model)
        design.controller.reset(point.command, [point.load_flow, math.nan])
        controller = design.controller
    # The meter lag in the feedback path does not depend on where the switched-plant step comes from (--run or
    # --scenario): it is the scenario's meter, else what the controller file records, else none.
    lag = 0.0
    if scenario is not None:
        lag = scenario.flow_sensor.time_constant
    elif args.controller is not None:
        # The loop that ran: y is the turbine meter's sample, so its lag is in the feedback path. The file
        # says what that lag was: an estimator models it (flow_time_constant); a PI/PID on the raw meter was
        # tuned with it (tuning.spec.sensor_time_constant_s).
        from controllers.kalman import EstimatedController

        if isinstance(controller, EstimatedController):
            lag = controller.estimator.flow_time_constant
        else:
            spec = (json.loads(Path(args.controller).read_text()).get("tuning") or {}).get("spec") or {}
            lag = float(spec.get("sensor_time_constant_s") or 0.0)
    if args.meter_lag_ms is not None:
        lag = args.meter_lag_ms * 1e-3
    run = None
    if args.run:
        run = load_run_step(args.run)
    elif scenario is not None:
        run = run_step_from_loop(run_on_scenario(scenario, controller), source=f"{scenario.name}, switched plant")
    analysis = analyze_loop(controller, model, sensor_time_constant=lag, ac_sweep=load_ac_sweep(model_path),
                            run=run, label=describe_controller(controller))
    files = write_loop_report(analysis, args.out)
    m = analysis.margins
    print(f"{analysis.label}: crossover {m['crossover_hz']:.3g} Hz, phase margin {m['phase_margin_deg']:.1f} deg, "
          f"gain margin {m['gain_margin_db']:.1f} dB, delay margin {1e3 * m['delay_margin_s']:.0f} ms "
          f"({m['delay_margin_samples']:.1f} samples), Ms {m['max_sensitivity']:.3f}, "
          f"Mt {m['max_complementary_sensitivity']:.3f}, bandwidth {m['bandwidth_hz']:.3g} Hz; "
          f"wrote {len(files)} files to {args.out}")

# --- end of pwmctl report -----------------------------------------------------------------------------------


def _cmd_export(args: argparse.Namespace) -> None:
    from controllers.base import load_controller
    from pwmctl.export.c import ExportError, generate_c
    from pwmctl.output import write_outputs

    if args.target not in EXPORT_TARGETS:
        raise CliError(f"--target {args.target}: must be one of {', '.join(EXPORT_TARGETS)}")
    block = load_controller(args.controller)
    try:
        export = generate_c(block)
    except ExportError as exc:
        raise CliError(f"{args.controller}: {exc}") from None

    if args.target == "fmu":
        from pwmctl.export.fmu import build_fmu, operating_outputs

        name = f"{FMU_MODEL_NAME}.fmu"

        def write_fmu(path: str) -> None:
            build_fmu(export, path, model_name=FMU_MODEL_NAME, initial_outputs=operating_outputs(block))

        try:
            write_outputs(args.out, {name: write_fmu})
        except ExportError as exc:  # FmuError: FMPy's headers or gcc missing, gcc failed
            problem = " | ".join(line.strip() for line in str(exc).splitlines() if line.strip())
            raise CliError(f"{Path(args.out) / name}: {problem}") from None
        print(f"wrote {name} to {args.out} (FMI 2.0 co-simulation of the {export.kind} block, "
              f"step {export.sample_time:g} s)")
        return

    def writer(text: str) -> Callable[[str], None]:
        def write(path: str) -> None:
            Path(path).write_text(text)
        return write

    files = write_outputs(args.out, {name: writer(text) for name, text in export.files.items()})
    print(f"wrote {', '.join(f.name for f in files)} to {args.out}")


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of ``pwmctl``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        release = version("pwmctl")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree that is not installed
        release = "unknown (not installed)"
    parser = _Parser(prog="pwmctl", description="PWM flow-control valve toolkit (Omara 1992).",
                     epilog="examples:\n  pwmctl run scenarios/setpoint-step.toml --out out/step\n"
                     "  pwmctl cycle --sleeve-factor 3.5 --load-pressure-bar 65\n  pwmctl COMMAND --help",
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"pwmctl {release}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_SubParser)

    p = sub.add_parser("cycle", epilog=_examples("cycle"),
                       help="periodic steady state of one operating point")
    _plant_options(p, rtol=True)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_cycle)

    p = sub.add_parser("simulate", epilog=_examples("simulate"),
                       help="transient run from t = 0: time series CSV and a Fig. 3.3 plot")
    _plant_options(p, rtol=True)
    p.add_argument("--duration", type=float, default=0.05, help="simulated time [s] (default 0.05)")
    p.add_argument("--initial-pressure-bar", type=float, default=0.0, help="pump pressure at t = 0 [bar], with "
                   "--start rest (default 0)")
    p.add_argument("--start", choices=["rest", "periodic"], default="rest", help="full plant: start from rest "
                   "(default) or from its periodic steady state at the preset's command")
    p.add_argument("--out", help="output folder for timeseries.csv, timeseries.png, summary.json")
    p.add_argument("--json", action="store_true", help="write no files; print a JSON summary")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("map", epilog=_examples("map"),
                       help="the studies of Figs. 3.4, 3.5, 3.6, 3.9 and 3.10 as CSV and PNG")
    _plant_options(p, operating=False, rtol=True)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--positions", type=int, default=21, help="normalized sleeve positions per curve (default 21)")
    p.add_argument("--load-pressures-bar", type=_float_list, default=[5, 20, 65, 100, 140],
                   help="comma-separated load pressures [bar]")
    p.add_argument("--shaft-speeds-rpm", type=_float_list, default=[900, 1800, 3600, 7200, 14400],
                   help="comma-separated shaft speeds for Fig. 3.9 [rpm]")
    p.add_argument("--shaft-diameters-mm", type=_float_list, default=[19.05, 38.1],
                   help="comma-separated shaft diameters for Fig. 3.10 [mm]")
    p.add_argument("--relief-pressure-bar", type=float,
                   help="pump pressure of the meter-in and pressure-centering baselines (default: top load + 10)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_map)

    p = sub.add_parser("calibrate", epilog=_examples("calibrate"),
                       help="fit the porting travel per cycle to a reported QL/QP")
    _plant_options(p)
    p.add_argument("--load-flow-ratio", type=float, required=True, help="reported QL/QP as a fraction")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("study", epilog=_examples("study"),
                       help="studies of the full plant: `study accumulator`")
    p.add_argument("name", choices=["accumulator"], help="which study")
    _plant_options(p, default_preset="omara-rig")
    p.add_argument("--volumes-cc", type=_float_list, default=[50, 100, 125, 250, 500, 1000, 2000],
                   help="comma-separated accumulator volumes [cc]")
    p.add_argument("--out", help="output folder for accumulator.csv and accumulator.png")
    p.add_argument("--json", action="store_true", help="print the rows as one JSON list; write nothing")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_study)

    p = sub.add_parser("identify", epilog=_examples("identify"),
                       help="identify the cycle-averaged plant from experiments on the switched plant")
    _plant_options(p, default_preset="omara-rig")
    p.add_argument("--out", required=True, help="output folder: model.json, frequency_response.csv, PNGs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_identify)

    p = sub.add_parser("run", epilog=_examples("run"),
                       help="run a scenario (TOML): tune, close the loop on the switched plant, measure")
    p.add_argument("scenario", help="scenario file, e.g. scenarios/setpoint-step.toml, or a built-in scenario's name "
                   "(setpoint-step; `pwmctl scenario list`)")
    p.add_argument("--out", help="output folder: timeseries.csv, metrics.json, controller.json, report.html")
    p.add_argument("--controller", choices=["pi", "pid", "mpc"], help="override the scenario's controller.kind")
    p.add_argument("--feedback", choices=["estimate", "measurement"], help="override controller.feedback")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--scheduler", metavar="ADDRESS", help="a scenario with [sweep]: run it on this Dask scheduler "
                   "(tcp://host:8786) instead of local processes")
    p.add_argument("--workers", type=int, metavar="N", help="a scenario with [sweep]: local processes (default: "
                   "one per core; 1 runs in this process)")
    p.set_defaults(func=_cmd_run)

    # --- pwmctl report ---
    p = sub.add_parser("report", epilog=_examples("report"),
                       help="linear analysis of a controller on the identified model: margins, Bode, "
                       "Nyquist, root locus, step beside a switched-plant run (report.html)")
    p.add_argument("--model", help="identified model file (model.json of pwmctl identify); default with "
                   "--scenario: the scenario's model.file")
    p.add_argument("--controller", help="controller file (controller.json of pwmctl run); default with "
                   "--scenario: the controller the scenario designs")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--run", help="a pwmctl run output folder: its step is shown beside the linear one")
    source.add_argument("--scenario", help="a scenario file: the controller is run on its switched plant")
    p.add_argument("--meter-lag-ms", type=float, help="flow meter lag in the feedback path [ms] (default: the "
                   "scenario's meter with --scenario; else the lag the controller file records (its estimator's "
                   "meter model, or the lag a PI/PID was tuned with); else none: H = 1/z)")
    p.add_argument("--out", required=True, help="output folder: report.html, loop.json, PNG and SVG figures")
    p.set_defaults(func=_cmd_report)
    # --- end of pwmctl report ---

    p = sub.add_parser("export", epilog=_examples("export"),
                       help="export a controller file as C99 (pwmctl_ctrl.c/.h) or as an FMI 2.0 "
                       "co-simulation FMU (pwmctl_ctrl.fmu)")
    p.add_argument("controller", help="controller file (controller.json of pwmctl run)")
    p.add_argument("--target", default="c", metavar="{c,fmu}", help="c: pwmctl_ctrl.c and .h (default); fmu: "
                   "pwmctl_ctrl.fmu, compiled with gcc against FMPy's FMI headers (pip install 'pwmctl[fmu]')")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("scenario", epilog=_examples("scenario"),
                       help="scenario files: list the built-in ones, make a new one from one, check one, print the "
                       "JSON Schema of the format")
    p.add_argument("action", choices=["list", "new", "check", "schema"], help="list: the built-in scenarios; new "
                   "NAME: a commented copy of a built-in scenario; check FILE: read and check it; schema: the JSON "
                   "Schema, for editors")
    p.add_argument("name", nargs="?", help="new: the new scenario's name; check: the file (or a built-in name)")
    p.add_argument("--from", dest="source", default="setpoint-step", metavar="BUILTIN",
                   help="new: the built-in scenario to start from (default setpoint-step; `pwmctl scenario list`)")
    p.add_argument("--out", help="new: the file or folder to write (default NAME.toml here)")
    p.set_defaults(func=_cmd_scenario)

    p = sub.add_parser("params", epilog=_examples("params"),
                       help="list every parameter with its value and unit")
    _plant_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_params)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``pwmctl``; return the exit code."""
    from pwmctl.valve.simulate import SimulationError

    parser = build_parser()
    args = parser.parse_args(argv)
    from pwmctl.threads import single_threaded_blas

    try:
        code = single_threaded_blas(args.func)(args)
        sys.stdout.flush()
    except BrokenPipeError:  # the reader went away (`pwmctl ... --json | head`): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit's own flush stays quiet
        return 0
    except (ParameterError, CliError, SimulationError, OSError) as exc:
        print(f"pwmctl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return code or 0


if __name__ == "__main__":
    sys.exit(main())
