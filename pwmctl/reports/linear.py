"""The linear analysis report: Bode, sensitivity, Nyquist, root locus, step, margins and poles of one loop.

The analysis itself is :func:`pwmctl.closedloop.loop_analysis.analyze_loop`. :func:`write_loop_report` writes
``report.html`` (one self-contained file), ``loop.json`` and every figure as PNG and SVG, all or nothing.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import control
import numpy as np

from pwmctl.closedloop.loop_analysis import LoopAnalysis
from pwmctl.params import LPM, MM
from pwmctl.reports.html import (
    RenderedFigure,
    document,
    escape,
    figure_html,
    mapping_table,
    page_writers,
    render_figure,
    section,
    table_html,
    versions_table,
)

# --- figures -------------------------------------------------------------------------------------------------

def _plt() -> Any:
    from pwmctl.reports.html import plt

    return plt


FIGURES = ("plant-bode", "controller-bode", "loop-bode", "sensitivity", "nyquist", "root-locus", "step-response")
TABLES = ("margins", "operating-point", "closed-loop-poles", "ac-sweep", "versions")


def _phase_deg(h: np.ndarray, start_near: float) -> np.ndarray:
    ph = np.degrees(np.unwrap(np.angle(h)))
    return ph - 360.0 * round((ph[0] - start_near) / 360.0)


#: Every figure of the report is drawn this wide [in]; the page shows each at its full width.
FIGURE_WIDTH = 10.0


def _phase_axis(ax: Any) -> None:
    """Phase ticks every 90 degrees."""
    from matplotlib.ticker import MultipleLocator

    ax.yaxis.set_major_locator(MultipleLocator(90.0))


def _sign_convention(h: np.ndarray) -> tuple[np.ndarray, str]:
    """Return the response as an engineer reads a reverse-acting element: -h where the DC gain is negative.

    The valve's flow falls as the sleeve opens the bleed (G(0) < 0), so the controller's gain is negative too and
    L = C H G is positive. Each is drawn as -G and -C, starting at 0 deg, and its label says so.
    """
    if h[0].real < 0:
        return -h, "−"
    return h, ""


def _mark_nyquist(ax: Any, analysis: LoopAnalysis) -> None:
    ax.axvline(0.5 / analysis.sample_time, color="0.5", ls=":", lw=0.8)


def plant_bode_figure(analysis: LoopAnalysis) -> Any:
    """Bode plot of the identified plant in (L/min)/mm, with the switched plant's AC-sweep points."""
    plt = _plt()
    f = analysis.frequency
    g, sign = _sign_convention(analysis.response(analysis.plant, f) * (MM / LPM))
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(FIGURE_WIDTH, 6), sharex=True)
    phase = _phase_deg(g, 0.0)
    ax_m.semilogx(f, 20 * np.log10(np.abs(g)), lw=1.2, label="identified model")
    ax_p.semilogx(f, phase, lw=1.2, label="identified model")
    if analysis.ac_sweep:
        pts = analysis.ac_sweep
        fs = np.array([p["frequency_hz"] for p in pts])
        mag = np.array([p["magnitude"] for p in pts])
        sig = np.array([p.get("magnitude_sigma", 0.0) or 0.0 for p in pts])
        ph = np.array([p["phase_deg"] for p in pts]) + (180.0 if sign else 0.0)
        ref = np.interp(np.log(fs), np.log(f), phase)
        ph = ph + 360.0 * np.round((ref - ph) / 360.0)
        db = 20 * np.log10(mag)
        err = [db - 20 * np.log10(np.maximum(mag - sig, mag * 1e-3)), 20 * np.log10(mag + sig) - db]
        ax_m.errorbar(fs, db, yerr=err, fmt="o", ms=4, mfc="none", color="C3", label="switched plant, AC sweep")
        ax_p.plot(fs, ph, "o", ms=4, mfc="none", color="C3", label="switched plant, AC sweep")
    ax_m.set_ylabel(f"|{sign}G| [dB re 1 (L/min)/mm]")
    right = ax_m.secondary_yaxis("right", functions=(lambda d: 10 ** (d / 20),
                                                     lambda v: 20 * np.log10(np.maximum(v, 1e-300))))
    from matplotlib.ticker import LogLocator

    right.yaxis.set_major_locator(LogLocator(subs=(1.0,)))
    right.set_ylabel("[(L/min)/mm]")
    ax_p.set_ylabel(f"phase of {sign}G [deg]")
    _phase_axis(ax_p)
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        _mark_nyquist(ax, analysis)
        ax.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize=8)
    note = " (G(0) < 0: shown as −G, the controller reverse-acting)" if sign else ""
    fig.suptitle(f"Plant: sleeve command → cycle-mean load flow{note}", fontsize=10)
    fig.tight_layout()
    return fig


def controller_bode_figure(analysis: LoopAnalysis) -> Any:
    """Bode plot of the controller's linear view: C (from the error) and R (from the reference), mm/(L/min)."""
    plt = _plt()
    f = analysis.frequency
    scale = LPM / MM
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(FIGURE_WIDTH, 6), sharex=True)
    signs = set()
    for sys, label in ((analysis.controller, "C: error → command"),
                       (analysis.reference_controller, "R: reference → command")):
        h = analysis.response(sys, f) * scale
        # A PI's C(z) has its pole at z = 1: the low end is the integrator, its sign the gain's.
        h, sign = (-h, "−") if h[-1].real < 0 or (h[0].real == 0 and h[0].imag > 0) else (h, "")
        signs.add(sign)
        ax_m.semilogx(f, 20 * np.log10(np.abs(h)), lw=1.2, label=f"{sign}{label}")
        ax_p.semilogx(f, _phase_deg(h, 0.0 if h[-1].real >= 0 else 180.0), lw=1.2, label=f"{sign}{label}")
    ax_m.set_ylabel("|C|, |R| [dB re 1 mm/(L/min)]")
    ax_p.set_ylabel("phase [deg]" + (" (of −C, −R: reverse-acting)" if "−" in signs else ""))
    _phase_axis(ax_p)
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        _mark_nyquist(ax, analysis)
        ax.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize=8)
    fig.suptitle(f"Controller ({analysis.label}), linearized at the operating point", fontsize=10)
    fig.tight_layout()
    return fig


def loop_bode_figure(analysis: LoopAnalysis) -> Any:
    """Bode plot of L with the crossovers and margins marked."""
    plt = _plt()
    f = analysis.frequency
    L = analysis.loop_response(f)
    m = analysis.margins
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(FIGURE_WIDTH, 6), sharex=True)
    ax_m.semilogx(f, 20 * np.log10(np.abs(L)), lw=1.2)
    ax_m.axhline(0.0, color="k", lw=0.6)
    phase = _phase_deg(L, 0.0)
    ax_p.semilogx(f, phase, lw=1.2)
    for k in range(math.floor((phase.min() + 180.0) / 360.0), math.ceil((phase.max() + 180.0) / 360.0) + 1):
        ax_p.axhline(360.0 * k - 180.0, color="k", lw=0.6)
    if math.isfinite(m["crossover_hz"]):
        ax_m.axvline(m["crossover_hz"], color="C2", ls="--", lw=0.8)
        ax_p.axvline(m["crossover_hz"], color="C2", ls="--", lw=0.8,
                     label=f"gain crossover {m['crossover_hz']:.3g} Hz: PM {m['phase_margin_deg']:.1f}°, "
                           f"delay margin {1e3 * m['delay_margin_s']:.1f} ms")
    if math.isfinite(m["phase_crossover_hz"]):
        ax_m.axvline(m["phase_crossover_hz"], color="C3", ls="--", lw=0.8)
        ax_p.axvline(m["phase_crossover_hz"], color="C3", ls="--", lw=0.8,
                     label=f"phase crossover {m['phase_crossover_hz']:.3g} Hz: GM {m['gain_margin_db']:.1f} dB")
    ax_m.set_ylabel("|L| [dB]")
    ax_p.set_ylabel("phase [deg]")
    _phase_axis(ax_p)
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        _mark_nyquist(ax, analysis)
        ax.grid(True, which="both", alpha=0.3)
    ax_p.legend(fontsize=8, loc="lower left")
    fig.suptitle(f"Loop L = C H G ({analysis.label}; H: {_feedback_label(analysis)})", fontsize=10)
    fig.tight_layout()
    return fig


def sensitivity_figure(analysis: LoopAnalysis) -> Any:
    """|S| and |T| against frequency, with their peaks."""
    plt = _plt()
    f = analysis.frequency
    L = analysis.loop_response(f)
    m = analysis.margins
    fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 4))
    ax.semilogx(f, 20 * np.log10(np.abs(1 / (1 + L))), lw=1.2, label=f"|S|, peak Ms = {m['max_sensitivity']:.3f}")
    ax.semilogx(f, 20 * np.log10(np.abs(L / (1 + L))), lw=1.2,
                label=f"|T|, peak Mt = {m['max_complementary_sensitivity']:.3f}")
    ax.plot([m["max_sensitivity_hz"]], [20 * math.log10(m["max_sensitivity"])], "o", color="C0", ms=4)
    ax.plot([m["max_complementary_sensitivity_hz"]], [20 * math.log10(m["max_complementary_sensitivity"])], "o",
            color="C1", ms=4)
    ax.axhline(-3.01, color="0.5", lw=0.6, ls=":")
    if math.isfinite(m["bandwidth_hz"]):
        ax.axvline(m["bandwidth_hz"], color="C1", ls="--", lw=0.8, label=f"bandwidth {m['bandwidth_hz']:.3g} Hz")
    _mark_nyquist(ax, analysis)
    ax.set_ylim(max(ax.get_ylim()[0], -60), ax.get_ylim()[1])
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("[dB]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle("Sensitivity S = 1/(1 + L) and complementary sensitivity T = L/(1 + L)", fontsize=10)
    fig.tight_layout()
    return fig


def nyquist_axes(ax: Any) -> None:
    """Mark -1 and set a Nyquist plot's window (around -1, equal scales), labels, grid and legend."""
    ax.plot([-1], [0], "+", color="C3", ms=10, mew=1.5)
    ax.set_xlim(-3, 1.5)
    ax.set_ylim(-2.5, 2.5)
    ax.set_aspect("equal")
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")


def nyquist_figure(analysis: LoopAnalysis) -> Any:
    """Nyquist curve of L near -1, with the unit circle and the Ms circle."""
    plt = _plt()
    f = analysis.frequency
    L = analysis.loop_response(f)
    m = analysis.margins
    fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 6))
    ax.plot(L.real, L.imag, lw=1.2, label="L, 0 → Nyquist")
    ax.plot(L.real, -L.imag, lw=0.8, ls="--", color="C0", alpha=0.6, label="mirror")
    th = np.linspace(0, 2 * math.pi, 361)
    ax.plot(np.cos(th), np.sin(th), color="0.6", lw=0.6, label="unit circle")
    r = 1.0 / m["max_sensitivity"]
    ax.plot(-1 + r * np.cos(th), r * np.sin(th), color="C3", lw=0.8, ls=":", label=f"1/Ms = {r:.3f} around -1")
    nyquist_axes(ax)
    fig.suptitle(f"Nyquist: {m['nyquist_encirclements']} encirclement(s) of -1", fontsize=10)
    fig.tight_layout()
    return fig


def root_locus_gains(analysis: LoopAnalysis, n: int = 400) -> np.ndarray:
    """Gain multipliers for the root locus: 0 to a few times the gain margin, dense near 1, with k = 1 itself."""
    top = max(3.0, 1.5 * analysis.margins["gain_margin"]) if math.isfinite(analysis.margins["gain_margin"]) else 10.0
    return np.unique(np.r_[0.0, np.geomspace(1e-3, top, n), np.linspace(0.5, 1.5, 101), 1.0])


def root_locus_figure(analysis: LoopAnalysis) -> Any:
    """Root locus of 1 + k L = 0 over k, with k = 1 (the loop) marked; the whole disk and a zoom near z = 1."""
    plt = _plt()
    gains = root_locus_gains(analysis)
    loci = analysis.root_locus(gains)
    fig, axes = plt.subplots(1, 2, figsize=(FIGURE_WIDTH, 6), gridspec_kw={"width_ratios": [2.2, 1]})
    th = np.linspace(0, 2 * math.pi, 361)
    branches = root_locus_branches(loci)
    open_poles = analysis.root_locus([0.0])[0]
    at_one = analysis.root_locus([1.0])[0]
    zeros = _zeros(analysis.loop)
    for ax in axes:
        ax.plot(np.cos(th), np.sin(th), color="0.6", lw=0.6)
        for b in branches.T:
            ax.plot(b.real, b.imag, lw=1.0, color="C0")
        for k, marker in ((analysis.margins["gain_margin"], "d"),):
            if math.isfinite(k):
                pk = analysis.root_locus([k])[0]
                ax.plot(pk.real, pk.imag, marker, color="C1", ms=5, mfc="none", label=f"k = GM = {k:.3g}")
        ax.plot(open_poles.real, open_poles.imag, "x", color="k", ms=7, label="open loop (k = 0)")
        if zeros.size:
            ax.plot(zeros.real, zeros.imag, "o", mfc="none", color="k", ms=6, label="zeros")
        ax.plot(at_one.real, at_one.imag, "s", color="C3", ms=6, mfc="none", mew=1.5, label="k = 1 (the loop)")
        ax.set_aspect("equal")
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("Re z")
    # The main panel: the loop's own poles (k = 1) and where they start (k = 0), framed with room around them;
    # the whole unit disk, where everything crowds near z = 1, is the small panel.
    pts = np.r_[open_poles, at_one]
    pts = pts[np.abs(pts) <= 1.5]
    cx, cy = 0.5 * (pts.real.max() + pts.real.min()), 0.0
    half = max(0.6 * max(np.ptp(pts.real), 2 * np.abs(pts.imag).max()), 0.05)
    axes[0].set_xlim(cx - half, min(cx + half, 1.3))
    axes[0].set_ylim(cy - half, cy + half)
    axes[0].set_ylabel("Im z")
    axes[0].set_title("the loop's poles", fontsize=9)
    axes[1].set_xlim(-1.3, 1.3)
    axes[1].set_ylim(-1.3, 1.3)
    axes[1].set_title("the whole unit disk", fontsize=9)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"Root locus against the gain multiplier k on the controller ({analysis.label})", fontsize=10)
    return fig


def root_locus_branches(loci: np.ndarray) -> np.ndarray:
    """Order each row's poles so that every column follows one branch (nearest match to the row before)."""
    from scipy.optimize import linear_sum_assignment

    out = np.array(loci, dtype=complex)
    for i in range(1, len(out)):
        cost = np.abs(out[i - 1][:, None] - out[i][None, :])
        _, cols = linear_sum_assignment(cost)
        out[i] = out[i][cols]
    return out


def _zeros(sys: Any) -> np.ndarray:
    try:
        z = np.asarray(control.zeros(sys))
    except Exception:  # noqa: BLE001 - a zero computation that fails leaves the plot without zeros
        return np.zeros(0, dtype=complex)
    return z[np.isfinite(z) & (np.abs(z) < 10)]


def step_figure(analysis: LoopAnalysis, duration: float | None = None) -> Any:
    """Plot the linear closed loop's step (reference -> logged true flow), beside the switched-plant run's."""
    plt = _plt()
    run = analysis.run
    if duration is None:
        duration = float(run.t[-1]) if run is not None and run.t.size > 1 else 3.0
    t, y = analysis.step_response(duration)
    size = run.step if run is not None else LPM
    fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 4))
    ax.axhline(size / LPM, color="k", lw=0.6, ls=":", label="reference step")
    ax.step(t, y / LPM, where="post", lw=1.2, label="linear closed loop (identified model)")
    if run is not None:
        ax.step(run.t, run.flow / LPM, where="post", lw=1.0, color="C3",
                label=f"{run.source} (step at {run.at:g} s)")
    ax.set_xlabel("time from the step [s]")
    ax.set_ylabel("true flow − before the step [L/min]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"Reference step of {size / LPM:.3g} L/min: the cycle-mean true flow", fontsize=10)
    fig.tight_layout()
    return fig


def _feedback_label(analysis: LoopAnalysis) -> str:
    tau = analysis.sensor_time_constant
    return "z⁻¹" if tau <= 0 else f"meter lag {1e3 * tau:.3g} ms, (1 − a)/(z − a)"


def loop_figures(analysis: LoopAnalysis) -> list[RenderedFigure]:
    """Every figure of the report, rendered (PNG, SVG), in :data:`FIGURES` order."""
    m = analysis.margins
    captions = {
        "plant-bode": ("Plant", "The identified model G (sleeve command to cycle-mean load flow) and the switched "
                       "plant's measured AC-sweep points" + ("" if analysis.ac_sweep else " (none in the model file)")
                       + "; the dotted line is the Nyquist frequency."),
        "controller-bode": ("Controller", "The controller's exact linearization at the operating point: C from "
                            "the error (the measured flow's path, sign flipped) and R from the reference."),
        "loop-bode": ("Loop", f"L = C H G, H = {_feedback_label(analysis)}; gain margin {m['gain_margin_db']:.2f} dB, "
                      f"phase margin {m['phase_margin_deg']:.2f}°."),
        "sensitivity": ("Sensitivities", f"Ms = {m['max_sensitivity']:.4f} at {m['max_sensitivity_hz']:.3g} Hz, "
                        f"Mt = {m['max_complementary_sensitivity']:.4f}."),
        "nyquist": ("Nyquist", "L from 0 to the Nyquist frequency (solid) and its mirror (dashed); the dotted "
                    "circle is 1/Ms around -1."),
        "root-locus": ("Root locus", "Closed-loop poles of 1 + k L = 0 against the gain multiplier k on the "
                       "controller; crosses: k = 0, squares: k = 1 (the loop as tuned), diamonds: k at the gain "
                       "margin, on the unit circle."),
        "step-response": ("Step response", "Reference step, linear closed loop"
                          + (f" beside the switched-plant run ({analysis.run.source})" if analysis.run else "")
                          + ", as deviations from the flow before the step."),
    }
    makers = {"plant-bode": plant_bode_figure, "controller-bode": controller_bode_figure,
              "loop-bode": loop_bode_figure, "sensitivity": sensitivity_figure, "nyquist": nyquist_figure,
              "root-locus": root_locus_figure, "step-response": step_figure}
    return [render_figure(makers[k](analysis), k, *captions[k]) for k in FIGURES]


# --- the report ------------------------------------------------------------------------------------------------

def _margins_rows(analysis: LoopAnalysis) -> list[tuple[str, Any, str]]:
    m = analysis.margins
    return [
        ("gain crossover", m["crossover_hz"], "Hz"),
        ("phase margin", m["phase_margin_deg"], "deg"),
        ("delay margin", m["delay_margin_s"] * 1e3, "ms"),
        ("delay margin", m["delay_margin_samples"], "samples"),
        ("phase crossover", m["phase_crossover_hz"], "Hz"),
        ("gain margin", m["gain_margin_db"], "dB"),
        ("gain margin", m["gain_margin"], "×"),
        ("lower gain margin", m["lower_gain_margin"], "× (0: none)"),
        ("max |S| (Ms)", m["max_sensitivity"], f"at {m['max_sensitivity_hz']:.4g} Hz"),
        ("max |T| (Mt)", m["max_complementary_sensitivity"], f"at {m['max_complementary_sensitivity_hz']:.4g} Hz"),
        ("stability margin 1/Ms", m["stability_margin"], ""),
        ("closed-loop bandwidth (|T| = −3 dB)", m["bandwidth_hz"], "Hz"),
        ("closed loop stable", m["stable"], ""),
        ("Nyquist encirclements of −1", m["nyquist_encirclements"], ""),
    ]


def _pole_rows(analysis: LoopAnalysis) -> list[list[Any]]:
    Ts = analysis.sample_time
    rows = []
    for p in sorted(analysis.poles, key=lambda p: -abs(p)):
        if p.imag < -1e-12:
            continue
        r = abs(p)
        s = complex(np.log(p)) / Ts if r > 0 else complex(-math.inf)
        wn = abs(s)
        zeta = -s.real / wn if wn > 0 and math.isfinite(wn) else math.nan
        tau = -1.0 / s.real if s.real < 0 and math.isfinite(s.real) else math.nan
        label = f"{p.real:.6f}" + (f" ± {abs(p.imag):.6f}j" if abs(p.imag) > 1e-12 else "")
        rows.append([label, r, wn / (2 * math.pi) if math.isfinite(wn) else math.nan, zeta, tau])
    return rows


def _sweep_rows(analysis: LoopAnalysis) -> list[list[Any]]:
    rows = []
    for p in analysis.ac_sweep:
        g = analysis.response(analysis.plant, [p["frequency_hz"]])[0] * (MM / LPM)
        dphase = (p["phase_deg"] - math.degrees(np.angle(g)) + 180.0) % 360.0 - 180.0
        rows.append([p["frequency_hz"], p["magnitude"], abs(g), 20 * math.log10(p["magnitude"] / abs(g)),
                     p["phase_deg"], dphase, p.get("coherence")])
    return rows


def loop_report_html(analysis: LoopAnalysis, figures: Sequence[RenderedFigure] | None = None) -> str:
    """Return the report as one self-contained HTML page."""
    figures = list(figures) if figures is not None else loop_figures(analysis)
    by_key = {f.key: f for f in figures}
    v = analysis.view
    op = {"controller": analysis.label, "kind": v.kind, "sample time [s]": analysis.sample_time,
          "feedback path H": _feedback_label(analysis),
          "operating command [mm]": v.operating_output / MM, "operating flow [L/min]": v.operating_input / LPM,
          "signal states linearized": ", ".join(v.state_names),
          "order of C (after dropping dead states)": int(analysis.controller.nstates),
          "order of L": int(analysis.loop.nstates),
          "linearization: largest forward/backward gap": v.nonlinearity,
          "linearization: drift at the operating point": float(np.max(np.abs(v.drift), initial=0.0))}
    m = analysis.margins
    parts = [
        section("Margins", table_html("margins", ["quantity", "value", "unit"], _margins_rows(analysis)),
                '<p class="note">Delay margin: the smallest PM/ωc over the gain crossovers. Peaks refined on a grid '
                "that is dense near every lightly damped pole of the plant and of the loop.</p>", key="margins"),
        section("Operating point and linear view", mapping_table("operating-point", op), key="operating-point"),
        section("Plant", figure_html(by_key["plant-bode"]),
                table_html("ac-sweep", ["f [Hz]", "sweep |G|", "model |G|", "error [dB]", "sweep phase [deg]",
                                        "phase error [deg]", "coherence"], _sweep_rows(analysis),
                           caption="AC sweep of the switched plant against the model, (L/min)/mm"),
                key="plant"),
        section("Controller", figure_html(by_key["controller-bode"]), key="controller"),
        section("Loop", figure_html(by_key["loop-bode"]), figure_html(by_key["sensitivity"]),
                figure_html(by_key["nyquist"]), key="loop"),
        section("Closed loop", figure_html(by_key["root-locus"]),
                table_html("closed-loop-poles", ["pole z", "|z|", "f [Hz]", "damping ζ", "time constant [s]"],
                           _pole_rows(analysis), caption="Closed-loop poles of the feedback loop (k = 1)"),
                figure_html(by_key["step-response"]), key="closed-loop"),
        section("Software", versions_table(), key="software"),
    ]
    intro = (f"{escape(analysis.label)} on the identified plant: crossover {m['crossover_hz']:.3g} Hz, phase margin "
             f"{m['phase_margin_deg']:.1f}°, gain margin {m['gain_margin_db']:.1f} dB, delay margin "
             f"{1e3 * m['delay_margin_s']:.1f} ms ({m['delay_margin_samples']:.2f} samples), "
             f"Ms {m['max_sensitivity']:.3f}, Mt {m['max_complementary_sensitivity']:.3f}.")
    return document(f"Linear analysis: {analysis.label}", parts, intro)


def loop_report_writers(analysis: LoopAnalysis) -> dict[str, Callable[[str], None]]:
    """``{file name: writer}`` for :func:`pwmctl.output.write_outputs`: report.html, loop.json, PNG and SVG."""
    figures = loop_figures(analysis)
    page = loop_report_html(analysis, figures)
    summary = analysis.to_dict()

    def write_json(path: str) -> None:
        with open(path, "w") as fh:
            json.dump(summary, fh, indent=1)
            fh.write("\n")

    writers = page_writers(page, figures)
    writers["loop.json"] = write_json  # after report.html: a failure there leaves nothing, as before
    return writers


def write_loop_report(analysis: LoopAnalysis, directory: str | Path) -> list[Path]:
    """Write the report into ``directory``, all or nothing; return the files."""
    from pwmctl.output import write_outputs

    return write_outputs(directory, loop_report_writers(analysis))
