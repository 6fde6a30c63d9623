"""Sweeps and Monte Carlo studies of a scenario: many closed loops on varied plants, locally or on a Dask cluster.

A scenario's ``[sweep]`` table (:class:`pwmctl.closedloop.scenario.SweepSpec`) names plant and sensor parameters
and how to vary them: a grid (the Cartesian product of each parameter's values) or Monte Carlo draws. Each run is the
scenario with its run's values applied (``plant.set``, ``[sensors.*]``), its own sensor-noise seed, and either
the controller designed once on the nominal scenario (``design = "nominal"``: the robustness of one design) or
its own design (``"per-run"``). The runs go to local processes or to a Dask cluster; the results are ordered by
run index, and both executors give the same rows bit for bit.

>>> from pwmctl.closedloop.scenario import load_scenario
>>> from pwmctl.closedloop.sweep import run_sweep
>>> result = run_sweep(load_scenario("scenarios/monte-carlo-robustness.toml"))  # doctest: +SKIP
>>> result.summary()["robustness"]["all"]["fraction"]  # doctest: +SKIP

A run that fails (a drawn plant that cannot give the initial flow, a solver failure) is a row with status
``"failed"`` and the error's text; the sweep goes on. A KeyboardInterrupt (Ctrl-C) cancels the pending runs,
stops the workers and returns the runs that had finished, with ``interrupted`` set.
"""

from __future__ import annotations

import concurrent.futures as cf
import copy
import csv
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import signal
import tempfile
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.closedloop.scenario import Scenario, SweepCriteria, SweepParameter
from pwmctl.closedloop.scenario_file import load_scenario, scenario_from_dict, scenario_to_dict
from pwmctl.output import json_ready
from pwmctl.params import ParameterError

__all__ = [
    "RunSpec",
    "SEED_STRIDE",
    "SweepResult",
    "design_payload",
    "flat_metrics",
    "run_one",
    "run_sweep",
    "run_variant",
    "sweep_payload",
    "sweep_runs",
]

#: Run i's sensor-noise seed is the scenario's seed + SEED_STRIDE * i: the loop takes three streams from a seed
#: (flow, pressure, extra noise: seed, seed + 1, seed + 2), so no two runs share a stream.
SEED_STRIDE = 3
#: Metrics for which a lower value is worse; every other metric is worse when higher (errors, overshoot,
#: times, IAE, ripple, counts), except those in _NO_WORST.
_LOWER_IS_WORSE = ("efficiency", "efficiency_whole_run")
_NO_WORST = ("initial_flow_lpm",)
#: Metrics whose null means "never, within the run" (did not rise, settle or recover): the worst value.
_NULL_IS_WORST = ("rise_time_s", "settling_time_s", "recovery_time_s")
#: Wall-clock metrics: the only ones that differ between two runs of the same inputs.
TIMING_METRICS = ("solve_time_median_ms", "solve_time_max_ms")
_HEADLINE = {
    "overshoot_pct": "overshoot [%]",
    "steady_state_error_pct": "steady-state error [%]",
    "settling_time_s": "settling time (2 %) [s]",
    "rise_time_s": "rise time (10-90 %) [s]",
    "iae": "IAE [(L/min) s]",
    "load_flow_ripple_lpm": "load-flow ripple [L/min]",
    "efficiency": "efficiency [-]",
}
_SCATTER = ("overshoot_pct", "steady_state_error_pct", "settling_time_s")


# --- the runs --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: its index, its parameter values (display units, by sweep name) and its noise seed."""

    index: int
    parameters: dict[str, float]
    seed: int

    def to_dict(self) -> dict[str, Any]:
        """Return the run as plain data."""
        return {"index": self.index, "parameters": dict(self.parameters), "seed": self.seed}


def _sweep_of(scenario: Scenario) -> Any:
    if scenario.sweep is None:
        raise ParameterError(f"{scenario.path}: has no [sweep] table; nothing to sweep (pwmctl run runs it once)")
    return scenario.sweep


def _open_uniform(rng: np.random.Generator, n: int) -> np.ndarray:
    """N uniform draws in the open interval (0, 1), on a 2^-53 lattice: no 0 or 1 for the quantile functions."""
    return (rng.integers(0, 2**53, size=n, dtype=np.int64).astype(float) + 0.5) * 2.0**-53


def draw(parameter: SweepParameter, u: np.ndarray) -> np.ndarray:
    """Map uniform draws ``u`` in (0, 1) to the parameter's distribution (inverse CDF; truncated where bounded).

    Parameters
    ----------
    parameter
        A Monte Carlo parameter (with a distribution).
    u
        Uniform draws in the open interval (0, 1).

    Returns
    -------
    numpy.ndarray
        Values in the parameter's display unit.

    """
    from scipy.special import ndtr, ndtri

    p = parameter
    u = np.asarray(u, dtype=float)
    if p.distribution == "uniform":
        return p.low + (p.high - p.low) * u
    a, b = p.standard_bounds()
    lo, hi = ndtr(a), ndtr(b)
    z = ndtri(lo + (hi - lo) * u)
    x = p.mean + p.std * z if p.distribution == "normal" else p.median * np.exp(p.sigma * z)
    if p.low is not None or p.high is not None:  # rounding at the bounds
        x = np.clip(x, -np.inf if p.low is None else p.low, np.inf if p.high is None else p.high)
    return x


def sweep_runs(scenario: Scenario) -> list[RunSpec]:
    """Return the runs of a scenario's sweep, in index order; deterministic.

    A grid is the Cartesian product of the parameters' values, the first parameter varying slowest. Monte Carlo
    draws each parameter from its own stream (``numpy.random.default_rng`` on a child of
    ``SeedSequence(sweep.seed)``), so the first n runs of a longer study are the runs of a shorter one, and
    adding a parameter at the end leaves the others' draws as they were. Run i's sensor-noise seed is the
    scenario's seed + ``SEED_STRIDE`` * i, or the scenario's seed for every run with ``noise_seeds = "common"``.
    """
    sw = _sweep_of(scenario)
    names = [p.name for p in sw.parameters]
    if sw.mode == "grid":
        combos: Any = itertools.product(*(p.grid_values() for p in sw.parameters))
    else:
        streams = np.random.SeedSequence(sw.seed).spawn(len(sw.parameters))
        columns = [draw(p, _open_uniform(np.random.default_rng(s), sw.runs)) for p, s in zip(sw.parameters, streams)]
        combos = zip(*columns)
    runs = []
    for i, values in enumerate(combos):
        seed = scenario.seed if sw.noise_seeds == "common" else scenario.seed + SEED_STRIDE * i
        runs.append(RunSpec(index=i, parameters={n: float(v) for n, v in zip(names, values)}, seed=seed))
    return runs


def sweep_payload(scenario: Scenario) -> dict[str, Any]:
    """Everything a worker needs to build any run of ``scenario``: plain, picklable data.

    The scenario as its TOML-shaped dict (the sweep left out, the model file's path absolute), its file name
    for messages, and the model file's bytes, which a worker that cannot see the file (a remote Dask worker
    without the shared folder) writes to a cache of its own.
    """
    data = scenario_to_dict(scenario)
    data.pop("sweep", None)
    data["model"] = {"file": str(scenario.model_path)}
    model = Path(scenario.model_path).read_bytes()
    return {"path": str(scenario.path), "scenario": data, "model": model,
            "model_sha256": hashlib.sha256(model).hexdigest()}


def _model_file(payload: Mapping[str, Any]) -> str:
    path = payload["scenario"]["model"]["file"]
    if Path(path).is_file() or payload.get("model") is None:
        return path
    cache = Path(tempfile.gettempdir()) / "pwmctl-models"
    target = cache / f"{payload['model_sha256']}.json"
    if not target.is_file():
        cache.mkdir(parents=True, exist_ok=True)
        temp = cache / f".{target.name}.{os.getpid()}.partial"
        temp.write_bytes(payload["model"])
        os.replace(temp, target)
    return str(target)


def _as_run(run: RunSpec | Mapping[str, Any]) -> RunSpec:
    if isinstance(run, RunSpec):
        return run
    return RunSpec(index=int(run["index"]), parameters=dict(run["parameters"]), seed=int(run["seed"]))


def _variant(payload: Mapping[str, Any], run: RunSpec) -> Scenario:
    data = copy.deepcopy(payload["scenario"])
    data["model"] = {"file": _model_file(payload)}
    data["seed"] = run.seed
    for name, value in run.parameters.items():
        if name.startswith("sensors."):
            _, sensor, key = name.split(".", 2)
            data.setdefault("sensors", {}).setdefault(sensor, {})[key] = value
        else:
            data.setdefault("plant", {}).setdefault("set", {})[name] = value
    return scenario_from_dict(data, payload["path"])


def run_variant(scenario: Scenario, run: RunSpec | Mapping[str, Any]) -> Scenario:
    """Return the scenario of one run: its parameter values applied, its noise seed, no sweep; checked.

    ``run_scenario(run_variant(s, result.runs[k]))`` re-runs run k in full (time series and all).

    Raises
    ------
    ScenarioError
        If the run's values make the scenario invalid (a pump too small for the reference, say).

    """
    return _variant(sweep_payload(scenario), _as_run(run))


def design_payload(design: Any, scenario: Scenario | None = None) -> dict[str, Any]:
    """Return a design (:class:`pwmctl.closedloop.runner.Design`) as plain data; each run builds a copy from it."""
    separate = design.estimator is not None and design.controller is design.law
    return {"controller": design.controller.to_dict(),
            "estimator": design.estimator.to_dict() if separate else None,
            "model": design.model.to_dict(),
            "stroke": [float(design.stroke[0]), float(design.stroke[1])],
            "cycle_period_s": None if scenario is None else scenario.params.cycle_period}


def _design_from(data: Mapping[str, Any]) -> Any:
    from controllers.base import block_from_dict
    from controllers.kalman import EstimatedController
    from controllers.model import LinearModel
    from pwmctl.closedloop.runner import Design

    controller = block_from_dict(data["controller"])
    if isinstance(controller, EstimatedController):
        law, estimator = controller.law, controller.estimator
    else:
        law = controller
        estimator = None if data.get("estimator") is None else block_from_dict(data["estimator"], "estimator")
    return Design(controller=controller, law=law, estimator=estimator, model=LinearModel.from_dict(data["model"]),
                  tuning=None, stroke=(float(data["stroke"][0]), float(data["stroke"][1])))


def flat_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """Flatten a run's metrics (:func:`pwmctl.closedloop.runner.run_scenario`) into one row of numbers (None for null).

    The scalar metrics as they are; ``status_<bit>`` counts; ``step<i>_<metric>`` for the steps after the
    first (the first's are the top-level step metrics); ``disturbance<i>_<metric>`` for each disturbance;
    ``tuning_<figure>`` for a design's achieved figures (per-run designs). Names and texts (controller kind,
    units) and the sample time are left out.
    """
    def number(v: Any) -> bool:
        return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))

    out: dict[str, Any] = {}
    for key, value in metrics.items():
        if key not in ("sample_time_s",) and number(value):
            out[key] = value
    for name, count in (metrics.get("status_counts") or {}).items():
        out[f"status_{name}"] = count
    for i, step in enumerate((metrics.get("steps") or [])[1:], start=1):
        for key in ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_pct"):
            out[f"step{i}_{key}"] = step.get(key)
    for i, d in enumerate(metrics.get("disturbances") or []):
        for key in ("peak_error_lpm", "recovery_time_s", "steady_state_error_pct"):
            out[f"disturbance{i}_{key}"] = d.get(key)
    tuning = metrics.get("tuning") or {}
    for key, value in (tuning.get("achieved") or {}).items():
        if number(value):
            out[f"tuning_{key}"] = value
    return out


def _failed_row(run: RunSpec, exc: BaseException) -> dict[str, Any]:
    text = " ".join(str(exc).split()) or "(no message)"
    return {"index": run.index, "seed": run.seed, "parameters": dict(run.parameters), "status": "failed",
            "error": f"{type(exc).__name__}: {text}", "metrics": {}}


def run_one(scenario: str | Path | Scenario | Mapping[str, Any], run: RunSpec | Mapping[str, Any],
            design: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Run one run of a sweep; a pure, picklable, top-level function (what the workers call).

    Parameters
    ----------
    scenario
        The nominal scenario: a :func:`sweep_payload` (what the executors send), a Scenario, or a file.
    run
        The run (:class:`RunSpec`, or its ``to_dict``).
    design
        A :func:`design_payload` to run (a fresh copy is built here), or None to design on the run's plant.

    Returns
    -------
    dict
        ``index``, ``seed``, ``parameters`` (display units), ``status`` (``"ok"`` or ``"failed"``), ``error``
        (the exception's type and text, or None), ``metrics`` (:func:`flat_metrics`; empty when failed) and
        ``wall_time_s`` (the only entry that is not reproducible). An exception in the run is caught and returned
        as a failed row; KeyboardInterrupt is not caught.

    """
    from pwmctl.closedloop.runner import run_scenario

    run = _as_run(run)
    t0 = time.perf_counter()
    try:
        if isinstance(scenario, (str, os.PathLike)):
            scenario = load_scenario(scenario)
        payload = sweep_payload(scenario) if isinstance(scenario, Scenario) else scenario
        variant = _variant(payload, run)
        ready = None
        if design is not None:
            period = design.get("cycle_period_s")
            if period is not None and abs(variant.params.cycle_period - period) > 1e-12 * period:
                raise ParameterError(f"the nominal design samples once per PWM cycle of {period * 1e3:.4g} ms; this "
                                     f"plant's cycle is {variant.params.cycle_period * 1e3:.4g} ms")
            ready = _design_from(design)
        result = run_scenario(variant, design=ready)
    except Exception as exc:  # one bad plant must not end the sweep
        return {**_failed_row(run, exc), "wall_time_s": time.perf_counter() - t0}
    return {"index": run.index, "seed": run.seed, "parameters": dict(run.parameters), "status": "ok", "error": None,
            "metrics": flat_metrics(result.metrics), "wall_time_s": time.perf_counter() - t0}


def _run_for_map(run: RunSpec, *, scenario: Mapping[str, Any], design: Mapping[str, Any] | None) -> dict[str, Any]:
    """``run_one`` with the run first, for ``Client.map``."""
    return run_one(scenario, run, design)


# --- executors -------------------------------------------------------------------------------------------------


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C reaches the whole process group; only the parent handles it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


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
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    for proc in processes:
        proc.join(timeout=2.0)


def _run_serial(payload: Any, runs: Sequence[RunSpec], design: Any, done: Callable[[dict], None]) -> None:
    for run in runs:
        done(run_one(payload, run, design))


def _run_processes(payload: Any, runs: Sequence[RunSpec], design: Any, done: Callable[[dict], None],
                   workers: int) -> None:
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=_process_context(), initializer=_ignore_sigint)
    futures: dict[cf.Future, RunSpec] = {}
    try:
        for run in runs:
            futures[pool.submit(run_one, payload, run, design)] = run
        for future in cf.as_completed(futures):
            try:
                row = future.result()
            except Exception as exc:  # a worker died (BrokenProcessPool): its runs fail, as rows
                row = _failed_row(futures[future], exc)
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
              progress: Callable[[int, int], None] | None = None, connect_timeout: float = 10.0) -> SweepResult:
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


# --- results ---------------------------------------------------------------------------------------------------


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return str(v)


@dataclass(eq=False)
class SweepResult:
    """A sweep's finished runs and what they say.

    Attributes
    ----------
    scenario
        The nominal scenario, with its sweep.
    runs
        Every run asked for (:func:`sweep_runs`).
    rows
        The finished runs (:func:`run_one`'s rows without their wall time), ordered by index: the same, bit for
        bit, whichever executor ran them.
    interrupted
        True if a KeyboardInterrupt stopped the sweep: then ``completed < requested``.
    executor
        Where the runs ran.
    wall_time_s, design_time_s
        Wall time of the runs, and of the nominal design before them.
    design
        The nominal controller file (``Design.to_dict``, with its tuning report), or None for per-run designs.
    run_wall_times_s
        Each finished run's wall time, in the order of ``rows``.

    """

    scenario: Scenario
    runs: list[RunSpec]
    rows: list[dict[str, Any]]
    interrupted: bool = False
    executor: str = ""
    wall_time_s: float = math.nan
    design_time_s: float = 0.0
    design: dict[str, Any] | None = None
    run_wall_times_s: list[float] | None = None

    # -- counts and columns --

    @property
    def requested(self) -> int:
        """Runs asked for."""
        return len(self.runs)

    @property
    def completed(self) -> int:
        """Runs finished (ok or failed)."""
        return len(self.rows)

    @property
    def failed(self) -> int:
        """Finished runs that failed."""
        return sum(1 for r in self.rows if r["status"] != "ok")

    @property
    def criteria(self) -> SweepCriteria:
        """The step specification the robustness figures use (the sweep's ``[sweep.spec]``)."""
        return self.scenario.sweep.spec

    @property
    def parameter_names(self) -> list[str]:
        """The swept parameters, in the sweep's order."""
        return [p.name for p in self.scenario.sweep.parameters]

    def metric_names(self) -> list[str]:
        """Return the metric columns, in the order the runs report them."""
        names: dict[str, None] = {}
        for row in self.rows:
            for k in row["metrics"]:
                names.setdefault(k, None)
        return list(names)

    def meets(self, row: Mapping[str, Any], criteria: SweepCriteria | None = None) -> bool:
        """Whether a run meets the step specification (a failed run does not)."""
        if row["status"] != "ok":
            return False
        return all((criteria or self.criteria).check(row["metrics"]).values())

    def table(self) -> list[dict[str, Any]]:
        """One flat dict per finished run: index, status, seed, parameters, metrics, meets_spec, error."""
        metrics = self.metric_names()
        out = []
        for row in self.rows:
            ok = row["status"] == "ok"
            out.append({"index": row["index"], "status": row["status"], "seed": row["seed"],
                        **{name: row["parameters"].get(name) for name in self.parameter_names},
                        **{name: row["metrics"].get(name) for name in metrics},
                        "meets_spec": self.meets(row) if ok else False, "error": row["error"]})
        return out

    # -- statistics --

    def _statistics(self, name: str) -> dict[str, Any]:
        ok = [r for r in self.rows if r["status"] == "ok"]
        values = [r["metrics"].get(name) for r in ok]
        finite = np.array([v for v in values if _finite(v)], dtype=float)
        out: dict[str, Any] = {"count": int(finite.size), "missing": len(ok) - int(finite.size)}
        if finite.size:
            p5, p50, p95 = np.percentile(finite, [5.0, 50.0, 95.0])
            out.update(mean=float(finite.mean()), std=float(finite.std(ddof=1)) if finite.size > 1 else None,
                       min=float(finite.min()), p5=float(p5), p50=float(p50), p95=float(p95),
                       max=float(finite.max()))
        else:
            out.update(mean=None, std=None, min=None, p5=None, p50=None, p95=None, max=None)
        worst = None
        if name not in _NO_WORST and ok:
            if name.endswith(_NULL_IS_WORST) and out["missing"]:
                worst = next(r for r in ok if not _finite(r["metrics"].get(name)))
            elif finite.size:
                pick = min if name in _LOWER_IS_WORSE else max
                worst = pick((r for r in ok if _finite(r["metrics"].get(name))), key=lambda r: r["metrics"][name])
        out["worst"] = None if worst is None else {
            "index": worst["index"], "value": worst["metrics"].get(name), "parameters": dict(worst["parameters"]),
            "seed": worst["seed"]}
        return out

    def summary(self, criteria: SweepCriteria | None = None) -> dict[str, Any]:
        """Summarize the runs: counts, statistics and worst case per metric, robustness against the specification.

        Parameters
        ----------
        criteria
            Another specification to judge the runs by (default: the sweep's ``[sweep.spec]``).

        Returns
        -------
        dict
            JSON-ready: ``requested``, ``completed``, ``failed``, ``interrupted``; ``metrics``: for each metric
            ``count`` (finite values over the runs that did not fail), ``missing`` (null), ``mean``, ``std``
            (ddof = 1), ``min``, ``p5``, ``p50``, ``p95``, ``max`` and ``worst`` (the run's index, value,
            parameters and seed; the highest value, the lowest for efficiency, a null first for a time that
            never came); ``robustness``: for each criterion and for ``all`` of them the runs that ``met`` it,
            ``of`` (every finished run: a failed run meets nothing) and the ``fraction``; ``parameters``: the
            drawn values' min, mean and max.

        """
        criteria = criteria or self.criteria
        tests = criteria.tests()
        n = self.completed
        per = {name: 0 for name in tests}
        met_all = 0
        for row in self.rows:
            if row["status"] != "ok":
                continue
            checks = criteria.check(row["metrics"])
            for name, ok in checks.items():
                per[name] += bool(ok)
            met_all += all(checks.values())
        robustness: dict[str, Any] = {}
        for name, (metric, op, limit) in tests.items():
            robustness[name] = {"metric": metric, "test": op if op != "settles" else "not null", "limit": limit,
                                "met": per[name], "of": n, "fraction": per[name] / n if n else None}
        robustness["all"] = {"met": met_all, "of": n, "fraction": met_all / n if n and tests else None}
        values = {name: [r["parameters"][name] for r in self.rows] for name in self.parameter_names}
        return json_ready({
            "scenario": self.scenario.name, "mode": self.scenario.sweep.mode, "design": self.scenario.sweep.design,
            "requested": self.requested, "completed": self.completed, "failed": self.failed,
            "interrupted": self.interrupted, "executor": self.executor, "wall_time_s": self.wall_time_s,
            "runs_per_s": self.completed / self.wall_time_s if self.wall_time_s > 0 else None,
            "run_wall_time_s": self._run_times(),
            "spec": {name: getattr(criteria, name) for name in ("overshoot_pct", "steady_state_error_pct",
                                                                 "rise_time_s", "settling_time_s", "iae",
                                                                 "min_efficiency", "settles")
                     if getattr(criteria, name) is not None},
            "robustness": robustness,
            "metrics": {name: self._statistics(name) for name in self.metric_names()},
            "parameters": {name: {"min": min(v), "mean": float(np.mean(v)), "max": max(v)} if v else None
                           for name, v in values.items()},
            "failures": [{"index": r["index"], "error": r["error"]} for r in self.rows if r["status"] != "ok"],
        })

    def _run_times(self) -> dict[str, Any] | None:
        times = [t for t in (self.run_wall_times_s or []) if _finite(t)]
        if not times:
            return None
        slowest = int(np.argmax(self.run_wall_times_s))
        return {"mean": float(np.mean(times)), "p50": float(np.median(times)), "max": float(np.max(times)),
                "slowest_run": self.rows[slowest]["index"]}

    def summary_tables(self, criteria: SweepCriteria | None = None) -> dict[str, list[dict[str, Any]]]:
        """Return the summary as tables (lists of flat row dicts) for a report.

        Tables: ``runs``, ``robustness``, ``statistics``, ``worst_cases`` (headline metrics), ``failures``.
        """
        s = self.summary(criteria)
        runs = [{key: s[key] for key in ("scenario", "mode", "design", "requested", "completed", "failed",
                                         "interrupted", "executor", "wall_time_s", "runs_per_s")}]
        robustness = []
        for name, r in s["robustness"].items():
            if name == "all":
                label = "all criteria"
            elif r["test"] == "not null":
                label = "settles (settling_time_s not null)"
            else:
                label = f"{r['metric']} {r['test']} {r['limit']:g}"
            robustness.append({"criterion": label, "met": r["met"], "of": r["of"], "fraction": r["fraction"]})
        statistics, worst = [], []
        for name, m in s["metrics"].items():
            statistics.append({"metric": name, **{k: m[k] for k in ("count", "missing", "mean", "std", "min", "p5",
                                                                     "p50", "p95", "max")}})
            if m["worst"] is not None and name in _HEADLINE:
                w = m["worst"]
                worst.append({"metric": name, "run": w["index"], "value": w["value"], **w["parameters"]})
        failures = [{"run": r["index"], **r["parameters"], "error": r["error"]}
                    for r in self.rows if r["status"] != "ok"]
        return {"runs": runs, "robustness": robustness, "statistics": statistics, "worst_cases": worst,
                "failures": failures}

    # -- figures --

    def _ok_values(self, metric: str) -> list[float]:
        return [r["metrics"][metric] for r in self.rows if r["status"] == "ok" and _finite(r["metrics"].get(metric))]

    def histogram_figure(self, criteria: SweepCriteria | None = None) -> Any:
        """Histograms of the headline metrics with the specification's limits, and the robustness fractions."""
        from matplotlib.figure import Figure

        criteria = criteria or self.criteria
        tests = criteria.tests()
        metrics = [m for m in _HEADLINE if self._ok_values(m)] or list(_HEADLINE)[:3]
        ncols = 4
        nrows = math.ceil((len(metrics) + 1) / ncols)
        fig = Figure(figsize=(3.3 * ncols, 2.7 * nrows), layout="constrained")
        axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
        ok = [r for r in self.rows if r["status"] == "ok"]
        for ax, metric in zip(axes, metrics):
            values = self._ok_values(metric)
            if values:
                ax.hist(values, bins=max(5, min(30, int(math.sqrt(len(values))) + 1)), color="C0", alpha=0.8)
            for m, op, limit in tests.values():
                if m == metric and op != "settles":
                    ax.axvline(limit, color="C3", ls="--", lw=1.2, label=f"spec {op} {limit:g}")
                    ax.legend(fontsize=7, loc="upper right")
            missing = len(ok) - len(values)
            if missing:
                what = "never" if metric.endswith(_NULL_IS_WORST) else "null"
                ax.text(0.98, 0.6, f"{missing} {what}", transform=ax.transAxes, ha="right", fontsize=7, color="C3")
            ax.set_xlabel(_HEADLINE[metric], fontsize=8)
            ax.set_ylabel("runs", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(True, alpha=0.3)
        ax = axes[len(metrics)]
        s = self.summary(criteria)
        labels = [n for n in s["robustness"] if n != "all"] + ["all"]
        fractions = [s["robustness"][n]["fraction"] or 0.0 for n in labels]
        ax.barh(range(len(labels)), fractions, color=["C0"] * (len(labels) - 1) + ["C2"])
        ax.set_yticks(range(len(labels)), labels, fontsize=7)
        ax.set_xlim(0.0, 1.0)
        ax.set_xlabel("fraction of runs meeting", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, axis="x", alpha=0.3)
        for extra in axes[len(metrics) + 1:]:
            extra.set_visible(False)
        sw = self.scenario.sweep
        fig.suptitle(f"{self.scenario.name}: {self.completed} of {self.requested} runs ({sw.mode}, {sw.design} "
                     f"design), {self.failed} failed" + (", interrupted" if self.interrupted else ""), fontsize=9)
        return fig

    def scatter_figure(self, criteria: SweepCriteria | None = None) -> Any:
        """Plot each headline step metric against each swept parameter.

        Runs that miss the spec are red, failed runs crosses on the axis, runs that never settled triangles at
        the top.
        """
        from matplotlib.figure import Figure

        criteria = criteria or self.criteria
        params = self.parameter_names
        metrics = [m for m in _SCATTER if self._ok_values(m)] or list(_SCATTER[:1])
        fig = Figure(figsize=(2.7 * len(params) + 0.6, 2.3 * len(metrics) + 0.5), layout="constrained")
        axes = fig.subplots(len(metrics), len(params), squeeze=False, sharex="col", sharey="row")
        ok = [r for r in self.rows if r["status"] == "ok"]
        bad = [r for r in self.rows if r["status"] != "ok"]
        meets = [self.meets(r, criteria) for r in ok]
        for i, metric in enumerate(metrics):
            for j, name in enumerate(params):
                ax = axes[i, j]
                for flag, color, label in ((True, "C0", "meets spec"), (False, "C3", "misses spec")):
                    pts = [(r["parameters"][name], r["metrics"][metric]) for r, m in zip(ok, meets)
                           if m == flag and _finite(r["metrics"].get(metric))]
                    if pts:
                        x, y = zip(*pts)
                        ax.scatter(x, y, s=9, color=color, alpha=0.7, label=label, linewidths=0)
                never = [r["parameters"][name] for r in ok if not _finite(r["metrics"].get(metric))]
                if never:
                    ax.scatter(never, [0.97] * len(never), transform=ax.get_xaxis_transform(), marker="^", s=14,
                               color="C3", label="null" if not metric.endswith(_NULL_IS_WORST) else "never")
                if bad:
                    ax.scatter([r["parameters"][name] for r in bad], [0.03] * len(bad), marker="x", s=16,
                               color="k", transform=ax.get_xaxis_transform(), label="failed run")
                for _, (m, op, limit) in criteria.tests().items():
                    if m == metric and op != "settles":
                        ax.axhline(limit, color="C3", ls="--", lw=1.0)
                ax.grid(True, alpha=0.3)
                ax.tick_params(labelsize=7)
                if i == len(metrics) - 1:
                    ax.set_xlabel(name, fontsize=7)
                if j == 0:
                    ax.set_ylabel(_HEADLINE[metric], fontsize=8)
        handles, labels = [], []
        for ax in axes.ravel():
            for h, lab in zip(*ax.get_legend_handles_labels()):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        if handles:
            fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), fontsize=7)
        fig.suptitle(f"{self.scenario.name}: step metrics against the swept parameters", fontsize=9)
        return fig

    def figures(self, criteria: SweepCriteria | None = None) -> dict[str, Any]:
        """``{"sweep_histograms": Figure, "sweep_scatter": Figure}`` (matplotlib, no display needed)."""
        return {"sweep_histograms": self.histogram_figure(criteria), "sweep_scatter": self.scatter_figure(criteria)}

    # -- files --

    def write_csv(self, path: str | Path) -> None:
        """One row per finished run (see :meth:`table`); floats as their shortest exact text, null as empty."""
        rows = self.table()
        columns = (["index", "status", "seed", *self.parameter_names, *self.metric_names(), "meets_spec", "error"])
        with open(path, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(columns)
            for row in rows:
                writer.writerow([_cell(row.get(c)) for c in columns])

    def to_json(self) -> dict[str, Any]:
        """Return what ``sweep.json`` holds: the summary, the spec, the scenario as given, the flags, the design."""
        return json_ready({"file": str(self.scenario.path), "scenario": scenario_to_dict(self.scenario),
                          "interrupted": self.interrupted, "requested": self.requested,
                          "completed": self.completed, "summary": self.summary(),
                          "design_time_s": self.design_time_s, "nominal_design": self.design,
                          "run_wall_times_s": {str(r["index"]): t for r, t in zip(self.rows,
                                                                                 self.run_wall_times_s or [])}})

    def write(self, directory: str | Path) -> list[Path]:
        """Write ``sweep.csv``, ``sweep.json``, ``report.html`` and the figures as PNG, all or nothing."""
        from pwmctl.output import write_outputs
        from pwmctl.sweep_report import write_sweep_report

        def write_json(path: str) -> None:
            with open(path, "w") as fh:
                json.dump(self.to_json(), fh, indent=1, allow_nan=False)
                fh.write("\n")

        def write_figure(make: Callable[[], Any]) -> Callable[[str], None]:
            def write(path: str) -> None:
                import matplotlib.pyplot as plt

                fig = make()
                try:
                    fig.savefig(path, dpi=110, format="png")
                finally:
                    plt.close(fig)
            return write

        return write_outputs(directory, {"sweep.csv": self.write_csv, "sweep.json": write_json,
                                         "report.html": lambda path: write_sweep_report(self, path),
                                         "sweep_histograms.png": write_figure(self.histogram_figure),
                                         "sweep_scatter.png": write_figure(self.scatter_figure)})
