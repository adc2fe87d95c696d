"""Would these PID gains hold the stage? The axis's own model answers, before they are applied.

Run-time gains (``vcmctl gains``) come from people and scripts in a hurry. A gain set far past
what the stage can take does not trip any protection: the loop goes bang-bang at the current
clamp, reversing hundreds of times a second, and every limit is respected while the stage
shakes. So a gain change is checked on the axis's model first and refused when the model says
the loop it closes would be unstable.

The model is the closed loop as the controller runs it, linear (no clamps), on the
estimate taken as the true position:

* the stage ``m x'' + c x' + k x = alpha u``, discretised exactly with a zero-order hold of the
  command over one period;
* one period of transport delay on the command (the converters, the computation and the
  amplifier's own lag together are about a sample; without it a loop is stable on paper at
  gains the bench cannot hold: 100x sim-xy's gains at 10 kHz);
* the PID of :mod:`vcmd.pid`: integral ``I += ki e dt``, derivative on the measurement
  through the first-order low-pass ``d += beta (kd (-dx/dt) - d)``.

With state ``s = [x, v, I, d, x_prev, u_prev]`` one tick is ``s' = T s``; the loop is stable when
every eigenvalue of ``T`` lies inside the unit circle. The radius is reported with the refusal.
sim-xy's commissioned gains give 0.9965 at 10 kHz and 0.983 at 2 kHz; ten times them at 2 kHz,
1.05: refused.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from .config import AxisConfig


def closed_loop_matrix(cfg: AxisConfig, dt: float, kp: float, ki: float, kd: float) -> np.ndarray:
    """One tick of the linear closed loop, ``s' = T s`` with ``s = [x, v, I, d, x_prev, u_prev]``."""
    st, coil = cfg.stage, cfg.coil
    m, c, k, alpha = st.mass_kg, st.damping_n_s_per_m, st.stiffness_n_per_m, coil.force_constant_n_per_a
    # exact ZOH discretisation of x'' = (-k x - c x' + alpha u) / m
    a = np.array([[0.0, 1.0], [-k / m, -c / m]])
    b = np.array([0.0, alpha / m])
    block = np.zeros((3, 3))
    block[:2, :2] = a * dt
    block[:2, 2] = b * dt
    e = expm(block)
    ad, bd = e[:2, :2], e[:2, 2]
    beta = 1.0 - math.exp(-2.0 * math.pi * cfg.pid.derivative_filter_hz * dt)
    X, V, I, D, XP, UP = range(6)
    i_new = np.zeros(6)
    i_new[I] = 1.0
    i_new[X] = -ki * dt                                   # I_n = I + ki (0 - x) dt
    d_new = np.zeros(6)
    d_new[D] = 1.0 - beta                                 # d_n = d + beta (d_raw - d)
    d_new[X] = -beta * kd / dt                            # d_raw = kd (0 - (x - x_prev) / dt)
    d_new[XP] = beta * kd / dt
    u_new = i_new + d_new
    u_new[X] -= kp                                        # u_n = kp (0 - x) + I_n + d_n
    t = np.zeros((6, 6))
    t[X, :2], t[V, :2] = ad[0], ad[1]
    t[X, UP], t[V, UP] = bd[0], bd[1]                      # the command of the tick before
    t[I], t[D], t[UP] = i_new, d_new, u_new
    t[XP, X] = 1.0
    return t


def closed_loop_radius(cfg: AxisConfig, dt: float, kp: float, ki: float, kd: float) -> float:
    """The largest closed-loop eigenvalue magnitude: below 1 is stable."""
    return float(np.max(np.abs(np.linalg.eigvals(closed_loop_matrix(cfg, dt, kp, ki, kd)))))


def unstable_reason(cfg: AxisConfig, dt: float, kp: float, ki: float, kd: float) -> str | None:
    """Why the model says these gains would not hold the stage, or None when they would."""
    radius = closed_loop_radius(cfg, dt, kp, ki, kd)
    if radius < 1.0:
        return None
    return (f"the axis's model says kp {kp:g}, ki {ki:g}, kd {kd:g} make the loop unstable at "
            f"{1.0 / dt:g} Hz (closed-loop pole at |z| = {radius:.4f}, needs < 1)")
