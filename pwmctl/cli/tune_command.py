"""``pwmctl tune``: the tuning page in the browser (:mod:`pwmctl.reports.tune_app`), served on 127.0.0.1."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from pwmctl.cli.common import CliError, _number, _scenario_file


def _cmd_tune(args: argparse.Namespace) -> int:
    import socket

    try:
        import bokeh  # noqa: F401
    except ImportError:
        raise CliError("the tuning page needs Bokeh: pip install 'pwmctl[tune]'") from None
    from pwmctl.closedloop.scenario_file import load_scenario
    from pwmctl.reports.tune import Tuner
    from pwmctl.reports.tune_app import serve

    with socket.socket() as probe:  # a port in use is one line now, not a traceback from the server's start
        try:
            probe.bind(("127.0.0.1", args.port))
        except OSError as exc:
            raise CliError(f"--port {args.port}: cannot listen on 127.0.0.1:{args.port} ({exc.strerror or exc}); "
                           "give another port") from None
    scenario = load_scenario(_scenario_file(args.scenario))
    tuner = Tuner(scenario)
    server = serve(tuner, Path(args.out).resolve(), args.port)
    print(f"pwmctl tune {scenario.name}: http://127.0.0.1:{server.port}/ (Save writes to {args.out}; Ctrl-C stops)",
          flush=True)
    # Ctrl-C and TERM stop the loop from the loop: raised as KeyboardInterrupt they could land inside a callback,
    # where tornado logs an exception and serves on (seen with both cores busy: still serving 20 s after Ctrl-C).
    stopped: list[int] = []

    def stop(signum: int, frame: object) -> None:
        stopped.append(signum)
        server.io_loop.asyncio_loop.call_soon_threadsafe(server.io_loop.stop)

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.io_loop.start()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    server.stop()
    if stopped:
        print("pwmctl tune: stopped", file=sys.stderr)
        return 130
    return 0


def add_tune_parser(sub: argparse._SubParsersAction, epilog: str) -> None:
    """Add ``pwmctl tune`` to the subcommands."""
    p = sub.add_parser("tune", epilog=epilog,
                       help="tune a scenario's controller in the browser: Bode, Nyquist, root locus, margins and "
                       "the linear step redrawn as the tuning specification changes; runs on the switched plant; "
                       "saves controller.json and scenario.toml (a local Bokeh server on 127.0.0.1)")
    p.add_argument("scenario", help="scenario file or a built-in scenario's name (without [sweep])")
    p.add_argument("--port", type=_number(1024, 65535, integer=True), default=5006,
                   help="the port on 127.0.0.1 (default 5006)")
    p.add_argument("--out", required=True, help="the folder Save writes controller.json and scenario.toml to")
    p.set_defaults(func=_cmd_tune)
