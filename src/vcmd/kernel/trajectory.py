"""Reference evaluation, one tick: ``(r, r', r'')`` of an axis's trajectory at time ``t``.

Every shape of :mod:`vcmd.trajectory` that the spec language makes is tagged there with a
kind and up to eight parameters (``TR_PARAMS``); this is the same arithmetic in the same
order. Powers the Python shapes take of constants (``rise ** 2``) come precomputed, since
libm's ``pow`` and a product differ in the last bit. Shapes built at run time from other
shapes (the daemon's blends and stops, an excitation) are ``SHAPE_EXTERNAL``: Python
evaluates them and leaves the result in ``TR_EXT``.
"""

from __future__ import annotations

import math

from . import kernel
from .layout import (SHAPE_CONST, SHAPE_EXTERNAL, SHAPE_RASTER, SHAPE_SINE, SHAPE_SQUARE, SHAPE_STEP,
                     SHAPE_TRIANGLE, TR_EXT, TR_KIND, TR_P0, TR_PARAMS, TR_RAMP, TR_START)

TAU = 2.0 * math.pi


@kernel
def smoothstep(s):
    """Quintic 0 -> 1 on s in [0, 1], with its first two derivatives (per unit s)."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    s2 = s * s
    return (s2 * s * (10.0 - 15.0 * s + 6.0 * s2),
            30.0 * s2 * (1.0 - 2.0 * s + s2),
            60.0 * s * (1.0 - 3.0 * s + 2.0 * s2))


@kernel
def unit_triangle(ph, corner):
    """Triangle -1..1 from 0 going up; parabolic corners over ``corner`` cycles."""
    ph = (ph + 0.25) % 1.0
    h = corner / 2.0
    g = 1.0 / (1.0 - corner)
    for j in range(3):
        c_at = 0.5 * j
        sign = -1.0 if j == 1 else 1.0
        d = ph - c_at
        if -h < d < h:
            acc = sign * 4.0 / h
            return g * (-sign + sign * 2.0 * h + 0.5 * acc * d * d), g * acc * d, g * acc
    if ph < 0.5:
        return g * (-1.0 + 4.0 * ph), 4.0 * g, 0.0
    return g * (1.0 - 4.0 * (ph - 0.5)), -4.0 * g, 0.0


@kernel
def unit_square(ph, edge, edge_sq):
    """Square -1..1 rising at phase 0; quintic edges over ``edge`` cycles."""
    ph = ph % 1.0
    for j in range(3):
        at = 0.5 * j
        d = ph - at + edge / 2.0
        if 0.0 <= d <= edge:
            w, w1, w2 = smoothstep(d / edge)
            sign = -1.0 if j == 1 else 1.0
            return -sign + 2.0 * sign * w, 2.0 * sign * w1 / edge, 2.0 * sign * w2 / edge_sq
    if ph < 0.5:
        return 1.0, 0.0, 0.0
    return -1.0, 0.0, 0.0


@kernel
def _raster_line(idx, lines, height, pitch):
    cycle = 2 * (lines - 1)
    idx %= cycle
    return -height / 2 + pitch * (idx if idx < lines else cycle - idx)


@kernel
def raster_lines(t, height, lines, half, tt, tt_sq, pitch):
    """Y steps one line per half period of X, bouncing between the first and last line."""
    k = t / half
    n = math.floor(k)
    frac = (k - n) * half
    n = int(n)
    y0 = _raster_line(n, lines, height, pitch)
    if frac < half - tt / 2 or n < 0:
        if frac < tt / 2 and n > 0:
            prev = _raster_line(n - 1, lines, height, pitch)
            w, w1, w2 = smoothstep(0.5 + frac / tt)
            return prev + (y0 - prev) * w, (y0 - prev) * w1 / tt, (y0 - prev) * w2 / tt_sq
        return y0, 0.0, 0.0
    nxt = _raster_line(n + 1, lines, height, pitch)
    w, w1, w2 = smoothstep((frac - (half - tt / 2)) / tt)
    return y0 + (nxt - y0) * w, (nxt - y0) * w1 / tt, (nxt - y0) * w2 / tt_sq


@kernel
def shape_at(ws, b, t):
    """The bare shape (no blend-in) at ``t`` seconds from the trajectory's start."""
    kind = ws[b + TR_KIND]
    q = b + TR_PARAMS
    if kind == SHAPE_CONST:
        return ws[q], 0.0, 0.0
    if kind == SHAPE_SINE:
        # amplitude, frequency, phase [cycles], offset, amplitude f, amplitude f^2
        a = TAU * (ws[q + 1] * t + ws[q + 2])
        s = math.sin(a)
        return ws[q + 3] + ws[q] * s, ws[q + 4] * (TAU * math.cos(a)), ws[q + 5] * (-TAU * TAU * s)
    if kind == SHAPE_TRIANGLE or kind == SHAPE_SQUARE:
        ph = ws[q + 1] * t + ws[q + 2]
        if kind == SHAPE_TRIANGLE:
            p, v, a = unit_triangle(ph + ws[q + 6], ws[q + 7])
        else:
            p, v, a = unit_square(ph, ws[q + 6], ws[q + 7])
        return ws[q + 3] + ws[q] * p, ws[q + 4] * v, ws[q + 5] * a
    if kind == SHAPE_STEP:
        # amplitude, at, rise, offset, rise^2
        rise = ws[q + 2]
        w, w1, w2 = smoothstep((t - ws[q + 1]) / rise)
        amp = ws[q]
        return ws[q + 3] + amp * w, amp * w1 / rise, amp * w2 / ws[q + 4]
    if kind == SHAPE_RASTER:
        # height, lines, half period, turn time, turn time^2, pitch
        return raster_lines(t, ws[q], int(ws[q + 1]), ws[q + 2], ws[q + 3], ws[q + 4], ws[q + 5])
    return ws[b + TR_EXT], ws[b + TR_EXT + 1], ws[b + TR_EXT + 2]


@kernel
def reference_at(ws, b, t):
    """``AxisTrajectory.at``: the shape, blended in from the start position over the ramp."""
    if ws[b + TR_KIND] == SHAPE_EXTERNAL:
        return ws[b + TR_EXT], ws[b + TR_EXT + 1], ws[b + TR_EXT + 2]
    tau = t - ws[b + TR_START]
    f, fd, fdd = shape_at(ws, b, tau)
    ramp = ws[b + TR_RAMP]
    if tau >= ramp:
        return f, fd, fdd
    w, w1, w2 = smoothstep(tau / ramp)
    w1 /= ramp
    w2 /= ramp * ramp
    p0 = ws[b + TR_P0]
    gap = f - p0
    return p0 + w * gap, w1 * gap + w * fd, w2 * gap + 2.0 * w1 * fd + w * fdd
