"""Physics of the load line: friction (steady, turbulent, frequency-dependent) and its frequency-domain proof.

Pure functions over arrays, SI units throughout. The line is a rigid circular bore of length L and diameter d
filled with oil of density rho, kinematic viscosity nu and bulk modulus beta. Three families of models:

- the lumped and segmented models built from the element equations of the time-domain kernel: per segment a
  series element (inertance, steady laminar resistance and optionally Trikha's three unsteady-friction states)
  and a shunt compliance (:func:`segmented_line_matrix`);
- the distributed model with Trikha's series impedance but exact propagation (:func:`line_matrix` with
  ``friction="unsteady"``), which separates the error of the weighting function from the error of lumping;
- the exact laminar (dissipative) line, the Bessel-function solution (:func:`exact_series_impedance`).

Transfer matrices map the outlet to the inlet: ``(P_in, Q_in) = M @ (P_out, Q_out)``, with both flows positive
in the direction inlet -> outlet (Q_in enters the line, Q_out leaves it). A matrix array has shape
``s.shape + (2, 2)``.

Oil: unless told otherwise, ISO VG 32 at 40 degC (:data:`ISO_VG32_40C_VISCOSITY`); dynamic viscosity
mu = rho*nu with the circuit's density.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import special

from pwmctl.params import ValveParams

# Kinematic viscosity of an ISO VG 32 mineral oil at 40 degC [m^2/s]: the viscosity grade is, by definition
# (ISO 3448), the midpoint kinematic viscosity at 40 degC in mm^2/s (32 mm^2/s, +-10 %). The rig's oil is assumed
# to be this grade near that temperature; nothing in the thesis gives it.
ISO_VG32_40C_VISCOSITY = 32.0e-6

# Trikha (1975): Zielke's weighting function W(tau) ~ sum m_i exp(-n_i tau), tau = nu t / r^2, as (m_i, n_i).
TRIKHA_TERMS: tuple[tuple[float, float], ...] = ((40.0, 8000.0), (8.1, 200.0), (1.0, 26.4))

LAMINAR_REYNOLDS = 2300.0  # below: Hagen-Poiseuille
TURBULENT_REYNOLDS = 4000.0  # above: Blasius (smooth pipe)

FRICTION_MODELS = ("none", "steady", "unsteady")


def bore_area(diameter: float) -> float:
    """Cross-section pi d^2/4 of the bore [m^2]."""
    return math.pi * diameter**2 / 4.0


def dynamic_viscosity(rho: float, nu: float = ISO_VG32_40C_VISCOSITY) -> float:
    """Dynamic viscosity mu = rho*nu [Pa s]."""
    return rho * nu


def laminar_resistance(mu: float, length: float, diameter: float) -> float:
    """Hagen-Poiseuille resistance 128 mu L/(pi d^4) [Pa s/m^3]."""
    return 128.0 * mu * length / (math.pi * diameter**4)


def line_inertance(rho: float, length: float, diameter: float) -> float:
    """Fluid inertance rho L/A of a uniform (plug) velocity profile [kg/m^4]."""
    return rho * length / bore_area(diameter)


def line_compliance(length: float, diameter: float, bulk_modulus: float) -> float:
    """Compliance A L/beta of the oil in the line (rigid wall) [m^3/Pa]."""
    return bore_area(diameter) * length / bulk_modulus


def wave_speed(rho: float, bulk_modulus: float) -> float:
    """Speed of sound sqrt(beta/rho) in the oil (rigid wall) [m/s]."""
    return math.sqrt(bulk_modulus / rho)


def reynolds_number(flow: np.ndarray | float, diameter: float, nu: float) -> np.ndarray:
    """Reynolds number |V| d/nu = 4|Q|/(pi d nu) of a flow [-]."""
    return 4.0 * np.abs(np.asarray(flow, dtype=float)) / (math.pi * diameter * nu)


def _smoothstep(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite weight 3x^2 - 2x^3 on [0, 1] (0 below, 1 above) and its derivative."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x), 6.0 * x * (1.0 - x)


def darcy_friction_factor(re: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Darcy friction factor f(Re) and df/dRe: laminar, Blasius and their blend.

    f = 64/Re below :data:`LAMINAR_REYNOLDS`, f = 0.3164 Re^-0.25 above :data:`TURBULENT_REYNOLDS`, and in
    between f = (1 - w) 64/Re + w 0.3164 Re^-0.25 with the cubic Hermite (smoothstep) weight
    w = 3x^2 - 2x^3, x = (Re - 2300)/(4000 - 2300): continuous with a continuous slope at both ends. Since the
    Blasius factor exceeds the laminar one over the whole blend, the pressure drop f Re^2 rises monotonically.
    Re must be positive.
    """
    re = np.asarray(re, dtype=float)
    f_lam, df_lam = 64.0 / re, -64.0 / re**2
    f_tur, df_tur = 0.3164 * re**-0.25, -0.25 * 0.3164 * re**-1.25
    w, dw = _smoothstep((re - LAMINAR_REYNOLDS) / (TURBULENT_REYNOLDS - LAMINAR_REYNOLDS))
    dw = dw / (TURBULENT_REYNOLDS - LAMINAR_REYNOLDS)
    f = (1.0 - w) * f_lam + w * f_tur
    df = (1.0 - w) * df_lam + w * df_tur + dw * (f_tur - f_lam)
    return f, df


def steady_pressure_drop_and_slope(flow: np.ndarray | float, *, rho: float, nu: float, length: float,
                                   diameter: float) -> tuple[np.ndarray, np.ndarray]:
    """Steady friction pressure drop over a line and its derivative d(dp)/dQ, for a Newton solver.

    dp = f(Re) (L/d) rho V|V|/2 with :func:`darcy_friction_factor`; signed (odd in Q), so that dp > 0 drives
    Q > 0. In the laminar range this is exactly R_lam Q (the laminar branch is evaluated as such, not through
    f, so Q = 0 is regular: dp = 0, slope R_lam).

    Returns
    -------
    dp : ndarray
        Pressure drop inlet - outlet [Pa].
    slope : ndarray
        d(dp)/dQ [Pa s/m^3], even in Q and at least R_lam.

    """
    q = np.asarray(flow, dtype=float)
    area = bore_area(diameter)
    r_lam = laminar_resistance(rho * nu, length, diameter)
    re = reynolds_number(q, diameter, nu)
    laminar = re <= LAMINAR_REYNOLDS
    re_safe = np.where(laminar, LAMINAR_REYNOLDS, re)
    f, df = darcy_friction_factor(re_safe)
    # dp = K f(Re) Re^2 sign(Q) with K = (L/d) rho (nu/d)^2 / 2; dRe/dQ = 4/(pi d nu) = d/(A nu).
    k = 0.5 * length / diameter * rho * (nu / diameter) ** 2
    dre_dq = diameter / (area * nu)
    dp_turb = np.sign(q) * k * f * re_safe**2
    slope_turb = k * (df * re_safe**2 + 2.0 * f * re_safe) * dre_dq
    dp = np.where(laminar, r_lam * q, dp_turb)
    slope = np.where(laminar, r_lam, slope_turb)
    return dp, slope


def steady_pressure_drop(flow: np.ndarray | float, *, rho: float, nu: float, length: float,
                         diameter: float) -> np.ndarray:
    """Steady friction pressure drop over a line [Pa] (see :func:`steady_pressure_drop_and_slope`)."""
    return steady_pressure_drop_and_slope(flow, rho=rho, nu=nu, length=length, diameter=diameter)[0]


def _terms(terms: Sequence[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    arr = np.asarray(terms, dtype=float).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def weighting_rates(nu: float, diameter: float,
                    terms: Sequence[tuple[float, float]] = TRIKHA_TERMS) -> np.ndarray:
    """Decay rates n_i nu/r^2 [1/s] of the unsteady-friction states y_i, dy_i/dt = -(n_i nu/r^2) y_i + m_i dQ/dt.

    The states' pressure drop over a line of laminar resistance R_lam is (R_lam/2) sum y_i (see
    :func:`model_series_impedance`).
    """
    return _terms(terms)[1] * nu / (diameter / 2.0) ** 2


def model_series_impedance(s: np.ndarray | complex, *, rho: float, nu: float, diameter: float,
                           friction: str = "unsteady",
                           terms: Sequence[tuple[float, float]] = TRIKHA_TERMS) -> np.ndarray:
    """Series impedance per length Z'(s) of the kernel's line element [(Pa/m)/(m^3/s)].

    Z'(s) = s rho/A + R' + (R'/2) sum_i m_i s/(s + n_i nu/r^2), R' = 128 mu/(pi d^4) = 8 mu/(pi r^4).

    This is the Laplace transform of Zielke's wall shear tau_w = 4 mu V/r + (2 mu/r) int W(t - u) dV/du du with
    dp/dx = -2 tau_w/r - rho dV/dt and W(tau) = sum m_i exp(-n_i nu t/r^2): the convolution term gives
    (4 mu/(pi r^4)) int W dQ/du du = (R'/2) sum y_i with dy_i/dt = -(n_i nu/r^2) y_i + m_i dQ/dt, which is
    (R'/2) m_i s Q/(s + n_i nu/r^2) in s. With sum m_i/n_i = 1/12 its low-frequency inertance is 4/3 rho/A.

    Parameters
    ----------
    s
        Laplace variable(s) [1/s].
    rho, nu, diameter
        Oil density [kg/m^3], kinematic viscosity [m^2/s], bore [m].
    friction
        ``"none"`` (inertance only), ``"steady"`` (plus R'), ``"unsteady"`` (plus the weighting-function terms).
    terms
        The weighting function's (m_i, n_i); Trikha's by default.

    """
    if friction not in FRICTION_MODELS:
        raise ValueError(f"friction = {friction!r}: must be one of {', '.join(FRICTION_MODELS)}")
    s = np.asarray(s, dtype=complex)
    area = bore_area(diameter)
    z = s * rho / area
    if friction == "none":
        return z
    r_per_length = laminar_resistance(rho * nu, 1.0, diameter)
    z = z + r_per_length
    if friction == "steady":
        return z
    m = _terms(terms)[0]
    rate = weighting_rates(nu, diameter, terms)
    z = z + 0.5 * r_per_length * np.sum(m * s[..., None] / (s[..., None] + rate), axis=-1)
    return z


def exact_series_impedance(s: np.ndarray | complex, *, rho: float, nu: float, diameter: float) -> np.ndarray:
    """Series impedance per length Z'(s) of laminar flow in a rigid pipe, exact (the Bessel-function solution).

    Z'(s) = (s rho/A) / (1 - 2 J1(kr)/(kr J0(kr))),  kr = j sqrt(s r^2/nu).

    With J0(z) + J2(z) = 2 J1(z)/z the denominator is -J2(kr)/J0(kr), computed so (no cancellation at low
    frequency) with exponentially scaled Bessel functions (no overflow at high frequency). J0 and J2 are both
    even in kr, so Z' depends on s r^2/nu only and the branch of the square root does not matter (the principal
    one is taken). Limits: Z' -> R' + s (4/3) rho/A as s -> 0 (the value at s = 0 is R'), and
    Z' -> s rho/A + (2 rho/A) sqrt(nu s)/r as s -> infinity.
    """
    s = np.asarray(s, dtype=complex)
    r = diameter / 2.0
    area = bore_area(diameter)
    zero = s == 0
    s_safe = np.where(zero, 1.0, s)
    kr = 1j * np.sqrt(s_safe * r * r / nu)
    ratio = -special.jve(0, kr) / special.jve(2, kr)  # = 1/(1 - 2 J1/(kr J0))
    return np.where(zero, laminar_resistance(rho * nu, 1.0, diameter) + 0j, s_safe * rho / area * ratio)


def shunt_admittance(s: np.ndarray | complex, *, diameter: float, bulk_modulus: float) -> np.ndarray:
    """Shunt admittance per length Y'(s) = s A/beta of the oil's compressibility [m^3/(s Pa) per m]."""
    return np.asarray(s, dtype=complex) * bore_area(diameter) / bulk_modulus


def distributed_matrix(series: np.ndarray, shunt: np.ndarray, length: float) -> np.ndarray:
    """Transfer matrix [[cosh G, Zc sinh G], [sinh G/Zc, cosh G]] of a uniform line, G = L sqrt(Z'Y').

    ``series`` and ``shunt`` are Z' and Y' per length at the same s. Written as Zc sinh G = Z' L sinh(G)/G and
    sinh(G)/Zc = Y' L sinh(G)/G, the matrix depends on Z'Y' only (no branch to choose) and is regular at G = 0.
    """
    series = np.asarray(series, dtype=complex)
    gamma = length * np.sqrt(series * shunt)
    small = np.abs(gamma) < 1e-4
    g_safe = np.where(small, 1.0, gamma)
    shc = np.where(small, 1.0 + gamma**2 / 6.0, np.sinh(g_safe) / g_safe)
    m = np.empty(series.shape + (2, 2), dtype=complex)
    m[..., 0, 0] = m[..., 1, 1] = np.cosh(gamma)
    m[..., 0, 1] = series * length * shc
    m[..., 1, 0] = shunt * length * shc
    return m


def line_matrix(s: np.ndarray | complex, *, rho: float, nu: float, length: float, diameter: float,
                bulk_modulus: float, friction: str = "exact",
                terms: Sequence[tuple[float, float]] = TRIKHA_TERMS) -> np.ndarray:
    """Transfer matrix of the distributed line (exact propagation) with an exact or modelled series impedance.

    ``friction="exact"``: :func:`exact_series_impedance` (the exact laminar line); ``"none"``, ``"steady"`` or
    ``"unsteady"``: :func:`model_series_impedance` (the last is the distributed Trikha model).
    """
    if friction == "exact":
        series = exact_series_impedance(s, rho=rho, nu=nu, diameter=diameter)
    else:
        series = model_series_impedance(s, rho=rho, nu=nu, diameter=diameter, friction=friction, terms=terms)
    return distributed_matrix(series, shunt_admittance(s, diameter=diameter, bulk_modulus=bulk_modulus), length)


def exact_line_matrix(s: np.ndarray | complex, *, rho: float, nu: float, length: float, diameter: float,
                      bulk_modulus: float) -> np.ndarray:
    """Transfer matrix of the exact laminar line (:func:`line_matrix` with ``friction="exact"``)."""
    return line_matrix(s, rho=rho, nu=nu, length=length, diameter=diameter, bulk_modulus=bulk_modulus)


def _series(z: np.ndarray) -> np.ndarray:
    m = np.zeros(z.shape + (2, 2), dtype=complex)
    m[..., 0, 0] = m[..., 1, 1] = 1.0
    m[..., 0, 1] = z
    return m


def _shunt(y: np.ndarray) -> np.ndarray:
    m = np.zeros(y.shape + (2, 2), dtype=complex)
    m[..., 0, 0] = m[..., 1, 1] = 1.0
    m[..., 1, 0] = y
    return m


LAYOUTS = ("pi", "T", "inlet")


def segmented_line_matrix(s: np.ndarray | complex, n_segments: int, *, rho: float, nu: float, length: float,
                          diameter: float, bulk_modulus: float, friction: str = "steady", layout: str = "pi",
                          terms: Sequence[tuple[float, float]] = TRIKHA_TERMS) -> np.ndarray:
    """Transfer matrix of the line as ``n_segments`` equal lumped segments, from the kernel's element equations.

    Each segment of length l = L/n has the series impedance l Z'(s) of :func:`model_series_impedance`
    (inertance, steady laminar resistance, optional Trikha states, each scaled to the segment) and the shunt
    compliance A l/beta, laid out as

    - ``"pi"``: half the compliance at each end of the segment;
    - ``"T"``: the compliance in the middle, half the series element on each side;
    - ``"inlet"``: all of it at the segment's inlet end (the kernel's single segment today: the whole line's
      compliance sits at the check valve's node A).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout = {layout!r}: must be one of {', '.join(LAYOUTS)}")
    if n_segments < 1 or int(n_segments) != n_segments:
        raise ValueError(f"n_segments = {n_segments!r}: must be a positive integer")
    s = np.asarray(s, dtype=complex)
    seg = length / n_segments
    z = seg * model_series_impedance(s, rho=rho, nu=nu, diameter=diameter, friction=friction, terms=terms)
    y = s * line_compliance(seg, diameter, bulk_modulus)
    if layout == "pi":
        one = _shunt(y / 2.0) @ _series(z) @ _shunt(y / 2.0)
    elif layout == "T":
        one = _series(z / 2.0) @ _shunt(y) @ _series(z / 2.0)
    else:
        one = _shunt(y) @ _series(z)
    return np.linalg.matrix_power(one, int(n_segments)) if one.ndim == 2 else _power(one, int(n_segments))


def _power(m: np.ndarray, n: int) -> np.ndarray:
    result = np.broadcast_to(np.eye(2, dtype=complex), m.shape).copy()
    base = m
    while n:
        if n & 1:
            result = result @ base
        base = base @ base
        n >>= 1
    return result


def driving_point_impedance(matrix: np.ndarray, inlet_admittance: np.ndarray | complex,
                            outlet_admittance: np.ndarray | complex) -> np.ndarray:
    """Impedance P_in/Q_inj seen by a flow injected at the inlet node of a line closed at both ends.

    The outlet is closed by ``outlet_admittance`` (Q_out = Y_out P_out: a node's s C + G), the inlet node has
    ``inlet_admittance`` to ground in parallel with the line: Q_inj = Y_in P_in + Q_in. This is what the check
    valve's flow sees at node A.
    """
    m = np.asarray(matrix)
    y_out = np.asarray(outlet_admittance)
    p_in = m[..., 0, 0] + m[..., 0, 1] * y_out
    q_in = m[..., 1, 0] + m[..., 1, 1] * y_out
    return p_in / (np.asarray(inlet_admittance) * p_in + q_in)


def gas_compliance(volume: float, precharge: float, pressure: float, exponent: float) -> float:
    """dV/dp of a gas accumulator's oil at a pressure, p V^n = const: V0/(n p) (p0/p)^(1/n); 0 below p0."""
    if pressure <= precharge or volume <= 0.0:
        return 0.0
    return volume / (exponent * pressure) * (precharge / pressure) ** (1.0 / exponent)


@dataclass(frozen=True)
class LineMode:
    """One oscillatory mode: its root s of the characteristic equation, natural frequency and damping ratio."""

    root: complex

    @property
    def frequency(self) -> float:
        """Undamped natural frequency |s|/(2 pi) [Hz]."""
        return abs(self.root) / (2.0 * math.pi)

    @property
    def damping_ratio(self) -> float:
        """Damping ratio -Re(s)/|s| [-]."""
        return -self.root.real / abs(self.root)


@dataclass(frozen=True)
class LoadLineModes:
    """The node-line-node mode by each model (:func:`load_line_mode`).

    ``analytic`` is the steady lumped formula omega^2 = (1/C1 + 1/C2)/I, zeta = R/(2 I omega) (conductances left
    out); ``lumped_*`` are roots of the lumped circuit's characteristic polynomial with that friction model;
    ``exact`` is the root of the exact line closed by the two nodes.
    """

    analytic: LineMode
    lumped_none: LineMode
    lumped_steady: LineMode
    lumped_unsteady: LineMode
    exact: LineMode


def _lumped_root(c1: float, c2: float, g1: float, g2: float, inertance: float, resistance: float,
                 rates: np.ndarray, weights: np.ndarray, guess: complex) -> complex:
    """Root near ``guess`` of Y1 Y2 N + (Y1 + Y2) D = 0, Z = N/D the lumped series element, Y = s C + G."""
    poly = np.polynomial.Polynomial
    y1, y2 = poly([g1, c1]), poly([g2, c2])
    den = poly([1.0])
    for a in rates:
        den = den * poly([a, 1.0])
    num = poly([resistance, inertance]) * den
    for i, m in enumerate(weights):
        others = poly([0.0, 0.5 * resistance * m])  # (R/2) m_i s prod_{j != i} (s + a_j)
        for j, b in enumerate(rates):
            if j != i:
                others = others * poly([b, 1.0])
        num = num + others
    roots = (y1 * y2 * num + (y1 + y2) * den).roots()
    return complex(roots[np.argmin(np.abs(roots - guess))])


def _newton(fun, guess: complex, *, tol: float = 1e-12, maxiter: int = 60) -> complex:
    """Complex Newton on an analytic function, with a central-difference derivative."""
    s = complex(guess)
    for _ in range(maxiter):
        h = 1e-6 * abs(s)
        d = (fun(s + h) - fun(s - h)) / (2.0 * h)
        step = fun(s) / d
        s -= step
        if abs(step) <= tol * abs(s):
            return s
    raise ArithmeticError(f"no root of the line's characteristic equation found near {guess}")


def load_line_mode(c1: float, c2: float, *, rho: float, nu: float, length: float, diameter: float,
                   bulk_modulus: float, g1: float = 0.0, g2: float = 0.0, layout: str = "pi",
                   terms: Sequence[tuple[float, float]] = TRIKHA_TERMS) -> LoadLineModes:
    """Find the pi-filter mode of node 1 - line - node 2 by the lumped models and by the exact line.

    Parameters
    ----------
    c1, c2
        Compliances of the two nodes beyond the line's own oil [m^3/Pa] (the accumulators' gas, see
        :func:`gas_compliance`, and any oil volume in the node).
    g1, g2
        Conductances to tank at the nodes [m^3/(s Pa)] (the needle valve's linearization kn/(2 sqrt p)).
    layout
        Where the lumped models put the line's compliance A L/beta: ``"pi"`` half at each node, ``"inlet"`` all at
        node 1 (the kernel today). The exact model distributes it.
    rho, nu, length, diameter, bulk_modulus
        The oil and the line (SI).
    terms
        The weighting function's (m_i, n_i) of the lumped unsteady model.

    Returns
    -------
    LoadLineModes
        The analytic estimate and the roots of each model; the exact root is found by Newton on the
        characteristic function M21 + M22 Y2 + Y1 (M11 + M12 Y2) of the exact line, started at the lumped
        unsteady root.

    """
    if layout not in ("pi", "inlet"):
        raise ValueError(f"layout = {layout!r}: the lumped mode takes 'pi' or 'inlet'")
    c_line = line_compliance(length, diameter, bulk_modulus)
    share = 0.5 if layout == "pi" else 1.0
    cl1, cl2 = c1 + share * c_line, c2 + (1.0 - share) * c_line
    inertance = line_inertance(rho, length, diameter)
    resistance = laminar_resistance(rho * nu, length, diameter)
    omega = math.sqrt((1.0 / cl1 + 1.0 / cl2) / inertance)
    zeta = resistance / (2.0 * inertance * omega)
    analytic = LineMode(complex(-zeta * omega, omega * math.sqrt(max(1.0 - zeta * zeta, 0.0))))
    m = _terms(terms)[0]
    rates = weighting_rates(nu, diameter, terms)
    none = _lumped_root(cl1, cl2, g1, g2, inertance, 0.0, np.empty(0), np.empty(0), 1j * omega)
    steady = _lumped_root(cl1, cl2, g1, g2, inertance, resistance, np.empty(0), np.empty(0), analytic.root)
    unsteady = _lumped_root(cl1, cl2, g1, g2, inertance, resistance, rates, m, analytic.root)

    def characteristic(s: complex) -> complex:
        mat = exact_line_matrix(s, rho=rho, nu=nu, length=length, diameter=diameter, bulk_modulus=bulk_modulus)
        y1, y2 = s * c1 + g1, s * c2 + g2
        return complex(mat[1, 0] + mat[1, 1] * y2 + y1 * (mat[0, 0] + mat[0, 1] * y2))

    exact = _newton(characteristic, unsteady)
    return LoadLineModes(analytic, LineMode(none), LineMode(steady), LineMode(unsteady), LineMode(exact))


def rig_node_compliances(params: ValveParams, pressure: float) -> tuple[float, float]:
    """Return the rig's node compliances beyond the line's oil at a pressure: (A's gas, B's gas and oil) [m^3/Pa].

    Node A: the 250 cc accumulator's gas. Node B: the end accumulator's gas and the end volume's oil. The
    line's own oil is left to the line models (the kernel adds ``line_volume``/beta at node A instead).
    """
    load, circuit = params.load, params.circuit
    if load is None or load.end_accumulator_volume <= 0.0:
        raise ValueError("the pi-filter mode needs a load line with an end accumulator (the omara-rig preset)")
    n = load.polytropic_exponent
    c1 = gas_compliance(load.accumulator_volume, load.precharge_pressure, pressure, n)
    c2 = gas_compliance(load.end_accumulator_volume, load.end_precharge_pressure, pressure, n)
    return c1, c2 + load.end_volume / circuit.bulk_modulus


def rig_load_line_mode(params: ValveParams, pressure: float, *, nu: float = ISO_VG32_40C_VISCOSITY,
                       needle: bool = False, layout: str = "pi") -> LoadLineModes:
    """:func:`load_line_mode` of a preset's load line at a load pressure (``needle``: with its conductance at B)."""
    load, circuit = params.load, params.circuit
    c1, c2 = rig_node_compliances(params, pressure)
    g2 = 0.0
    if needle:
        kn = load.needle_discharge_coefficient * load.needle_valve_area * math.sqrt(2.0 / circuit.oil_density)
        g2 = kn / (2.0 * math.sqrt(pressure))
    return load_line_mode(c1, c2, rho=circuit.oil_density, nu=nu, length=load.line_length,
                          diameter=load.line_diameter, bulk_modulus=circuit.bulk_modulus, g2=g2, layout=layout)
