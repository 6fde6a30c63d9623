"""Where a sweep's runs execute: in this process, on local worker processes, or on a Dask cluster.

:func:`run_sweep` designs the controller once where ``design = "nominal"``, hands the runs to an executor, and
gathers their rows into a :class:`pwmctl.closedloop.sweep_result.SweepResult`. A KeyboardInterrupt (Ctrl-C)
cancels the pending runs, stops the workers and returns the runs that had finished, with ``interrupted`` set.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import multiprocessing
import os
import re
import signal
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pwmctl.closedloop.scenario import Scenario
from pwmctl.closedloop.scenario_file import load_scenario
from pwmctl.closedloop.sweep import (
    RunSpec,
    _failed_row,
    _run_for_map,
    _sweep_of,
    design_payload,
    run_one,
    sweep_payload,
    sweep_runs,
)
from pwmctl.closedloop.sweep_result import SweepResult
from pwmctl.params import ParameterError


class ExecutorError(RuntimeError):
    """The executor failed (its worker processes could not start or died): no run's own failure."""


def _worker_init(parent_pid: int) -> None:
    """Worker initializer: leave Ctrl-C to the parent, and die with it.

    Ctrl-C reaches the whole process group; only the parent handles it. A worker's own parent is the forkserver,
    not the process that runs the sweep, so a thread watches that process and ends the worker once it is gone
    (killed, even by SIGKILL): no worker outlives the sweep holding its caller's stdout and stderr open.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while True:
            time.sleep(0.5)
            try:
                os.kill(parent_pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:  # pragma: no cover - the pid was reused by someone else's process
                os._exit(1)

    threading.Thread(target=watch, name="pwmctl-parent-watch", daemon=True).start()


def _process_context() -> Any:
    """Forkserver where there is one (workers forked from a clean process with pwmctl imported), else spawn."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["pwmctl.closedloop.sweep"])
        return ctx
    return multiprocessing.get_context("spawn")


def _stop_pool(pool: cf.ProcessPoolExecutor, futures: Sequence[cf.Future]) -> None:
    """Cancel what has not started, then stop the workers now rather than after their current runs."""
    for f in futures:
        f.cancel()
    terminate = getattr(pool, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:
        terminate()
        return
    processes = list((getattr(pool, "_processes", None) or {}).values())  # CPython's table; shutdown clears it
    call_queue = getattr(pool, "_call_queue", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    for proc in processes:
        proc.join(timeout=2.0)
    # CPython before 3.11.5 (gh-94777, Debian 12's 3.11.2 among them): a pool that breaks while its feeder thread
    # writes a task into the call queue's full pipe leaves that write waiting for a reader forever, its manager
    # thread joining the feeder, and the interpreter's exit joining the manager (seen: a script without a main
    # guard raised ExecutorError and then never exited). Closing the parent's reading end, as CPython's fix does,
    # makes the write fail; the workers, which read their own copies, are gone by now.
    reader = getattr(call_queue, "_reader", None)
    if reader is not None:
        reader.close()


def _run_serial(payload: Any, runs: Sequence[RunSpec], design: Any, done: Callable[[dict], None]) -> None:
    for run in runs:
        done(run_one(payload, run, design))


def _run_processes(payload: Any, runs: Sequence[RunSpec], design: Any, done: Callable[[dict], None],
                   workers: int) -> None:
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=_process_context(), initializer=_worker_init,
                                  initargs=(os.getpid(),))
    futures: dict[cf.Future, RunSpec] = {}
    try:
        for run in runs:
            futures[pool.submit(run_one, payload, run, design)] = run
        finished = 0
        for future in cf.as_completed(futures):
            try:
                row = future.result()
            except cf.process.BrokenProcessPool as exc:
                # The pool is gone and every pending run with it: the executor failed, not a plant. The usual
                # cause is a script without a __main__ guard, whose workers re-run it on import and die.
                raise ExecutorError(
                    f"the local worker processes stopped after {finished} of {len(futures)} runs had finished "
                    f"({' '.join(str(exc).split()) or type(exc).__name__}); a script that calls run_sweep must keep "
                    'its top-level code under if __name__ == "__main__": (each worker imports the script), or '
                    "pass workers=1 to run in this process") from None
            except Exception as exc:  # the run raised in the worker: that run fails, as a row
                row = _failed_row(futures[future], exc)
            finished += 1
            done(row)
    except BaseException:
        _stop_pool(pool, list(futures))
        raise
    pool.shutdown(wait=True)


def _connect(scheduler: Any, timeout: float) -> tuple[Any, bool]:
    try:
        import distributed
    except ImportError:
        raise ImportError("a Dask scheduler needs dask.distributed: pip install 'pwmctl[dask]'") from None
    if isinstance(scheduler, distributed.Client):
        return scheduler, False
    text = str(scheduler)
    if not re.fullmatch(r"(?:tcp|tls|ucx|ws|wss)://[A-Za-z0-9_.\-\[\]:]+|[A-Za-z0-9_.\-\[\]]+:\d{1,5}", text):
        raise ParameterError(f"scheduler = {text!r}: must be a Dask scheduler's address, such as tcp://host:8786 "
                             "(protocol tcp, tls, ucx, ws or wss; a host; a port)")
    try:
        return distributed.Client(scheduler, timeout=timeout, set_as_default=False), True
    except (OSError, TimeoutError) as exc:
        raise ConnectionError(f"cannot reach the Dask scheduler at {scheduler} ({' '.join(str(exc).split())})"
                              ) from None


def _run_dask(client: Any, payload: Any, runs: Sequence[RunSpec], design: Any,
              done: Callable[[dict], None]) -> None:
    import distributed

    futures: list[Any] = []
    try:
        [scenario_future] = client.scatter([payload], broadcast=True, hash=False)
        design_future = None
        if design is not None:
            [design_future] = client.scatter([design], broadcast=True, hash=False)
        token = uuid.uuid4().hex[:12]
        keys = [f"pwmctl-sweep-{token}-{run.index}" for run in runs]
        futures = client.map(_run_for_map, list(runs), scenario=scenario_future, design=design_future, key=keys,
                             pure=False)
        by_key = {f.key: run for f, run in zip(futures, runs)}
        for future in distributed.as_completed(futures, loop=client.loop):
            try:
                row = future.result()
            except Exception as exc:  # a worker died (KilledWorker), a lost connection: the run fails, as a row
                row = _failed_row(by_key[future.key], exc)
            done(row)
    except BaseException:
        if futures:
            client.cancel([f for f in futures if not f.done()])
        raise


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def run_sweep(scenario: Scenario | str | Path, *, scheduler: Any = None, workers: int | None = None,
              progress: Callable[[int, int], None] | None = None, connect_timeout: float = 10.0,
              on_start: Callable[[int, int, str], None] | None = None) -> SweepResult:
    """Run a scenario's sweep on local processes or a Dask cluster.

    Parameters
    ----------
    scenario
        A scenario with a ``[sweep]`` table, or its file.
    scheduler
        A Dask scheduler's address (``tcp://host:8786``) or a ``distributed.Client``; None runs locally.
    workers
        Local processes (default: the cores this process may use, at most one per run); 1 runs in this
        process, without a pool. Not with ``scheduler``: a cluster has its workers.
    progress
        Called as ``progress(done, total)``: once at the start, then after each finished run.
    connect_timeout
        Seconds to wait for the scheduler.
    on_start
        Called as ``on_start(runs, parallel, executor)`` once the executor is known and before the first run:
        how many runs, how many run at once, and on what (so that a caller can say what the sweep will cost).

    Returns
    -------
    SweepResult
        The finished runs ordered by index; ``interrupted`` if a KeyboardInterrupt stopped the sweep (the pending
        runs are cancelled and the local workers terminated; on Dask, the cluster drops the pending runs).

    Notes
    -----
    Local workers start from a fresh interpreter (forkserver, or spawn where there is none), as multiprocessing
    does by default from Python 3.14: a script that calls this must keep its top-level code under
    ``if __name__ == "__main__":``.

    Raises
    ------
    ParameterError
        For a scenario without a sweep or a bad ``workers``.
    ImportError
        With a scheduler, when dask.distributed is not installed.
    ConnectionError
        When the scheduler cannot be reached.
    ExecutorError
        When the local worker processes cannot start or die (a script without a ``__main__`` guard, a killed
        worker): the executor's failure, never counted as failed runs.

    """
    from pwmctl.closedloop.runner import design_controller

    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    sw = _sweep_of(scenario)
    if workers is not None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ParameterError(f"workers = {workers!r}: must be an integer >= 1")
        if scheduler is not None:
            raise ParameterError("workers: only for local processes; with a Dask scheduler its workers run the sweep")
    runs = sweep_runs(scenario)
    payload = sweep_payload(scenario)
    client, own_client = (None, False) if scheduler is None else _connect(scheduler, connect_timeout)
    rows: dict[int, dict[str, Any]] = {}
    times: dict[int, float] = {}
    interrupted = False
    try:
        t0 = time.perf_counter()
        design, nominal = None, None
        if sw.design == "nominal":
            made = design_controller(scenario)
            design, nominal = design_payload(made, scenario), made.to_dict()
        t_design = time.perf_counter() - t0

        def done(row: dict[str, Any]) -> None:
            times[row["index"]] = row.pop("wall_time_s", math.nan)
            rows[row["index"]] = row
            if progress is not None:
                progress(len(rows), len(runs))

        t1 = time.perf_counter()
        if client is not None:
            n = len(client.scheduler_info().get("workers", {}))
            executor = f"dask ({client.scheduler.address}, {n} worker{'s' if n != 1 else ''})"
        else:
            n = min(workers or _cores(), max(len(runs), 1))
            executor = "serial (this process)" if n == 1 else f"local processes ({n} workers)"
        try:
            if on_start is not None:
                on_start(len(runs), max(n, 1), executor)
            if progress is not None:
                progress(0, len(runs))
            if client is not None:
                _run_dask(client, payload, runs, design, done)
            elif n == 1:
                _run_serial(payload, runs, design, done)
            else:
                _run_processes(payload, runs, design, done, n)
        except KeyboardInterrupt:
            interrupted = True
        wall = time.perf_counter() - t1
    finally:
        if own_client:
            client.close()
    return SweepResult(scenario=scenario, runs=runs, rows=[rows[i] for i in sorted(rows)], interrupted=interrupted,
                       executor=executor, wall_time_s=wall, design_time_s=t_design, design=nominal,
                       run_wall_times_s=[times[i] for i in sorted(rows)])
