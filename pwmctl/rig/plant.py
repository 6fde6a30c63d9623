"""Python side of the full plant (:mod:`pwmctl.rig.kernel`): constants, state, runs with held inputs.

A run is a sequence of intervals over which the sleeve command and the shaft speeds are held; that is how a
sampled controller drives the plant, and how a speed step enters as a disturbance.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pwmctl.params import BAR, LPM, ParameterError, ValveParams
from pwmctl.rig import kernel, line
from pwmctl.threads import single_threaded_blas
from pwmctl.valve import integrator


def plant_constants(params: ValveParams, *, valve_speed: float | None = None,
                    pump_speed: float | None = None) -> np.ndarray:
    """Return the constants vector of :func:`pwmctl.rig.kernel.integrate_full` (SI)."""
    g, c, o = params.geometry, params.circuit, params.operating
    k = np.zeros(kernel.N_CONST)
    k[kernel.TRAVEL] = g.porting_travel_per_cycle
    k[kernel.DIAMOND] = g.diamond_side
    k[kernel.CYCLES_PER_REV] = g.cycles_per_revolution
    k[kernel.ORIFICE_GAIN] = c.discharge_coefficient * math.sqrt(2.0 / c.oil_density)
    k[kernel.INV_C] = 1.0 / c.compliance
    k[kernel.CHECK_G] = 1.0 / c.check_valve_resistance
    k[kernel.LOAD_P] = o.load_pressure
    drive = params.drive
    if drive is None:
        k[kernel.PUMP_FLOW] = c.pump_flow
        k[kernel.VALVE_SPEED] = o.shaft_speed if valve_speed is None else valve_speed
    else:
        n_pump = drive.pump_speed if pump_speed is None else pump_speed
        k[kernel.PUMP_FLOW] = drive.displacement * n_pump
        k[kernel.LEAK] = drive.leakage_coefficient
        if drive.valve_on_pump_shaft:
            k[kernel.VALVE_SPEED] = n_pump
        else:
            k[kernel.VALVE_SPEED] = o.shaft_speed if valve_speed is None else valve_speed
    s = params.sleeve
    k[kernel.X_MAX] = 0.5 * g.porting_travel_per_cycle
    if s is not None:
        w = 2.0 * math.pi * s.servo_frequency
        k[kernel.HAS_SLEEVE] = 1.0
        k[kernel.MASS] = s.mass
        k[kernel.DAMPING] = s.viscous_damping
        k[kernel.KP] = s.mass * w * w
        k[kernel.KD] = 2.0 * s.servo_damping * w * s.mass - s.viscous_damping
        k[kernel.FORCE_MAX] = s.force_limit
        k[kernel.K_STOP] = s.stop_stiffness
        k[kernel.C_STOP] = s.stop_damping
    load = params.load
    if load is not None:
        k[kernel.HAS_LOAD] = 1.0
        k[kernel.ACC_V0] = load.accumulator_volume
        k[kernel.ACC_P0] = load.precharge_pressure
        k[kernel.ACC_N] = load.polytropic_exponent
        k[kernel.C_LINE] = load.line_volume / c.bulk_modulus
        k[kernel.INERTANCE] = load.line_inertance(c.oil_density)
        k[kernel.NEEDLE_GAIN] = load.needle_discharge_coefficient * load.needle_valve_area * math.sqrt(
            2.0 / c.oil_density)
        if load.end_accumulator_volume > 0.0:
            k[kernel.HAS_END] = 1.0
            k[kernel.END_V0] = load.end_accumulator_volume
            k[kernel.END_P0] = load.end_precharge_pressure
            k[kernel.C_END] = load.end_volume / c.bulk_modulus
        if not load.lossless:
            _loss_constants(k, load, c.oil_density, c.bulk_modulus)
    return k


def _loss_constants(k: np.ndarray, load: Any, density: float, bulk_modulus: float) -> None:
    """Fill the kernel's loss constants (issue 19) from the line's and the ports' geometry and the oil."""
    mu = line.dynamic_viscosity(density, load.oil_viscosity)
    d = load.line_diameter
    k[kernel.HAS_LOSSES] = 1.0
    if load.line_friction >= 1:
        k[kernel.LINE_R] = line.laminar_resistance(mu, load.line_length, d)  # Hagen-Poiseuille
        k[kernel.LINE_RE_PER_FLOW] = float(line.reynolds_number(1.0, d, load.oil_viscosity))  # Re per unit flow
    if load.line_friction == 2:
        k[kernel.UNSTEADY] = 1.0
        rates = line.weighting_rates(load.oil_viscosity, d, line.TRIKHA_TERMS)
        for i, ((m, _), a) in enumerate(zip(line.TRIKHA_TERMS, rates, strict=True)):
            k[kernel.Y_M1 + i] = m
            k[kernel.Y_A1 + i] = a
    k[kernel.N_SEGMENTS] = load.line_segments
    if load.line_segments > 1:
        k[kernel.C_NODE_A] = load.check_valve_node_volume / bulk_modulus
    if load.line_segments > 1 or load.accumulator_ports:  # the load side as a chain (else the lossless stage)
        k[kernel.CHAIN] = 1.0
    if not load.accumulator_ports:  # friction alone runs the lossless line's stage, its momentum with the losses
        return
    k[kernel.HAS_PORTS] = 1.0
    ports = ((kernel.PORT_R_A, kernel.PORT_KT_A, kernel.PORT_I_A, kernel.C_PORT_A, load.accumulator_port_diameter,
              load.accumulator_port_length),
             (kernel.PORT_R_B, kernel.PORT_KT_B, kernel.PORT_I_B, kernel.C_PORT_B, load.end_accumulator_port_diameter,
              load.end_accumulator_port_length))
    for i_r, i_kt, i_i, i_c, dp, lp in ports:
        area = math.pi * dp**2 / 4.0
        k[i_c] = area * lp / bulk_modulus  # the port's oil: the gas node's only compliance below the precharge
        k[i_r] = line.laminar_resistance(mu, lp, dp)
        k[i_kt] = load.port_loss_coefficient * density / (2.0 * area**2)
        k[i_i] = line.line_inertance(density, lp, dp)


def initial_state(params: ValveParams, *, pump_pressure: float = 0.0) -> np.ndarray:
    """Start of a run: the sleeve at rest at its commanded position, the load line in steady flow at PL."""
    k = plant_constants(params)
    st = np.zeros(kernel.N_STATE)
    st[kernel.S_P] = pump_pressure
    st[kernel.S_X] = params.sleeve_position
    st[kernel.S_MODE] = -1.0  # chosen from the pressures by the kernel
    st[kernel.S_PA] = params.operating.load_pressure
    if params.load is not None:
        pl = params.operating.load_pressure
        st[kernel.S_VA] = kernel.node_volume(pl, k)
        st[kernel.S_Q] = k[kernel.NEEDLE_GAIN] * math.sqrt(pl)
        st[kernel.S_PB] = pl
        st[kernel.S_VB] = kernel.end_volume_compliance(pl, k)[0] if k[kernel.HAS_END] else 0.0
        if k[kernel.CHAIN]:
            _chain_initial_state(st, k, pl)
        elif k[kernel.HAS_LOSSES]:  # friction alone: the check valve's node holds the line's drop more
            st[kernel.S_PA] = pl + float(kernel.line_drop(st[kernel.S_Q], k)[0])
            st[kernel.S_VA] = kernel.node_volume(st[kernel.S_PA], k)
    return st


def _chain_initial_state(st: np.ndarray, k: np.ndarray, pl: float) -> None:
    """Set a chained load side (ports, segments) in steady flow with the load at ``pl``: each segment's drop."""
    nseg = int(k[kernel.N_SEGMENTS])
    q = st[kernel.S_Q]
    drop = float(kernel.line_drop(q, k)[0]) / nseg  # each segment's
    half = 0.0 if nseg == 1 else k[kernel.C_LINE] / (2.0 * nseg)
    c_a = k[kernel.C_LINE] if nseg == 1 else k[kernel.C_NODE_A] + half
    ports = bool(k[kernel.HAS_PORTS])
    pa = pl + nseg * drop
    st[kernel.S_PA] = pa
    if ports:
        st[kernel.S_PGA] = pa
        st[kernel.S_VGA] = kernel.gas_node(pa, k[kernel.ACC_V0], k[kernel.ACC_P0], k[kernel.ACC_N],
                                           k[kernel.C_PORT_A])[0]
        st[kernel.S_VA] = c_a * pa + st[kernel.S_VGA]
    else:
        st[kernel.S_VA] = kernel.gas_node(pa, k[kernel.ACC_V0], k[kernel.ACC_P0], k[kernel.ACC_N], c_a)[0]
    inner = 0.0
    for j in range(1, nseg):
        st[kernel.S_QSEG + j - 1] = q
        st[kernel.S_VSEG + j - 1] = k[kernel.C_LINE] / nseg * (pl + (nseg - j) * drop)
        inner += st[kernel.S_VSEG + j - 1]
    if k[kernel.HAS_END]:
        st[kernel.S_PB] = pl
        if ports:
            st[kernel.S_PGB] = pl
            st[kernel.S_VGB] = kernel.gas_node(pl, k[kernel.END_V0], k[kernel.END_P0], k[kernel.ACC_N],
                                               k[kernel.C_PORT_B])[0]
            st[kernel.S_VB] = (k[kernel.C_END] + half) * pl + st[kernel.S_VGB] + inner
        else:
            st[kernel.S_VB] = kernel.gas_node(pl, k[kernel.END_V0], k[kernel.END_P0], k[kernel.ACC_N],
                                              k[kernel.C_END] + half)[0] + inner


@dataclass(frozen=True)
class Hold:
    """One interval of a run: until ``until`` [s] the sleeve command and speeds are held (None: as preset)."""

    until: float
    sleeve_position: float | None = None
    valve_speed: float | None = None
    pump_speed: float | None = None


@dataclass(frozen=True)
class FullTrajectory:
    """A run of the full plant: step-end samples (SI) and per-cycle statistics."""

    records: np.ndarray
    cycle_table: np.ndarray
    params: ValveParams
    final_state: np.ndarray

    @property
    def t(self) -> np.ndarray:
        """Sample times [s]."""
        return self.records[:, kernel.R_T]

    def column(self, index: int) -> np.ndarray:
        """One recorded column (see ``fullplant.R_*``)."""
        return self.records[:, index]

    @functools.cached_property
    def cycles(self) -> np.ndarray:
        """Statistics rows merged by cycle index (fragments of one cycle from several holds add up)."""
        table = self.cycle_table
        if table.size == 0:
            return table
        out: list[np.ndarray] = []
        for row in table:
            if out and out[-1][kernel.F_CYCLE] == row[kernel.F_CYCLE]:
                merged = out[-1]
                for col in range(kernel.N_FULL_STATS):
                    if col in (kernel.F_P_START, kernel.F_VA_START, kernel.F_VB_START, kernel.F_CYCLE):
                        continue
                    if col in (kernel.F_P_END, kernel.F_VA_END, kernel.F_VB_END):
                        merged[col] = row[col]
                    elif col in (kernel.F_P_MAX, kernel.F_PA_MAX, kernel.F_Q_MAX):
                        merged[col] = max(merged[col], row[col])
                    elif col in (kernel.F_P_MIN, kernel.F_PA_MIN, kernel.F_Q_MIN):
                        merged[col] = min(merged[col], row[col])
                    else:
                        merged[col] += row[col]
            else:
                out.append(row.copy())
        return np.array(out)

    def volume_balance_error(self) -> float:
        """(int Qpump - int Qleak - int Qvalve - C dP - dV_A - dV_B - int Qload) / int Qpump over the run."""
        tab = self.cycle_table
        pumped = tab[:, kernel.F_PUMP_VOLUME].sum()
        out = tab[:, kernel.F_LEAK_VOLUME].sum() + tab[:, kernel.F_VALVE_VOLUME].sum()
        c = self.params.circuit.compliance
        stored = c * (self.final_state[kernel.S_P] - self.records[0, kernel.R_P])
        if self.params.load is not None:
            stored += self.final_state[kernel.S_VA] - tab[0, kernel.F_VA_START]
            stored += self.final_state[kernel.S_VB] - tab[0, kernel.F_VB_START]
            out += tab[:, kernel.F_LOAD_VOLUME].sum()
        else:
            out += tab[:, kernel.F_CHECK_VOLUME].sum()
        return float((pumped - out - stored) / pumped)

    def summary(self, *, window: float | None = None) -> dict[str, Any]:
        """Means over the last ``window`` seconds (default: the complete cycles after the first), display units.

        ``load_flow_ripple_lpm`` is the peak-to-peak load flow in that window.
        """
        t = self.t
        cyc = self.cycles
        period = cyc[:, kernel.F_DURATION].max()
        if window is None:
            complete = np.nonzero(cyc[:, kernel.F_DURATION] >= period * (1 - 1e-9))[0]
            chosen = complete[1:] if complete.size >= 2 else (complete if complete.size else np.arange(len(cyc)))
        else:
            ends = np.cumsum(cyc[:, kernel.F_DURATION]) + t[0]
            chosen = np.nonzero(ends > t[-1] - window + 1e-9 * window)[0]
        sel = cyc[chosen]
        dur = sel[:, kernel.F_DURATION].sum()
        start = t[-1] - dur
        in_window = t >= start - 1e-12
        q = self.column(kernel.R_Q)[in_window]
        pump_energy = sel[:, kernel.F_PUMP_ENERGY].sum()
        return {
            "duration_s": float(t[-1] - t[0]),
            "averaged_over_s": float(dur),
            "averaged_from_s": float(start),
            "averaged_to_s": float(t[-1]),
            "mean_load_flow_lpm": float(sel[:, kernel.F_LOAD_VOLUME].sum() / dur / LPM),
            "load_flow_ripple_lpm": float((q.max() - q.min()) / LPM),
            "mean_load_pressure_bar": float(sel[:, kernel.F_INT_PLOAD].sum() / dur / BAR),
            "mean_check_valve_outlet_pressure_bar": float(sel[:, kernel.F_INT_PA].sum() / dur / BAR),
            "mean_pump_pressure_bar": float(sel[:, kernel.F_INT_P].sum() / dur / BAR),
            "mean_valve_flow_lpm": float(sel[:, kernel.F_VALVE_VOLUME].sum() / dur / LPM),
            "pump_flow_lpm": float(sel[:, kernel.F_PUMP_VOLUME].sum() / dur / LPM),
            "load_flow_ratio": float(sel[:, kernel.F_LOAD_VOLUME].sum() / sel[:, kernel.F_PUMP_VOLUME].sum()),
            "efficiency": float(sel[:, kernel.F_LOAD_ENERGY].sum() / pump_energy) if pump_energy > 0 else 0.0,
            "mean_sleeve_position_mm": float(sel[:, kernel.F_INT_X].sum() / dur * 1e3),
            "valve_dissipation_w": float(sel[:, kernel.F_VALVE_ENERGY].sum() / dur),
            "check_valve_dissipation_w": float(sel[:, kernel.F_CHECK_ENERGY].sum() / dur),
            "volume_balance_error": self.volume_balance_error(),
            "steps": int(self.cycle_table[:, kernel.F_STEPS].sum()),
        }

    def plot(self, fig: Any = None, *, window: float | None = None) -> Any:
        """Plot the run; the title gives :meth:`summary` over the same ``window`` and names it.

        See :func:`pwmctl.reports.figures.full_trajectory_figure`.
        """
        from pwmctl.reports.figures import full_trajectory_figure

        return full_trajectory_figure(self, fig, window=window)

    def columns(self) -> dict[str, np.ndarray]:
        """Return the time series in display units, keyed by CSV column name."""
        r = self.records
        return {
            "t_s": r[:, kernel.R_T],
            "porting_area_mm2": r[:, kernel.R_AREA] * 1e6,
            "pump_pressure_bar": r[:, kernel.R_P] / BAR,
            "valve_flow_lpm": r[:, kernel.R_QV] / LPM,
            "check_valve_flow_lpm": r[:, kernel.R_QC] / LPM,
            "load_flow_lpm": r[:, kernel.R_Q] / LPM,
            "load_pressure_bar": r[:, kernel.R_PLOAD] / BAR,
            "check_valve_outlet_pressure_bar": r[:, kernel.R_PA] / BAR,
            "sleeve_position_mm": r[:, kernel.R_X] * 1e3,
        }

    def write_csv(self, path: str | Path) -> None:
        """Write :meth:`columns` as CSV."""
        from pwmctl.output import write_columns_csv

        write_columns_csv(path, self.columns())


def run_full(params: ValveParams, holds: Sequence[Hold], *, initial_pressure: float = 0.0,
             options: Any = None, state: np.ndarray | None = None, record: bool = True) -> FullTrajectory:
    """Run the full plant through consecutive holds from t = 0 (or from ``state``).

    Parameters
    ----------
    params
        Plant; its extensions that are None behave as in the thesis (ideal sleeve, constant load pressure,
        constant pump flow).
    holds
        Intervals, in increasing ``until``; each holds a sleeve position command [m] and shaft speeds [rad/s].
    initial_pressure
        Pump pressure at t = 0 [Pa].
    options
        :class:`pwmctl.valve.simulate.SolverOptions`.
    state
        Start from this state instead of :func:`initial_state`.
    record
        Keep step-end samples.

    """
    from pwmctl.valve.simulate import _STATUS_TEXT, SimulationError, SolverOptions

    options = options or SolverOptions()
    st = initial_state(params, pump_pressure=initial_pressure) if state is None else state.copy()
    x_max = 0.5 * params.geometry.porting_travel_per_cycle
    t0 = 0.0
    tables, recs = [], []
    for i, hold in enumerate(holds):
        if not (math.isfinite(hold.until) and hold.until > t0):
            raise ParameterError(f"holds[{i}].until = {hold.until!r} s must be after {t0:g} s")
        if hold.pump_speed is not None and params.drive is None:
            raise ParameterError(f"holds[{i}].pump_speed needs a pump drive (drive.*); this plant has a constant "
                                 "pump flow")
        for name in ("valve_speed", "pump_speed"):
            speed = getattr(hold, name)
            if speed is not None and not (math.isfinite(speed) and speed > 0):
                raise ParameterError(f"holds[{i}].{name} = {speed!r} rad/s must be a finite number > 0")
        xc = params.sleeve_position if hold.sleeve_position is None else hold.sleeve_position
        if not math.isfinite(xc):
            raise ParameterError(f"holds[{i}].sleeve_position = {xc!r} is not finite")
        xc = min(max(xc, 0.0), x_max)  # the actuator's command saturation
        if params.sleeve is None:
            st[kernel.S_X] = xc  # an ideal sleeve follows its command at once
        k = plant_constants(params, valve_speed=hold.valve_speed, pump_speed=hold.pump_speed)
        cycles = (hold.until - t0) * k[kernel.VALVE_SPEED] * k[kernel.CYCLES_PER_REV] / (2 * math.pi)
        capacity = int(400 * (cycles + 2)) if record else 0
        while True:
            status, end, table, rec, n = kernel.integrate_full(st, t0, hold.until, xc, k, options.rtol, options.atol,
                                                           capacity, options.max_steps)
            if status != integrator.RECORD_FULL:
                break
            capacity *= 2
        if status != integrator.OK:
            raise SimulationError(f"{_STATUS_TEXT[status]} (hold {i}, t = {t0:g} to {hold.until:g} s)")
        tables.append(table)
        if record:
            recs.append(rec[:n] if not recs else rec[1:n])
        st = end
        t0 = hold.until
    records = np.concatenate(recs) if record else np.empty((0, kernel.N_REC))
    return FullTrajectory(records=records, cycle_table=np.concatenate(tables), params=params, final_state=st)


def hydraulic_natural_frequency(params: ValveParams, load_pressure: float | None = None) -> float:
    """Natural frequency [Hz] of the load line's fluid inertance on its compliances, at a load pressure.

    1/(2*pi*sqrt(I*C_A)) with the needle valve at the line's end; with an accumulator there too, the pi filter's
    sqrt((1/C_A + 1/C_B)/I)/(2*pi). This is the hydraulic natural frequency that §2.4 trades against
    smoothing: a larger accumulator lowers it.
    """
    if params.load is None:
        raise ParameterError("hydraulic natural frequency needs a load line (the omara-rig preset has one)")
    k = plant_constants(params)
    pl = params.operating.load_pressure if load_pressure is None else load_pressure
    stiffness = 1.0 / kernel.node_compliance(pl, k)
    if k[kernel.HAS_END]:
        stiffness += 1.0 / kernel.end_volume_compliance(pl, k)[1]
    return math.sqrt(stiffness / k[kernel.INERTANCE]) / (2.0 * math.pi)


def with_group(params: ValveParams, group: str, **changes: float) -> ValveParams:
    """Return ``params`` with fields of one extension group replaced (SI names)."""
    return dataclasses.replace(params, **{group: dataclasses.replace(getattr(params, group), **changes)})




def simulate_full(params: ValveParams, duration: float, *, initial_pressure: float = 0.0,
                  options: Any = None, periodic_start: bool = False,
                  time_limit: float | None = None) -> FullTrajectory:
    """Run the full plant for ``duration`` seconds at the preset's sleeve command and speeds.

    Parameters
    ----------
    params
        Plant and operating point; ``operating.load_pressure`` is the initial load pressure when the plant has
        a load line.
    duration
        Simulated time [s].
    initial_pressure
        Pump pressure at t = 0 [Pa].
    options
        Solver tolerances.
    periodic_start
        Start from the plant's periodic steady state at its preset command (:func:`periodic_full`) rather than
        from rest; ``initial_pressure`` must then be 0.
    time_limit
        Seconds the periodic search may take (:func:`periodic_full`); None: no limit.

    """
    from pwmctl.valve.simulate import check_run

    check_run(params, duration, initial_pressure)
    state = None
    if periodic_start:
        if initial_pressure:
            raise ParameterError(f"initial_pressure = {initial_pressure!r} Pa: a periodic start takes its own state")
        state = periodic_full(params, with_state=True, time_limit=time_limit)["state"]
    return run_full(params, [Hold(until=float(duration))], initial_pressure=initial_pressure, options=options,
                    state=state)


def delivered_flow(params: ValveParams, sleeve_position: float, load_pressure: float, options: Any = None) -> float:
    """Mean flow the valve delivers [m^3/s] at a sleeve position and a constant load pressure.

    This is Eq. 3.22 averaged over a cycle: the thesis model's periodic steady state, with the plant's pump flow
    (its drive's, if it has one) and the valve shaft's speed.
    """
    from pwmctl.params import OperatingPoint
    from pwmctl.valve.simulate import periodic_steady_state

    k = plant_constants(params)
    operating = OperatingPoint(sleeve_factor=2 * sleeve_position / params.geometry.diamond_diagonal,
                               load_pressure=load_pressure, shaft_speed=k[kernel.VALVE_SPEED])
    thesis = ValveParams(geometry=params.geometry, circuit=dataclasses.replace(params.circuit,
                         pump_flow=k[kernel.PUMP_FLOW]), operating=operating)
    return periodic_steady_state(thesis, options).mean_load_flow


def describe_plant(params: ValveParams) -> str:
    """Describe the plant's operating parameters in display units, for messages: sleeve, speeds, flow, needle."""
    k = plant_constants(params)
    parts = [f"sleeve {params.sleeve_position * 1e3:.4g} mm (X = {params.operating.sleeve_factor:.4g})",
             f"pump flow {k[kernel.PUMP_FLOW] / LPM:.4g} L/min",
             f"valve shaft {k[kernel.VALVE_SPEED] * 60 / (2 * math.pi):.4g} rpm"]
    if params.load is not None:
        parts.append(f"needle {params.load.needle_valve_area * 1e6:.4g} mm^2")
    return ", ".join(parts)


def steady_load_pressure(params: ValveParams) -> float:
    """Load pressure [Pa] at which the valve's mean delivered flow equals the needle valve's flow.

    The delivered flow is the thesis model's periodic QL at a constant load pressure, with the plant's pump flow
    and sleeve position; an accumulator keeps the real load pressure within a small ripple of it. Found with
    Brent's method on [1 bar, the pressure at which the needle would pass the whole pump flow].
    """
    from scipy.optimize import brentq

    if params.load is None:
        raise ParameterError("a steady load pressure needs a load line (the omara-rig preset has one)")
    k = plant_constants(params)
    qp = k[kernel.PUMP_FLOW]

    top = (qp / k[kernel.NEEDLE_GAIN]) ** 2
    low = 1.0 * BAR

    def mismatch(pl: float) -> float:
        from pwmctl.valve.simulate import SimulationError

        try:
            return delivered_flow(params, params.sleeve_position, pl) - k[kernel.NEEDLE_GAIN] * math.sqrt(pl)
        except SimulationError as exc:
            # The trial pressure is the search's, not the plant's: name the plant, and the trial as a trial.
            reason = str(exc).split(" (operating point")[0]
            raise SimulationError(
                f"no steady load pressure for this plant ({describe_plant(params)}): the thesis model's periodic "
                f"cycle failed at the search's trial load pressure {pl / BAR:.4g} bar (the search spans 1 bar to "
                f"{top / BAR:.4g} bar, where the needle would pass the whole pump flow): {reason}") from None
    if top <= low or mismatch(low) < 0.0 or mismatch(top) > 0.0:
        raise ParameterError(
            f"load.needle_valve_area_mm2 = {params.load.needle_valve_area * 1e6:g}: no load pressure between "
            f"1 bar and {max(top, low) / BAR:.3g} bar balances the valve's delivered flow with the needle's; "
            "give a smaller opening")
    return float(brentq(mismatch, low, top, xtol=1e-6 * BAR))


@single_threaded_blas
def accumulator_study(params: ValveParams, volumes: Sequence[float], *, progress: Any = None,
                      time_limit: float | None = None) -> list[dict[str, float]]:
    """Trade-off of §2.4: load-flow ripple, hydraulic natural frequency and efficiency against accumulator volume.

    Each volume's periodic steady state of the full plant (:func:`periodic_full`) gives its ripple, efficiency
    and means; the line's lightly damped mode makes a transient run's window a poor stand-in for it.

    Parameters
    ----------
    params
        A plant with a load line.
    volumes
        Accumulator gas volumes [m^3], each > 0.
    progress
        ``progress(done, total)`` callback.
    time_limit
        Seconds each volume's periodic search may take (:func:`periodic_full`); None: no limit.

    """
    from pwmctl.params import LoadLine, check_field

    if params.load is None:
        raise ParameterError("the accumulator study needs a load line (the omara-rig preset has one)")
    if len(volumes) == 0:
        raise ParameterError("accumulator volumes: give at least one")
    for i, v in enumerate(volumes):  # against the field's own range, as every parameter is
        check_field(LoadLine, "accumulator_volume", v, label=f"volumes_cc[{i}]")
        if v == 0:
            raise ParameterError(f"volumes_cc[{i}] = 0: the study needs an accumulator (a volume > 0)")
    rows = []
    for i, volume in enumerate(volumes):
        p = with_group(params, "load", accumulator_volume=volume)
        s = periodic_full(p, time_limit=time_limit)
        rows.append({
            "accumulator_volume_cc": volume * 1e6,
            "load_flow_ripple_lpm": s["load_flow_ripple_lpm"],
            "hydraulic_natural_frequency_hz": hydraulic_natural_frequency(p, s["mean_load_pressure_bar"] * BAR),
            "efficiency": s["efficiency"],
            "mean_load_flow_lpm": s["mean_load_flow_lpm"],
            "mean_load_pressure_bar": s["mean_load_pressure_bar"],
            "load_pressure_ripple_bar": s["load_pressure_ripple_bar"],
        })
        if progress is not None:
            progress(i + 1, len(volumes))
    return rows

# The states the full plant's one-cycle map acts on (the check valve's mode and the cached pressures follow).
_SHOOTING_STATES = (kernel.S_P, kernel.S_VA, kernel.S_Q, kernel.S_VB, kernel.S_X, kernel.S_V)


# Why a periodic search of the full plant fails where it does: a slow shaft's cycle outlasts the load line's
# filtering, and the one-cycle map turns strongly nonlinear (the check valve closes for part of each cycle).
_FIRST_CYCLE_STEPS = 10**7  # the first cycle of a search, from the steady load pressure
_STEP_MULTIPLE, _FEWEST_CYCLE_STEPS = 20, 100_000  # each later cycle: at most 20 times the first's steps
_FEWEST_STEPS = 3  # Newton steps of the quickest search (from the steady load pressure, at the rig's speeds)
_SLOW_HINT = ("; below a few hundred rpm the porting cycle outlasts the load line's filtering and may have no "
              "periodic state that Newton shooting finds: run it from rest with `pwmctl simulate` instead")


class _OutOfTimeError(Exception):
    """The periodic search's time limit passed (raised by its cycle, caught by the search)."""


def _check_physical_cycle(table: np.ndarray, params: ValveParams) -> None:
    """Refuse a full-plant cycle that breaks volume conservation or whose mean flows exceed the pump's.

    Over one cycle the pump node takes in the pump's volume and gives it to the valve, the check valve, the leak
    and its own compliance; the load side takes the check valve's volume and gives it to the needle valve and the
    two nodes' stored volumes. Both balances hold to round-off where the integrator resolved the cycle.
    """
    from pwmctl.valve.simulate import BALANCE_TOLERANCE, SimulationError, _describe

    f = kernel
    pump = table[:, f.F_PUMP_VOLUME].sum()
    stored_pump = params.circuit.compliance * (table[-1, f.F_P_END] - table[0, f.F_P_START])
    check = table[:, f.F_CHECK_VOLUME].sum()
    pump_side = (pump - table[:, f.F_VALVE_VOLUME].sum() - check - table[:, f.F_LEAK_VOLUME].sum()
                 - stored_pump) / pump
    load_side = (check - table[:, f.F_LOAD_VOLUME].sum() - (table[-1, f.F_VA_END] - table[0, f.F_VA_START])
                 - (table[-1, f.F_VB_END] - table[0, f.F_VB_START])) / pump
    problems = [f"the {side} volume balance is off by {error:.3g} of the pumped volume"
                for side, error in (("pump node's", pump_side), ("load line's", load_side))
                if not abs(error) <= BALANCE_TOLERANCE]
    dur = table[:, f.F_DURATION].sum()
    qp, slack = pump / dur, 1e-6 * pump / dur
    flows = {"valve": table[:, f.F_VALVE_VOLUME].sum() / dur, "load": table[:, f.F_LOAD_VOLUME].sum() / dur}
    if not all(-slack <= q <= qp + slack for q in flows.values()):
        problems.append(f"its mean flows (valve {flows['valve'] / LPM:.4g}, load {flows['load'] / LPM:.4g} L/min) "
                        f"are not within the pump's {qp / LPM:.4g} L/min")
    if problems:
        raise SimulationError(f"no physical periodic state of the full plant at this {_describe(params)}: "
                              + "; ".join(problems) + " (the integrator cannot resolve it; a smaller --rtol may)")


def periodic_full(params: ValveParams, *, rtol: float = 1e-6, tol: float = 1e-9, max_iterations: int = 30,
                  with_state: bool = False, progress: Callable[[int, int, float, float], None] | None = None,
                  time_limit: float | None = None) -> dict[str, Any]:
    """Periodic steady state of the full plant at its preset sleeve command and speeds.

    Newton shooting on the one-cycle map of (P, V_A, Q, V_B, x, v), with a finite-difference Jacobian: the
    load node's slow pole and the line's lightly damped mode give the map eigenvalues near 1, where plain
    iteration would take thousands of cycles. It starts from the steady load pressure
    (:func:`steady_load_pressure`) and stops when the map moves the state by less than ``tol`` relative to
    each state's scale.

    Parameters
    ----------
    params
        The full plant and its operating point.
    rtol, tol, max_iterations
        The integrator's relative tolerance; the shooting's tolerance and its most Newton steps.
    with_state
        Also return the periodic state and the parameters at the steady load pressure.
    time_limit
        Seconds the search may take: refused at once when its first cycle says that even the fewest Newton steps
        would take longer, stopped when the next step would pass it. None: no limit.
    progress
        Called as ``progress(step, max_iterations, residual, seconds)``: first (step 0) after the first cycle with
        the estimated seconds of one Newton step, so that a caller can say what the search will cost before it
        starts; then after each Newton step with the seconds spent so far.

    Raises
    ------
    SimulationError
        When the search fails, or its cycle breaks volume conservation (:func:`_check_physical_cycle`).

    Returns
    -------
    dict
        The periodic cycle's means and ripples (display units in the keys), with ``periodic_iterations``;
        with ``with_state``, also ``state`` (the full-plant state at the cycle's start, shaft angle 0) and
        ``params`` (``params`` with the load pressure at its steady value).

    """
    from pwmctl.valve.simulate import SimulationError, _describe

    p = params
    if params.load is not None:
        pl = steady_load_pressure(params)
        p = dataclasses.replace(params, operating=dataclasses.replace(params.operating, load_pressure=pl))
    k = plant_constants(p)
    x_cmd = min(max(p.sleeve_position, 0.0), 0.5 * p.geometry.porting_travel_per_cycle)
    base = initial_state(p)
    base[kernel.S_P] = p.operating.load_pressure + k[kernel.PUMP_FLOW] / k[kernel.CHECK_G]  # end of the closed phase
    idx = [i for i in _SHOOTING_STATES if i not in (kernel.S_VA, kernel.S_Q, kernel.S_VB) or p.load is not None]
    if p.sleeve is None:
        idx = [i for i in idx if i not in (kernel.S_X, kernel.S_V)]
    flows = [kernel.S_Q]
    if k[kernel.HAS_LOAD] and k[kernel.HAS_LOSSES]:  # the losses' states that carry dynamics
        extra = [i for i in (kernel.S_VGA, kernel.S_VGB)
                 if k[kernel.HAS_PORTS] and (i == kernel.S_VGA or k[kernel.HAS_END])]
        if k[kernel.UNSTEADY]:
            extra += [kernel.S_Y1, kernel.S_Y2, kernel.S_Y3]
        if k[kernel.PORT_I_A] > 0.0:
            extra.append(kernel.S_QPA)
        if k[kernel.HAS_END] and k[kernel.PORT_I_B] > 0.0:
            extra.append(kernel.S_QPB)
        inner = int(k[kernel.N_SEGMENTS]) - 1  # the segments' flows, inner nodes' oil and friction states
        extra += [kernel.S_QSEG + j for j in range(inner)] + [kernel.S_VSEG + j for j in range(inner)]
        if k[kernel.UNSTEADY]:
            extra += [kernel.S_YSEG + j for j in range(3 * inner)]
        idx += extra
        flows += [kernel.S_Y1, kernel.S_Y2, kernel.S_Y3, kernel.S_QPA, kernel.S_QPB]
        flows += [kernel.S_QSEG + j for j in range(inner)] + [kernel.S_YSEG + j for j in range(3 * inner)]
    scale = np.array([max(abs(base[i]), 1e-12) for i in idx])
    scale[[j for j, i in enumerate(idx) if i == kernel.S_V]] = 1e-3  # m/s
    scale[[j for j, i in enumerate(idx) if i in flows]] = k[kernel.PUMP_FLOW]

    def start(z: np.ndarray) -> np.ndarray:
        st = base.copy()
        st[idx] = z
        st[kernel.S_MODE] = -1.0
        st[kernel.S_PA] = (k[kernel.LOAD_P] if p.load is None
                           else kernel.node_pressure(st[kernel.S_VA], k, base[kernel.S_PA]))
        st[kernel.S_PB] = st[kernel.S_PA]
        st[kernel.S_ANGLE] = 0.0
        return st

    capacity = 4096  # the record's length, kept from cycle to cycle (a slow shaft's cycle needs a million steps)
    # Steps one cycle may take: after the first cycle, a multiple of its count. A trial state far from the
    # periodic one can collapse the step size; without a bound such a cycle took 1e8 steps (80 s, and a record
    # of gigabytes) before it failed.
    most_steps = _FIRST_CYCLE_STEPS
    deadline = math.inf  # set once the first cycle has run; every later cycle keeps to it (Jacobian, backtracking)

    def cycle(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        nonlocal capacity
        if time.perf_counter() > deadline:
            raise _OutOfTimeError
        st = start(z)
        while True:
            status, end, table, rec, n = kernel.integrate_full(st, 0.0, p.cycle_period, x_cmd, k, rtol, 1e-4,
                                                           capacity, most_steps)
            if status != integrator.RECORD_FULL or capacity > most_steps:
                break
            capacity *= 2
        if status != integrator.OK:
            raise SimulationError(f"the full plant failed during the periodic-steady-state search ({status})")
        return end[idx], table, rec[:n]

    z = base[idx].copy()
    began = time.perf_counter()
    fz, table, rec = cycle(z)
    most_steps = max(_FEWEST_CYCLE_STEPS, _STEP_MULTIPLE * len(rec))
    per_step = (len(idx) + 1) * (time.perf_counter() - began)  # a Newton step is len(idx) + 1 cycles, or more
    if progress is not None:  # what the search will cost, before it starts
        progress(0, max_iterations, float(np.max(np.abs((fz - z) / scale))), per_step)
    if time_limit is not None and _FEWEST_STEPS * per_step > time_limit:
        raise SimulationError(f"the periodic search of the full plant at this {_describe(p)} would take at least "
                              f"{_FEWEST_STEPS * per_step:.0f} s ({per_step:.1f} s per Newton step, and it needs "
                              f"{_FEWEST_STEPS} or more), over its limit of {time_limit:.0f} s{_SLOW_HINT}")
    if time_limit is not None:
        deadline = began + time_limit
    iteration, residual = 0, (fz - z) / scale
    try:
        for iteration in range(1, max_iterations + 1):  # noqa: B007 - the count is reported after the loop
            residual = (fz - z) / scale
            if np.max(np.abs(residual)) <= tol:
                break
            spent = time.perf_counter() - began
            if iteration > 1 and progress is not None:
                progress(iteration - 1, max_iterations, float(np.max(np.abs(residual))), spent)
            if time_limit is not None and spent + per_step > time_limit:
                raise SimulationError(f"the periodic search of the full plant at this {_describe(p)} stopped at its "
                                      f"limit of {time_limit:.0f} s after {iteration - 1} Newton steps (residual "
                                      f"{np.max(np.abs(residual)):.3g}){_SLOW_HINT}")
            jac = np.empty((len(idx), len(idx)))
            for j in range(len(idx)):
                dz = np.zeros(len(idx))
                dz[j] = 1e-6 * scale[j]
                jac[:, j] = ((cycle(z + dz)[0] - (z + dz)) / scale - residual) / 1e-6
            step = np.linalg.lstsq(jac, -residual, rcond=None)[0] * scale
            # Backtracking: a full Newton step can leave the physical states (a negative pump pressure, a line
            # flow far beyond the pump's) where the kernel's step size collapses; halve it until the cycle runs
            # and the residual falls.
            norm = np.max(np.abs(residual))
            for _ in range(12):
                try:
                    trial = z + step
                    f_trial, t_trial, r_trial = cycle(trial)
                    if np.max(np.abs((f_trial - trial) / scale)) < norm:
                        break
                except SimulationError:
                    pass
                step = 0.5 * step
            else:
                raise SimulationError(f"the periodic-steady-state search of the full plant stalled at this "
                                      f"{_describe(p)} (no Newton step reduced the residual {norm:.3g}){_SLOW_HINT}")
            z, fz, table, rec = trial, f_trial, t_trial, r_trial
        else:
            raise SimulationError(f"no periodic steady state of the full plant at this {_describe(p)} within "
                                  f"{max_iterations} Newton steps (residual {np.max(np.abs(residual)):.3g})"
                                  f"{_SLOW_HINT}")
    except _OutOfTimeError:
        raise SimulationError(f"the periodic search of the full plant at this {_describe(p)} stopped at its limit "
                              f"of {time_limit:.0f} s in Newton step {iteration} (residual "
                              f"{np.max(np.abs(residual)):.3g}){_SLOW_HINT}") from None
    _check_physical_cycle(table, p)
    dur = table[:, kernel.F_DURATION].sum()
    q = rec[:, kernel.R_Q]
    pump_energy = table[:, kernel.F_PUMP_ENERGY].sum()
    extra = {"state": start(z), "params": p} if with_state else {}
    return extra | {
        "load_flow_ratio": float(table[:, kernel.F_LOAD_VOLUME].sum() / table[:, kernel.F_PUMP_VOLUME].sum()),
        "efficiency": float(table[:, kernel.F_LOAD_ENERGY].sum() / pump_energy) if pump_energy > 0 else 0.0,
        "mean_pump_pressure_bar": float(table[:, kernel.F_INT_P].sum() / dur / BAR),
        "mean_load_flow_lpm": float(table[:, kernel.F_LOAD_VOLUME].sum() / dur / LPM),
        "load_flow_ripple_lpm": float((q.max() - q.min()) / LPM),
        "mean_load_pressure_bar": float(table[:, kernel.F_INT_PLOAD].sum() / dur / BAR),
        "load_pressure_ripple_bar": float(np.ptp(rec[:, kernel.R_PLOAD]) / BAR),
        "max_pump_pressure_bar": float(table[:, kernel.F_P_MAX].max() / BAR),
        "pump_flow_lpm": float(table[:, kernel.F_PUMP_VOLUME].sum() / dur / LPM),
        "valve_dissipation_w": float(table[:, kernel.F_VALVE_ENERGY].sum() / dur),
        "check_valve_dissipation_w": float(table[:, kernel.F_CHECK_ENERGY].sum() / dur),
        "cycle_period_ms": float(dur * 1e3),
        "periodic_iterations": iteration,
        "periodic_residual": float(np.max(np.abs(residual))),
        "converged": True,
    }
