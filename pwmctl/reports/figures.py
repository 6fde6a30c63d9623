"""Figures: the time history of Fig. 3.3 and the study plots of Figs. 3.4-3.10 (matplotlib, no display needed)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

if "matplotlib.pyplot" not in sys.modules:  # headless for files; a notebook's own backend (inline) is left alone
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from pwmctl.params import BAR, LPM, MM, RPM  # noqa: E402

if TYPE_CHECKING:
    from pwmctl.valve.simulate import Trajectory
    from pwmctl.valve.studies import StudyResult


def trajectory_figure(traj: Trajectory, fig: Any = None) -> Any:
    """Porting area, pump pressure, valve flow and load flow against time, as Fig. 3.3 shows them."""
    fig = fig or plt.figure(figsize=(8, 9))
    axes = fig.subplots(4, 1, sharex=True)
    t_ms = traj.t * 1e3
    o = traj.params.operating
    series = (
        (traj.porting_area * 1e6, "porting area [mm²]"),
        (traj.pump_pressure / BAR, "pump pressure [bar]"),
        (traj.valve_flow / LPM, "valve flow [L/min]"),
        (traj.load_flow / LPM, "load flow [L/min]"),
    )
    for ax, (y, label) in zip(axes, series):
        ax.plot(t_ms, y, lw=1.0)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[1].axhline(o.load_pressure / BAR, color="k", ls=":", lw=0.8, label="load pressure")
    axes[1].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [ms]")
    s = traj.summary()
    fig.suptitle(
        f"X = {o.sleeve_factor:g}, PL = {o.load_pressure / BAR:g} bar, "
        f"C = {traj.params.circuit.compliance * BAR * 1e9:.3g} mm³/bar, {o.shaft_speed / RPM:g} rpm, "
        f"D = {traj.params.geometry.shaft_diameter * 1e3:g} mm: QL/QP = {100 * s['load_flow_ratio']:.2f} %, "
        f"η = {100 * s['efficiency']:.1f} %",
        fontsize=9,
    )
    fig.tight_layout()
    return fig


def full_trajectory_figure(traj: Any, fig: Any = None, *, window: float | None = None) -> Any:
    """Time history of the full plant: porting area, pressures, flows and the sleeve position.

    The title gives the run's summary over ``window`` (as :meth:`FullTrajectory.summary` takes it) and says which
    interval that is; the interval is shaded on the load-flow axis.
    """
    from pwmctl.rig.kernel import R_AREA, R_P, R_PLOAD, R_Q, R_QC, R_QV, R_X

    fig = fig or plt.figure(figsize=(8, 11))
    axes = fig.subplots(5, 1, sharex=True)
    t_ms = traj.t * 1e3
    axes[0].plot(t_ms, traj.column(R_AREA) * 1e6, lw=0.8)
    axes[0].set_ylabel("porting area [mm²]")
    axes[1].plot(t_ms, traj.column(R_P) / BAR, lw=0.8, label="pump")
    axes[1].plot(t_ms, traj.column(R_PLOAD) / BAR, lw=1.2, label="load")
    axes[1].set_ylabel("pressure [bar]")
    axes[1].legend(loc="upper right", fontsize=8)
    axes[2].plot(t_ms, traj.column(R_QV) / LPM, lw=0.8, label="valve (bleed)")
    axes[2].plot(t_ms, traj.column(R_QC) / LPM, lw=0.8, label="check valve")
    axes[2].set_ylabel("flow [L/min]")
    axes[2].legend(loc="upper right", fontsize=8)
    axes[3].plot(t_ms, traj.column(R_Q) / LPM, lw=1.0)
    axes[3].set_ylabel("load flow [L/min]")
    axes[4].plot(t_ms, traj.column(R_X) * 1e3, lw=1.0)
    axes[4].set_ylabel("sleeve position [mm]")
    axes[-1].set_xlabel("time [ms]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    s = traj.summary(window=window)
    axes[3].axvspan(s["averaged_from_s"] * 1e3, s["averaged_to_s"] * 1e3, color="C1", alpha=0.08, lw=0)
    fig.suptitle(f"over t = {s['averaged_from_s']:.3g}–{s['averaged_to_s']:.3g} s (shaded): mean load flow "
                 f"{s['mean_load_flow_lpm']:.3f} L/min, ripple {s['load_flow_ripple_lpm']:.3f} L/min p-p, "
                 f"load pressure {s['mean_load_pressure_bar']:.1f} bar, η = {100 * s['efficiency']:.1f} %", fontsize=9)
    fig.tight_layout()
    return fig


def accumulator_figure(rows: list[dict[str, float]]) -> Any:
    """Plot the §2.4 trade-off: load-flow ripple and natural frequency against accumulator volume."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    v = [r["accumulator_volume_cc"] for r in rows]
    axes[0].loglog(v, [r["load_flow_ripple_lpm"] for r in rows], "o-")
    axes[0].set_ylabel("load flow ripple [L/min p-p]")
    axes[1].semilogx(v, [r["hydraulic_natural_frequency_hz"] for r in rows], "s-", color="C1")
    axes[1].set_ylabel("hydraulic natural\nfrequency [Hz]")
    axes[2].semilogx(v, [100 * r["efficiency"] for r in rows], "^-", color="C2")
    axes[2].set_ylabel("efficiency [%]")
    axes[2].set_xlabel("accumulator volume [cc]")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title("Accumulator size: smoother load flow against a lower natural frequency (§2.4)", fontsize=9)
    fig.tight_layout()
    return fig


def _series_label(series: str, value: float) -> str:
    units = {"load_pressure_bar": "bar", "compliance_scale": "× C", "shaft_speed_rpm": "rpm",
             "shaft_diameter_mm": "mm"}
    return f"{value:g} {units.get(series, '')}".strip()


def study_figure(result: StudyResult) -> Any:
    """Plot one study of :func:`pwmctl.valve.studies.map_studies`."""
    fig, ax = plt.subplots(figsize=(7, 5))
    curves = result.curves()
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    if result.name == "fig3_4_load_flow":
        for i, (value, rows) in enumerate(curves.items()):
            ax.plot([r["normalized_sleeve_position"] for r in rows], [r["load_flow_ratio"] for r in rows],
                    "o-", ms=3, color=colors[i % len(colors)], label=_series_label(result.series, value))
        ax.set_xlabel("normalized sleeve position X/X_max")
        ax.set_ylabel("normalized load flow QL/QP")
    else:
        if result.name in ("fig3_6_compliance", "fig3_10_shaft_diameter"):
            styles = ["-", "--", ":", "-."]
            for i, (value, rows) in enumerate(curves.items()):
                for j, pl in enumerate(dict.fromkeys(r["load_pressure_bar"] for r in rows)):
                    sel = [r for r in rows if r["load_pressure_bar"] == pl]
                    ax.plot([r["load_flow_ratio"] for r in sel], [r["efficiency"] for r in sel],
                            styles[i % len(styles)], color=colors[j % len(colors)],
                            label=f"{pl:g} bar, {_series_label(result.series, value)}")
        else:
            for i, (value, rows) in enumerate(curves.items()):
                color = colors[i % len(colors)]
                ax.plot([r["load_flow_ratio"] for r in rows], [r["efficiency"] for r in rows], "o-", ms=3,
                        color=color, label=f"PWM, {_series_label(result.series, value)}")
                if result.name == "fig3_5_efficiency":
                    ax.plot([r["load_flow_ratio"] for r in rows], [r["meter_in_efficiency"] for r in rows], ":",
                            color=color, lw=1)
                    ax.axhline(rows[0]["pressure_centering_efficiency"], color=color, ls="-.", lw=0.8)
        ax.plot([0, 1], [0, 1], "k--", lw=1.2, label="bleed-off (Eq. 2.5)" +
                (", the high-speed asymptote" if result.name == "fig3_9_shaft_speed" else ""))
        if result.name == "fig3_5_efficiency":
            relief = result.rows[0]["relief_pressure_bar"]
            ax.plot([], [], "k:", lw=1, label=f"meter-in (Eq. 2.2), PP = {relief:g} bar")
            ax.plot([], [], "k-.", lw=0.8, label=f"pressure-centering (Eq. 2.6), PP = {relief:g} bar")
        ax.set_xlabel("QL/QP")
        ax.set_ylabel("efficiency η (Eq. 3.23)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(result.title, fontsize=9)
    fig.tight_layout()
    return fig


def save_figure(fig: Any, path: str) -> None:
    """Save a figure as PNG and close it."""
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)


def identification_bode_figure(result: Any) -> Any:
    """Bode plot: the switched plant's AC sweep, the identified model and the physics-based averaged model."""
    import numpy as np

    rows = result.frequency_rows()
    f = np.array([r["frequency_hz"] for r in rows])
    fine = np.logspace(np.log10(f.min()) - 0.3, np.log10(0.5 / result.point.period * 0.999), 300)
    hm = result.model.discrete_response(fine)
    ha = result.averaged.discrete_response(fine)
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    scale = 1e-3 / LPM  # (m^3/s)/m -> (L/min)/mm
    ax_m.loglog(fine, np.abs(hm) * scale, "C0-", label=result.model.name)
    ax_m.loglog(fine, np.abs(ha) * scale, "C1--", label="physics-based averaged")
    ax_m.errorbar(f, [r["magnitude"] for r in rows], yerr=[r["magnitude_sigma"] for r in rows], fmt="ko", ms=4,
                  label="switched plant, AC sweep")
    ax_p.semilogx(fine, np.degrees(np.unwrap(np.angle(hm))), "C0-")
    ax_p.semilogx(fine, np.degrees(np.unwrap(np.angle(ha))), "C1--")
    ax_p.semilogx(f, np.degrees(np.unwrap(np.radians([r["phase_deg"] for r in rows]))), "ko", ms=4)
    for ax in (ax_m, ax_p):
        ax.axvline(0.5 / result.point.period / 3, color="0.6", ls=":", lw=1)
        ax.grid(True, which="both", alpha=0.3)
    ax_m.set_ylabel("|load flow / sleeve| [(L/min)/mm]")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz] (dotted: a third of the PWM Nyquist frequency)")
    ax_m.legend(fontsize=8)
    ax_m.set_title("Sleeve command to cycle-mean load flow, at the cycle rate", fontsize=9)
    fig.tight_layout()
    return fig


def identification_validation_figure(result: Any) -> Any:
    """Plot the validation run: the switched plant against the identified model's simulation."""
    import numpy as np

    v = result.validation
    t = np.arange(len(v["y"])) * result.point.period
    fig, (ax_u, ax_y) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax_u.step(t, np.asarray(v["u"]) * 1e3, where="post", lw=0.8)
    ax_u.set_ylabel("sleeve command [mm]")
    ax_y.plot(t, np.asarray(v["y"]) / LPM, "k", lw=0.8, label="switched plant (cycle means)")
    ax_y.plot(t, np.asarray(v["y_model"]) / LPM, "C0", lw=1.0, label=f"model, fit {v['fit_percent']:.1f} %")
    ax_y.set_ylabel("load flow deviation [L/min]")
    ax_y.set_xlabel("time [s]")
    ax_y.legend(fontsize=8)
    for ax in (ax_u, ax_y):
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


def nonlinear_validation_figure(records: list[dict[str, Any]]) -> Any:
    """Plot each validation record: the switched plant against the nonlinear and the linear averaged model."""
    import numpy as np

    n = len(records)
    cols = 2
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(11, 2.6 * rows), squeeze=False)
    for ax, r in zip(axes.ravel(), records):
        t = np.asarray(r["t"])
        ax.plot(t, np.asarray(r["y"]) / LPM, "k", lw=1.0, label="switched plant")
        ax.plot(t, np.asarray(r["y_nonlinear"]) / LPM, "C1", lw=1.0,
                label=f"nonlinear, fit {r['fit_nonlinear_percent']:.1f} %")
        ax.plot(t, np.asarray(r["y_linear"]) / LPM, "C0--", lw=0.9,
                label=f"linear, fit {r['fit_linear_percent']:.1f} %")
        ax.set_title(f"{r['name']} ({r['load_pressure_bar']:.0f} bar)", fontsize=8)
        ax.set_ylabel("load flow [L/min]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]", fontsize=8)
    fig.tight_layout()
    return fig


def replay_figure(result: Any) -> Any:
    """Plot a replayed command history: the command, and each sensor's samples over the true signal it measured."""
    fig = plt.figure(figsize=(8, 8))
    axes = fig.subplots(3, 1, sharex=True)
    m, true = result.measured, result.true
    t = m["time_s"]
    axes[0].step(t, m["sleeve_command_mm"], where="post", lw=1.0, label="command")
    axes[0].plot(t, true["sleeve_position_mm"], lw=0.8, label="sleeve (true)")
    axes[0].set_ylabel("sleeve [mm]")
    axes[1].plot(t, true["load_flow_lpm"], lw=0.8, color="0.5", label="true")
    axes[1].plot(t, m["load_flow_measured_lpm"], ".", ms=2, label="turbine meter")
    axes[1].set_ylabel("load flow [L/min]")
    axes[2].plot(t, true["pump_pressure_bar"], lw=0.6, color="0.5", label="true (at the samples)")
    axes[2].plot(t, true["load_pressure_bar"], lw=0.8, color="C2", label="load (true)")
    axes[2].plot(t, m["pump_pressure_measured_bar"], ".", ms=2, label="pump-pressure transducer")
    axes[2].set_ylabel("pressure [bar]")
    axes[-1].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    s = result.summary()
    fig.suptitle(f"{s['source']}: {s['rows']} rows over {s['duration_s']:.3g} s; {s['flow_samples']} flow and "
                 f"{s['pressure_samples']} pressure samples", fontsize=9)
    fig.tight_layout()
    return fig


def plan_figure(plan: Any) -> Any:
    """Plot each planned experiment: its command and the load flow the switched plant is predicted to give."""
    import numpy as np

    experiments = [e for pp in plan.points for e in pp.experiments]
    fig = plt.figure(figsize=(9, 2.2 * len(experiments) + 0.6))
    axes = fig.subplots(len(experiments), 1, squeeze=False)[:, 0]
    for ax, e in zip(axes, experiments, strict=True):
        t = np.arange(e.commands.size) * e.period
        ax.step(t, e.commands * 1e3, where="post", lw=0.8, color="C0")
        ax.set_ylabel("command [mm]", color="C0", fontsize=8)
        twin = ax.twinx()
        twin.plot(t, e.predicted_flow / LPM, lw=0.8, color="C1")
        twin.set_ylabel("flow [L/min]", color="C1", fontsize=8)
        ax.set_title(f"{e.name}: {e.description}", fontsize=8)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def data_bode_figure(result: Any) -> Any:
    """Bode plot of a record's identification: its estimate with two-sigma bounds, the model, the averaged model."""
    import numpy as np

    rows = result.frequency_rows()
    f = np.array([r["frequency_hz"] for r in rows])
    fine = np.logspace(np.log10(f.min()) - 0.3, np.log10(0.5 / result.period * 0.999), 300)
    hm = result.main.model.discrete_response(fine)
    ha = result.averaged.discrete_response(fine)
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    scale = MM / LPM  # (m^3/s)/m -> (L/min)/mm
    mag = np.array([r["magnitude"] for r in rows])
    ax_m.fill_between(f, [r["magnitude_low"] for r in rows], [r["magnitude_high"] for r in rows], color="0.85",
                      step="mid", label="record, two-sigma bounds")
    ax_m.loglog(f, mag, "k.", ms=3, label="record (Welch estimate)")
    ax_m.loglog(fine, np.abs(hm) * scale, "C0-", label=result.main.model.name)
    ax_m.loglog(fine, np.abs(ha) * scale, "C1--", label="physics-based averaged (the preset)")
    phase = np.degrees(np.unwrap(np.radians([r["phase_deg"] for r in rows])))
    bound = np.array([r["phase_bound_deg"] for r in rows])
    ax_p.fill_between(f, phase - bound, phase + bound, color="0.85", step="mid")
    ax_p.semilogx(f, phase, "k.", ms=3)
    ax_p.semilogx(fine, np.degrees(np.unwrap(np.angle(hm))), "C0-")
    ax_p.semilogx(fine, np.degrees(np.unwrap(np.angle(ha))), "C1--")
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    ax_m.set_ylabel("|load flow / sleeve| [(L/min)/mm]")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    ax_m.legend(fontsize=8)
    ax_m.set_title(f"Identified from {Path(result.record.source).name}: sleeve command to cycle-mean load flow",
                   fontsize=9)
    fig.tight_layout()
    return fig


def data_validation_figure(result: Any) -> Any:
    """Plot a record's operating points: the measured flow against the model, the held-out part marked."""
    import numpy as np

    parts = result.parts
    fig, axes = plt.subplots(len(parts), 1, figsize=(8, 3 * len(parts)), squeeze=False)
    for ax, p in zip(axes[:, 0], parts):
        v = p.validation
        t = np.asarray(v["t"])
        ax.plot(t, np.asarray(v["y"]) / LPM, "0.5", lw=0.6, label="measured (on the cycle grid)")
        ax.plot(t, np.asarray(v["y_model"]) / LPM, "C0", lw=1.0,
                label=f"model; held-out fit {v['fit_percent']:.1f} % (noise allows "
                      f"{v['noise_limited_fit_percent']:.1f} %)")
        ax.axvspan(t[v["split"]], t[-1], color="C2", alpha=0.08, label="held out")
        ax.set_ylabel("load flow [L/min]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
        ax.set_title(f"operating point at {p.command_mean / MM:.2f} mm", fontsize=9)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    return fig
