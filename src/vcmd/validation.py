"""Reference recordings from an integration that shares nothing with vcmd's own.

To score an estimator honestly the truth must not come from the same
discretisation the estimator uses. These recordings integrate the paper's
eqs. 1-2 with scipy's ``solve_ivp`` (DOP853 at tight tolerance) and sample
the result, as the paper's Simulink model did: the coil is driven by a
smooth voltage, no amplifier, so the samples are exact up to the converter
model applied afterwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.integrate import solve_ivp

from .config import CoilConfig, StageConfig


@dataclass
class Reference:
    t: np.ndarray
    v: np.ndarray
    i: np.ndarray
    x: np.ndarray


def voltage_driven_recording(coil: CoilConfig, stage: StageConfig, *, rate_hz: float, duration_s: float,
                             amplitude_v: float, frequency_hz: float, ramp_s: float = 0.0,
                             delay_s: float = 0.0,
                             resistance: Callable[[float], float] | None = None,
                             force: Callable[[float], float] | None = None,
                             rtol: float = 1e-11, atol: float = 1e-15) -> Reference:
    """Sample ``v, i, x`` of a coil driven by ``v(t) = A sin(2 pi f (t - delay))`` from ``delay_s`` on.

    Before ``delay_s`` the coil is undriven (v = 0) and the stage at rest: a quiet lead-in.

    ``resistance(t)`` lets R drift during the run (coil heating); ``force(t)``
    adds an external force (ground vibration).
    """
    R0, L, alpha = coil.resistance_ohm, coil.inductance_h, coil.force_constant_n_per_a
    k, c, m = stage.stiffness_n_per_m, stage.damping_n_s_per_m, stage.mass_kg
    w = 2.0 * math.pi * frequency_hz

    def volts(t):
        t -= delay_s
        if t <= 0.0:
            return 0.0
        env = 1.0
        if ramp_s > 0 and t < ramp_s:
            s = t / ramp_s
            env = s * s * s * (10 - 15 * s + 6 * s * s)
        return amplitude_v * env * math.sin(w * t)

    def rhs(t, y):
        x, xd, i = y
        r = resistance(t) if resistance else R0
        f = force(t) if force else 0.0
        return [xd, (alpha * i - k * x - c * xd + f) / m, (volts(t) - r * i - alpha * xd) / L]

    n = int(round(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    # DOP853's dense output (7th order) samples between its own steps; the step may not
    # straddle the start of the drive, where the voltage has a kink
    sol = solve_ivp(rhs, (0.0, t[-1]), [0.0, 0.0, 0.0], method="DOP853", t_eval=t, rtol=rtol, atol=atol,
                    max_step=max(delay_s, 1.0 / rate_hz) if delay_s else 0.05 / max(frequency_hz, 1e-3))
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    v = np.array([volts(tt) for tt in t])
    return Reference(t=t, v=v, i=sol.y[2], x=sol.y[0])
