"""The robustness report of a sweep or Monte Carlo study: one self-contained HTML file.

It holds the robustness summary (the fraction of runs meeting the step specification, per criterion and all
together), the spread of every metric (mean, std, percentiles, min, max), the worst case of each headline
metric with the parameters that gave it, the failed runs, the histograms and scatter plots of
:class:`pwmctl.closedloop.sweep_result.SweepResult`, the scenario as given and the software versions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pwmctl.reports.html import (
    RenderedFigure,
    document,
    escape,
    figure_html,
    render_figure,
    section,
    table_html,
    versions_table,
)
from pwmctl.reports.scenario import scenario_text

_CAPTIONS = {
    "sweep_histograms": ("Spread of the headline metrics", "Each metric over the finished runs, with the "
                         "specification's limits."),
    "sweep_scatter": ("Metrics against the swept parameters", "Each run's metric against each parameter; runs "
                      "that miss the specification are marked."),
}


def sweep_figures(result: Any) -> list[RenderedFigure]:
    """Render the sweep's figures (SVG for the page; PNG beside)."""
    out = []
    for key, fig in result.figures().items():
        title, caption = _CAPTIONS.get(key, (key, ""))
        out.append(render_figure(fig, key.replace("_", "-"), title, caption))
    return out


def _table(key: str, rows: list[dict[str, Any]], caption: str = "") -> str:
    if not rows:
        return f'<p class="note" data-table="{escape(key)}" id="{escape(key)}">none</p>'
    header = list(rows[0])
    for row in rows[1:]:
        header += [k for k in row if k not in header]
    return table_html(key, header, [[row.get(k) for k in header] for row in rows], caption)


def sweep_report_html(result: Any, figures: list[RenderedFigure] | None = None) -> str:
    """Return the page for a :class:`pwmctl.closedloop.sweep_result.SweepResult`."""
    figures = figures if figures is not None else sweep_figures(result)
    tables = result.summary_tables()
    s = result.summary()
    sc = result.scenario
    r = s["robustness"].get("all", {})
    if r.get("fraction") is not None:
        headline = (f"The step specification is met on {r['met']} of {r['of']} runs "
                    f"({100 * r['fraction']:.1f} %).")
    else:
        headline = "No run finished with a step to judge."
    interrupted = " The sweep was interrupted: these are the runs that had finished." if result.interrupted else ""
    intro = escape(f"{sc.description or sc.name}. {s['completed']} of {s['requested']} runs finished "
                   f"({s['failed']} failed) on {s['executor']} in {s['wall_time_s']:.1f} s. {headline}"
                   f"{interrupted}")
    parts = [
        section("Robustness", _table("robustness", tables["robustness"],
                                     "Runs meeting each criterion of [sweep.spec], and all of them."),
                _table("runs", tables["runs"]), key="robustness"),
        section("Spread of every metric", _table("statistics", tables["statistics"]), key="statistics"),
        section("Worst cases", _table("worst-cases", tables["worst_cases"],
                                      "The run that did worst on each headline metric, with its parameters."),
                key="worst-cases"),
        section("Failed runs", _table("failures", tables["failures"]), key="failures"),
        section("Figures", *(figure_html(f) for f in figures), key="figures"),
        section("Scenario", f'<p class="note">{escape(sc.path)}</p>',
                f'<pre id="scenario-text" data-scenario="{escape(sc.name)}">{escape(scenario_text(sc))}</pre>',
                key="scenario"),
        section("Software", versions_table(), key="software"),
    ]
    return document(f"Robustness study: {sc.name}", parts, intro)


def write_sweep_report(result: Any, path: str | Path) -> None:
    """Write :func:`sweep_report_html` to ``path``."""
    Path(path).write_text(sweep_report_html(result), encoding="utf-8")
