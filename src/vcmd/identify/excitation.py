"""The live excitations: what current to drive for each test, sized from the config.

The daemon imports only this module (numpy, no scipy): the fits run offline, in ``vcmd identify``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..config import AxisConfig, CoilConfig, StageConfig
from ..errors import RecordingError

TESTS = ("electrical", "step", "sweep")


@dataclass(frozen=True)
class Excitation:
    """An open-loop current for ``Controller.set_excitation``, and how long to record it."""

    current: Callable[[float], float]
    duration_s: float
    description: str


def _max_compliance_m_per_a(coil: CoilConfig, stage: StageConfig, f_lo: float, f_hi: float) -> float:
    w = 2 * math.pi * np.geomspace(max(f_lo, 1e-3), f_hi, 4000)
    wn = stage.natural_frequency_rad_s
    if f_lo <= wn / (2 * math.pi) <= f_hi:
        w = np.append(w, wn)
    g = coil.force_constant_n_per_a / np.abs(stage.stiffness_n_per_m - stage.mass_kg * w ** 2
                                             + 1j * w * stage.damping_n_s_per_m)
    return float(np.max(g))


def plan_excitation(test: str, axis_cfg: AxisConfig, rate_hz: float) -> Excitation:
    """The excitation for a live test, sized from the config so the stage stays inside its limits.

    Amplitudes keep the *configured* stage's largest excursion under 30 % of the tighter
    position limit and the current under a fraction of ``limits.current_a``.
    """
    coil, stage, lim = axis_cfg.coil, axis_cfg.stage, axis_cfg.limits
    x_room = 0.3 * min(abs(lim.position_m[0]), abs(lim.position_m[1]))
    alpha, k = coil.force_constant_n_per_a, stage.stiffness_n_per_m
    wn, zeta = stage.natural_frequency_rad_s, stage.damping_ratio
    fn = wn / (2 * math.pi)
    slow_tau = 1.0 / (wn * (zeta - math.sqrt(zeta * zeta - 1))) if zeta >= 1 else 1.0 / (zeta * wn)
    if test == "electrical":
        amp = min(0.15 * lim.current_a, x_room * k / alpha)
        if zeta < 1:
            # above the resonance the stage hardly moves: a fast square wave keeps it at rest
            freq = min(max(10 * fn, 20.0), 50.0, rate_hz / 100)
        else:
            # an overdamped stage creeps: make each plateau ten slow time constants long
            freq = 1.0 / (2 * max(10 * slow_tau, 0.02))
        period = 1.0 / freq
        duration = max(1.0, 6 * period)

        def current(t, amp=amp, period=period):
            # a quarter plateau first: no net impulse, so the stage is not set ringing
            phase = (t / period + 0.25) % 1.0
            return amp if phase < 0.5 else -amp
        return Excitation(current, duration, f"current square wave +-{amp:.3g} A at {freq:.3g} Hz")
    if test == "step":
        amp = min(0.5 * lim.current_a, x_room * k / alpha)
        hold = (min(max(1.5 * slow_tau, 4 * 2 * math.pi / wn), 30.0) if zeta < 1
                else max(10 * slow_tau, 0.5))
        at = 0.1

        def current(t, amp=amp, at=at):
            return amp if t >= at else 0.0
        return Excitation(current, at + hold, f"current step of {amp:.3g} A at {at:g} s")
    if test == "sweep":
        if zeta < 1:
            f_lo, f_hi = fn / 4, 8 * fn
            tail = min(1.5 * slow_tau, 10.0)
        else:
            fk = k / stage.damping_n_s_per_m / (2 * math.pi)
            fc = stage.damping_n_s_per_m / stage.mass_kg / (2 * math.pi)
            f_lo, f_hi = min(fk, fn) / 3, max(fc, fn) * 2
            tail = 0.2
        f_lo, f_hi = max(f_lo, 0.1), min(f_hi, 1000.0, rate_hz / 10)
        amp = min(0.25 * lim.current_a, x_room / _max_compliance_m_per_a(coil, stage, f_lo, f_hi))
        sweep_s = 20.0
        rate = math.log(f_hi / f_lo) / sweep_s
        # first a short fast square wave: it shows the current loop, which L needs (module doc)
        burst = plan_excitation("electrical", axis_cfg, rate_hz)
        burst_s = min(0.2, burst.duration_s)

        def current(t, amp=amp, f_lo=f_lo, rate=rate, sweep_s=sweep_s, burst=burst.current, burst_s=burst_s):
            if t < burst_s:
                return burst(t)
            t -= burst_s + 0.05
            if t >= sweep_s or t < 0:
                return 0.0
            taper = min(1.0, t / 0.5, (sweep_s - t) / 0.5)
            return amp * taper * math.sin(2 * math.pi * f_lo * (math.exp(rate * t) - 1) / rate)
        return Excitation(current, burst_s + 0.05 + sweep_s + tail,
                          f"{burst_s:g} s of {burst.description}, then a current log chirp {amp:.3g} A, "
                          f"{f_lo:.3g}-{f_hi:.3g} Hz over {sweep_s:g} s")
    raise RecordingError(f"unknown test {test!r}; tests: {', '.join(TESTS)}")
