"""Self-contained HTML reports: figures inlined as SVG, tables, escaped text; nothing is fetched from anywhere.

The pieces the reports share (:mod:`pwmctl.reports.linear`, :mod:`pwmctl.reports.scenario`):

* :func:`render_figure` draws a matplotlib figure once, into PNG bytes, an SVG file's text and an inline SVG
  fragment whose ids carry the figure's key (two inline SVGs in one page must not share ids);
* :func:`figure_html` and :func:`table_html` give every figure a ``data-figure`` and every table a
  ``data-table`` attribute (and an id), which the tests count;
* :func:`document` wraps the sections in one HTML page with its own CSS: no external stylesheet, script,
  font or image.
"""

from __future__ import annotations

import html
import io
import math
import platform
import re
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import matplotlib

if "matplotlib.pyplot" not in sys.modules:  # headless for files; a notebook's own backend (inline) is left alone
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

#: The packages whose versions a report lists (distribution names).
PACKAGES = ("pwmctl", "numpy", "scipy", "control", "casadi", "filterpy", "numba", "matplotlib")

_CSS = """
body { font-family: sans-serif; margin: 1.5em auto; padding: 0 1em; max-width: 70em; color: #222; line-height: 1.4; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
figure { margin: 1em 0; } figure svg { width: 100%; height: auto; display: block; }
figcaption { font-size: 0.9em; color: #555; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.9em; display: block; max-width: 100%;
        overflow-x: auto; }
table table { display: table; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: left; vertical-align: top; }
td { overflow-wrap: anywhere; } td.text { white-space: pre-wrap; min-width: 20em; max-width: 48em; }
th { background: #f3f3f3; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
pre { background: #f7f7f7; border: 1px solid #ddd; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
p.note { font-size: 0.9em; color: #555; }
"""


@dataclass(frozen=True)
class RenderedFigure:
    """A figure drawn once: ``png`` bytes, ``svg`` (a file's text) and ``inline`` (an SVG fragment for HTML)."""

    key: str
    title: str
    caption: str
    png: bytes
    svg: str
    inline: str

    def writers(self) -> dict[str, Callable[[str], None]]:
        """``{"<key>.png": writer, "<key>.svg": writer}`` for :func:`pwmctl.output.write_outputs`."""
        def write_png(path: str) -> None:
            with open(path, "wb") as fh:
                fh.write(self.png)

        def write_svg(path: str) -> None:
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(self.svg)

        out = {f"{self.key}.png": write_png} if self.png else {}
        return {**out, f"{self.key}.svg": write_svg}


def inline_svg(svg: str, key: str) -> str:
    """Turn an SVG file's text into a fragment for an HTML page.

    The XML declaration, the DOCTYPE, the metadata and the namespace declarations go (HTML's parser puts
    ``<svg>`` and ``xlink:href`` in their namespaces itself); every id, and every reference to one, gets the
    prefix ``key-``.
    """
    text = re.sub(r"<\?xml[^>]*\?>", "", svg)
    text = re.sub(r"<!DOCTYPE[^>]*>", "", text, flags=re.S)
    text = re.sub(r"<metadata>.*?</metadata>", "", text, flags=re.S)
    text = re.sub(r'\s+xmlns(:\w+)?="[^"]*"', "", text)
    text = re.sub(r'\bid="([^"]+)"', lambda m: f'id="{key}-{m.group(1)}"', text)
    text = re.sub(r'((?:xlink:)?href)="#([^"]+)"', lambda m: f'{m.group(1)}="#{key}-{m.group(2)}"', text)
    text = re.sub(r"url\(#([^)]+)\)", lambda m: f"url(#{key}-{m.group(1)})", text)
    return text.strip()


def render_figure(fig: Any, key: str, title: str, caption: str = "", *, png: bool = True, dpi: int = 110
                  ) -> RenderedFigure:
    """Draw ``fig`` as SVG and PNG, then close it.

    The SVG has its text as paths, so that no font is needed to view it; with ``png=False`` no PNG is drawn
    (the ``png`` field is empty).
    """
    try:
        with plt.rc_context({"svg.fonttype": "path", "svg.hashsalt": key}):
            buf = io.BytesIO()
            fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
            svg = buf.getvalue().decode("utf-8")
            image = b""
            if png:
                buf = io.BytesIO()
                fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
                image = buf.getvalue()
    finally:
        plt.close(fig)
    return RenderedFigure(key=key, title=title, caption=caption, png=image, svg=svg, inline=inline_svg(svg, key))


def escape(text: Any) -> str:
    """HTML-escape ``str(text)``."""
    return html.escape(str(text), quote=True)


def format_value(value: Any) -> str:
    """Format a number with 4 significant digits (integers and booleans as they are), or the text; None as a dash."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "–"
        if math.isinf(value):
            return "∞" if value > 0 else "−∞"
        return f"{value:.4g}"
    return str(value)


def figure_html(fig: RenderedFigure) -> str:
    """``<figure id="fig-KEY" data-figure="KEY">`` with the inline SVG and the caption."""
    caption = f"<strong>{escape(fig.title)}.</strong> {escape(fig.caption)}".rstrip()
    return (f'<figure id="fig-{escape(fig.key)}" data-figure="{escape(fig.key)}">\n{fig.inline}\n'
            f"<figcaption>{caption}</figcaption>\n</figure>")


def _cell(value: Any) -> str:
    numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
    text = escape(format_value(value))
    if numeric:
        return f'<td class="num">{text}</td>'
    if isinstance(value, str) and len(value) > 40:  # an error or a note: wrapped, readable, within the page
        return f'<td class="text">{text}</td>'
    return f"<td>{text}</td>"


def table_html(key: str, header: Sequence[str], rows: Iterable[Sequence[Any]], caption: str = "",
               raw_cells: bool = False) -> str:
    """``<table id="tab-KEY" data-table="KEY">``; ``raw_cells``: cells that are already HTML pass unescaped."""
    head = "".join(f"<th>{escape(h)}</th>" for h in header)
    body = []
    for row in rows:
        cells = "".join(c if raw_cells and isinstance(c, str) and c.startswith("<") else _cell(c) for c in row)
        body.append(f"<tr>{cells}</tr>")
    cap = f"<caption>{escape(caption)}</caption>" if caption else ""
    return (f'<table id="tab-{escape(key)}" data-table="{escape(key)}">{cap}<thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(body)}</tbody></table>")


def mapping_table(key: str, data: Mapping[str, Any], caption: str = "",
                  labels: Mapping[str, str] | None = None) -> str:
    """Return a two-column table of ``data``; a nested mapping or a list of mappings becomes a sub-table in its cell.

    Sub-tables are keyed ``KEY.name`` (and carry ``data-table`` too); a list of plain values is joined by commas.
    ``labels`` gives the name shown for a key (a human name with its unit); the keys stay the table's ids.
    """
    labels = labels or {}
    rows = []
    for key_name, value in data.items():
        sub = f"{key}.{key_name}"
        name = labels.get(key_name, key_name)
        if isinstance(value, Mapping):
            cell = mapping_table(sub, value, labels=labels) if value else "<td>–</td>"
            rows.append((name, f"<td>{cell}</td>" if value else cell))
        elif isinstance(value, (list, tuple)) and value and all(isinstance(v, Mapping) for v in value):
            header = list(dict.fromkeys(k for v in value for k in v))
            rows.append((name, "<td>" + table_html(sub, [labels.get(h, h) for h in header],
                                                   [[v.get(h) for h in header] for v in value]) + "</td>"))
        elif isinstance(value, (list, tuple)):
            rows.append((name, "<td>" + escape(", ".join(format_value(v) for v in value) or "–") + "</td>"))
        else:
            rows.append((name, _cell(value)))
    body = "".join(f"<tr><th>{escape(name)}</th>{cell}</tr>" for name, cell in rows)
    cap = f"<caption>{escape(caption)}</caption>" if caption else ""
    return f'<table id="tab-{escape(key)}" data-table="{escape(key)}">{cap}<tbody>{body}</tbody></table>'


def software_versions() -> dict[str, str]:
    """Versions of Python and of :data:`PACKAGES` ("not installed" where one is missing)."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def versions_table(key: str = "versions") -> str:
    """Return the software versions as a table."""
    return table_html(key, ["software", "version"], software_versions().items())


def section(title: str, *parts: str, key: str | None = None) -> str:
    """Return a ``<section>`` with an ``<h2>``."""
    ident = f' id="sec-{escape(key)}"' if key else ""
    return f"<section{ident}>\n<h2>{escape(title)}</h2>\n" + "\n".join(parts) + "\n</section>"


def document(title: str, sections: Sequence[str], intro: str = "") -> str:
    """Return the whole page: one file, its CSS inline, no script, nothing to fetch."""
    head = (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n<title>{escape(title)}</title>\n'
            f"<style>{_CSS}</style>\n</head>\n<body>\n<h1>{escape(title)}</h1>\n")
    lead = f"<p>{intro}</p>\n" if intro else ""
    return head + lead + "\n".join(sections) + "\n</body>\n</html>\n"


def page_writers(page: str, figures: Sequence[RenderedFigure]) -> dict[str, Callable[[str], None]]:
    """``{file name: writer}`` for :func:`pwmctl.output.write_outputs`: ``report.html`` and each figure's files."""
    def write_html(path: str) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(page)

    writers: dict[str, Callable[[str], None]] = {"report.html": write_html}
    for fig in figures:
        writers.update(fig.writers())
    return writers
