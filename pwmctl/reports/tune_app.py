"""``pwmctl tune``'s page: a Bokeh server app over :class:`pwmctl.reports.tune.Tuner`, bound to 127.0.0.1.

Every control change is designed and analysed in a worker thread (the latest values win: a burst of changes
designs once more, not once per change) and the figures' sources are updated on the document's next tick, so the
server's event loop never waits on a design. The switched-plant run has its own thread and reports its progress
the same way. Nothing here raises into the page: a refused value or a failed run is a message in a Div, and the
figures keep the last good design.
"""

from __future__ import annotations

import html
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from bokeh.layouts import column, row
from bokeh.models import Button, ColumnDataSource, Div, Select, Span, Spinner
from bokeh.palettes import Category10_10
from bokeh.plotting import figure

from pwmctl.params import ParameterError
from pwmctl.reports.tune import CONTROLS, Candidate, Refusal, RunOverlay, Tuner, margins_rows
from pwmctl.valve.simulate import SimulationError

_CIRCLE = np.linspace(0.0, 2.0 * math.pi, 181)
_MESSAGE = '<div style="color:#b00020;font-weight:bold">{}</div>'


class _Latest:
    """A daemon thread that runs ``work`` on the latest item submitted (older pending items are dropped)."""

    def __init__(self, work: Callable[[Any], None]) -> None:
        self._work = work
        self._cv = threading.Condition()
        self._pending: Any = None
        self._stopped = False
        threading.Thread(target=self._loop, daemon=True, name="pwmctl-tune-design").start()

    def submit(self, item: Any) -> None:
        with self._cv:
            self._pending = item
            self._cv.notify()

    def stop(self) -> None:
        with self._cv:
            self._stopped = True
            self._cv.notify()

    def _loop(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._stopped:
                    self._cv.wait()
                if self._stopped:
                    return
                item, self._pending = self._pending, None
            self._work(item)


def _margins_html(candidate: Candidate) -> str:
    cells = "".join(f"<tr><td>{html.escape(k)}</td><td style='text-align:right'>{html.escape(v)}</td></tr>"
                    for k, v in margins_rows(candidate.margins))
    return (f"<table data-margins='{candidate.margins.get('max_sensitivity', 0):.6g}' "
            f"style='border-collapse:collapse'><caption style='text-align:left'><b>Margins "
            f"({html.escape(candidate.scenario.controller.kind)}, on the identified model)</b></caption>"
            f"{cells}</table>")


def _metrics_html(runs: list[RunOverlay]) -> str:
    if not runs:
        return ""
    rows = []
    for i, r in enumerate(runs, 1):
        m = r.metrics

        def fmt(key: str, spec: str, m: dict[str, Any] = m) -> str:
            value = m.get(key)
            return "none" if not isinstance(value, (int, float)) or not math.isfinite(value) else f"{value:{spec}}"
        rows.append(f"<tr><td>run {i} ({html.escape(r.label)})</td><td>{fmt('rise_time_s', '.3f')} s</td>"
                    f"<td>{fmt('overshoot_pct', '.1f')} %</td><td>{fmt('settling_time_s', '.3f')} s</td>"
                    f"<td>{fmt('iae', '.3g')} {html.escape(str(m.get('iae_unit', '')))}</td></tr>")
    return ("<table><caption style='text-align:left'><b>Switched-plant runs</b></caption><tr><th></th>"
            "<th>rise</th><th>overshoot</th><th>settling</th><th>IAE</th></tr>" + "".join(rows) + "</table>")


def make_document(doc: Any, tuner: Tuner, first: Candidate, out: Path) -> None:
    """Build the page in ``doc``: the controls, the linear views of ``first``, Run and Save."""
    state: dict[str, Any] = {"candidate": first, "runs": [], "running": False, "generation": 0}
    values = dict(first.values)

    widgets: dict[str, Any] = {}
    for ctl in CONTROLS:
        value = values[ctl.name]
        if ctl.options:
            options = list(tuner.kinds()) if ctl.key == "kind" else list(ctl.options)
            w = Select(title=ctl.label, value=str(value), options=options, name=ctl.name, width=260)
        else:
            w = Spinner(title=ctl.label, value=value, step=ctl.step, name=ctl.name, width=260,
                        mode="int" if ctl.integer else "float")
        widgets[ctl.name] = w

    message = Div(text="", name="message", width=270)
    margins = Div(text=_margins_html(first), name="margins", width=270)
    progress = Div(text="", name="progress", width=270)
    saved = Div(text=f"Save writes to {html.escape(str(out))}", name="saved", width=270)
    run_info = Div(text="", name="run_info", width=800)
    run_button = Button(label="Run on the switched plant", button_type="primary", name="run", width=260)
    save_button = Button(label="Save controller.json and scenario.toml", name="save", width=260)

    bode_src = ColumnDataSource(name="bode", data={})
    nyq_src = ColumnDataSource(name="nyquist", data={})
    ms_src = ColumnDataSource(name="ms_circle", data={})
    locus_src = ColumnDataSource(name="locus", data={})
    open_src = ColumnDataSource(name="open_poles", data={})
    poles_src = ColumnDataSource(name="loop_poles", data={})
    step_src = ColumnDataSource(name="step", data={})
    runs_src = ColumnDataSource(name="runs", data={"xs": [], "ys": [], "color": [], "label": []})

    tools = "pan,wheel_zoom,box_zoom,reset,save"
    mag = figure(title="Loop L = C H G: magnitude", x_axis_type="log", width=460, height=230, tools=tools,
                 y_axis_label="|L| [dB]")
    mag.line("f", "mag", source=bode_src, line_width=1.5)
    mag.add_layout(Span(location=0, dimension="width", line_color="black", line_width=0.6))
    phase = figure(title="Loop L: phase", x_axis_type="log", width=460, height=230, tools=tools,
                   x_range=mag.x_range, x_axis_label="frequency [Hz]", y_axis_label="phase [deg]")
    phase.line("f", "phase", source=bode_src, line_width=1.5)
    phase.add_layout(Span(location=-180, dimension="width", line_color="black", line_width=0.6))
    nyq = figure(title="Nyquist of L near -1 (dotted: the 1/Ms circle)", width=400, height=400, tools=tools,
                 x_range=(-3, 1.5), y_range=(-2.5, 2.5), x_axis_label="Re L", y_axis_label="Im L")
    nyq.line("re", "im", source=nyq_src, line_width=1.5, legend_label="L")
    nyq.line("re", "mirror", source=nyq_src, line_width=0.8, line_dash="dashed", alpha=0.6, legend_label="mirror")
    nyq.line(np.cos(_CIRCLE), np.sin(_CIRCLE), color="grey", line_width=0.6)
    nyq.line("x", "y", source=ms_src, color="firebrick", line_dash="dotted", line_width=1.2)
    nyq.scatter([-1], [0], marker="cross", size=12, color="firebrick")
    locus = figure(title="Root locus of 1 + k L = 0 over the gain multiplier k", width=400, height=400,
                   tools=tools, x_range=(-1.3, 1.3), y_range=(-1.3, 1.3), x_axis_label="Re z", y_axis_label="Im z")
    locus.line(np.cos(_CIRCLE), np.sin(_CIRCLE), color="grey", line_width=0.6)
    locus.multi_line("xs", "ys", source=locus_src, line_width=1.0)
    locus.scatter("x", "y", source=open_src, marker="x", size=9, color="black", legend_label="k = 0")
    locus.scatter("x", "y", source=poles_src, marker="square", size=8, fill_alpha=0, line_color="firebrick",
                  line_width=1.5, legend_label="k = 1 (the loop)")
    step = figure(title="Reference step: linear closed loop (and the switched-plant runs)", width=440, height=300,
                  tools=tools, x_axis_label="time from the step [s]", y_axis_label="flow − before the step [L/min]")
    step.step("t", "y", source=step_src, mode="after", line_width=1.5, legend_label="linear (identified model)")
    step.line("t", "ref", source=step_src, line_dash="dotted", color="black", legend_label="reference step")
    step.multi_line("xs", "ys", source=runs_src, color="color", line_width=1.2, legend_field="label")
    for fig in (nyq, locus, step):
        fig.legend.location = "bottom_right"
        fig.legend.label_text_font_size = "8pt"

    def draw(candidate: Candidate) -> None:
        v = candidate.views
        bode_src.data = {"f": v.frequency_hz, "mag": v.magnitude_db, "phase": v.phase_deg}
        nyq_src.data = {"re": v.nyquist.real, "im": v.nyquist.imag, "mirror": -v.nyquist.imag}
        r = 1.0 / candidate.margins["max_sensitivity"]
        ms_src.data = {"x": -1 + r * np.cos(_CIRCLE), "y": r * np.sin(_CIRCLE)}
        locus_src.data = {"xs": [b.real for b in v.locus], "ys": [b.imag for b in v.locus]}
        open_src.data = {"x": v.open_poles.real, "y": v.open_poles.imag}
        poles_src.data = {"x": v.loop_poles.real, "y": v.loop_poles.imag}
        step_src.data = {"t": v.step_t, "y": v.step_flow_lpm, "ref": np.full(v.step_t.shape, v.step_lpm)}
        margins.text = _margins_html(candidate)

    def show(generation: int, result: Candidate | Refusal) -> None:
        if generation != state["generation"]:
            return  # the controls have moved on: a newer design is coming
        if isinstance(result, Refusal):
            message.text = _MESSAGE.format(html.escape(result.message) + "<br>The page shows the last good "
                                           "design; Run and Save use it.")
            return
        state["candidate"] = result
        message.text = ""
        draw(result)
        for ctl in CONTROLS:
            widgets[ctl.name].disabled = result.scenario.controller.kind not in ctl.kinds

    def design(item: tuple[int, dict[str, Any]]) -> None:
        generation, vals = item
        try:
            result: Candidate | Refusal = tuner.evaluate(vals)
        except Exception as exc:  # noqa: BLE001 - the page's edge: a message, never a traceback
            result = Refusal(f"the design failed: {type(exc).__name__}: {exc}")
        doc.add_next_tick_callback(lambda: show(generation, result))

    worker = _Latest(design)
    doc.on_session_destroyed(lambda context: worker.stop())  # the page closed: its design thread ends

    def changed(attr: str, old: Any, new: Any) -> None:
        state["generation"] += 1
        worker.submit((state["generation"], {name: w.value for name, w in widgets.items()}))

    for w in widgets.values():
        w.on_change("value", changed)

    def set_progress(text: str, done: int = 0, total: int = 0) -> None:
        bar = f"<progress value='{done}' max='{total}'></progress> " if total else ""
        progress.text = f"{bar}{html.escape(text)}"

    def finished(outcome: RunOverlay | str, seconds: float) -> None:
        state["running"] = False
        run_button.disabled = False
        if isinstance(outcome, str):
            set_progress("")
            message.text = _MESSAGE.format(html.escape(outcome))
            return
        runs = state["runs"]
        runs.append(outcome)
        colors = [Category10_10[(i + 1) % 10] for i in range(len(runs))]
        runs_src.data = {"xs": [r.t for r in runs], "ys": [r.flow_lpm for r in runs], "color": colors,
                         "label": [f"run {i} ({r.label}), switched plant" for i, r in enumerate(runs, 1)]}
        run_info.text = _metrics_html(runs)
        set_progress(f"run {len(runs)} done in {seconds:.1f} s")

    def run_in_thread(candidate: Candidate) -> None:
        start = time.perf_counter()
        last = [0.0]

        def tick(stage: str, done: int, total: int) -> None:
            now = time.perf_counter()
            if now - last[0] > 0.2 or done == total:
                last[0] = now
                doc.add_next_tick_callback(lambda: set_progress(f"running: {stage}", done, total))

        try:
            outcome: RunOverlay | str = tuner.run(candidate, progress=tick)
        except (ParameterError, SimulationError) as exc:
            outcome = f"the switched-plant run was refused: {exc}"
        except Exception as exc:  # noqa: BLE001 - the page's edge: a message, never a traceback
            outcome = f"the switched-plant run failed: {type(exc).__name__}: {exc}"
        seconds = time.perf_counter() - start
        doc.add_next_tick_callback(lambda: finished(outcome, seconds))

    def run_clicked() -> None:
        if state["running"]:
            return
        state["running"] = True
        run_button.disabled = True
        set_progress("running: starting", 0, 1)
        threading.Thread(target=run_in_thread, args=(state["candidate"],), daemon=True,
                         name="pwmctl-tune-run").start()

    def save_clicked() -> None:
        try:
            files = tuner.save(state["candidate"], out)
        except (ParameterError, OSError) as exc:
            saved.text = _MESSAGE.format(html.escape(f"not saved: {exc}"))
            return
        saved.text = (f"<span data-saved='{html.escape(str(files[0]))}'>saved "
                      + ", ".join(html.escape(p.name) for p in files) + f" to {html.escape(str(out))}</span>")

    run_button.on_click(run_clicked)
    save_button.on_click(save_clicked)
    show(0, first)

    name, about = html.escape(tuner.scenario.name), html.escape(tuner.scenario.description)
    title = Div(text=f"<h2>pwmctl tune: {name}</h2><p>{about}</p>", width=1000)
    controls = column(message, margins, run_button, progress, save_button, saved, *widgets.values())
    plots = column(row(column(mag, phase), step), row(nyq, locus), run_info)
    doc.add_root(column(title, row(controls, plots)))
    doc.title = f"pwmctl tune {tuner.scenario.name}"


def serve(tuner: Tuner, out: Path, port: int) -> Any:
    """Start the Bokeh server on 127.0.0.1:``port`` (not its loop); return the server.

    The scenario's own values are designed first: a scenario whose controller cannot be designed is refused here
    (a ParameterError), before anything listens.
    """
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from bokeh.server.server import Server

    first = tuner.evaluate(tuner.initial_values())
    if isinstance(first, Refusal):
        raise ParameterError(first.message)
    # the first Run's settled initial point (a second or two), found while the user looks at the page
    threading.Thread(target=_quietly(tuner.initial_point), daemon=True, name="pwmctl-tune-settle").start()
    app = Application(FunctionHandler(lambda doc: make_document(doc, tuner, first, out)))
    server = Server({"/": app}, address="127.0.0.1", port=port, num_procs=1,
                    allow_websocket_origin=[f"127.0.0.1:{port}", f"localhost:{port}"])
    server.start()
    return server


def _quietly(work: Callable[[], Any]) -> Callable[[], None]:
    def run() -> None:
        try:
            work()
        except Exception:  # noqa: BLE001, S110 - a failure here is met again, and shown, by the first Run
            pass
    return run
