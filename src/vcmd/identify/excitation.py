"""The live excitations: what current to drive for each test, sized from the config.

The daemon imports only this module (numpy, no scipy): the fits run offline, in ``vcmd identify``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..config import AxisConfig, CoilConfig, StageConfig
from ..errors import RecordingError

TESTS = ("electrical", "step", "sweep", "nonlinear")

#: the nonlinear test's DC levels, as fractions of its range, in the order driven: alternating
#: sides, so the coil warms evenly and a drift does not pass for an asymmetry
NONLINEAR_LEVELS = (0.0, 1 / 3, -1 / 3, 2 / 3, -2 / 3, 1.0, -1.0)
NONLINEAR_RAMP_S = 2.0
NONLINEAR_SETTLE_S = 1.0
NONLINEAR_CHIRP_S = 8.0
NONLINEAR_TAIL_S = 1.0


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
            return _log_chirp(t, amp, f_lo, rate, sweep_s)
        return Excitation(current, burst_s + 0.05 + sweep_s + tail,
                          f"{burst_s:g} s of {burst.description}, then a current log chirp {amp:.3g} A, "
                          f"{f_lo:.3g}-{f_hi:.3g} Hz over {sweep_s:g} s")
    if test == "nonlinear":
        return _plan_nonlinear(axis_cfg, x_room, fn, zeta, rate_hz)
    raise RecordingError(f"unknown test {test!r}; tests: {', '.join(TESTS)}")


def _log_chirp(t: float, amp: float, f_lo: float, rate: float, span_s: float) -> float:
    """The sweep's current at ``t`` into it: a log chirp from ``f_lo`` (its frequency grows as
    ``exp(rate t)``), tapered over its first and last 0.5 s of ``span_s``."""
    taper = min(1.0, t / 0.5, (span_s - t) / 0.5)
    return amp * taper * math.sin(2 * math.pi * f_lo * (math.exp(rate * t) - 1) / rate)


def _raised_cosine(t: float, span: float) -> float:
    """0 to 1 over ``span`` seconds with zero slope at both ends: a ramp that sets nothing ringing."""
    if t <= 0:
        return 0.0
    if t >= span:
        return 1.0
    return 0.5 - 0.5 * math.cos(math.pi * t / span)


def _plan_nonlinear(axis_cfg: AxisConfig, x_room: float, fn: float, zeta: float, rate_hz: float) -> Excitation:
    """A short chirp across the resonance at each of several DC deflections (NONLINEAR_LEVELS of
    ``x_room``): each level's impedance gives alpha and the local stiffness there
    (:mod:`.nonlinear_fit`). A level is reached by a raised-cosine ramp and held a second first."""
    coil, stage, lim = axis_cfg.coil, axis_cfg.stage, axis_cfg.limits
    if zeta >= 1:
        raise RecordingError("the nonlinear test sweeps across a resonance; this stage is overdamped "
                             f"(zeta = {zeta:.3g}): measure alpha(x) and k(x) with an encoder")
    dc_per_m = stage.stiffness_n_per_m / coil.force_constant_n_per_a
    reach = min(x_room, 0.5 * lim.current_a / dc_per_m)       # the DC takes at most half the current
    f_lo, f_hi = max(fn / 2, 0.1), min(2 * fn, 1000.0, rate_hz / 10)
    # the chirp's excursion is largest as it passes the resonance: there a quarter of the spacing
    # between levels, small enough that alpha(x) and k(x) hardly change over it and large enough
    # that the floor's and the cables' vibration do not bias alpha's tilt (on sim-bench, at a
    # third of this amplitude, c1 read +0.0005 against the true -0.004). A chirp passes the
    # resonance too fast to build the steady-state peak up: on the biflex stage (Q = 39) the
    # peak was 7.8 times the band edge's excursion (measured), hence "passing"
    edge = coil.force_constant_n_per_a / abs(stage.stiffness_n_per_m - stage.mass_kg * (2 * math.pi * f_lo) ** 2)
    passing = min(8.0, 1.0 / (2.0 * zeta))
    amp = min(0.1 * lim.current_a, (reach / 3 / 4) / (edge * passing))
    rate = math.log(f_hi / f_lo) / NONLINEAR_CHIRP_S
    levels = [f * reach * dc_per_m for f in NONLINEAR_LEVELS]
    step_s = NONLINEAR_RAMP_S + NONLINEAR_SETTLE_S + NONLINEAR_CHIRP_S + NONLINEAR_TAIL_S

    def current(t, levels=levels, amp=amp, f_lo=f_lo, rate=rate, step_s=step_s):
        j = int(t // step_s)
        if j >= len(levels):                       # the way back to rest
            return levels[-1] * (1.0 - _raised_cosine(t - len(levels) * step_s, NONLINEAR_RAMP_S))
        tau = t - j * step_s
        before = levels[j - 1] if j > 0 else 0.0
        dc = before + (levels[j] - before) * _raised_cosine(tau, NONLINEAR_RAMP_S)
        tc = tau - NONLINEAR_RAMP_S - NONLINEAR_SETTLE_S
        if 0 <= tc < NONLINEAR_CHIRP_S:
            dc += _log_chirp(tc, amp, f_lo, rate, NONLINEAR_CHIRP_S)
        return dc
    return Excitation(current, len(levels) * step_s + NONLINEAR_RAMP_S + 0.5,
                      f"a current chirp {amp:.3g} A, {f_lo:.3g}-{f_hi:.3g} Hz over {NONLINEAR_CHIRP_S:g} s, "
                      f"at each of {len(levels)} DC levels up to +-{max(levels):.3g} A "
                      f"(+-{1e3 * reach:.3g} mm on the configured stage)")
