"""The page of ``pwmctl compare``: several designs of one scenario, overlaid, in one self-contained HTML file.

A design is a run of ``pwmctl run`` or ``pwmctl cosim`` (its folder: ``timeseries.csv``, ``metrics.json``,
``controller.json``), read by :func:`load_run`, or a controller file run on a scenario's switched plant
(:func:`design_on_scenario`). :func:`check_comparable` refuses designs that are not of one scenario (another
reference, other plant disturbances, another duration): their curves on common axes would mislead.

The page (:func:`compare_page`) holds the time plots on common axes (the load flow with each reference step's
2 % band and, where a run has one, the physical limit; the sleeve; the pump pressure), one table with a column
per design in which the best value of each row is marked (:data:`ROWS` says which way is better), the loop
analysis of each design on one identified model (:func:`pwmctl.closedloop.loop_analysis.analyze_loop`: the
margins, the loop's Bode and Nyquist plots overlaid) and whether each design meets the spec (:func:`spec_for`).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.closedloop.sweep_spec import SweepCriteria
from pwmctl.output import read_json
from pwmctl.params import ParameterError
from pwmctl.reports.html import (
    RenderedFigure,
    document,
    escape,
    figure_html,
    format_value,
    page_writers,
    render_figure,
    section,
    versions_table,
)
from pwmctl.reports.scenario import FIGURE_WIDTH, METRIC_LABELS

#: The columns a design's time series needs (``timeseries.csv``'s names, display units).
SERIES = ("time_s", "reference_lpm", "load_flow_true_lpm", "sleeve_command_mm", "sleeve_position_mm",
          "pump_pressure_bar")

#: The spec when the scenario gives none: issue 15's targets for a setpoint step (the NMPC's tests hold them).
DEFAULT_SPEC = SweepCriteria(overshoot_pct=5.0, steady_state_error_pct=0.5, settling_time_s=1.0, settles=True)
#: ... and the rise time within this many times the physical limit's, where the run computed the limit.
RISE_VS_LIMIT = 1.5

LOWER, HIGHER = "lower", "higher"
#: The table's rows: (key, which way is better or None for a fact). Top-level metrics keys, then the margins.
ROWS: tuple[tuple[str, str | None], ...] = (
    ("controller", None), ("feedback", None), ("sample_time_s", None),
    ("rise_time_s", LOWER), ("overshoot_pct", LOWER), ("settling_time_s", LOWER),
    ("steady_state_error_pct", LOWER), ("iae", LOWER), ("load_flow_ripple_lpm", LOWER),
    ("load_flow_ripple_max_lpm", LOWER), ("efficiency", HIGHER), ("constraint_violations", LOWER),
    ("rise_time_vs_limit", LOWER), ("settling_time_vs_limit", LOWER), ("recovery_time_vs_limit", LOWER),
    ("solve_time_median_ms", LOWER), ("solve_time_max_ms", LOWER),
)
#: The loop margins' rows (``analysis.margins`` keys).
MARGIN_ROWS: tuple[tuple[str, str | None], ...] = (
    ("phase_margin_deg", HIGHER), ("gain_margin_db", HIGHER), ("delay_margin_s", HIGHER),
    ("max_sensitivity", LOWER), ("max_complementary_sensitivity", LOWER), ("crossover_hz", None),
    ("bandwidth_hz", None), ("stable", None),
)
#: A disturbance's rows (each disturbance of the scenario gets them).
DISTURBANCE_ROWS: tuple[tuple[str, str | None], ...] = (("peak_error_lpm", LOWER), ("recovery_time_s", LOWER))
LABELS = {**METRIC_LABELS, "rise_time_vs_limit": "rise time / the limit's", "delay_margin_s": "delay margin [s]",
          "settling_time_vs_limit": "settling time / the limit's", "stable": "closed loop stable",
          "recovery_time_vs_limit": "recovery time / the limit's (first disturbance)"}

_CSS = """
td.best { background: #d9f2d9; font-weight: bold; }
td.fails { color: #a00; } td.meets { color: #070; }
"""


@dataclass(frozen=True, eq=False)
class Design:
    """One design to compare: its label, where it came from, its metrics, controller file and time series.

    ``series`` holds :data:`SERIES` as arrays in display units; ``analysis`` is its loop on the identified model
    (:func:`analyze_designs`), or None with ``analysis_note`` saying why.
    """

    label: str
    source: str
    metrics: dict[str, Any]
    controller_file: dict[str, Any]
    series: dict[str, np.ndarray]
    analysis: Any = None
    analysis_note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


#: The columns of the physical limit's trajectory (``limit_timeseries.csv``) that the flow plot draws.
LIMIT_SERIES = ("time_s", "load_flow_true_lpm")


def _read_series(path: Path, columns: Sequence[str] = SERIES) -> dict[str, np.ndarray]:
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
        if not rows:
            raise ValueError("no rows")
        return {k: np.array([float(r[k]) for r in rows]) for k in columns}
    except (OSError, UnicodeDecodeError, csv.Error, KeyError, ValueError, TypeError) as exc:
        why = f"no column {exc}" if isinstance(exc, KeyError) else str(exc)
        raise ParameterError(f"{path}: not a pwmctl run's {path.name} ({why})") from None


def load_run(directory: str | Path, label: str | None = None) -> Design:
    """Read a folder of ``pwmctl run`` or ``pwmctl cosim``; a folder that is not one is one ParameterError."""
    folder = Path(directory)
    if not folder.is_dir():
        raise ParameterError(f"{directory}: not a folder (give a run folder: pwmctl run SCENARIO --out DIR)")
    for name in ("metrics.json", "controller.json", "timeseries.csv"):
        if not (folder / name).is_file():
            raise ParameterError(f"{directory}: not a pwmctl run folder (no {name}; pwmctl run SCENARIO --out DIR "
                                 "writes one)")
    metrics = read_json(folder / "metrics.json", "run's metrics")
    if not isinstance(metrics, dict) or "controller" not in metrics:
        raise ParameterError(f"{folder / 'metrics.json'}: not a pwmctl run's metrics (no key 'controller')")
    for key, fields in (("steps", ("at_s", "from_lpm", "to_lpm")), ("disturbances", ("at_s",))):
        items = metrics.get(key) or []
        if not isinstance(items, list) or not all(
                isinstance(x, dict) and all(isinstance(x.get(f), (int, float)) and not isinstance(x.get(f), bool)
                                            for f in fields) for x in items):
            raise ParameterError(f"{folder / 'metrics.json'}: {key} = {str(items)[:60]}: must be a list of objects "
                                 f"with numbers {', '.join(fields)} (as pwmctl run writes it)")
    controller = read_json(folder / "controller.json", "controller")
    if not isinstance(controller, dict):
        raise ParameterError(f"{folder / 'controller.json'}: cannot read a controller (not a JSON object)")
    extra = {}
    if (folder / "limit_timeseries.csv").is_file():  # pwmctl run wrote the limit's trajectory beside its own
        extra["limit_series"] = _read_series(folder / "limit_timeseries.csv", LIMIT_SERIES)
    return Design(label=label or folder.resolve().name, source=str(directory), metrics=metrics,
                  controller_file=controller, series=_read_series(folder / "timeseries.csv"), extra=extra)


def design_on_scenario(scenario: Any, controller_path: str | Path, label: str | None = None) -> Design:
    """Run a controller file on the scenario's switched plant (as ``pwmctl report --scenario`` does)."""
    from controllers.base import load_controller
    from pwmctl.closedloop.loop import PLANT_DISTURBANCES
    from pwmctl.closedloop.loop_analysis import run_on_scenario
    from pwmctl.closedloop.metrics import loop_metrics
    from pwmctl.params import BAR, LPM, MM

    block = load_controller(controller_path)
    if block.kind == "kalman":
        raise ParameterError(f"{controller_path}: kind 'kalman' is an estimator, not a controller")
    data = read_json(controller_path, "controller")
    loop = run_on_scenario(scenario, block)
    ref = scenario.reference
    steps = [(s.at, ref.value(s.at - 1e-9), s.value) for s in ref.steps]
    times = [(d.kind, d.start) for d in scenario.disturbances if d.kind in PLANT_DISTURBANCES]
    metrics = loop_metrics(loop, steps, times, ref.value)
    metrics.update(controller=block.kind, feedback="estimate" if block.kind == "estimated" else "measurement",
                   tuning=data.get("tuning"),
                   plant={"preset": str(scenario.preset), "overrides": dict(scenario.overrides)})
    s = loop.samples
    series = {"time_s": s["t"], "reference_lpm": s["reference"] / LPM, "load_flow_true_lpm": s["flow_true"] / LPM,
              "sleeve_command_mm": s["command"] / MM, "sleeve_position_mm": s["sleeve_position"] / MM,
              "pump_pressure_bar": s["pump_pressure"] / BAR}
    return Design(label=label or Path(controller_path).stem, source=str(controller_path), metrics=metrics,
                  controller_file=data, series={k: np.asarray(v, dtype=float) for k, v in series.items()})


def labelled(designs: Sequence[Design], labels: Sequence[str] | None = None) -> list[Design]:
    """Return the designs with ``labels`` (as many as designs), or their own with a repeated one numbered."""
    if labels:
        if len(labels) != len(designs):
            raise ParameterError(f"--label: {len(labels)} labels for {len(designs)} designs (give one per design, "
                                 "in order, or none)")
        designs = [replace(d, label=str(lab)) for d, lab in zip(designs, labels, strict=True)]
    seen: dict[str, int] = {}
    out = []
    for d in designs:
        seen[d.label] = seen.get(d.label, 0) + 1
        out.append(d if seen[d.label] == 1 else replace(d, label=f"{d.label} ({seen[d.label]})"))
    return out


def _fingerprint(d: Design) -> dict[str, Any]:
    m, t = d.metrics, d.series["time_s"]
    return {"duration": round(float(t[-1]), 6),
            "initial reference": round(float(d.series["reference_lpm"][0]), 6),
            "reference steps": [(round(s.get("at_s", 0), 6), round(s.get("to_lpm", 0), 6))
                                for s in m.get("steps") or []],
            "plant disturbances": [(x.get("kind"), round(x.get("at_s", 0), 6)) for x in m.get("disturbances") or []],
            "plant": m.get("plant")}  # preset and overrides; None in a run folder written before pwmctl recorded it


def check_comparable(designs: Sequence[Design]) -> None:
    """Refuse designs that are not of one scenario.

    Another duration, reference, set of plant disturbances or plant (preset and overrides, where both runs
    recorded them) is refused.
    """
    if len(designs) < 2:
        raise ParameterError(f"give at least two designs to compare ({len(designs)} given)")
    first = _fingerprint(designs[0])
    for d in designs[1:]:
        other = _fingerprint(d)
        for what, value in first.items():
            if what == "plant" and (value is None or other[what] is None):
                continue
            if other[what] != value:
                raise ParameterError(f"{d.source}: not a run of {designs[0].source}'s scenario: its {what} is "
                                     f"{other[what]}, against {value}; compare designs of one scenario (runs of "
                                     "one scenario file with other controllers, a run and its cosim)")


def spec_for(scenario: Any = None) -> SweepCriteria:
    """Return the spec: the scenario's ``[sweep.spec]`` where it has one, else :data:`DEFAULT_SPEC`."""
    sweep = getattr(scenario, "sweep", None)
    return sweep.spec if sweep is not None else DEFAULT_SPEC


def spec_checks(design: Design, spec: SweepCriteria, *, with_limit: bool = True) -> dict[str, bool]:
    """Return each criterion's verdict for a design (``rise_vs_limit`` too, with ``with_limit``, where it has one)."""
    out = spec.check(design.metrics)
    ratio = design.metrics.get("rise_time_vs_limit")
    if with_limit and isinstance(ratio, (int, float)):
        out["rise_vs_limit"] = ratio <= RISE_VS_LIMIT
    return out


#: Rows whose missing value means "does not apply" (a PI has no solver), not "worst": ranked among two or more.
ONLY_WHERE_GIVEN = frozenset({"solve_time_median_ms", "solve_time_max_ms"})


def best_of(values: Sequence[Any], better: str | None, *, at_least: int = 1) -> list[int]:
    """Return the indices of the best values (all of them on a tie); [] for a fact or where none is a number.

    A missing value (None: a settling that never happened) is never best; with fewer than ``at_least`` numbers
    there is no best.
    """
    if better is None:
        return []
    nums = [(i, float(v)) for i, v in enumerate(values)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
    if len(nums) < max(at_least, 1):
        return []
    top = (min if better == LOWER else max)(v for _, v in nums)
    return [i for i, v in nums if math.isclose(v, top, rel_tol=1e-9, abs_tol=0.0)]


@dataclass(frozen=True)
class Row:
    """One row of the comparison table: ``key``, its name, a value per design, which way is better, the best."""

    key: str
    name: str
    values: list[Any]
    better: str | None
    best: list[int]
    limit: Any = None


def comparison_rows(designs: Sequence[Design], spec: SweepCriteria) -> list[Row]:
    """Return the rows of the comparison table (metrics, disturbances, margins, the spec's verdicts)."""
    limit = limit_of(designs)
    rows = []

    def add(key: str, name: str, values: list[Any], better: str | None, lim: Any = None) -> None:
        if all(v is None for v in values) and lim is None:
            return
        at_least = 2 if key in ONLY_WHERE_GIVEN else 1
        rows.append(Row(key, name, values, better, best_of(values, better, at_least=at_least), lim))

    for key, better in ROWS:
        add(key, LABELS.get(key, key), [d.metrics.get(key) for d in designs], better,
            (limit or {}).get(key) if key in ("rise_time_s", "overshoot_pct", "settling_time_s",
                                              "steady_state_error_pct", "iae") else None)
    disturbances = designs[0].metrics.get("disturbances") or []
    for i, dist in enumerate(disturbances):
        lim_d = ((limit or {}).get("disturbances") or [{}] * (i + 1))
        for key, better in DISTURBANCE_ROWS:
            values = [((d.metrics.get("disturbances") or [{}] * (i + 1))[i]).get(key) for d in designs]
            add(f"disturbances.{i}.{key}", f"{dist.get('kind')} at {dist.get('at_s')} s: {LABELS.get(key, key)}",
                values, better, lim_d[i].get(key) if i < len(lim_d) else None)
    for key, better in MARGIN_ROWS:
        values = [None if d.analysis is None else d.analysis.margins.get(key) for d in designs]
        add(f"loop.{key}", f"loop: {LABELS.get(key, key)}", values, better)
    verdicts = [spec_checks(d, spec) for d in designs]
    for name in dict.fromkeys(k for v in verdicts for k in v):
        add(f"spec.{name}", f"spec: {_criterion_text(spec, name)}", [v.get(name) for v in verdicts], None)
    add("spec.all", "meets the spec", [bool(v) and all(v.values()) for v in verdicts], None)
    return rows


def _criterion_text(spec: SweepCriteria, name: str) -> str:
    if name == "rise_vs_limit":
        return f"rise time ≤ {RISE_VS_LIMIT:g}× the physical limit's"
    metric, op, limit = spec.tests()[name]
    if op == "settles":
        return "settles into the 2 % band"
    return f"{LABELS.get(metric, metric)} {'≤' if op == '<=' else '≥'} {limit:g}"


def _cell(value: Any, key: str, best: bool) -> str:
    if key == "settling_time_s" and value is None:
        text = "never"
    else:
        text = format_value(value)
    classes = []
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        classes.append("num")
    if best:
        classes.append("best")
    if key.startswith("spec.") and isinstance(value, bool):
        classes.append("meets" if value else "fails")
    cls = f' class="{" ".join(classes)}"' if classes else ""
    mark = ' data-best="true"' if best else ""
    return f"<td{cls}{mark}>{escape(text)}</td>"


def comparison_table(designs: Sequence[Design], rows: Sequence[Row]) -> str:
    """Return ``<table data-table="comparison">``: a column per design (``data-design``), the best cells marked."""
    with_limit = any(r.limit is not None for r in rows)
    head = "<th>metric</th>" + "".join(f'<th data-design="{escape(d.label)}">{escape(d.label)}</th>'
                                       for d in designs)
    if with_limit:
        head += '<th data-limit="true">physical limit</th>'
    body = []
    for r in rows:
        cells = "".join(_cell(v, r.key, i in r.best) for i, v in enumerate(r.values))
        if with_limit:
            cells += _cell(r.limit, r.key, False) if r.limit is not None else "<td></td>"
        better = f' data-better="{r.better}"' if r.better else ""
        body.append(f'<tr data-metric="{escape(r.key)}"{better}><th>{escape(r.name)}</th>{cells}</tr>')
    return (f'<table id="tab-comparison" data-table="comparison"><thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(body)}</tbody></table>")


# --- figures -------------------------------------------------------------------------------------------------

def _plt() -> Any:
    from pwmctl.reports.html import plt

    return plt


def flow_compare_figure(designs: Sequence[Design]) -> Any:
    """Every design's true load flow on one axis, with the reference, each step's 2 % band and the limit's marks."""
    from pwmctl.closedloop.metrics import BAND

    plt = _plt()
    fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 4.8))
    first = designs[0]
    s = first.series
    ax.step(s["time_s"], s["reference_lpm"], where="post", color="k", lw=1.0, ls="--", label="reference")
    end = max(float(d.series["time_s"][-1]) for d in designs)
    steps = first.metrics.get("steps") or []
    limit = limit_of(designs)
    for i, step in enumerate(steps):
        at, a, b = step["at_s"], step["from_lpm"], step["to_lpm"]
        until = steps[i + 1]["at_s"] if i + 1 < len(steps) else end
        half = BAND * abs(b - a)
        ax.fill_between([at, until], b - half, b + half, color="C2", alpha=0.12, lw=0,
                        label="2 % band of the step" if i == 0 else None)
        settle = (limit or {}).get("settling_time_s") if len(steps) == 1 else None
        if settle is not None:
            ax.axvline(at + settle, color="0.35", lw=1.2, ls=(0, (1, 1)),
                       label=f"physical limit settled (2 %) at {at + settle:.3g} s (rise {limit['rise_time_s']:.3g} s)")
    traced = next((d for d in designs if "limit_series" in d.extra), None)
    if traced is not None:
        ls = traced.extra["limit_series"]
        ax.step(ls["time_s"], ls["load_flow_true_lpm"], where="pre", color="0.2", lw=1.0, ls=":",
                label=f"physical limit (its commands on the switched plant; from {traced.label})")
    for k, d in enumerate(designs):
        color = f"C{k % 10}" if k % 10 != 2 else "C9"
        ax.step(d.series["time_s"], d.series["load_flow_true_lpm"], where="pre", color=color, lw=1.3,
                label=f"{d.label} (true flow, mean over the interval)")
        settled = d.metrics.get("settling_time_s")
        if len(steps) == 1 and isinstance(settled, (int, float)):
            ax.axvline(steps[0]["at_s"] + settled, color=color, lw=0.9, ls="-.")
    ax.set_xlim(0.0, end)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("load flow [L/min]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    fig.suptitle("Load flow of each design (dash-dot: where each settled into the 2 % band)", fontsize=10)
    fig.tight_layout()
    return fig


def _series_figure(designs: Sequence[Design], column: str, ylabel: str, title: str) -> Any:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 3.6))
    for k, d in enumerate(designs):
        color = f"C{k % 10}" if k % 10 != 2 else "C9"
        ax.step(d.series["time_s"], d.series[column], where="post" if "command" in column else "pre", color=color,
                lw=1.1, label=d.label)
    ax.set_xlim(0.0, max(float(d.series["time_s"][-1]) for d in designs))
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def loop_bode_compare_figure(designs: Sequence[Design]) -> Any:
    """Plot the loop L = C H G of each analysed design: magnitude and phase, with its gain crossover."""
    from pwmctl.reports.linear import _phase_axis, _phase_deg

    plt = _plt()
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(FIGURE_WIDTH, 6), sharex=True)
    for k, d in enumerate(designs):
        if d.analysis is None:
            continue
        color = f"C{k % 10}" if k % 10 != 2 else "C9"
        f = d.analysis.frequency
        L = d.analysis.loop_response(f)
        m = d.analysis.margins
        ax_m.semilogx(f, 20 * np.log10(np.abs(L)), color=color, lw=1.2, label=d.label)
        ax_p.semilogx(f, _phase_deg(L, 0.0), color=color, lw=1.2,
                      label=f"{d.label}: PM {m['phase_margin_deg']:.1f}°, GM {m['gain_margin_db']:.1f} dB")
        if math.isfinite(m["crossover_hz"]):
            for ax in (ax_m, ax_p):
                ax.axvline(m["crossover_hz"], color=color, ls="--", lw=0.8)
    ax_m.axhline(0.0, color="k", lw=0.6)
    ax_p.axhline(-180.0, color="k", lw=0.6)
    ax_m.set_ylabel("|L| [dB]")
    ax_p.set_ylabel("phase [deg]")
    _phase_axis(ax_p)
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize=8, loc="lower left")
    ax_p.legend(fontsize=8, loc="lower left")
    fig.suptitle("Loop L = C H G of each design on the identified model (dashed: gain crossovers)", fontsize=10)
    fig.tight_layout()
    return fig


def nyquist_compare_figure(designs: Sequence[Design]) -> Any:
    """Plot the Nyquist curve of each analysed design's loop near -1, with the unit circle and each 1/Ms circle."""
    from pwmctl.reports.linear import nyquist_axes

    plt = _plt()
    fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 6))
    th = np.linspace(0, 2 * math.pi, 361)
    ax.plot(np.cos(th), np.sin(th), color="0.6", lw=0.6, label="unit circle")
    for k, d in enumerate(designs):
        if d.analysis is None:
            continue
        color = f"C{k % 10}" if k % 10 != 2 else "C9"
        L = d.analysis.loop_response(d.analysis.frequency)
        r = 1.0 / d.analysis.margins["max_sensitivity"]
        ax.plot(L.real, L.imag, color=color, lw=1.2, label=f"{d.label} (1/Ms = {r:.3f}, dotted)")
        ax.plot(L.real, -L.imag, color=color, lw=0.7, ls="--", alpha=0.5)
        ax.plot(-1 + r * np.cos(th), r * np.sin(th), color=color, lw=0.8, ls=":")
    nyquist_axes(ax)
    fig.suptitle("Nyquist curves of the loops (dashed: the mirror)", fontsize=10)
    fig.tight_layout()
    return fig


def compare_figures(designs: Sequence[Design], *, png: bool = False) -> list[RenderedFigure]:
    """Return the page's figures, rendered: flow, sleeve, pressure, and the loop's Bode and Nyquist if analysed."""
    out = [render_figure(flow_compare_figure(designs), "flow", "Load flow",
                         "The cycle-mean true load flow of every design on common axes, the reference, each "
                         "reference step's 2 % band, where each design settled into it, and where a run computed "
                         "the physical limit, where the limit settled.", png=png),
           render_figure(_series_figure(designs, "sleeve_command_mm", "sleeve command [mm]", "Sleeve command of "
                                        "each design"), "sleeve", "Sleeve command",
                         "Each controller's command, held over the next interval.", png=png),
           render_figure(_series_figure(designs, "pump_pressure_bar", "pump pressure [bar]", "Pump pressure of "
                                        "each design"), "pressure", "Pump pressure",
                         "The mean pump pressure over each interval.", png=png)]
    if any(d.analysis is not None for d in designs):
        out += [render_figure(loop_bode_compare_figure(designs), "loop-bode", "Loop Bode",
                              "L = C H G of each design, linearized at the model's operating point.", png=png),
                render_figure(nyquist_compare_figure(designs), "nyquist", "Nyquist",
                              "Each loop's Nyquist curve near -1 with its 1/Ms circle.", png=png)]
    return out


# --- the loop analysis and the page --------------------------------------------------------------------------

def analyze_designs(designs: Sequence[Design], model_path: str | Path) -> list[Design]:
    """Return the designs with their loop on the model (``analysis``), or a note where it cannot be analysed."""
    from controllers.base import block_from_dict
    from controllers.model import load_linear_model
    from pwmctl.closedloop.loop_analysis import analyze_loop, controller_file_lag, describe_controller

    model = load_linear_model(model_path)
    out = []
    for d in designs:
        try:
            block = block_from_dict(d.controller_file, source=f"{d.source} controller")
            lag = controller_file_lag(block, d.controller_file)
            analysis = analyze_loop(block, model, sensor_time_constant=lag,
                                    label=f"{d.label}: {describe_controller(block)}")
            out.append(replace(d, analysis=analysis))
        except Exception as exc:  # noqa: BLE001 - one design the linear analysis cannot take is a note, not the end
            out.append(replace(d, analysis_note=f"{type(exc).__name__}: {exc}"))
    return out


def comparison_data(designs: Sequence[Design], rows: Sequence[Row], spec: SweepCriteria) -> dict[str, Any]:
    """Return ``compare.json``: the designs, each row's values and best, the spec."""
    traced = next((d.label for d in designs if "limit_series" in d.extra), None)
    return {"designs": [{"label": d.label, "source": d.source, "analysis_note": d.analysis_note or None}
                        for d in designs],
            "physical_limit_trajectory_from": traced,
            "spec": {k: list(v) for k, v in spec.tests().items()} | {"rise_vs_limit": RISE_VS_LIMIT},
            "rows": [{"key": r.key, "name": r.name, "better": r.better,
                      "values": dict(zip((d.label for d in designs), r.values, strict=True)),
                      "best": [designs[i].label for i in r.best], "physical_limit": r.limit} for r in rows]}


def compare_page(designs: Sequence[Design], spec: SweepCriteria, *, model_note: str = "",
                 figures: Sequence[RenderedFigure] | None = None) -> str:
    """Return the page: the time plots, the comparison table, the loops' figures, the designs' sources."""
    figures = list(figures) if figures is not None else compare_figures(designs)
    rows = comparison_rows(designs, spec)
    meets = next(r for r in rows if r.key == "spec.all").values
    verdict = ", ".join(f"{d.label} {'meets' if ok else 'does not meet'} it" for d, ok in zip(designs, meets,
                                                                                           strict=True))
    criteria = "; ".join(_criterion_text(spec, name) for name in spec.tests())
    spec_text = (f"The spec: {criteria}; and, where a run computed the physical limit, the rise time ≤ "
                 f"{RISE_VS_LIMIT:g}× the limit's.")
    time_figs = [f for f in figures if f.key in ("flow", "sleeve", "pressure")]
    loop_figs = [f for f in figures if f.key not in ("flow", "sleeve", "pressure")]
    notes = "".join(f'<p class="note">{escape(d.label)}: no loop analysis ({escape(d.analysis_note)})</p>'
                    for d in designs if d.analysis_note)
    sources = "".join(f"<tr><th>{escape(d.label)}</th><td>{escape(d.source)}</td>"
                      f"<td>{escape(d.metrics.get('controller'))} on the {escape(d.metrics.get('feedback'))}"
                      f"{' (co-simulation)' if 'cosim' in d.metrics else ''}</td></tr>" for d in designs)
    parts = [
        f"<style>{_CSS}</style>",
        section("Time plots", *(figure_html(f) for f in time_figs), key="time-plots"),
        section("Metrics", '<p class="note">One column per design; the best value of each row with a direction '
                "(lower or higher is better) is on green and bold, every one of them on a tie. A missing value "
                "(a settling that never happened) is never best." + (" The physical limit's column is the "
                                                                     "scenario's best possible response, not a "
                                                                     "design, and is not ranked." if any(
                                                                         r.limit is not None for r in rows)
                                                                     else "") + "</p>",
                comparison_table(designs, rows), f'<p class="note">{escape(spec_text)}</p>', key="metrics"),
        section("Loops on the identified model", f'<p class="note">{escape(model_note)}</p>', notes,
                *(figure_html(f) for f in loop_figs), key="loops"),
        section("Designs", '<table id="tab-designs" data-table="designs"><tbody>' + sources + "</tbody></table>",
                key="designs"),
        section("Software", versions_table(), key="software"),
    ]
    intro = escape(f"{len(designs)} designs of one scenario. {spec_text} {verdict}.")
    return document("Design comparison: " + ", ".join(d.label for d in designs), parts, intro)


def compare_writers(designs: Sequence[Design], spec: SweepCriteria, *, model_note: str = ""
                    ) -> dict[str, Callable[[str], None]]:
    """``{file name: writer}`` for :func:`pwmctl.output.write_outputs`: report.html, compare.json, the figures."""
    import json

    from pwmctl.output import readable

    figures = compare_figures(designs, png=True)
    writers = page_writers(compare_page(designs, spec, model_note=model_note, figures=figures), figures)
    data = comparison_data(designs, comparison_rows(designs, spec), spec)

    def write_json(path: str) -> None:
        with open(path, "w") as fh:
            json.dump(readable(data), fh, indent=1, allow_nan=False)
            fh.write("\n")

    return {**writers, "compare.json": write_json}


def limit_of(designs: Sequence[Design]) -> Mapping[str, Any] | None:
    """Return the physical limit a run computed (the first that did), or None."""
    return next((d.metrics["limit"] for d in designs if isinstance(d.metrics.get("limit"), dict)), None)
