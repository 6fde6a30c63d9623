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

import copy
import hashlib
import itertools
import math
import os
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.closedloop.scenario import Scenario
from pwmctl.closedloop.scenario_file import load_scenario, scenario_from_dict, scenario_to_dict
from pwmctl.closedloop.sweep_spec import SweepParameter
from pwmctl.params import ParameterError
from pwmctl.threads import single_threaded_blas

__all__ = [
    "RunSpec",
    "SEED_STRIDE",
    "design_payload",
    "flat_metrics",
    "run_one",
    "run_variant",
    "sweep_payload",
    "sweep_runs",
]

#: Run i's sensor-noise seed is the scenario's seed + SEED_STRIDE * i: the loop takes three streams from a seed
#: (flow, pressure, extra noise: seed, seed + 1, seed + 2), so no two runs share a stream.
SEED_STRIDE = 3
#: Wall-clock metrics: the only ones that differ between two runs of the same inputs.
TIMING_METRICS = ("solve_time_median_ms", "solve_time_max_ms")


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
    from pwmctl.closedloop.loop_analysis import controller_view

    separate = design.estimator is not None and design.controller is design.law
    return {"controller": design.controller.to_dict(),
            "estimator": design.estimator.to_dict() if separate else None,
            "model": design.model.to_dict(),
            "stroke": [float(design.stroke[0]), float(design.stroke[1])],
            "cycle_period_s": None if scenario is None else scenario.params.cycle_period,
            # The controller's linear view, once for the study: each run's margins on its plant reuse it.
            "linear_view": controller_view(design.controller, design.model)}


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


@single_threaded_blas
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
    metrics = flat_metrics(result.metrics)
    metrics.update(_plant_margins(variant, result, None if design is None else design.get("linear_view")))
    return {"index": run.index, "seed": run.seed, "parameters": dict(run.parameters), "status": "ok", "error": None,
            "metrics": metrics, "wall_time_s": time.perf_counter() - t0}


def _plant_margins(variant: Scenario, result: Any, view: Any = None) -> dict[str, Any]:
    """``loop_<margin>`` of the run's controller on the run's plant (its averaged model at the run's start).

    A plant the averaged model cannot describe there (below the accumulator's precharge, say) gives None for each,
    and the run stands: its time-domain metrics are measured on the switched plant all the same.
    """
    from controllers.base import block_from_dict
    from pwmctl.closedloop.loop_analysis import PLANT_MARGINS, margins_on_plant

    law = block_from_dict(result.design.controller.to_dict())  # a fresh copy: the run's controller has moved on
    try:
        margins = margins_on_plant(law, variant.params, result.initial.command,
                                   sensor_time_constant=variant.flow_sensor.time_constant, view=view)
    except (ParameterError, ArithmeticError, ValueError, np.linalg.LinAlgError):
        return {f"loop_{key}": None for key in PLANT_MARGINS}
    return {f"loop_{key}": (value if math.isfinite(value) else None) for key, value in margins.items()}


def _run_for_map(run: RunSpec, *, scenario: Mapping[str, Any], design: Mapping[str, Any] | None) -> dict[str, Any]:
    """``run_one`` with the run first, for ``Client.map``."""
    return run_one(scenario, run, design)
