"""The ``pwmctl`` command: a thin layer over the Python API. Units appear only here, in the option names.

This module holds the parser and :func:`main`; the commands are in :mod:`pwmctl.cli.plant_commands` (the valve and
the rig) and :mod:`pwmctl.cli.loop_commands` (the closed loop), what they share in :mod:`pwmctl.cli.common`.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Sequence

from pwmctl.cli.common import CliError, _number, _number_list, _Parser, _plant_options, _SubParser
from pwmctl.cli.compare_command import add_compare_parser
from pwmctl.cli.loop_commands import _cmd_cosim, _cmd_export, _cmd_limit, _cmd_report, _cmd_run, _cmd_scenario
from pwmctl.cli.plant_commands import (
    _cmd_calibrate,
    _cmd_cycle,
    _cmd_experiment,
    _cmd_export_plant,
    _cmd_identify,
    _cmd_map,
    _cmd_params,
    _cmd_record,
    _cmd_simulate,
    _cmd_study,
)
from pwmctl.cli.tune_command import add_tune_parser
from pwmctl.params import ParameterError

#: Examples shown by ``pwmctl COMMAND --help``.
EXAMPLES: dict[str, tuple[str, ...]] = {
    "cycle": (
        "pwmctl cycle --sleeve-factor 3.5 --load-pressure-bar 65 --shaft-rpm 1800",
        "pwmctl cycle --preset omara-rig --json",
    ),
    "simulate": (
        "pwmctl simulate --duration 0.05 --out out/fig3-3",
        "pwmctl simulate --preset omara-rig --duration 2 --json",
        "pwmctl simulate --preset omara-rig --command CMD.csv --set sensors.flow.sample_rate_hz=100 --out out/rec",
    ),
    "map": (
        "pwmctl map --out out/maps",
        "pwmctl map --positions 11 --load-pressures-bar 20,65 --out out/quick",
    ),
    "calibrate": (
        "pwmctl calibrate --sleeve-factor 3.5 --load-pressure-bar 65 --shaft-rpm 1800 --load-flow-ratio 0.3623",
        "pwmctl calibrate --preset omara-rig --data out/rec/measured.csv --fit load.needle_valve_area_mm2,"
        "load.precharge_pressure_bar --set sensors.flow.sample_rate_hz=100 --out out/cal",
    ),
    "study": (
        "pwmctl study accumulator --json",
        "pwmctl study accumulator --volumes-cc 125,250,500 --out out/acc",
    ),
    "identify": (
        "pwmctl identify --out out/model",
        "pwmctl identify --set load.needle_valve_area_mm2=1.0 --out out/m2",
        "pwmctl identify --data out/rec/measured.csv --meter-bandwidth-hz 8 --out out/m-rig",
    ),
    "experiment": (
        "pwmctl experiment --preset omara-rig --out out/plan",
        "pwmctl experiment --flows-lpm 4,6 --amplitude-mm 0.5 --out out/plan2",
    ),
    "record": (
        "pwmctl record out/rec/measured.csv",
        "pwmctl record rig.mat --columns time_s=t,load_flow_measured_lpm=Q1,sleeve_command_mm=x_cmd --json",
    ),
    "run": (
        "pwmctl run scenarios/setpoint-step.toml --out out/step",
        "pwmctl run scenarios/load-disturbance.toml --controller mpc --json",
    ),
    "limit": (
        "pwmctl limit setpoint-step --out out/limit",
        "pwmctl limit scenarios/load-disturbance.toml --json",
    ),
    "report": (
        "pwmctl report --scenario scenarios/setpoint-step.toml --out out/loop",
        "pwmctl report --model M.json --controller out/step/controller.json --run out/step --out out/loop",
    ),
    "compare": (
        "pwmctl compare out/step out/step-mpc --out out/compare",
        "pwmctl compare out/step out/cosim --label run --label cosim --out out/run-vs-cosim",
        "pwmctl compare --scenario setpoint-step out/step/controller.json out/step-mpc/controller.json --out out/c2",
    ),
    "tune": (
        "pwmctl tune setpoint-step --out out/tuned",
        "pwmctl tune scenarios/setpoint-step-mpc.toml --port 5007 --out out/tuned-mpc",
    ),
    "export": (
        "pwmctl export out/step/controller.json --out out/c",
        "pwmctl export out/step/controller.json --target fmu --out out/fmu",
    ),
    "export-plant": (
        "pwmctl export-plant --preset omara-rig --out out/plant",
        "pwmctl export-plant --preset omara1992 --sleeve-factor 3 --out out/plant-thesis",
        "pwmctl export-plant --preset omara-rig --target fmu --out out/plant-fmu",
    ),
    "cosim": (
        "pwmctl cosim setpoint-step --out out/cosim",
        "pwmctl cosim scenarios/load-disturbance.toml --compare --out out/cosim-load",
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


class _Version(argparse.Action):
    """``--version``: the installed release, looked up only when asked (the lookup scans the installed packages)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        from importlib.metadata import PackageNotFoundError, version

        try:
            release = version("pwmctl")
        except PackageNotFoundError:  # pragma: no cover - a source tree that is not installed
            release = "unknown (not installed)"
        print(f"pwmctl {release}")
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of ``pwmctl``."""
    parser = _Parser(prog="pwmctl", description="PWM flow-control valve toolkit (Omara 1992).",
                     epilog="examples:\n  pwmctl run scenarios/setpoint-step.toml --out out/step\n"
                     "  pwmctl cycle --sleeve-factor 3.5 --load-pressure-bar 65\n  pwmctl COMMAND --help",
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action=_Version, nargs=0, help="print the release and exit")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_SubParser)

    p = sub.add_parser("cycle", epilog=_examples("cycle"),
                       help="periodic steady state of one operating point")
    _plant_options(p, rtol=True)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_cycle)

    p = sub.add_parser("simulate", epilog=_examples("simulate"),
                       help="transient run from t = 0: time series CSV and a Fig. 3.3 plot")
    _plant_options(p, rtol=True)
    p.add_argument("--duration", type=_number(0.0, 3600.0, "s", low_open=True),
                   default=None, help="simulated time [s] (default 0.05)")
    p.add_argument("--command", dest="command_file", metavar="CSV",
                   help="replay a command history on the full plant, open loop: a CSV with time_s, "
                   "sleeve_command_mm and optionally valve_speed_rpm, pump_speed_rpm, needle_valve_area_mm2, "
                   "each held from its row's time; writes measured.csv (what the sensors "
                   "logged; --set sensors.flow.sample_rate_hz=100 and the like choose them) and timeseries.csv "
                   "(the true signals at the same instants)")
    p.add_argument("--seed", type=_number(0, 2**32 - 1, integer=True), default=None,
                   help="with --command: seed of the sensors' noise (default 0)")
    p.add_argument("--initial-pressure-bar", type=_number(0.0, 1.0e4, "bar"),
                   default=0.0, help="pump pressure at t = 0 [bar], with "
                   "--start rest (default 0)")
    p.add_argument("--start", choices=["rest", "periodic"], default=None, help="full plant: start from rest "
                   "(default) or from its periodic steady state at the preset's command (with --command: at the "
                   "first row's, the default there)")
    p.add_argument("--out", help="output folder for timeseries.csv, timeseries.png, summary.json")
    p.add_argument("--json", action="store_true", help="write no files; print a JSON summary")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("map", epilog=_examples("map"),
                       help="the studies of Figs. 3.4, 3.5, 3.6, 3.9 and 3.10 as CSV and PNG")
    _plant_options(p, operating=False, rtol=True)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--positions", type=_number(2, 1001, integer=True),
                   default=21, help="normalized sleeve positions per curve (default 21)")
    p.add_argument("--load-pressures-bar", type=_number_list(0.0, 1.0e4, "bar", low_open=True),
                   default=[5, 20, 65, 100, 140],
                   help="comma-separated load pressures [bar]")
    p.add_argument("--shaft-speeds-rpm", type=_number_list(1.0, 1.0e5, "rpm"), default=[900, 1800, 3600, 7200, 14400],
                   help="comma-separated shaft speeds for Fig. 3.9 [rpm]")
    p.add_argument("--shaft-diameters-mm", type=_number_list(1.0e-3, 1.0e3, "mm"), default=[19.05, 38.1],
                   help="comma-separated shaft diameters for Fig. 3.10 [mm]")
    p.add_argument("--relief-pressure-bar", type=_number(0.0, 1.0e4, "bar", low_open=True),
                   help="pump pressure of the meter-in and pressure-centering baselines (default: top load + 10)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_map)

    p = sub.add_parser("calibrate", epilog=_examples("calibrate"),
                       help="fit the porting travel per cycle to a reported QL/QP (--load-flow-ratio), or fit "
                       "physical parameters of the full plant to a rig's record (--data with --fit)")
    _plant_options(p)
    p.add_argument("--load-flow-ratio", type=_number(0.0, 1.0, low_open=True, high_open=True),
                   help="reported QL/QP as a fraction (the thesis's porting-travel calibration)")
    p.add_argument("--data", metavar="RECORD", help="a rig's record (CSV or .mat, as pwmctl record reads): fit "
                   "--fit's parameters to its flow by simulating the full plant on its commands")
    p.add_argument("--fit", metavar="NAME,NAME", help="with --data: the parameters to fit, by the names `pwmctl "
                   "params --preset omara-rig` lists, e.g. load.needle_valve_area_mm2,load.precharge_pressure_bar")
    p.add_argument("--columns", default="", metavar="NAME=SOURCE,...", help="with --data: the file's names for the "
                   "record's columns, e.g. time_s=t,load_flow_measured_lpm=Q1")
    p.add_argument("--workers", type=_number(1, 64, integer=True), default=2, metavar="N",
                   help="with --data: processes for the Jacobian's columns (default 2; 1 runs in this process)")
    p.add_argument("--out", help="with --data: output folder for preset.toml, calibration.json, calibration.png, "
                   "flow.csv")
    p.add_argument("--quiet", action="store_true", help="with --data: no progress lines")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("study", epilog=_examples("study"),
                       help="studies of the full plant: `study accumulator`")
    p.add_argument("name", choices=["accumulator"], help="which study")
    _plant_options(p, default_preset="omara-rig")
    p.add_argument("--volumes-cc", type=_number_list(0.0, 1.0e5, "cc", low_open=True),
                   default=[50, 100, 125, 250, 500, 1000, 2000],
                   help="comma-separated accumulator volumes [cc]")
    p.add_argument("--out", help="output folder for accumulator.csv and accumulator.png")
    p.add_argument("--json", action="store_true", help="print the rows as one JSON list; write nothing")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_study)

    p = sub.add_parser("identify", epilog=_examples("identify"),
                       help="identify the cycle-averaged plant from experiments on the switched plant, or from a "
                       "rig's logged record (--data)")
    _plant_options(p, default_preset="omara-rig")
    p.add_argument("--data", metavar="RECORD",
                   help="identify from this record (CSV or .mat: time_s, sleeve_command_mm, "
                   "load_flow_measured_lpm, ...; `pwmctl record` checks one) instead of the simulator; the preset "
                   "gives the stroke, the valve speed (unless the record logs it) and the averaged model beside it")
    p.add_argument("--columns", metavar="NAME=SOURCE,...",
                   help="with --data: map the record's columns onto the logger's names, e.g. time_s=t")
    p.add_argument("--meter-bandwidth-hz", type=_number(0.1, 1e4, "Hz"),
                   help="with --data: the flow meter's first-order bandwidth, divided out (default: estimated "
                   "with the model)")
    p.add_argument("--validation-fraction", type=_number(0.1, 0.5),
                   help="with --data: the last part of each operating point held out for validation, in "
                   "[0.1, 0.5] (default 0.3)")
    p.add_argument("--out", required=True, help="output folder: model.json, frequency_response.csv, PNGs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_identify)

    p = sub.add_parser("experiment", epilog=_examples("experiment"),
                       help="plan the identification experiments a rig operator runs: command files (steps, PRBS, "
                       "multisine) around chosen operating points, with the responses the simulator predicts")
    _plant_options(p, operating=False, default_preset="omara-rig")
    p.add_argument("--flows-lpm", type=_number_list(0.0, 1e3, "L/min", low_open=True), default=[5.0],
                   help="operating points, as mean load flows [L/min] (default 5)")
    p.add_argument("--amplitude-mm", type=_number(0.0, 5.0, "mm", low_open=True), default=0.25,
                   help="largest amplitude [mm] (default 0.25); halved where the plant is not linear over it")
    p.add_argument("--step-seconds", type=_number(1.0, 60.0, "s"), default=5.0, help="each step's hold [s]")
    p.add_argument("--prbs-seconds", type=_number(5.0, 600.0, "s"), default=40.0, help="PRBS length [s]")
    p.add_argument("--multisine-band-hz", type=_number(0.0, 1e4, "Hz", low_open=True), default=10.0,
                   help="the multisine's highest frequency [Hz] (default 10)")
    p.add_argument("--seed", type=_number(0, 2**32 - 1, integer=True), default=3, help="the PRBS's seed (default 3)")
    p.add_argument("--out", required=True, help="output folder: the command files, their predicted responses, "
                   "plan.json, plan.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_experiment)

    p = sub.add_parser("record", epilog=_examples("record"),
                       help="read and check a rig's logged record (CSV or MATLAB .mat): its span, rates, missing "
                       "samples and ranges, and whether identification can use it")
    p.add_argument("file", help="the record: time_s, sleeve_command_mm, load_flow_measured_lpm, optionally "
                   "pump_pressure_measured_bar, valve_speed_rpm")
    p.add_argument("--columns", default="", metavar="NAME=SOURCE,...", help="the file's names for the record's "
                   "columns, e.g. time_s=t,load_flow_measured_lpm=Q1")
    p.add_argument("--preset", default="omara-rig", metavar="NAME", help="the plant whose stroke the command must "
                   "keep to (default omara-rig)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_record)

    p = sub.add_parser("run", epilog=_examples("run"),
                       help="run a scenario (TOML): tune, close the loop on the switched plant, measure")
    p.add_argument("scenario", help="scenario file, e.g. scenarios/setpoint-step.toml, or a built-in scenario's name "
                   "(setpoint-step; `pwmctl scenario list`)")
    p.add_argument("--out", help="output folder: timeseries.csv, metrics.json, controller.json, report.html (and "
                   "limit_timeseries.csv, the physical limit's trajectory, unless --no-limit)")
    # the kinds of pwmctl.closedloop.scenario.CONTROLLER_KINDS (not imported: the CLI starts without numpy)
    p.add_argument("--controller", choices=["pi", "pid", "scheduled-pi", "scheduled-pid", "mpc", "nmpc"],
                   help="override the scenario's controller.kind")
    p.add_argument("--feedback", choices=["estimate", "measurement"], help="override controller.feedback")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--no-limit", action="store_true", help="skip the physical limit (pwmctl limit) and the "
                   "metrics' *_vs_limit ratios: a few seconds less")
    p.add_argument("--scheduler", metavar="ADDRESS", help="a scenario with [sweep]: run it on this Dask scheduler "
                   "(tcp://host:8786) instead of local processes")
    p.add_argument("--workers", type=_number(1, 1024, integer=True),
                   metavar="N", help="a scenario with [sweep]: local processes (default: "
                   "one per core; 1 runs in this process)")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("limit", epilog=_examples("limit"),
                       help="the physical limit of a scenario: optimal sleeve commands on the nonlinear averaged "
                       "model, replayed on the switched plant (limit.json, limit_timeseries.csv, limit.png)")
    p.add_argument("scenario", help="scenario file or a built-in scenario's name")
    p.add_argument("--out", help="output folder: limit.json, limit_timeseries.csv, limit.png")
    p.add_argument("--json", action="store_true", help="print limit.json's contents")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_limit)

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
    p.add_argument("--meter-lag-ms", type=_number(0.0, 1.0e4, "ms"),
                   help="flow meter lag in the feedback path [ms] (default: the "
                   "scenario's meter with --scenario; else the lag the controller file records (its estimator's "
                   "meter model, or the lag a PI/PID was tuned with); else none: H = 1/z)")
    p.add_argument("--out", required=True, help="output folder: report.html, loop.json, PNG and SVG figures")
    p.set_defaults(func=_cmd_report)
    # --- end of pwmctl report ---
    add_compare_parser(sub, _examples("compare"))
    add_tune_parser(sub, _examples("tune"))

    p = sub.add_parser("export", epilog=_examples("export"),
                       help="export a controller file as C99 (pwmctl_ctrl.c/.h) or as an FMI 2.0 "
                       "co-simulation FMU (pwmctl_ctrl.fmu)")
    p.add_argument("controller", help="controller file (controller.json of pwmctl run)")
    p.add_argument("--target", default="c", metavar="{c,fmu}", help="c: pwmctl_ctrl.c and .h (default); fmu: "
                   "pwmctl_ctrl.fmu, compiled with gcc against FMPy's FMI headers (pip install 'pwmctl[fmu]')")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("export-plant", epilog=_examples("export-plant"),
                       help="export the full switched plant as C99 (pwmctl_plant.c/.h, plant.json) or as an FMI "
                       "2.0 co-simulation FMU (pwmctl_plant.fmu) for a hardware-in-the-loop target, from its "
                       "periodic state at the preset's operating point")
    _plant_options(p, default_preset="omara-rig")
    p.add_argument("--target", default="c", metavar="{c,fmu}", help="c: pwmctl_plant.c and .h, plant.json "
                   "(default); fmu: pwmctl_plant.fmu, FMI 2.0 co-simulation, compiled with gcc against FMPy's FMI "
                   "headers (pip install 'pwmctl[fmu]')")
    p.add_argument("--seed", type=_number(0, 2**31 - 1, integer=True), default=0,
                   help="seed of the transducers' noise in the plant (the FMU's sensor_seed; plant.json's seeds for "
                   "pwmctl_plant_set_sensor_reading): the flow sensor's generator from it, the pressure sensor's "
                   "from it + 1 (default 0); the noise level, quantization and range are --set sensors.flow.* and "
                   "sensors.pressure.* keys")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_cmd_export_plant)

    p = sub.add_parser("cosim", epilog=_examples("cosim"),
                       help="co-simulate a scenario: the exported controller FMU against the exported plant FMU under "
                       "an FMI 2.0 master (timeseries.csv, metrics.json, report.html, controller.fmu, plant.fmu)")
    p.add_argument("scenario", help="scenario file or a built-in scenario's name (without [sweep])")
    p.add_argument("--out", help="output folder: timeseries.csv, metrics.json, controller.json, report.html, "
                   "controller.fmu, plant.fmu (and comparison.json with --compare)")
    p.add_argument("--compare", action="store_true", help="also run pwmctl run's loop, with the FMU's one-sample "
                   "delay and without, and report how the co-simulation differs from each (comparison.json)")
    p.add_argument("--json", action="store_true", help="print the metrics (and the comparison) as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_cosim)

    p = sub.add_parser("scenario", epilog=_examples("scenario"),
                       help="scenario files: list the built-in ones, make a new one from one, check one, print the "
                       "JSON Schema of the format")
    p.add_argument("action", choices=["list", "new", "check", "schema"], help="list: the built-in scenarios; new "
                   "NAME: a commented copy of a built-in scenario; check FILE: read and check it; schema: the JSON "
                   "Schema, for editors")
    p.add_argument("name", nargs="?", help="new: the new scenario's name; check: the file (or a built-in name)")
    p.add_argument("--from", dest="source", default="setpoint-step", metavar="BUILTIN",
                   help="new: the built-in scenario to start from (default setpoint-step; `pwmctl scenario list`)")
    p.add_argument("--to", help="new: the file or folder to write (default NAME.toml here)")
    p.set_defaults(func=_cmd_scenario)

    p = sub.add_parser("params", epilog=_examples("params"),
                       help="list every parameter with its value and unit")
    _plant_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_params)
    return parser


#: The arguments that name files or folders (by their dest), and how a message names each.
_PATH_ARGUMENTS = {"scenario": "scenario", "model": "--model", "controller": "controller", "run": "--run",
                   "to": "--to", "name": "name", "data": "--data", "designs": "design"}


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``pwmctl``; return the exit code."""
    from pwmctl.valve.simulate import SimulationError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a refused argument (one line on stderr, 2), or --help / --version (0)
        return exc.code if isinstance(exc.code, int) else 2
    from pwmctl.output import check_output_folder, check_path
    from pwmctl.threads import single_threaded_blas

    def terminated(signum: int, frame: object) -> None:  # TERM ends a command as Ctrl-C does
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, terminated)
    except ValueError:  # not the main thread (main() called from a worker thread): leave TERM as it is
        previous = None
    try:
        for dest, flag in _PATH_ARGUMENTS.items():  # every path given, checked once, before any use
            value = getattr(args, dest, None)
            for path in [value] if isinstance(value, str) else value if isinstance(value, list) else []:
                check_path(path, flag)
        if getattr(args, "out", None) is not None:
            check_output_folder(args.out)  # before the work: a refusal after a minute of work helps nobody
        code = single_threaded_blas(args.func)(args)
        sys.stdout.flush()
    except (KeyboardInterrupt, SystemError) as exc:
        # Ctrl-C inside compiled code surfaces as "CPUDispatcher(...) returned a result with an exception set",
        # caused by another SystemError (numba's unpickler), caused by the KeyboardInterrupt: walk the chain.
        cause, seen = exc, 0
        while cause is not None and not isinstance(cause, KeyboardInterrupt) and seen < 20:
            cause, seen = cause.__cause__ or cause.__context__, seen + 1
        if not isinstance(cause, KeyboardInterrupt):
            raise
        print(f"pwmctl {args.command}: interrupted; nothing written", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (`pwmctl ... --json | head`): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit's own flush stays quiet
        return 0
    except (ParameterError, CliError, SimulationError, OSError) as exc:
        print(f"pwmctl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return code or 0
