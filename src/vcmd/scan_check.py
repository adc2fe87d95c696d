"""Is a setpoint path safe to drive? One check for ``vcmd run --scan`` and the daemon.

A scan is refused *before* any current flows when its reference leaves an
axis's position limits, or when the model feedforward it implies,
``i_ff = (m r'' + c r' + k r) / alpha``, needs more than the axis's current
limit. Refused, never clamped: a clamped reference is a path the user did
not ask for, and a clamped current is a following-error fault waiting to
happen a few hundred milliseconds into the scan.

The check holds over the whole path; it never trusts samples alone. A
sampled check sees only its samples: a 50 mm, 999.5 Hz sine sampled at
2 kHz looks like a slow one and passed, demanding 15,900 A. Every shape of
the spec language carries its :class:`~vcmd.trajectory.ShapeBounds`
(position range, largest speed, acceleration and jerk, from its parameters):

* position: the shape's range, and during the blend-in the range spanned by
  the start position and the shape (the blend is a convex mix of the two);
* current: for a pure sinusoid the exact maximum ``|k_ff off| + A |k_ff -
  m_ff w^2 + j c_ff w|`` (a phasor's magnitude). For the other shapes the
  bound ``k_ff max|r| + c_ff max|r'| + m_ff max|r''|`` first; where that
  is too loose to pass, and always for the blend-in from the start
  position, the current is evaluated on a grid over one span of the path (a
  period, the time to its final value, or the blend) and the largest value
  is raised by the most the current can change between two grid points,
  ``L h / 2``, with ``L`` the bound on ``|d i_ff / dt| = |m_ff r''' + c_ff
  r'' + k_ff r'|`` (during the blend-in, ``r = p0 + w (f - p0)`` and its
  derivatives bounded with the quintic's largest ``|w'|``, ``|w''|`` and
  ``|w'''|``). The grid is fine enough for a margin of 1 % of the limit
  (within :data:`MAX_POINTS` points, a wider margin past that);
* aliasing: the shape's fastest content (its frequency, or a corner's, an
  edge's or the blend-in's time scale) must have at least
  :data:`SAMPLES_PER_PERIOD` loop ticks per period. A faster spec cannot be
  followed by the loop at all, whatever the limits say.
* no jump: a scan without a blend-in (``ramp=0``) must start where each of its
  axes is, within :data:`JUMP_TOLERANCE_M`: its reference is the shape itself
  from the first tick on.

``vcmd run`` and ``vcmd serve`` call the same functions, so a spec the
daemon refuses is refused by a single job too, with the same words. Each
``axis`` is anything with the controller's envelope attributes: ``x_low``,
``x_high`` [m], ``i_max`` [A] and the feedforward coefficients ``ff_m``,
``ff_c``, ``ff_k`` (:class:`vcmd.controller.Axis` has them).
"""

from __future__ import annotations

import math
from typing import Callable, Mapping

import numpy as np

from .errors import Refused
from .trajectory import (SMOOTH_W1_MAX, SMOOTH_W2_MAX, SMOOTH_W3_MAX, AxisTrajectory, Scan, ShapeBounds,
                         bounds_of, kernel_form)
from .units import format_milli, format_milli_range

#: the largest step of the reference a scan without a blend-in (ramp=0) may start with
JUMP_TOLERANCE_M = 1e-6
#: the fewest loop ticks per period of a scan's fastest content
SAMPLES_PER_PERIOD = 20
#: a sampled current check's grid: fine enough for a margin of this share of the limit ...
MARGIN_SHARE = 0.01
#: ... within these many points
MIN_POINTS, MAX_POINTS = 200, 20_000


def check_position(axis, name: str, p: float, what: str) -> None:
    """Refuse a reference ``p`` [m] outside the axis's position limits."""
    if not axis.x_low <= p <= axis.x_high:
        raise Refused(f"{what}: {format_milli(p, 'm', '.4g')} is outside axis {name}'s limits "
                      f"{format_milli_range(axis.x_low, axis.x_high, 'm')} (refused, not clamped)")


def check_current(axis, name: str, r: float, rd: float, rdd: float, what: str) -> None:
    """Refuse a reference whose feedforward current bound exceeds the axis's current limit."""
    _check_need(axis, name, abs(axis.ff_k * r) + abs(axis.ff_c * rd) + abs(axis.ff_m * rdd), what)


def _check_need(axis, name: str, need: float, what: str) -> None:
    if not need <= axis.i_max:
        amount = f"{need:.3g} A" if math.isfinite(need) else "more than 1.8e+308 A"
        raise Refused(f"{what}: needs {amount} of feedforward on axis {name}, above its "
                      f"{axis.i_max:g} A limit (refused)")


def current_bound(axis, b: ShapeBounds) -> float:
    """The largest feedforward current [A] the shape can ask of ``axis`` (exact for a sinusoid)."""
    if b.sine is not None:
        a, w, off = b.sine
        return abs(axis.ff_k * off) + a * math.hypot(axis.ff_k - axis.ff_m * w * w, axis.ff_c * w)
    return axis.ff_k * max(abs(b.low), abs(b.high)) + axis.ff_c * b.v_max + axis.ff_m * b.a_max


def blend_bounds(b: ShapeBounds, p0: float, ramp_s: float) -> ShapeBounds:
    """Bounds of ``r = p0 + w g`` (``g = f - p0``, ``0 <= w <= 1``) over a blend-in of ``ramp_s``.

    ``r' = w' g + w f'``, ``r'' = w'' g + 2 w' f' + w f''`` and
    ``r''' = w''' g + 3 w'' f' + 3 w' f'' + w f'''``; ``r`` stays between ``p0`` and the shape.
    """
    gap = max(abs(b.low - p0), abs(b.high - p0))            # the largest |f - p0|
    w1, w2, w3 = SMOOTH_W1_MAX / ramp_s, SMOOTH_W2_MAX / ramp_s ** 2, SMOOTH_W3_MAX / ramp_s ** 3
    return ShapeBounds(min(p0, b.low), max(p0, b.high), w1 * gap + b.v_max,
                       w2 * gap + 2.0 * w1 * b.v_max + b.a_max, max(b.f_max_hz, 1.0 / ramp_s),
                       j_max=w3 * gap + 3.0 * w2 * b.v_max + 3.0 * w1 * b.a_max + b.j_max, span_s=ramp_s)


def sampled_current_bound(axis, at: Callable[[float], tuple[float, float, float]], b: ShapeBounds) -> float:
    """The largest feedforward current [A] of ``at(t)`` over ``[0, b.span_s]``, on a grid, raised by
    the most it can change between two grid points (from ``b``'s bounds on r', r'' and r''')."""
    slope = axis.ff_m * b.j_max + axis.ff_c * b.a_max + axis.ff_k * b.v_max     # bound on |d i_ff / dt|
    span = b.span_s
    if not math.isfinite(slope * span):
        return math.inf
    wanted = math.ceil(slope * span / (2.0 * MARGIN_SHARE * axis.i_max)) + 1
    points = int(min(max(wanted, MIN_POINTS), MAX_POINTS))
    h = span / (points - 1)
    worst = 0.0
    for t in np.linspace(0.0, span, points):
        r, rd, rdd = at(float(t))
        worst = max(worst, abs(axis.ff_m * rdd + axis.ff_c * rd + axis.ff_k * r))
    return worst + slope * h / 2.0


def check_bounds(axis, name: str, b: ShapeBounds, what: str, rate_hz: float | None,
                 at: Callable[[float], tuple[float, float, float]] | None = None) -> None:
    """Position and aliasing from the bounds; the current from them, or from ``at`` on a grid with
    its margin where the bounds alone are too loose to pass (any shape but a sinusoid)."""
    check_position(axis, name, b.low, what)
    check_position(axis, name, b.high, what)
    if rate_hz is not None and b.f_max_hz * SAMPLES_PER_PERIOD > rate_hz:
        raise Refused(f"{what}: has content at {b.f_max_hz:.4g} Hz on axis {name}, faster than a "
                      f"{rate_hz:g} Hz loop can follow ({rate_hz / SAMPLES_PER_PERIOD:g} Hz at most: "
                      f"{SAMPLES_PER_PERIOD} ticks per period; refused)")
    need = current_bound(axis, b)
    if need > axis.i_max and b.sine is None and at is not None and b.span_s > 0:
        need = sampled_current_bound(axis, at, b)
    _check_need(axis, name, need, what)


def check_finite(name: str, shape, b: ShapeBounds, what: str) -> None:
    """Refuse a shape whose time scale or parameters are not finite numbers.

    Bounds are worked out from the parameters, and an infinite time scale makes them small, not
    large: a raster at 5e-324 Hz has a half period of 0.5 / 5e-324 = inf, so its line steps'
    speed bound is pitch / inf = 0 and it passed every check, then drove r = nan from the first
    tick (0 * inf), a fault that disabled both axes.
    """
    form = kernel_form(shape)
    numbers = [b.low, b.high, b.v_max, b.a_max, b.f_max_hz, b.j_max, *(form[1] if form else ())]
    if not math.isfinite(b.span_s) or any(math.isnan(v) for v in numbers) \
            or (form is not None and not all(math.isfinite(v) for v in form[1])):
        raise Refused(f"{what}: axis {name}'s path has a time scale or parameter that is not a finite "
                      "number (a frequency, rise, corner or turn too close to 0?); refused")


def check_scan(scan: Scan, axes: Mapping[str, object], *, rate_hz: float | None = None,
               starts: Mapping[str, float] | None = None) -> None:
    """Raise :class:`~vcmd.errors.Refused` if ``scan`` breaks any axis's limits anywhere.

    ``rate_hz`` adds the aliasing check; ``starts`` (axis -> position [m]) the blend-in from
    where each axis is.
    """
    try:
        _check_scan(scan, axes, rate_hz, starts)
    except ArithmeticError as err:
        what = "a division by zero" if isinstance(err, ZeroDivisionError) else "an overflow"
        raise Refused(f"scan {scan.spec}: out of range ({what} checking the path; refused)") from None


def _check_scan(scan: Scan, axes: Mapping[str, object], rate_hz: float | None,
                starts: Mapping[str, float] | None) -> None:
    what = f"scan {scan.spec}"
    ramp = scan.ramp_s
    if not (math.isfinite(ramp) and ramp >= 0.0):
        raise Refused(f"{what}: its blend-in time {ramp:g} s is not a finite time (refused)")
    for name, shape in scan.shapes.items():
        axis = axes[name]
        b = bounds_of(shape)
        if b is None:
            raise Refused(f"{what}: axis {name}'s shape has no bounds to check (refused)")
        check_bounds(axis, name, b, what, rate_hz, shape)
        check_finite(name, shape, b, what)
        if starts and name in starts and scan.ramp_s > 0:
            blend = AxisTrajectory(shape, 0.0, starts[name], scan.ramp_s)
            check_bounds(axis, name, blend_bounds(b, starts[name], scan.ramp_s), f"{what} (blend-in)",
                         rate_hz, blend.at)
        elif starts and name in starts:
            check_no_jump(name, shape, starts[name], what)


def check_no_jump(name: str, shape, start: float, what: str) -> None:
    """Without a blend-in (ramp=0) the reference is the shape from the first tick on: refuse a
    shape that does not start where the axis is. Was: held at 4 mm, ``sine:axis=x,amplitude=1mm,
    frequency=1Hz,offset=-3mm,ramp=0`` was accepted and its 7 mm step of the reference tripped
    the following error on the first tick; with a wider following-error limit it is driven at
    the current clamp."""
    p0 = shape(0.0)[0]
    if not abs(p0 - start) <= JUMP_TOLERANCE_M:
        raise Refused(f"{what}: without a blend-in (ramp 0 s) axis {name}'s reference would jump from "
                      f"{format_milli(start, 'm', '.4g')} to {format_milli(p0, 'm', '.4g')} on the first "
                      "tick; give a ramp (a step: a later at), or start the shape where the axis is (refused)")
