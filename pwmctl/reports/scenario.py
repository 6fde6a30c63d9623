"""The report of a ``pwmctl run``: time plots, the metrics, the scenario as given and the software, in one HTML file.

:func:`write_scenario_report` writes ``report.html`` for a :class:`pwmctl.closedloop.runner.ScenarioResult`; the pieces
are functions of their own: the figures (:func:`flow_figure`, :func:`sleeve_figure`, :func:`pressure_figure`),
the ripple band from the plant's cycle table (:func:`ripple_band`), the metrics table (:func:`metrics_table`),
the scenario's text (:func:`scenario_text`) and the page (:func:`scenario_report_html`). The page is
self-contained: figures inline as SVG, CSS inline, nothing fetched.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.params import BAR, LPM, MM
from pwmctl.reports.html import (
    RenderedFigure,
    document,
    escape,
    figure_html,
    mapping_table,
    page_writers,
    render_figure,
    section,
    versions_table,
)
from pwmctl.rig import kernel

FIGURES = ("flow", "sleeve", "pressure")
#: Every figure is drawn this wide [in], so that the page's figures line up.
FIGURE_WIDTH = 9.0

#: The names a person reads for the metrics' keys, with their units.
METRIC_LABELS = {
    "rise_time_s": "rise time 10–90 % [s]",
    "overshoot_pct": "overshoot [%]",
    "settling_time_s": "settling time 2 % [s]",
    "steady_state_error_pct": "steady-state error [%]",
    "steps": "reference steps",
    "disturbances": "plant disturbances",
    "iae": "IAE [(L/min) s]",
    "iae_unit": "IAE unit",
    "load_flow_ripple_lpm": "load-flow ripple, mean per cycle [L/min p-p]",
    "load_flow_ripple_max_lpm": "load-flow ripple, largest cycle [L/min p-p]",
    "efficiency": "efficiency (Eq. 3.23) [-]",
    "efficiency_whole_run": "efficiency over the whole run [-]",
    "efficiency_window_s": "efficiency window [s]",
    "status_counts": "controller status (samples)",
    "constraint_violations": "constraint violations (samples)",
    "sample_time_s": "sample time [s]",
    "controller": "controller",
    "feedback": "feedback",
    "estimator_sensors": "estimator sensors",
    "initial_flow_lpm": "initial load flow [L/min]",
    "tuning": "tuning",
    "at_s": "at [s]",
    "from_lpm": "from [L/min]",
    "to_lpm": "to [L/min]",
    "kind": "kind",
    "peak_error_lpm": "peak error [L/min]",
    "recovery_time_s": "recovery 2 % [s]",
    "solve_time_median_ms": "solve time, median [ms]",
    "solve_time_max_ms": "solve time, max [ms]",
    "max_sensitivity": "Ms (max |S|)",
    "max_complementary_sensitivity": "Mt (max |T|)",
    "crossover_hz": "crossover [Hz]",
    "phase_margin_deg": "phase margin [deg]",
    "gain_margin_db": "gain margin [dB]",
    "bandwidth_hz": "bandwidth [Hz]",
    "sensor_time_constant_s": "meter lag in the loop [s]",
    "feedback_delay_samples": "feedback delay beyond pwmctl run's [samples]",
    "cosim": "co-simulation",
    "controller_fmu": "controller FMU",
    "plant_fmu": "plant FMU",
    "plant_steps": "plant FMU steps",
    "command_vs_python_max_mm": "controller FMU against its Python twin, largest command difference [mm]",
}

#: The tuning's achieved loop properties, in the order the page shows them near its top.
DESIGN_ROWS = ("crossover_hz", "phase_margin_deg", "gain_margin_db", "max_sensitivity",
               "max_complementary_sensitivity", "bandwidth_hz", "stable")


def _plt() -> Any:
    from pwmctl.reports.html import plt

    return plt


def ripple_band(cycle_table: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-cycle extremes of the instantaneous load flow: (cycle start [s], cycle end [s], min, max [m^3/s]).

    Times are the cumulative sum of ``F_DURATION`` over the table's rows. The loop integrates interval by
    interval, so one PWM cycle can come in fragments (rows sharing ``F_CYCLE``); they are merged, as
    :func:`pwmctl.closedloop.metrics.cycle_ripple` merges them. The run's first and last cycles are kept (the metric
    leaves them out as partial).
    """
    table = np.asarray(cycle_table, dtype=float)
    if table.size == 0:
        empty = np.zeros(0)
        return empty, empty, empty, empty
    ends = np.cumsum(table[:, kernel.F_DURATION])
    starts = ends - table[:, kernel.F_DURATION]
    cycle = np.round(table[:, kernel.F_CYCLE]).astype(np.int64)
    _, first = np.unique(cycle, return_index=True)
    first = np.sort(first)
    last = np.r_[first[1:], len(table)] - 1
    return (starts[first], ends[last], np.minimum.reduceat(table[:, kernel.F_Q_MIN], first),
            np.maximum.reduceat(table[:, kernel.F_Q_MAX], first))


def _step_marks(ax: Any, result: Any) -> None:
    """Each reference step's 2 % band, its 10 % and 90 % instants and the instant it settled, on the flow plot."""
    from pwmctl.closedloop.metrics import BAND, rise_instants

    s = result.loop.samples
    t, y = s["t"], s["flow_true"]
    end = t[-1]
    steps = result.metrics.get("steps") or []
    for i, step in enumerate(steps):
        at, a, b = step["at_s"], step["from_lpm"] * LPM, step["to_lpm"] * LPM
        until = steps[i + 1]["at_s"] if i + 1 < len(steps) else end
        half = BAND * abs(b - a)
        ax.fill_between([at, until], (b - half) / LPM, (b + half) / LPM, color="C2", alpha=0.12, lw=0,
                        label="2 % band of the step" if i == 0 else None)
        t10, t90 = rise_instants(t, y, at, until, a, b)
        for when, text in ((t10, "10 %"), (t90, "90 %")):
            if np.isfinite(when):
                ax.axvline(when, color="C4", lw=0.8, ls=":")
                ax.annotate(text, (when, (a + 0.1 * (b - a) if text == "10 %" else a + 0.9 * (b - a)) / LPM),
                            fontsize=7, color="C4", xytext=(3, -10), textcoords="offset points")
        settled = step.get("settling_time_s")
        if settled is not None and np.isfinite(settled):
            ax.axvline(at + settled, color="C2", lw=1.0, ls="-.")
            ax.annotate(f"settled (2 %) at {at + settled:.3g} s", (at + settled, b / LPM), fontsize=7, color="C2",
                        xytext=(3, 6), textcoords="offset points")


def flow_figure(result: Any) -> Any:
    """Load flow: true cycle mean, measured, estimated, the reference, the ripple band and each step's marks."""
    plt = _plt()
    s = result.loop.samples
    t = s["t"]
    fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 4.8))
    start, stop, low, high = ripple_band(result.loop.cycle_table)
    if start.size:
        edges = np.r_[start, stop[-1]]
        ax.stairs(high / LPM, edges, baseline=low / LPM, fill=True, color="C0", alpha=0.18, lw=0,
                  label="ripple band (per-cycle min–max of the instantaneous flow)")
    ax.step(t, s["reference"] / LPM, where="post", color="k", lw=1.0, ls="--", label="reference")
    ax.step(t, s["flow_true"] / LPM, where="pre", color="C0", lw=1.4, label="true (mean over the last interval)")
    ax.plot(t, s["flow_measured"] / LPM, ".", color="C2", ms=2.5, label="measured (flow meter)")
    est = s["flow_estimated"]
    if np.any(np.isfinite(est)):
        ax.step(t, est / LPM, where="pre", color="C1", lw=1.0, label="estimated")
    limit = getattr(result, "limit", None)
    if limit is not None:
        ls = limit.replay.samples
        ax.step(ls["t"], ls["flow_true"] / LPM, where="pre", color="C3", lw=1.0, ls="-.",
                label="physical limit (optimal commands, switched plant)")
    _step_marks(ax, result)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("load flow [L/min]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, frameon=False)
    fig.suptitle(f"{result.scenario.name}: load flow", fontsize=10)
    fig.tight_layout()
    return fig


def sleeve_figure(result: Any) -> Any:
    """Sleeve command (held over each interval) and mean position, with the stroke limits."""
    plt = _plt()
    s = result.loop.samples
    t = s["t"]
    lo, hi = result.loop.stroke
    fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 3.6))
    ax.step(t, s["command"] / MM, where="post", lw=1.2, label="command (held over the next interval)")
    ax.step(t, s["sleeve_position"] / MM, where="pre", lw=1.0, label="position (mean over the last interval)")
    for value, name in ((lo, "stroke min"), (hi, "stroke max")):
        if np.isfinite(value):
            ax.axhline(value / MM, color="C3", lw=0.8, ls=":")
            ax.annotate(f"{name} {value / MM:.3g} mm", (t[0], value / MM), fontsize=7, color="C3",
                        xytext=(2, 2), textcoords="offset points")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("sleeve [mm]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.suptitle(f"{result.scenario.name}: sleeve", fontsize=10)
    fig.tight_layout()
    return fig


def pressure_figure(result: Any) -> Any:
    """Pump and load pressure, means over each interval."""
    plt = _plt()
    s = result.loop.samples
    t = s["t"]
    fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 3.6))
    ax.step(t, s["pump_pressure"] / BAR, where="pre", lw=1.2, label="pump (mean over the interval)")
    ax.step(t, s["load_pressure"] / BAR, where="pre", lw=1.2, label="load (mean over the interval)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("pressure [bar]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.suptitle(f"{result.scenario.name}: pressures", fontsize=10)
    fig.tight_layout()
    return fig


def limit_figure(limit: Any) -> Any:
    """Plot the physical limit: the switched plant's flow under the optimal commands, the model's, the sleeve."""
    plt = _plt()
    s = limit.replay.samples
    t = s["t"]
    fig, (ax, ax_u) = plt.subplots(2, 1, figsize=(FIGURE_WIDTH, 6.0), sharex=True)
    ax.step(t, s["reference"] / LPM, where="post", color="k", lw=1.0, ls="--", label="reference")
    ax.step(t, s["flow_true"] / LPM, where="pre", color="C3", lw=1.4, label="switched plant (mean over each sample)")
    ax.step(t, limit.flow_model / LPM, where="pre", color="C1", lw=1.0, ls=":", label="nonlinear averaged model")
    ax.set_ylabel("load flow [L/min]")
    ax.legend(fontsize=8)
    ax_u.step(t, s["command"] / MM, where="post", color="C3", lw=1.0, label="optimal command")
    ax_u.plot(t, s["sleeve_position"] / MM, color="C0", lw=0.9, label="sleeve (mean over each sample)")
    lo, hi = limit.replay.stroke
    for v in (lo, hi):
        if math.isfinite(v):
            ax_u.axhline(v / MM, color="0.5", lw=0.7, ls="--")
    ax_u.set_ylabel("sleeve [mm]")
    ax_u.set_xlabel("time [s]")
    ax_u.legend(fontsize=8)
    for a in (ax, ax_u):
        a.grid(True, alpha=0.3)
    fig.suptitle(f"{limit.scenario.name}: the physical limit", fontsize=10)
    fig.tight_layout()
    return fig


def scenario_figures(result: Any, *, png: bool = False) -> list[RenderedFigure]:
    """Return the report's figures, rendered (as PNG too with ``png``), in :data:`FIGURES` order."""
    return [render_figure(flow_figure(result), "flow", "Load flow",
                          "The cycle-mean true flow, the meter's samples, the estimate, the reference, the band "
                          "between each PWM cycle's smallest and largest instantaneous load flow, and for each "
                          "reference step its 2 % band, its 10 % and 90 % instants and where it settled.", png=png),
            render_figure(sleeve_figure(result), "sleeve", "Sleeve", "The controller's command and the sleeve's "
                          "mean position, with the stroke limits.", png=png),
            render_figure(pressure_figure(result), "pressure", "Pressures", "Mean pump and load pressure over "
                          "each sample interval.", png=png)]


def metrics_table(metrics: dict[str, Any]) -> str:
    """Return the metrics as a table with human names and units; nested tables become sub-tables (``metrics.NAME``)."""
    return mapping_table("metrics", metrics, labels=METRIC_LABELS)


def design_table(metrics: dict[str, Any]) -> str:
    """Return the tuned loop's margins and peaks (on the identified model), or a note where there is no tuning."""
    from pwmctl.reports.html import table_html

    tuning = metrics.get("tuning") or {}
    achieved = tuning.get("achieved") or {}
    if not achieved:
        return '<p class="note">No frequency-domain tuning (an MPC is designed by its weights and horizons).</p>'
    rows = [[METRIC_LABELS.get(k, k), achieved[k]] for k in DESIGN_ROWS if k in achieved]
    spec = tuning.get("spec") or {}
    for k in ("max_sensitivity", "max_complementary_sensitivity"):
        if k in spec:
            rows.append([f"{METRIC_LABELS[k]} asked", spec[k]])
    return table_html("design", ["property", "value"], rows)


def scenario_text(scenario: Any) -> str:
    """Return the scenario file's text as given; where it cannot be read, the scenario as data (TOML-shaped JSON)."""
    path = Path(scenario.path)
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        import json

        from pwmctl.closedloop.scenario_file import scenario_to_dict

        return f"# {path} could not be read; the scenario as run:\n" + json.dumps(scenario_to_dict(scenario),
                                                                                     indent=1, default=str)


def _as_run_note(scenario: Any) -> str:
    """Return a note when the run differs from the file (a command-line override of the controller)."""
    try:
        from pwmctl.closedloop.scenario_file import load_scenario, scenario_to_dict

        given = scenario_to_dict(load_scenario(scenario.path))
        run = scenario_to_dict(scenario)
    except Exception:  # noqa: BLE001 - the note is optional; the file's text is shown either way
        return ""
    if given == run:
        return ""
    diff = {k: run[k] for k in run if given.get(k) != run[k]}
    import json

    return ('<p class="note">The run differs from the file (command-line overrides); as run:</p>\n'
            '<pre id="scenario-as-run">' + escape(json.dumps(diff, indent=1, default=str)) + "</pre>")


def scenario_report_html(result: Any, figures: list[RenderedFigure] | None = None) -> str:
    """Return the page for a :class:`pwmctl.closedloop.runner.ScenarioResult`."""
    figures = figures if figures is not None else scenario_figures(result)
    sc = result.scenario
    m = result.metrics
    method = (m.get("tuning") or {}).get("method")
    parts = [
        section("Design" + (f" ({method})" if method else ""), design_table(m), key="design"),
        section("Time plots", *(figure_html(f) for f in figures), key="time-plots"),
        section("Metrics", metrics_table(m), key="metrics"),
        section("Scenario", f'<p class="note">{escape(sc.path)}</p>',
                f'<pre id="scenario-text" data-scenario="{escape(sc.name)}">{escape(scenario_text(sc))}</pre>',
                _as_run_note(sc), key="scenario"),
        section("Software", versions_table(), key="software"),
    ]

    def num(label: str, key: str, unit: str) -> str:
        v = m.get(key)
        return f"{label} {'–' if v is None else format(v, '.3g')}{unit}"

    intro = escape(f"{sc.description or sc.name}. {m.get('controller')} on the {m.get('feedback')}: "
                   + ", ".join([num("rise", "rise_time_s", " s"), num("overshoot", "overshoot_pct", " %"),
                                num("settling (2 %)", "settling_time_s", " s"),
                                num("steady-state error", "steady_state_error_pct", " %"),
                                num("IAE", "iae", " (L/min) s"), num("ripple", "load_flow_ripple_lpm", " L/min")])
                   + ".")
    if "cosim" in m:  # pwmctl cosim: the exported controller FMU against the exported plant FMU
        intro = escape("Co-simulation: the exported controller FMU against the exported plant FMU, the controller "
                       f"acting on the samples {m.get('feedback_delay_samples', 1)} sample late (no direct "
                       "feedthrough). ") + intro
        return document(f"Co-simulation: {sc.name}", parts, intro)
    return document(f"Scenario run: {sc.name}", parts, intro)


def write_scenario_report(result: Any, path: str | Path) -> None:
    """Write ``report.html`` for a run at ``path`` (one file; use it as a writer of :func:`write_outputs`)."""
    page = scenario_report_html(result)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(page)


def scenario_report_writers(result: Any) -> dict[str, Any]:
    """``{file name: writer}`` for :func:`pwmctl.output.write_outputs`: report.html and each figure's PNG and SVG."""
    figures = scenario_figures(result, png=True)
    return page_writers(scenario_report_html(result, figures), figures)
