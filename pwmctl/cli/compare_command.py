"""``pwmctl compare``: several designs of one scenario on one page (:mod:`pwmctl.reports.compare`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pwmctl.cli.common import CliError, _scenario_file


def _cmd_compare(args: argparse.Namespace) -> None:
    from pwmctl.closedloop.builtin import builtin_model
    from pwmctl.output import write_outputs
    from pwmctl.reports.compare import (
        analyze_designs,
        check_comparable,
        compare_writers,
        design_on_scenario,
        labelled,
        load_run,
        spec_checks,
        spec_for,
    )

    out = Path(args.out).resolve()
    for item in args.designs:
        if Path(item).resolve() == out:
            raise CliError(f"--out {args.out}: is the design {item}; the comparison would replace the run it reads "
                           "(give another --out)")
    scenario = None
    if args.scenario is not None:
        from pwmctl.closedloop.scenario_file import load_scenario

        scenario = load_scenario(_scenario_file(args.scenario))
    files = [item for item in args.designs if not Path(item).is_dir()]
    if files and scenario is not None and scenario.sweep is not None:
        raise CliError(f"--scenario {args.scenario}: has a [sweep] table; a controller file is run on one plant "
                       "(give a scenario without [sweep])")
    if files and scenario is None:
        raise CliError(f"{files[0]}: not a run folder; a controller file needs --scenario (the scenario it is run "
                       "on), and a run folder is what pwmctl run SCENARIO --out DIR writes")
    if args.label and len(args.label) != len(args.designs):
        raise CliError(f"--label: {len(args.label)} labels for {len(args.designs)} designs (give one per design, in "
                       "order, or none)")
    if len(args.designs) < 2:
        raise CliError(f"give at least two designs to compare ({len(args.designs)} given)")
    designs = [load_run(item) if Path(item).is_dir() else None for item in args.designs]  # read all before running
    designs = [d if d is not None else design_on_scenario(scenario, item)
               for d, item in zip(designs, args.designs, strict=True)]
    designs = labelled(designs, args.label)
    check_comparable(designs)
    if args.model is not None:
        model_path, model_note = Path(args.model), f"The loops are on the model {args.model} (--model)."
    elif scenario is not None:
        model_path, model_note = scenario.model_path, f"The loops are on the scenario's model {scenario.model_path}."
    else:
        model_path = builtin_model("omara-rig")
        model_note = ("The loops are on the built-in model omara-rig, the one the shipped scenarios design on "
                      "(no --model or --scenario given: a run folder does not name its model).")
    designs = analyze_designs(designs, model_path)
    spec = spec_for(scenario)
    files_written = write_outputs(args.out, compare_writers(designs, spec, model_note=model_note))
    verdicts = []
    for d in designs:
        checks = spec_checks(d, spec)
        ok = bool(checks) and all(checks.values())
        failed = [name for name, good in checks.items() if not good]
        verdicts.append(f"{d.label} {'meets the spec' if ok else 'misses ' + ', '.join(failed)}")
    print(f"compared {len(designs)} designs: " + "; ".join(verdicts) + f"; wrote {len(files_written)} files to "
          f"{args.out}")


def add_compare_parser(sub: argparse._SubParsersAction, epilog: str) -> None:
    """Add ``pwmctl compare`` to the subcommands."""
    p = sub.add_parser("compare", epilog=epilog,
                       help="compare designs of one scenario on one page: runs of pwmctl run or cosim (their "
                       "folders), or controller files with --scenario (report.html, compare.json, figures)")
    p.add_argument("designs", nargs="+", metavar="DESIGN", help="a run folder (pwmctl run or pwmctl cosim --out), "
                   "or with --scenario a controller file (controller.json)")
    p.add_argument("--scenario", help="the scenario the controller files are run on; its model for the loops and "
                   "its [sweep.spec], where it has one, as the spec (with controller files, a scenario with [sweep] is "
                   "refused)")
    p.add_argument("--model", help="the identified model the loops are analysed on (default: the scenario's; "
                   "without --scenario the built-in omara-rig model)")
    p.add_argument("--label", action="append", metavar="NAME", help="a design's name on the page, once per design "
                   "in order (default: the folder's or file's name)")
    p.add_argument("--out", required=True, help="output folder: report.html, compare.json, PNG and SVG figures")
    p.set_defaults(func=_cmd_compare)
