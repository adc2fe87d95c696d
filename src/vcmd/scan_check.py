"""Is a setpoint path safe to drive? One check for ``vcmd run --scan`` and the daemon.

A scan is refused *before* any current flows when its reference leaves an
axis's position limits, or when the model feedforward it implies,
``i_ff = (m r'' + c r' + k r) / alpha``, needs more than the axis's current
limit. Refused, never clamped: a clamped reference is a path the user did
not ask for, and a clamped current is a following-error fault waiting to
happen a few hundred milliseconds into the scan.

``vcmd run`` and ``vcmd serve`` call the same functions, so a spec the
daemon refuses is refused by a single job too, with the same words.

The pattern is sampled over its first period (at least 2 000 points, 2 kHz),
and so is the blend-in from the start position when the caller knows it.
Each ``axis`` is anything with the controller's envelope attributes:
``x_low``, ``x_high`` [m], ``i_max`` [A] and the feedforward coefficients
``ff_m``, ``ff_c``, ``ff_k`` (:class:`vcmd.controller.Axis` has them).
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from .errors import Refused
from .trajectory import Scan
from .units import format_milli, format_milli_range


def check_position(axis, name: str, p: float, what: str) -> None:
    """Refuse a reference ``p`` [m] outside the axis's position limits."""
    if not axis.x_low <= p <= axis.x_high:
        raise Refused(f"{what}: {format_milli(p, 'm', '.4g')} is outside axis {name}'s limits "
                      f"{format_milli_range(axis.x_low, axis.x_high, 'm')} (refused, not clamped)")


def check_current(axis, name: str, r: float, rd: float, rdd: float, what: str) -> None:
    """Refuse a reference whose feedforward current exceeds the axis's current limit."""
    need = abs(axis.ff_m * rdd + axis.ff_c * rd + axis.ff_k * r)
    if need > axis.i_max:
        amount = f"{need:.3g} A" if math.isfinite(need) else "more than 1.8e+308 A"
        raise Refused(f"{what}: needs {amount} on axis {name}, above its "
                      f"{axis.i_max:g} A limit (refused)")


def sample_times(scan: Scan, duration_s: float) -> np.ndarray:
    """Where to look at the pattern: its first period (or the whole scan if shorter)."""
    span = scan.duration_s if duration_s == 0 else min(duration_s, max(scan.duration_s, 1.0))
    return np.linspace(0.0, span, min(20_000, max(2_000, int(span * 2000))))


def check_scan(scan: Scan, axes: Mapping[str, object], *, duration_s: float | None = None,
               starts: Mapping[str, float] | None = None) -> None:
    """Raise :class:`~vcmd.errors.Refused` if ``scan`` breaks any axis's limits.

    ``starts`` (axis -> position [m]) adds the blend-in from where each axis is.
    """
    duration = scan.duration_s if duration_s is None else duration_s
    what = f"scan {scan.spec}"
    taus = sample_times(scan, duration)
    for name, shape in scan.shapes.items():
        axis = axes[name]
        for tau in taus:
            r, rd, rdd = shape(float(tau))
            check_position(axis, name, r, what)
            check_current(axis, name, r, rd, rdd, what)
    if starts:
        ramp = scan.ramp_s
        blend = np.linspace(0.0, ramp, 400) if ramp > 0 else ()
        for name, traj in scan.start(0.0, dict(starts)).items():
            if name not in scan.shapes:
                continue
            axis = axes[name]
            for tau in blend:
                r, rd, rdd = traj.at(float(tau))
                check_position(axis, name, r, f"{what} (blend-in)")
                check_current(axis, name, r, rd, rdd, f"{what} (blend-in)")
