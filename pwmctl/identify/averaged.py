"""The physics-based cycle-averaged model: Eq. 3.22 averaged over a cycle, linearized, with the load line and servo."""

from __future__ import annotations

import math

import control

from pwmctl.identify.experiments import IdentificationPoint
from pwmctl.identify.models import DelayedModel
from pwmctl.rig import kernel
from pwmctl.rig.plant import plant_constants


def averaged_model(point: IdentificationPoint) -> DelayedModel:
    """Build the physics-based cycle-averaged model at an operating point.

    - Valve: Eq. 3.22 averaged over a cycle is the periodic-steady-state mean delivered flow q(x, P_A) of the
      thesis model at a constant load pressure; its slopes dq/dx and dq/dP_A come from central differences.
    - PWM modulation. The porting samples the sleeve at the closing edge, t_c = (2x/S)*T into the cycle, and a
      change there moves the edge where the delivery starts: in small signal an impulse at t_c
      (:func:`discretize_pwm_edge`), equivalent for slow signals to a held input delayed by t_c - T/2.
    - Sleeve. The actuator's position loop (w, zeta) has, by t_c, covered the fraction a0 of a step commanded
      at the cycle's start (its step response at t_c); the rest arrives a cycle later, which adds (1 - a0)*T.
      The servo's own lag is otherwise hidden inside the cycle, so it is not cascaded as a transfer function.
    - Load line: C_A dP_A/dt = q - Q, I dQ/dt = P_A - P_B, C_B dP_B/dt = Q - Qn(P_B) (without the end node,
      I dQ/dt = P_A - Qn^-1(Q)), linearized at the point; the output is the needle valve's flow.
    """
    from pwmctl.rig.plant import delivered_flow
    from pwmctl.valve.simulate import SolverOptions

    p = point.params
    k = plant_constants(p)
    x0, pl = point.command, point.load_pressure
    tight = SolverOptions(rtol=1e-6, atol=1e-3)

    def delivered(x: float, pa: float) -> float:
        return delivered_flow(p, x, pa, tight)

    dx, dp = 1e-5, 0.01 * pl
    kx = (delivered(x0 + dx, pl) - delivered(x0 - dx, pl)) / (2 * dx)
    kp = (delivered(x0, pl + dp) - delivered(x0, pl - dp)) / (2 * dp)
    ca = kernel.node_compliance(pl, k)
    inertance = k[kernel.INERTANCE]
    kn = k[kernel.NEEDLE_GAIN]
    T = point.period
    t_close = 2 * x0 / p.geometry.porting_travel_per_cycle * T
    s = p.sleeve
    edge = min(t_close / T, 0.999)  # the servo is modelled explicitly, read at the edge (sampled_servo)
    if k[kernel.HAS_END]:
        cb = kernel.end_volume_compliance(pl, k)[1]
        gn = kn / (2 * math.sqrt(pl))  # dQn/dP_B
        # states dP_A, dQ, dP_B; input dq (delivered-flow change from the sleeve)
        A = [[kp / ca, -1 / ca, 0], [1 / inertance, 0, -1 / inertance], [0, 1 / cb, -gn / cb]]
        line = control.ss(A, [[1 / ca], [0], [0]], [[0, 0, gn]], [[0]])
    else:
        rq = 2 * abs(point.load_flow) / kn**2  # d(Q|Q|/kn^2)/dQ
        A = [[kp / ca, -1 / ca], [1 / inertance, -rq / inertance]]
        line = control.ss(A, [[1 / ca], [0]], [[0, 1]], [[0]])
    import warnings

    with warnings.catch_warnings():  # SI coefficients span many decades; the conversion is still exact enough
        warnings.simplefilter("ignore")
        g = control.minreal(kx * control.ss2tf(line), verbose=False)
    return DelayedModel(g, (edge - 0.5) * T, T, name="physics-based averaged", edge_phase=edge,
                        actuator=(s.servo_frequency, s.servo_damping))
