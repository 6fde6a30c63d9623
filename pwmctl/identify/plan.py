"""Planning the experiments a rig operator runs for identification (issue 16, item 3).

For each chosen operating point (a mean load flow), :func:`plan_experiments` finds the sleeve command that
delivers it on the switched plant, chooses an amplitude that keeps to the stroke and to the plant's linear range
(checked on the simulator: a step up and a step down of that amplitude must give gains within
:data:`LINEARITY_TOLERANCE` of each other, else the amplitude is halved), and writes three command histories,
each held cycle by cycle (a zero-order hold at the PWM cycle rate, as a sampled controller or sequencer applies
it):

* **steps**: up by the amplitude, back, down, back, each held ``step_seconds`` (the gain and the slow pole);
* **prbs**: a random binary sequence switching on a clock of ``prbs_clock_cycles`` cycles (broadband);
* **multisine**: a Schroeder-phased sum of sines on the harmonics of its period from the lowest to
  ``multisine_band_hz``, two periods (the first lets the transient die; the second is periodic), its peak the
  amplitude. Its spectrum is known exactly, so an empirical frequency response from it needs no window.

With each comes the response the simulator predicts (the cycle-mean load flow of the switched plant) and, for the
PRBS and the multisine, the band a record of it will identify through the turbine meter's noise. The files
are in the command format :mod:`pwmctl.rig.replay` reads (``pwmctl simulate --command`` replays them through the
sensor models, as the rig's logger would record them).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pwmctl.identify.empirical import predicted_error
from pwmctl.identify.experiments import BelowPrechargeError, IdentificationPoint, prbs, respond, settle_point
from pwmctl.params import LPM, MM, ParameterError, ValveParams

#: The largest relative difference between the up and the down step's gains at an accepted amplitude.
LINEARITY_TOLERANCE = 0.2
#: Halvings of the amplitude tried before the plan gives up on a point.
MAX_HALVINGS = 4
#: The most operating points one plan takes.
MAX_POINTS = 10
#: Each experiment is replayed on the switched plant after this long at the point's command [s] (the periodic
#: state, the reference against which its load line's ringing is judged).
RINGING_LEAD_S = 1.0
#: The Welch segment [s] the identifiable band is predicted for (0.1 Hz resolution).
IDENTIFICATION_SEGMENT_S = 10.0


def _tag(flow: float) -> str:
    """Name an operating point in the files' names: its flow to 0.001 L/min (``5lpm``, ``4.25lpm``)."""
    return f"{round(flow / LPM, 3):g}lpm"


@dataclass(frozen=True, eq=False)
class Experiment:
    """One planned experiment: a command held cycle by cycle and the switched plant's predicted response (SI).

    ``identifiable`` (PRBS and multisine): what a record of it will show through the turbine meter's noise
    (:func:`pwmctl.identify.empirical.predicted_error`): ``band_hz``, up to which the empirical response is
    within 1 dB at one standard deviation, and ``seconds_for_band``, the record that would reach the multisine's
    band so. ``ringing``: where the switched plant's load line rings on the experiment (see
    :func:`pwmctl.identify.calibration.load_line_ringing`): ``seconds``, ``largest_ripple_ratio``, ``windows_s``.
    """

    name: str
    kind: str
    period: float
    commands: np.ndarray
    predicted_flow: np.ndarray
    description: str
    identifiable: dict[str, float] | None = None
    ringing: dict[str, Any] | None = None

    @property
    def duration(self) -> float:
        """Length [s]."""
        return float(self.commands.size * self.period)

    def command_columns(self) -> dict[str, np.ndarray]:
        """Return the command file's columns: one row per change, and a last row that ends the run."""
        u = self.commands
        change = np.r_[0, np.nonzero(np.diff(u))[0] + 1]
        t = np.r_[change * self.period, u.size * self.period]
        return {"time_s": t, "sleeve_command_mm": np.r_[u[change], u[-1]] / MM}

    def predicted_columns(self) -> dict[str, np.ndarray]:
        """Return the predicted cycle means: each cycle's start, its command and its mean load flow."""
        t = np.arange(self.commands.size) * self.period
        return {"time_s": t, "sleeve_command_mm": self.commands / MM, "load_flow_predicted_lpm":
                self.predicted_flow / LPM}


@dataclass(frozen=True, eq=False)
class PointPlan:
    """The experiments at one operating point, and how its amplitude was chosen."""

    flow: float
    point: IdentificationPoint
    amplitude: float
    gains: tuple[float, float]
    asymmetry: float
    tried: list[dict[str, float]]
    experiments: list[Experiment] = field(default_factory=list)


@dataclass(frozen=True, eq=False)
class Plan:
    """All the points' experiments; :meth:`to_dict` is ``plan.json``."""

    points: list[PointPlan]
    settings: dict[str, Any]

    @staticmethod
    def flow_swing(pp: PointPlan) -> float:
        """Return the steady flow change the amplitude gives [m^3/s]: amplitude times the smaller step gain."""
        return pp.amplitude * min(abs(g) for g in pp.gains)

    def warning(self, pp: PointPlan) -> str | None:
        """Return why the flow swing is too small (below the meter's noise: long averaging needed), or None."""
        noise = self.settings["meter_noise_std_lpm"] * LPM
        swing = self.flow_swing(pp)
        if swing >= noise:
            return None
        return (f"the amplitude {pp.amplitude / MM:.3g} mm moves the flow by only {swing / LPM:.3g} L/min, below the "
                f"meter's noise ({noise / LPM:g} L/min std): the plant is not linear over more here, so the "
                "record needs long averaging, or choose another operating point")

    @staticmethod
    def ringing_warning(e: Experiment) -> str | None:
        """Return what the load line's ringing on ``e`` means for a record of it, or None where it does not ring."""
        if not e.ringing or not e.ringing["seconds"]:
            return None
        return (f"{e.name} rings the load line over {e.ringing['seconds']:.1f} s (its load-pressure ripple up to "
                f"{e.ringing['largest_ripple_ratio']:.0f}x the periodic state's, as a step sweeps the line's mode "
                "through the PWM frequency): calibration to a record of it (pwmctl calibrate --data) can stop short "
                "of the truth there; a smaller --amplitude-mm avoids it")

    def to_dict(self) -> dict[str, Any]:
        """Return the plan as plain data, display units."""
        out = []
        for pp in self.points:
            out.append({
                "load_flow_lpm": pp.flow / LPM, "sleeve_command_mm": pp.point.command / MM,
                "load_flow_settled_lpm": pp.point.load_flow / LPM,
                "load_pressure_bar": pp.point.load_pressure / 1e5,
                "amplitude_mm": pp.amplitude / MM,
                "step_gains_lpm_per_mm": [g * MM / LPM for g in pp.gains], "gain_asymmetry": pp.asymmetry,
                "amplitudes_tried": pp.tried,
                "flow_swing_lpm": self.flow_swing(pp) / LPM,
                "warning": self.warning(pp),
                "experiments": [{"name": e.name, "kind": e.kind, "file": f"{e.name}.csv",
                                 "predicted_file": f"{e.name}-predicted.csv", "duration_s": e.duration,
                                 "description": e.description,
                                 "command_range_mm": [float(e.commands.min() / MM), float(e.commands.max() / MM)],
                                 "predicted_flow_range_lpm": [float(e.predicted_flow.min() / LPM),
                                                              float(e.predicted_flow.max() / LPM)],
                                 **({} if e.identifiable is None else {
                                     "identifiable_band_hz": e.identifiable["band_hz"],
                                     "seconds_for_band": e.identifiable["seconds_for_band"],
                                     "band_asked_hz": self.settings["multisine_band_hz"]}),
                                 "load_line_ringing": e.ringing, "ringing_warning": self.ringing_warning(e)}
                                for e in pp.experiments]})
        return {"settings": self.settings, "points": out,
                "linearity_tolerance": LINEARITY_TOLERANCE,
                "note": "Each file holds the command cycle by cycle (time_s, sleeve_command_mm; the last row ends "
                        "the run). Replay one with `pwmctl simulate --preset ... --command FILE` to see what the "
                        "rig's sensors would log."}


def command_for_flow(params: ValveParams, flow: float, *, tol: float = 0.005) -> IdentificationPoint:
    """Return the settled point whose mean load flow is ``flow`` [m^3/s], by bisection on the sleeve command.

    The valve's flow falls as the sleeve rises. Raises ParameterError where the flow is beyond what the
    stroke delivers.
    """
    if not (math.isfinite(flow) and flow > 0):
        raise ParameterError(f"load flow {flow / LPM:g} L/min: must be > 0")
    lo, hi = 0.0, params.full_stroke

    def at(x: float) -> IdentificationPoint | None:
        try:
            return settle_point(params, x, settle=8.0)  # five of the accumulator's slow time constants
        except BelowPrechargeError:
            return None  # too little flow for the accumulator: treat as below any target

    top, bottom = at(lo), at(hi)
    q_top = top.load_flow if top else 0.0
    q_bottom = bottom.load_flow if bottom else 0.0
    if not q_bottom <= flow <= q_top:
        raise ParameterError(f"load flow {flow / LPM:g} L/min: this plant delivers {q_bottom / LPM:.3g} to "
                             f"{q_top / LPM:.3g} L/min over its stroke")
    best = top
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        pt = at(mid)
        q = pt.load_flow if pt else 0.0
        if pt is not None and (best is None or abs(q - flow) < abs(best.load_flow - flow)):
            best = pt
        if pt is not None and abs(q - flow) <= tol * flow:
            return pt
        lo, hi = (mid, hi) if q > flow else (lo, mid)
    if best is None or abs(best.load_flow - flow) > 0.05 * flow:
        raise ParameterError(f"load flow {flow / LPM:g} L/min: no sleeve command settles within 5 % of it")
    return best


def _step_gains(point: IdentificationPoint, amplitude: float, seconds: float) -> tuple[float, float]:
    """Gains [(m^3/s)/m] of a step up and a step down by ``amplitude`` from the point, on the switched plant."""
    n = max(2, round(seconds / point.period))
    tail = max(1, round(min(1.0, seconds / 3) / point.period))
    # Against the point held over the same time, not its settled mean: the accumulator's slow pole still drifts
    # a few hundredths of a L/min after the settle, which is most of a small step's response.
    baseline = respond(point, np.full(n, point.command))[-tail:].mean()
    gains = []
    for sign in (1.0, -1.0):
        y = respond(point, np.full(n, point.command + sign * amplitude))
        gains.append(float((y[-tail:].mean() - baseline) / (sign * amplitude)))
    return gains[0], gains[1]


def _ringing(point: IdentificationPoint, commands: np.ndarray, period: float) -> dict[str, Any]:
    """Return where the switched plant's load line rings on ``commands`` (held cycle by cycle).

    They are replayed after :data:`RINGING_LEAD_S` at the point's command (see
    :func:`pwmctl.identify.calibration.load_line_ringing`).
    """
    from pwmctl.identify.calibration import RINGING_FACTOR, load_line_ringing
    from pwmctl.rig.replay import CommandHistory, replay_commands
    from pwmctl.rig.sensors import FlowSensorParams, PressureSensorParams

    change = np.r_[0, np.nonzero(np.diff(commands))[0] + 1]
    time = np.r_[0.0, RINGING_LEAD_S + change * period, RINGING_LEAD_S + commands.size * period]
    history = CommandHistory(source="plan", time=time, sleeve_command=np.r_[point.command, commands[change],
                                                                             commands[-1]])
    run = replay_commands(point.params, history, flow_sensor=FlowSensorParams(sample_rate=1000.0, noise_std=0.0,
                                                                             quantization=0.0),
                          pressure_sensor=PressureSensorParams(sample_rate=1.0))
    windows, ratio = load_line_ringing(run.true["time_s"] - RINGING_LEAD_S, run.true["load_pressure_bar"])
    return {"seconds": float(sum(b - a for a, b in windows)), "largest_ripple_ratio": ratio,
            "windows_s": [list(w) for w in windows], "factor": RINGING_FACTOR}


def schroeder_multisine(n: int, harmonics: Sequence[int]) -> np.ndarray:
    """Return one period (``n`` samples) of a Schroeder-phased multisine on ``harmonics``, scaled to peak 1."""
    k = np.asarray(harmonics, dtype=float)
    m = k.size
    phases = -np.pi * np.arange(1, m + 1) * np.arange(m) / m  # Schroeder (1970): low crest factor, flat spectrum
    t = np.arange(n) / n
    x = np.sum(np.cos(2 * np.pi * np.outer(k, t) + phases[:, None]), axis=0)
    return x / np.max(np.abs(x))


def plan_experiments(params: ValveParams, flows: Sequence[float], *, amplitude: float = 0.25 * MM,
                     step_seconds: float = 5.0, prbs_seconds: float = 40.0, prbs_clock_cycles: int = 30,
                     multisine_period_s: float = 20.0, multisine_band_hz: float = 10.0, seed: int = 3,
                     meter_noise_std: float = 0.1 * LPM,
                     progress: Callable[[int, int], None] | None = None) -> Plan:
    """Plan the steps, the PRBS and the multisine at each load flow of ``flows`` [m^3/s] (see the module).

    ``meter_noise_std`` [m^3/s] is the turbine meter's noise, against which each point's flow swing is judged.

    Raises
    ------
    ParameterError
        For a flow the plant cannot deliver, settings outside their ranges, or a point where no amplitude down to
        1/16 of the one asked for passes the linearity check.

    """
    if params.load is None or params.sleeve is None:
        raise ParameterError("experiment planning needs the full plant (a sleeve and a load line: omara-rig)")
    if not 1 <= len(flows) <= MAX_POINTS:
        raise ParameterError(f"flows: give 1 to {MAX_POINTS} operating points ({len(flows)} given)")
    tags = [_tag(f) for f in flows]
    if len(set(tags)) != len(tags):
        raise ParameterError(f"flows = {[f / LPM for f in flows]!r} L/min: give each operating point once")
    T = params.cycle_period
    nyquist = 0.5 / T
    # (name, value, low, high, low end open): the command line's flags take the same ranges.
    checks = (("amplitude_mm", amplitude / MM, 0.0, 5.0, True), ("step_seconds", step_seconds, 1.0, 60.0, False),
              ("prbs_seconds", prbs_seconds, 5.0, 600.0, False), ("prbs_clock_cycles", prbs_clock_cycles, 1, 600,
                                                                   False),
              ("multisine_period_s", multisine_period_s, 2.0, 300.0, False),
              ("multisine_band_hz", multisine_band_hz, 0.0, nyquist, True))
    for name, value, lo, hi, low_open in checks:
        inside = isinstance(value, (int, float)) and math.isfinite(value) and value <= hi and (
            value > lo if low_open else value >= lo)
        if not inside:
            shown = f"{value:g}" if isinstance(value, (int, float)) else repr(value)
            raise ParameterError(f"{name} = {shown}: must be in {'(' if low_open else '['}{lo:g}, {hi:g}]")
    n_period = round(multisine_period_s / T)
    harmonics = [k for k in range(1, n_period // 2) if k / (n_period * T) <= multisine_band_hz]
    if len(harmonics) < 3:
        raise ParameterError(f"multisine_band_hz = {multisine_band_hz:g}: fewer than 3 harmonics of the "
                             f"{multisine_period_s:g} s period below it")
    settings = {"amplitude_mm": amplitude / MM, "step_seconds": step_seconds, "prbs_seconds": prbs_seconds,
                "prbs_clock_cycles": prbs_clock_cycles, "multisine_period_s": n_period * T,
                "multisine_band_hz": multisine_band_hz, "multisine_harmonics": len(harmonics),
                "cycle_period_s": T, "seed": seed, "meter_noise_std_lpm": meter_noise_std / LPM}
    points = []
    for i, flow in enumerate(flows):
        if progress:
            progress(i, len(flows))
        # The predictions start from the command settled 20 s: the accumulator's slow pole still drifts a little
        # after the bisection's 8 s.
        point = settle_point(params, command_for_flow(params, flow).command, settle=20.0)
        x0 = point.command
        a = min(amplitude, x0, params.full_stroke - x0)
        tried = []
        for _ in range(MAX_HALVINGS + 1):
            if a <= 0:
                break
            g_up, g_down = _step_gains(point, a, step_seconds)
            asym = abs(g_up - g_down) / max(abs(0.5 * (g_up + g_down)), 1e-300)
            tried.append({"amplitude_mm": a / MM, "gain_up_lpm_per_mm": g_up * MM / LPM,
                          "gain_down_lpm_per_mm": g_down * MM / LPM, "asymmetry": asym})
            if asym <= LINEARITY_TOLERANCE:
                break
            a *= 0.5
        else:
            smallest = tried[-1]["amplitude_mm"]
            raise ParameterError(f"load flow {flow / LPM:g} L/min: no amplitude down to {smallest:.3g} mm keeps the "
                                 f"up and down steps' gains within {100 * LINEARITY_TOLERANCE:g} % (the plant is "
                                 "not linear there; choose another point)")
        if not tried or tried[-1]["asymmetry"] > LINEARITY_TOLERANCE:
            raise ParameterError(f"load flow {flow / LPM:g} L/min: the command {x0 / MM:.3g} mm sits at the stroke's "
                                 "end, so no amplitude fits")
        pp = PointPlan(flow=flow, point=point, amplitude=a, gains=(g_up, g_down), asymmetry=asym, tried=tried)
        tag = tags[i]
        n_step = round(step_seconds / T)
        lead = round(1.0 / T)
        u_steps = x0 + a * np.r_[np.zeros(lead), np.ones(n_step), np.zeros(n_step), -np.ones(n_step),
                                 np.zeros(n_step)]
        n_prbs = round(prbs_seconds / T)
        u_prbs = x0 + a * np.r_[np.zeros(lead), prbs(n_prbs, prbs_clock_cycles, seed=seed + i)]
        u_multi = x0 + a * np.tile(schroeder_multisine(n_period, harmonics), 2)
        for kind, u, text in (
                ("steps", u_steps, f"+-{a / MM:.3g} mm steps from {x0 / MM:.4g} mm, {step_seconds:g} s each"),
                ("prbs", u_prbs, f"PRBS +-{a / MM:.3g} mm, clock {prbs_clock_cycles} cycles "
                                 f"({prbs_clock_cycles * T:.3g} s), {prbs_seconds:g} s, seed {seed + i}"),
                ("multisine", u_multi, f"Schroeder multisine, peak {a / MM:.3g} mm, {len(harmonics)} harmonics "
                                       f"of {n_period * T:.4g} s up to {multisine_band_hz:g} Hz, two periods")):
            y = respond(point, u)
            known = None
            if kind != "steps":
                # a multisine is estimated over whole periods (its harmonics each in one bin), a PRBS in segments
                segment = n_period * T if kind == "multisine" else IDENTIFICATION_SEGMENT_S
                e = predicted_error(u, y, T, meter_noise_std, segment_s=segment, band_hz=multisine_band_hz)
                known = {"band_hz": e["band_hz"], "seconds_for_band": e["seconds_for_band"]}
            pp.experiments.append(Experiment(name=f"{kind}-{tag}", kind=kind, period=T, commands=u,
                                             predicted_flow=y, description=text, identifiable=known,
                                             ringing=_ringing(point, u, T)))
        points.append(pp)
    if progress:
        progress(len(flows), len(flows))
    return Plan(points=points, settings=settings)


def plan_writers(plan: Plan) -> dict[str, Callable[[str], None]]:
    """Return ``{file name: writer}`` for the plan's outputs (for :func:`pwmctl.output.write_outputs`)."""
    from pwmctl.output import write_columns_csv, write_json

    writers: dict[str, Callable[[str], None]] = {}
    for pp in plan.points:
        for e in pp.experiments:
            writers[f"{e.name}.csv"] = (lambda ex: lambda p: write_columns_csv(p, ex.command_columns(), exact=True))(e)
            writers[f"{e.name}-predicted.csv"] = (
                lambda ex: lambda p: write_columns_csv(p, ex.predicted_columns(), exact=True))(e)

    writers["plan.json"] = lambda path: write_json(path, plan.to_dict())
    return writers

