"""Ziegler-Nichols tuning, as the paper used (section 6), from the model instead of a test rig.

The classic procedure raises a P-only gain until the loop oscillates
steadily, and reads the ultimate gain Ku and period Tu. On a flexure stage
with only a spring and a mass, a P loop never goes unstable by itself; what
makes it oscillate is the sampled loop's own lag: one tick of computation
delay, the zero-order hold of the DAC and the current amplifier's bandwidth.
:func:`ultimate_gain` finds Ku and Tu from exactly that loop.

The rules give aggressive gains (quarter-amplitude decay for ``classic``);
they are a starting point, as in the paper, not vcmd's shipped gains.
"""

from __future__ import annotations

import math

import numpy as np

from .config import CoilConfig, StageConfig

RULES = {
    #            kp/Ku  Ti/Tu  Td/Tu
    "classic": (0.60, 0.50, 0.125),
    "pessen": (0.70, 0.40, 0.15),
    "some-overshoot": (0.33, 0.50, 0.33),
    "no-overshoot": (0.20, 0.50, 0.33),
}


def ultimate_gain(coil: CoilConfig, stage: StageConfig, rate_hz: float,
                  amplifier_bandwidth_hz: float = 2000.0) -> tuple[float, float]:
    """``(Ku [A/m], Tu [s])`` of the sampled P loop: plant, amplifier, ZOH and one tick of delay."""
    dt = 1.0 / rate_hz
    k, c, m = stage.stiffness_n_per_m, stage.damping_n_s_per_m, stage.mass_kg
    alpha = coil.force_constant_n_per_a
    wa = 2.0 * math.pi * amplifier_bandwidth_hz
    w = np.logspace(0, math.log10(math.pi / dt), 200_000)
    s = 1j * w
    plant = alpha / (m * s ** 2 + c * s + k) * wa / (s + wa)
    lag = np.exp(-s * dt) * np.exp(-s * dt / 2) * np.sinc(w * dt / (2 * math.pi))  # delay, ZOH
    loop = plant * lag
    phase = np.unwrap(np.angle(loop))
    crossing = np.nonzero(phase <= -math.pi)[0]
    if not len(crossing):
        raise ValueError("the loop never reaches -180 degrees below Nyquist")
    n = crossing[0]
    return 1.0 / abs(loop[n]), 2.0 * math.pi / w[n]


def ziegler_nichols(ku: float, tu: float, rule: str = "classic") -> dict[str, float]:
    """PID gains ``{"kp", "ki", "kd"}`` in vcmd's parallel form from Ku and Tu."""
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}; rules: {', '.join(RULES)}")
    a, b, c = RULES[rule]
    kp = a * ku
    ti, td = b * tu, c * tu
    return {"kp": kp, "ki": kp / ti, "kd": kp * td}
