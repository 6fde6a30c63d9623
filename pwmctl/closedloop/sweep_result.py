"""A sweep's finished runs and what they say: robustness summary, spread and worst case of each metric, files."""

from __future__ import annotations

import csv
import json
import math
import textwrap
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.closedloop.scenario import Scenario
from pwmctl.closedloop.scenario_file import scenario_to_dict
from pwmctl.closedloop.sweep import RunSpec
from pwmctl.closedloop.sweep_spec import SweepCriteria
from pwmctl.output import json_ready

#: Metrics for which a lower value is worse; every other metric is worse when higher (errors, overshoot,
#: times, IAE, ripple, counts), except those in _NO_WORST.
_LOWER_IS_WORSE = ("efficiency", "efficiency_whole_run", "loop_gain_margin_db", "loop_phase_margin_deg",
                   "loop_delay_margin_s")
_NO_WORST = ("initial_flow_lpm",)
#: Metrics whose null means "never, within the run" (did not rise, settle or recover): the worst value.
_NULL_IS_WORST = ("rise_time_s", "settling_time_s", "recovery_time_s")
_HEADLINE = {
    "overshoot_pct": "overshoot [%]",
    "steady_state_error_pct": "steady-state error [%]",
    "settling_time_s": "settling time (2 %) [s]",
    "rise_time_s": "rise time (10-90 %) [s]",
    "iae": "IAE [(L/min) s]",
    "load_flow_ripple_lpm": "load-flow ripple [L/min]",
    "efficiency": "efficiency [-]",
    "loop_gain_margin_db": "gain margin on the plant's averaged model [dB]",
    "loop_phase_margin_deg": "phase margin on the plant's averaged model [deg]",
    "loop_delay_margin_s": "delay margin on the plant's averaged model [s]",
    "loop_max_sensitivity": "Ms on the plant's averaged model",
}
_SCATTER = ("overshoot_pct", "steady_state_error_pct", "settling_time_s")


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
            ax.set_xlabel(textwrap.fill(_HEADLINE[metric], 34), fontsize=8)
            ax.set_ylabel("runs", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(True, alpha=0.3)
        ax = axes[len(metrics)]
        s = self.summary(criteria)
        labels = [n for n in s["robustness"] if n != "all"] + ["all"]
        fractions = [s["robustness"][n]["fraction"] or 0.0 for n in labels]
        ax.barh(range(len(labels)), fractions, color=["C0"] * (len(labels) - 1) + ["C2"])
        ax.set_yticks(range(len(labels)), [n.replace("_", " ") for n in labels], fontsize=7)
        for i, name in enumerate(labels):  # the count at the bar's end, inside it where the bar is long
            r = s["robustness"][name]
            inside = fractions[i] > 0.75
            ax.text(fractions[i] + (-0.02 if inside else 0.02), i, f"{r['met']}/{r['of']}", va="center",
                    ha="right" if inside else "left", fontsize=7, color="white" if inside else "black")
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
        from pwmctl.reports.sweep import write_sweep_report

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
