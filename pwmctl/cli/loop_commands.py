"""The commands on the closed loop: run (and its sweeps), report, export, scenario."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pwmctl.cli.common import (
    EXPORT_TARGETS,
    FMU_MODEL_NAME,
    CliError,
    _announce_compilation,
    _print_json,
    _Progress,
    _scenario_file,
    _Stages,
)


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
    target = Path(args.to) if args.to else Path(f"{args.name}.toml")
    if target.is_dir():
        target = target / f"{args.name}.toml"
    if target.exists():
        raise CliError(f"{target}: exists; scenario new does not overwrite (give another NAME or --to)")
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
    # One file into a folder of the user's: written beside its name, then linked in (which fails if it exists).
    import os
    import tempfile

    fd, temp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent or ".")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(out)
        os.link(temp, target)
    except FileExistsError:
        raise CliError(f"{target}: exists; scenario new does not overwrite (give another NAME or --to)") from None
    finally:
        os.unlink(temp)
    print(f"wrote {target} (from the built-in {args.source}); check it with `pwmctl scenario check {target}`")


def _json_writer(obj: object, exact: bool) -> Callable[[str], None]:
    """Return a writer of ``obj`` as JSON: exact (every digit) or readable (rounded for reading)."""
    from pwmctl.output import json_ready, readable

    def write(path: str) -> None:
        with open(path, "w") as fh:
            json.dump(json_ready(obj) if exact else readable(obj), fh, indent=1, allow_nan=False)
            fh.write("\n")
    return write


def _summary_parts(scenario: Any, m: dict[str, Any]) -> list[str]:
    """Return the phrases of a run's one-line summary (``pwmctl run``, ``pwmctl cosim``)."""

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
    ratios = [f"{name} {m[key]:.2f}x" for name, key in (("rise", "rise_time_vs_limit"),
                                                         ("settling", "settling_time_vs_limit"),
                                                         ("recovery", "recovery_time_vs_limit"))
              if m.get(key) is not None]
    if ratios:
        parts.append("against the physical limit: " + ", ".join(ratios))
    return parts


def _cmd_run(args: argparse.Namespace) -> int | None:
    import dataclasses

    from pwmctl.closedloop.runner import run_scenario
    from pwmctl.closedloop.scenario_file import load_scenario
    from pwmctl.output import write_outputs
    from pwmctl.reports.scenario import scenario_report_writers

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
    limit_note = ""
    with_limit = not args.no_limit
    if with_limit:
        from pwmctl.output import read_json

        if "nonlinear_model" not in read_json(scenario.model_path, "model"):
            with_limit = False
            limit_note = (f"; no physical limit: {scenario.model_path.name} has no nonlinear model "
                          "(identify the plant again with pwmctl identify)")
    result = run_scenario(scenario, progress=progress, limit=with_limit)
    m = result.metrics

    if args.out:
        progress("report", 0, 1)
        writers = {"timeseries.csv": result.loop.write_csv, "metrics.json": _json_writer(m, exact=False),
                   "controller.json": _json_writer(result.controller_file, exact=True),
                   **scenario_report_writers(result)}
        if result.limit is not None:  # its trajectory, which pwmctl compare draws beside the run's
            from pwmctl.output import write_columns_csv

            writers["limit_timeseries.csv"] = lambda path: write_columns_csv(path, result.limit.columns())
        files = write_outputs(args.out, writers)
        progress("report", 1, 1)
    if args.json:
        _print_json(m)
        return

    parts = _summary_parts(scenario, m)
    where = f"; wrote {len(files)} files to {args.out}" if args.out else ""
    if m.get("limit_note"):
        limit_note = "; " + m["limit_note"]
    print(f"{scenario.name} ({m['controller']} on the {m['feedback']}): " + ", ".join(parts) + where + limit_note)


def _cmd_limit(args: argparse.Namespace) -> None:
    from pwmctl.closedloop.limit import compute_limit
    from pwmctl.closedloop.scenario_file import load_scenario
    from pwmctl.output import readable, write_columns_csv, write_outputs
    from pwmctl.reports.figures import save_figure
    from pwmctl.reports.scenario import limit_figure

    if args.out and Path(args.out).exists() and not Path(args.out).is_dir():
        raise CliError(f"--out {args.out!r} exists and is not a directory")
    scenario = load_scenario(_scenario_file(args.scenario))
    if scenario.sweep is not None:
        raise CliError(f"{args.scenario}: has a [sweep] table; the physical limit is of one plant (give a scenario "
                       "without [sweep])")
    _announce_compilation(args.quiet)
    progress = _Stages(f"limit {scenario.name}", enabled=not args.quiet, bars=())
    progress("optimal control", 0, 1)
    limit = compute_limit(scenario, progress=lambda d, n: progress("optimal control", d, n))
    data = limit.to_json()
    files: list[Any] = []
    if args.out:
        def write_json(path: str) -> None:
            with open(path, "w") as fh:
                json.dump(readable(data), fh, indent=1, allow_nan=False)
                fh.write("\n")

        files = write_outputs(args.out, {
            "limit.json": write_json,
            "limit_timeseries.csv": lambda path: write_columns_csv(path, limit.columns()),
            "limit.png": lambda path: save_figure(limit_figure(limit), path)})
    if args.json:
        _print_json(data)
        return
    m = limit.metrics

    def shown(value: Any, unit: str, never: str = "-") -> str:
        return never if value is None else f"{value:.3g} {unit}".rstrip()

    parts = []
    if scenario.reference.steps:
        parts.append(f"rise {shown(m.get('rise_time_s'), 's')}, overshoot {shown(m.get('overshoot_pct'), '%')}, "
                     f"settling (2 %) {shown(m.get('settling_time_s'), 's', 'never')}")
    for d in m.get("disturbances", []):
        parts.append(f"{d['kind']} at {d['at_s']:g} s: peak error {shown(d.get('peak_error_lpm'), 'L/min')}, "
                     f"recovery {shown(d.get('recovery_time_s'), 's', 'never')}")
    if not parts:
        parts.append("no reference step and no plant disturbance: nothing to optimize")
    where = f"; wrote {len(files)} files to {args.out}" if args.out else ""
    print(f"{scenario.name}, physical limit on the switched plant: " + "; ".join(parts) + where)


def _cmd_sweep(args: argparse.Namespace, scenario: Any) -> int:
    """Run a scenario's sweep (local processes or a Dask cluster); write sweep.csv, sweep.json and two PNGs."""
    import importlib.util
    import signal

    from pwmctl.closedloop.executors import ExecutorError, run_sweep

    if args.scheduler is not None:
        if args.workers is not None:
            raise CliError("--workers is for local processes; with --scheduler the cluster's workers run the sweep")
        if importlib.util.find_spec("distributed") is None:
            raise CliError(f"--scheduler {args.scheduler}: dask.distributed is not installed "
                           "(pip install 'pwmctl[dask]')")
    bar = _Progress(f"sweep {scenario.name}", enabled=not args.quiet and not args.json)
    try:
        result = run_sweep(scenario, scheduler=args.scheduler, workers=args.workers, progress=bar,
                           on_start=lambda runs, parallel, executor: bar.start_sweep(runs, parallel, executor,
                                                                                   scenario.duration))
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


def _cmd_report(args: argparse.Namespace) -> None:
    from controllers.base import load_controller
    from controllers.model import load_linear_model
    from pwmctl.closedloop.loop_analysis import (
        analyze_loop,
        controller_file_lag,
        describe_controller,
        load_ac_sweep,
        load_run_step,
        run_on_scenario,
        run_step_from_loop,
    )
    from pwmctl.closedloop.scenario_file import load_scenario
    from pwmctl.reports.linear import write_loop_report

    if args.run and Path(args.run).resolve() == Path(args.out).resolve():
        raise CliError(f"--out {args.out}: is the --run folder; the report would replace the run it reads (give "
                       "another --out)")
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
        from pwmctl.output import read_json

        lag = controller_file_lag(controller, read_json(args.controller, "controller"))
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
        from pwmctl.export.fmu_common import one_line

        name = f"{FMU_MODEL_NAME}.fmu"

        def write_fmu(path: str) -> None:
            build_fmu(export, path, model_name=FMU_MODEL_NAME, initial_outputs=operating_outputs(block))

        try:
            write_outputs(args.out, {name: write_fmu})
        except ExportError as exc:  # FmuError: FMPy's headers or gcc missing, gcc failed
            raise CliError(f"{Path(args.out) / name}: {one_line(exc)}") from None
        print(f"wrote {name} to {args.out} (FMI 2.0 co-simulation of the {export.kind} block, "
              f"step {export.sample_time:g} s)")
        return

    def writer(text: str) -> Callable[[str], None]:
        def write(path: str) -> None:
            Path(path).write_text(text)
        return write

    files = write_outputs(args.out, {name: writer(text) for name, text in export.files.items()})
    print(f"wrote {', '.join(f.name for f in files)} to {args.out}")


def _cmd_cosim(args: argparse.Namespace) -> int | None:
    import shutil
    import tempfile

    from pwmctl.closedloop.scenario_file import load_scenario
    from pwmctl.export.cosim import CosimError, compare_runs, cosim_scenario
    from pwmctl.output import write_outputs
    from pwmctl.params import LPM, MM
    from pwmctl.reports.scenario import scenario_report_writers

    scenario = load_scenario(_scenario_file(args.scenario))  # --out is checked by main; a sweep by cosim_scenario
    _announce_compilation(args.quiet)
    progress = _Stages(f"cosim {scenario.name}", enabled=not args.quiet, bars=("co-simulation",))
    with tempfile.TemporaryDirectory(prefix="pwmctl-cosim-fmus-") as kept:
        try:
            result = cosim_scenario(scenario, keep_fmus=kept, progress=progress)
        except CosimError as exc:
            raise CliError(f"{args.scenario}: {exc}") from None
        m = result.metrics
        comparison = None
        if args.compare:
            from pwmctl.closedloop.runner import run_scenario

            progress("pwmctl run's loop, delayed", 0, 1)
            delayed = run_scenario(scenario, delay_samples=1)
            progress("pwmctl run's loop, delayed", 1, 1)
            progress("pwmctl run's loop", 0, 1)
            direct = run_scenario(scenario)
            progress("pwmctl run's loop", 1, 1)
            comparison = {"against_the_delayed_loop": compare_runs(result, delayed),
                          "against_pwmctl_run": compare_runs(result, direct)}
        files: list[Any] = []
        if args.out:
            def copier(name: str) -> Callable[[str], None]:
                return lambda path: shutil.copyfile(Path(kept) / name, path)

            writers = {"timeseries.csv": result.loop.write_csv, "metrics.json": _json_writer(m, exact=False),
                       "controller.json": _json_writer(result.controller_file, exact=True),
                       "controller.fmu": copier("controller.fmu"), "plant.fmu": copier("plant.fmu"),
                       **scenario_report_writers(result)}
            if comparison is not None:
                writers["comparison.json"] = _json_writer(comparison, exact=True)
            progress("report", 0, 1)
            files = write_outputs(args.out, writers)
            progress("report", 1, 1)
    if args.json:
        _print_json(m if comparison is None else {**m, "comparison": comparison})
        return None
    parts = _summary_parts(scenario, m)
    where = f"; wrote {len(files)} files to {args.out}" if args.out else ""
    print(f"{scenario.name} (co-simulation: the {m['controller']} FMU on the {m['feedback']}, the plant FMU): "
          + ", ".join(parts) + where)
    if comparison is not None:
        for label, key in (("the same loop in Python with the FMU's one-sample delay", "against_the_delayed_loop"),
                           ("pwmctl run (no delay)", "against_pwmctl_run")):
            c = comparison[key]
            print(f"  against {label}: metrics within {c['max_relative_metric_difference']:.2g} relative; "
                  f"flow within {c['timeseries']['flow_true'] / LPM:.2g} L/min, command within "
                  f"{c['timeseries']['command'] / MM:.2g} mm")
    return None
