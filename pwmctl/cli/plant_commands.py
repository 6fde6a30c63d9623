"""The commands on the valve and the rig: cycle, simulate, map, calibrate, study, identify, params."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from pwmctl.cli.common import (
    CliError,
    _announce_compilation,
    _operating_dict,
    _options_from,
    _params_from,
    _print_json,
    _Progress,
    _Stages,
    _thesis_params,
)
from pwmctl.params import BAR, MM, RPM, iter_parameters

#: Seconds `pwmctl cycle`, `simulate --start periodic` and `study` give one periodic search of the full plant (a
#: 10 rpm shaft's would take ten minutes and fail).
CYCLE_TIME_LIMIT = 120.0
DEFAULT_DURATION_S = 0.05  # pwmctl simulate's run without --command: Fig. 3.3's 50 ms


class _NewtonProgress:
    """Say on stderr what a long periodic search of the full plant will cost, then a line per Newton step.

    Silent when ten Newton steps (a long search) would take under ``quiet_below`` seconds: the usual case.
    """

    def __init__(self, command: str, quiet_below: float = 10.0) -> None:
        self.command, self.quiet_below, self.loud = command, quiet_below, False

    def __call__(self, step: int, most: int, residual: float, seconds: float) -> None:
        if step == 0:
            self.loud = 10 * seconds > self.quiet_below
            if self.loud:
                print(f"pwmctl {self.command}: periodic search of the full plant: about {seconds:.2g} s per Newton "
                      f"step or more, at most {most} steps, within {CYCLE_TIME_LIMIT:.0f} s; residual {residual:.3g}, "
                      "wanted 1e-9", file=sys.stderr, flush=True)
        elif self.loud:
            print(f"pwmctl {self.command}: Newton step {step}: residual {residual:.3g} after {seconds:.0f} s",
                  file=sys.stderr, flush=True)


def _cmd_cycle(args: argparse.Namespace) -> None:
    from pwmctl.valve.simulate import periodic_steady_state

    params = _params_from(args)
    _announce_compilation(full_plant=params.extended)
    if params.extended:
        from pwmctl.rig.plant import periodic_full

        rtol = {} if args.rtol is None else {"rtol": _options_from(args).rtol}
        result = periodic_full(params, progress=_NewtonProgress("cycle"), time_limit=CYCLE_TIME_LIMIT, **rtol)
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
    from pwmctl.output import write_json, write_outputs
    from pwmctl.valve.simulate import simulate

    if (args.out is None) == (not args.json):
        raise CliError("give exactly one of --out DIR or --json")
    if args.command_file is not None:
        _replay(args)
        return
    for name in ("seed",):
        if getattr(args, name) is not None:
            raise CliError(f"--{name}: only with --command (the sensors' noise of a replay)")
    if args.duration is None:
        args.duration = DEFAULT_DURATION_S
    if args.start is None:
        args.start = "rest"
    params = _params_from(args)
    _announce_compilation(full_plant=params.extended)
    if params.extended:
        from pwmctl.rig.plant import simulate_full

        periodic = args.start == "periodic"
        if periodic and args.initial_pressure_bar:
            raise CliError("--initial-pressure-bar is for --start rest; a periodic start takes its own state")
        traj = simulate_full(params, args.duration, initial_pressure=args.initial_pressure_bar * BAR,
                             options=_options_from(args), periodic_start=periodic,
                             time_limit=CYCLE_TIME_LIMIT)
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

    files = write_outputs(args.out, {
        "timeseries.csv": traj.write_csv,
        "timeseries.png": plot,
        "summary.json": lambda path: write_json(path, summary),
    })
    where = (f" over t = {summary['averaged_from_s']:.3g}-{summary['averaged_to_s']:.3g} s"
             if "averaged_from_s" in summary else "")
    print(f"QL/QP = {100 * summary['load_flow_ratio']:.2f} %, efficiency = {100 * summary['efficiency']:.2f} %{where}; "
          f"wrote {', '.join(str(f) for f in files)}")


def _replay(args: argparse.Namespace) -> None:
    """``pwmctl simulate --command CMD.csv``: the full plant open loop on a command history, through the sensors."""
    from pwmctl.output import write_json, write_outputs
    from pwmctl.rig.replay import read_command_history, replay_commands, sensor_overrides

    if args.duration is not None:
        raise CliError("--duration: a replay runs from the command file's first row's time to its last's")
    if args.initial_pressure_bar:
        raise CliError("--initial-pressure-bar: a replay starts from the periodic state at the first row's "
                       "command, or from rest (--start rest)")
    plant_overrides, flow_sensor, pressure_sensor = sensor_overrides(args.overrides)
    params = _params_from(argparse.Namespace(**{**vars(args), "overrides": plant_overrides}))
    if not params.extended or params.load is None or params.sleeve is None:
        raise CliError(f"--command: needs the full plant (a sleeve and a load line); preset {args.preset!r} has "
                       "neither (use --preset omara-rig)")
    history = read_command_history(args.command_file, params)
    _announce_compilation(full_plant=True)
    result = replay_commands(params, history, flow_sensor=flow_sensor, pressure_sensor=pressure_sensor,
                             seed=0 if args.seed is None else int(args.seed), start=args.start or "periodic",
                             rtol=_options_from(args).rtol)
    summary = result.summary()
    if args.json:
        _print_json(summary)
        return
    from pwmctl.reports.figures import replay_figure, save_figure

    files = write_outputs(args.out, {
        "measured.csv": result.write_measured,
        "timeseries.csv": result.write_true,
        "timeseries.png": lambda path: save_figure(replay_figure(result), path),
        "summary.json": lambda path: write_json(path, summary),
    })
    print(f"replayed {summary['rows']} rows over {summary['duration_s']:.6g} s: {summary['flow_samples']} flow and "
          f"{summary['pressure_samples']} pressure samples; wrote {', '.join(str(f) for f in files)}")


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

    data_mode = args.data is not None or args.fit is not None
    if data_mode and args.load_flow_ratio is not None:
        raise CliError("give --load-flow-ratio (the porting travel to a reported QL/QP) or --data with --fit (the "
                       "full plant to a record), not both")
    if not data_mode and args.load_flow_ratio is None:
        raise CliError("give --load-flow-ratio FRACTION (the porting travel to a reported QL/QP) or --data RECORD "
                       "with --fit NAME,... (the full plant's parameters to a record)")
    if data_mode:
        _calibrate_to_record(args)
        return
    # The factor is what is fitted: start from one long enough to admit the requested sleeve factor.
    overrides = [*args.overrides, ("geometry.porting_travel_factor", 20.0)]
    base = _thesis_params(argparse.Namespace(**{**vars(args), "overrides": overrides}))
    if args.out is not None or args.columns:  # after the plant's checks: those name the value given
        raise CliError(f"{'--out' if args.out is not None else '--columns'}: only with --data (the porting-travel "
                       "calibration prints its factor)")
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


def _calibrate_to_record(args: argparse.Namespace) -> None:
    """``pwmctl calibrate --data RECORD --fit NAME,...``: the full plant's parameters fitted to a record."""
    from pwmctl.identify.calibration import calibrate_to_record
    from pwmctl.identify.record import parse_columns, read_record
    from pwmctl.params import LPM, is_preset_file, read_preset_file, write_preset_file
    from pwmctl.rig.replay import sensor_overrides

    if args.data is None or args.fit is None:
        raise CliError("--data RECORD and --fit NAME,NAME go together (the record, and the parameters to fit "
                       "to it)")
    plant_overrides, flow_sensor, _ = sensor_overrides(args.overrides)
    plant_args = argparse.Namespace(**{**vars(args), "overrides": plant_overrides})
    params = _params_from(plant_args)
    if params.load is None or params.sleeve is None:
        raise CliError(f"--data: calibration to a record needs the full plant (a sleeve and a load line); preset "
                       f"{args.preset!r} has neither (use --preset omara-rig)")
    names = [n.strip() for n in args.fit.split(",") if n.strip()]
    record = read_record(args.data, parse_columns(args.columns))
    _announce_compilation(args.quiet, full_plant=True)
    progress = None if args.quiet or args.json else (lambda line: print(f"calibrate: {line}", file=sys.stderr,
                                                                         flush=True))
    result = calibrate_to_record(params, record, names, flow_sensor=flow_sensor, workers=int(args.workers),
                                 progress=progress)
    summary = {**result.to_dict(), "preset": args.preset}
    if args.out is not None:
        from pwmctl.output import write_json, write_outputs
        from pwmctl.reports.calibration_figure import calibration_figure
        from pwmctl.reports.figures import save_figure

        base, overrides = (read_preset_file(args.preset) if is_preset_file(args.preset) else (args.preset, {}))
        named = {k: v for k, v in _params_overrides(plant_args).items() if v is not None}
        overrides = {**overrides, **named, **result.overrides()}
        notes = {}
        for n, e in zip(result.names, result.standard_errors, strict=True):
            why = result.unidentifiable.get(n)
            notes[n] = f"+- {e:.3g} (1 standard error)" + (f"; unidentifiable: {why}" if why else "")
        comments = [f"pwmctl preset file, written by pwmctl calibrate --data {args.data} --fit {args.fit}",
                    f"from the record {args.data} ({result.flow_samples} flow samples): residual "
                    f"{result.residual_rms / LPM:.4g} L/min RMS (meter noise {result.meter_noise / LPM:.4g}), from "
                    f"{result.residual_rms_start / LPM:.4g} at the start",
                    "use it with --preset FILE on any command; the fitted values carry their standard errors"]
        write_outputs(args.out, {
            "preset.toml": lambda path: write_preset_file(path, base, overrides, comments=comments, notes=notes),
            "calibration.json": lambda path: write_json(path, summary),
            "calibration.png": lambda path: save_figure(calibration_figure(result), path),
            "flow.csv": result.write_flow_csv,
        })
    if args.json:
        _print_json(summary)
        return
    for i, name in enumerate(result.names):
        flag = f"  UNIDENTIFIABLE: {result.unidentifiable[name]}" if name in result.unidentifiable else ""
        print(f"{name} = {result.fitted[i]:.6g} +- {result.standard_errors[i]:.3g} {result.units[i]} (start "
              f"{result.start[i]:.6g}, {100 * (result.fitted[i] / result.start[i] - 1):+.1f} %){flag}")
    print(f"residual {result.residual_rms / LPM:.4f} L/min RMS (meter noise {result.meter_noise / LPM:.4f}; start "
          f"{result.residual_rms_start / LPM:.4f}), fit {result.fit_percent:.1f} %, {result.simulations} simulations "
          f"in {result.wall_time:.0f} s" + (f"; wrote {args.out}/preset.toml, calibration.json, calibration.png, "
                                            "flow.csv" if args.out is not None else ""))
    if result.restarts:
        print(f"note: the fit restarted {result.restarts} time(s) from a lower point 3 standard errors along its "
              "weakest direction (the first stop was not a minimum)")
    if result.at_bound:
        print(f"warning: {', '.join(result.at_bound)} ended at the search's bound (a factor of 2 from the start, "
              "or the field's range)")
    if result.ringing:
        shown = ", ".join(f"{a:.1f}-{b:.1f} s" for a, b in result.ringing[:4]) + (", ..." if len(result.ringing) > 4
                                                                                 else "")
        print(f"warning: the fitted plant's load line rings over {result.ringing_seconds:.1f} s of the record "
              f"({shown}: its load-pressure ripple up to {result.ringing_ratio:.0f}x the periodic state's); there "
              "the cycle-mean flow is not a smooth function of the parameters, so the fit may stop short of the "
              "best one and its standard errors may not cover the error: record with a smaller command "
              "amplitude (pwmctl experiment's default)")


def _params_overrides(args: argparse.Namespace) -> dict[str, float | None]:
    """Return the overrides the plant options give: --set's and the named flags'."""
    return {**dict(args.overrides), "operating.sleeve_factor": getattr(args, "sleeve_factor", None),
            "operating.load_pressure_bar": getattr(args, "load_pressure_bar", None),
            "operating.shaft_speed_rpm": getattr(args, "shaft_rpm", None),
            "circuit.compliance_scale": args.compliance_scale, "geometry.shaft_diameter_mm": args.shaft_diameter_mm}


def _cmd_study(args: argparse.Namespace) -> None:
    from pwmctl.rig.plant import accumulator_study

    _announce_compilation(args.quiet)
    if not args.json and args.out is None:
        raise CliError("give --json to print the rows, or --out DIR for CSV and PNG")
    params = _params_from(args)
    volumes = [v * 1e-6 for v in args.volumes_cc]
    rows = accumulator_study(params, volumes, time_limit=CYCLE_TIME_LIMIT,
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


def _cmd_experiment(args: argparse.Namespace) -> None:
    from pwmctl.identify.plan import plan_experiments, plan_writers
    from pwmctl.output import write_outputs
    from pwmctl.params import LPM
    from pwmctl.reports.figures import plan_figure, save_figure

    params = _params_from(args)
    if params.load is None or params.sleeve is None:
        raise CliError(f"--preset {args.preset}: experiment planning needs the full plant (a sleeve and a load "
                       "line: omara-rig)")
    _announce_compilation(args.quiet, full_plant=True)
    plan = plan_experiments(params, [q * LPM for q in args.flows_lpm], amplitude=args.amplitude_mm * MM,
                            step_seconds=args.step_seconds, prbs_seconds=args.prbs_seconds,
                            multisine_band_hz=args.multisine_band_hz, seed=int(args.seed),
                            progress=_Progress("experiment", enabled=not args.quiet))
    writers = plan_writers(plan)
    writers["plan.png"] = lambda path: save_figure(plan_figure(plan), path)
    files = write_outputs(args.out, writers)
    for pp in plan.points:
        print(f"{pp.flow / LPM:g} L/min: command {pp.point.command / MM:.4g} mm, amplitude {pp.amplitude / MM:.3g} mm "
              f"(step gains {pp.gains[0] * MM / LPM:.3f} / {pp.gains[1] * MM / LPM:.3f} L/min/mm, "
              f"{100 * pp.asymmetry:.0f} % apart); " + ", ".join(f"{e.name}.csv ({e.duration:g} s)"
                                                                for e in pp.experiments))
        for e in pp.experiments:
            if e.identifiable is not None:
                need = e.identifiable["seconds_for_band"]
                band = e.identifiable["band_hz"]
                print(f"  {e.name}: " + (f"a record identifies up to {band:.3g} Hz within 1 dB" if band > 0 else
                                        "a record identifies no frequency within 1 dB")
                      + f" through the meter's noise; up to {args.multisine_band_hz:g} Hz would take "
                      + (f"{need:.3g} s" if need < 1e6 else "more than 10^6 s (a quieter meter or a larger amplitude)"))
        if plan.warning(pp):
            print(f"  warning: {plan.warning(pp)}")
        for e in pp.experiments:
            if plan.ringing_warning(e):
                print(f"  warning: {plan.ringing_warning(e)}")
    print(f"wrote {len(files)} files to {args.out}")


def _cmd_record(args: argparse.Namespace) -> None:
    from pwmctl.identify.record import RecordError, check_excitation, parse_columns, read_record
    from pwmctl.params import ParameterError, preset

    try:
        plant = preset(args.preset)  # a name or a preset file
    except ParameterError as e:
        raise CliError(f"--preset {args.preset!r}: {e}") from None
    record = read_record(args.file, parse_columns(args.columns))
    summary = record.summary()
    try:
        check_excitation(record, stroke=plant.full_stroke)
        summary["identifiable"], summary["why_not"] = True, None
    except RecordError as e:
        summary["identifiable"], summary["why_not"] = False, str(e)
    if args.json:
        _print_json(summary)
        return
    lines = [f"{summary['source']}: {summary['samples']} samples over {summary['duration_s']:.6g} s from "
             f"{summary['start_s']:g} s, every {summary['median_interval_ms']:.4g} ms (median; "
             f"{'uniform' if summary['uniform'] else 'not uniform'})"]
    for name in ("sleeve_command_mm", "load_flow_measured_lpm", "pump_pressure_measured_bar", "valve_speed_rpm"):
        if name in summary:
            c = summary[name]
            lines.append(f"  {name}: {c['samples']} samples ({100 * c['missing_fraction']:.1f} % missing), "
                         f"{c['min']:.6g} to {c['max']:.6g}" if c["samples"] else f"  {name}: no samples")
    lines.append("  identification can use it" if summary["identifiable"] else
                 f"  identification cannot use it: {summary['why_not']}")
    print("\n".join(lines))


def _cmd_identify(args: argparse.Namespace) -> None:
    from pwmctl.identify.pipeline import identify

    if args.data is not None:
        _identify_data(args)
        return
    for flag, value in (("--columns", args.columns), ("--meter-bandwidth-hz", args.meter_bandwidth_hz),
                        ("--validation-fraction", args.validation_fraction)):
        if value is not None:
            raise CliError(f"{flag} {value}: only with --data (identification from a record)")
    _announce_compilation(args.quiet)
    params = _params_from(args)
    progress = _Stages("identify", enabled=not args.quiet, bars=("static sweep", "step tests", "AC sweep"))
    result = identify(params, progress=progress)
    files = result.write(args.out)
    q = result.quality
    print(f"{result.model.name}: validation fit {result.validation['fit_percent']:.1f} %, "
          f"sweep error up to {q['max_magnitude_error_db']:.1f} dB / {q['max_phase_error_deg']:.0f} deg in "
          f"{q['band_hz'][0]:g}-{q['band_hz'][1]:g} Hz; wrote {len(files)} files to {args.out}")


def _identify_data(args: argparse.Namespace) -> None:
    from pwmctl.identify.from_record import DataSettings, identify_record
    from pwmctl.identify.record import parse_columns, read_record

    for flag, value in (("--sleeve-factor", args.sleeve_factor), ("--load-pressure-bar", args.load_pressure_bar)):
        if value is not None:
            raise CliError(f"{flag} {value}: not with --data (the record's command sets the operating point)")
    params = _params_from(args)
    if params.load is None or params.sleeve is None:
        raise CliError(f"--preset {args.preset}: identification from a record needs the full plant (a sleeve and a "
                       "load line; use --preset omara-rig)")
    record = read_record(args.data, parse_columns(args.columns) if args.columns else None)
    settings = DataSettings(meter_bandwidth=args.meter_bandwidth_hz,
                            validation_fraction=0.3 if args.validation_fraction is None else args.validation_fraction)
    _announce_compilation(args.quiet)
    progress = _Stages("identify", enabled=not args.quiet, bars=("operating points",))
    result = identify_record(params, record, settings, progress=progress)
    files = result.write(args.out)
    m = result.main
    band = m.quality["trusted_band_hz"]
    meter = f"meter {m.meter_bandwidth:.3g} Hz ({'estimated' if m.meter_estimated else 'given'})"
    trusted = f"from {band[0]:g} to {band[1]:g} Hz" if band else "nowhere"
    v = m.validation
    print(f"{m.model.name} from {record.source} ({len(result.parts)} operating point(s), {meter}): held-out fit "
          f"{v['fit_percent']:.1f} % (the meter's noise allows {v['noise_limited_fit_percent']:.1f} %); the "
          f"record's estimate is within 1 dB {trusted}; wrote {len(files)} files to {args.out}")
    for note in result.to_json()["notes"]:
        print(f"note: {note}")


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


#: The plant FMU's model name (its modelIdentifier and file name).
PLANT_FMU_NAME = "pwmctl_plant"


def _cmd_export_plant(args: argparse.Namespace) -> None:
    """``pwmctl export-plant``: the full switched plant as C99 (issue 17), with its start and interface."""
    from pwmctl.export.plant_c import PlantExportError, periodic_start, plant_c_sources, plant_interface
    from pwmctl.output import write_json, write_outputs
    from pwmctl.rig.replay import sensor_overrides
    from pwmctl.valve.simulate import SimulationError

    if args.target not in ("c", "fmu"):
        raise CliError(f"--target {args.target}: must be c (pwmctl_plant.c/.h, plant.json) or fmu "
                       f"({PLANT_FMU_NAME}.fmu)")
    # --set sensors.flow.<name>=... and sensors.pressure.<name>=...: the FMU's sensor parameters' start values
    # (their bandwidth, high-pass and rate, noise, quantization and range; plant.json lists them for
    # pwmctl_plant_set_sensor and pwmctl_plant_set_sensor_reading), --seed the generators' seed.
    plant_overrides, flow_sensor, pressure_sensor = sensor_overrides(args.overrides)
    params = _params_from(argparse.Namespace(**{**vars(args), "overrides": plant_overrides}))
    try:
        start = periodic_start(params)
        sources = plant_c_sources(params, periodic_state=start)
    except (PlantExportError, SimulationError) as exc:
        raise CliError(f"--preset {args.preset}: {exc}") from None
    if args.target == "fmu":
        from pwmctl.export.c import ExportError
        from pwmctl.export.fmu_common import one_line
        from pwmctl.export.plant_fmu import build_plant_fmu

        name = f"{PLANT_FMU_NAME}.fmu"

        def write_fmu(path: str) -> None:
            build_plant_fmu(params, path, model_name=PLANT_FMU_NAME, periodic_state=start, flow_sensor=flow_sensor,
                            pressure_sensor=pressure_sensor, sensor_seed=args.seed)

        try:
            write_outputs(args.out, {name: write_fmu})
        except ExportError as exc:  # FmuError: FMPy's headers or gcc missing, gcc failed
            raise CliError(f"{Path(args.out) / name}: {one_line(exc)}") from None
        print(f"wrote {name} to {args.out} (FMI 2.0 co-simulation of the full plant from its periodic state at "
              f"{params.sleeve_position / MM:.4g} mm, step {params.cycle_period:g} s)")
        return

    interface = plant_interface(params, start)
    units = {"flow": "m3/s", "pressure": "Pa"}
    interface["sensors"] = {name: {"bandwidth_hz": sensor.bandwidth, "highpass_time_constant_s":
                                   sensor.highpass_time_constant, "sample_rate_hz": sensor.sample_rate,
                                   f"noise_std_{units[name]}": sensor.noise_std,
                                   f"quantization_{units[name]}": sensor.quantization,
                                   f"range_min_{units[name]}": sensor.range_min,
                                   f"range_max_{units[name]}": sensor.range_max, "seed": args.seed + offset}
                            for offset, (name, sensor) in enumerate((("flow", flow_sensor),
                                                                     ("pressure", pressure_sensor)))}
    interface["sensors"]["noise"] = ("pwmctl_plant_set_sensor_reading(s, which, noise_std, quantization, "
                                     "range_min, range_max, seed): xoshiro256** seeded by splitmix64, one standard "
                                     "normal (polar method) a sample; not numpy's sequence")

    def writer(text: str) -> Callable[[str], None]:
        def write(path: str) -> None:
            Path(path).write_text(text)
        return write

    files = write_outputs(args.out, {**{name: writer(text) for name, text in sources.items()},
                                     "plant.json": lambda path: write_json(path, interface)})
    print(f"wrote {', '.join(f.name for f in files)} to {args.out} (the plant from its periodic state at "
          f"{params.sleeve_position / MM:.4g} mm: pwmctl_plant_init_periodic)")
