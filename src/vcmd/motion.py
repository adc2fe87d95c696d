"""Point-to-point moves and smooth stops, as trajectory shapes ``f(tau) -> (r, r', r'')``.

The daemon's ``move`` and ``stop`` commands build their references here so
that they go through the same :class:`~vcmd.trajectory.AxisTrajectory`
machinery (and the same model feedforward) as any scan.

* :func:`move_shape`: the time-optimal trapezoidal velocity profile from rest
  to rest, limited in velocity and acceleration. The acceleration steps
  between ``+a``, 0 and ``-a``; that is finite, which is all the feedforward
  needs.
* :func:`stop_shape`: from a moving reference ``(p0, v0)`` to rest, with the
  velocity decaying along the quintic smoothstep so the peak deceleration is
  the limit and the reference ends without a jerk at rest.
"""

from __future__ import annotations

import math
from typing import Callable

from .trajectory import Shape, smoothstep

#: the quintic smoothstep's largest slope, max w'(s) on [0, 1]
_W1_MAX = 1.875


def move_duration(distance: float, v_max: float, a_max: float) -> float:
    d = abs(distance)
    if d * a_max <= v_max * v_max:
        return 2.0 * math.sqrt(d / a_max)
    return v_max / a_max + d / v_max


def move_shape(p0: float, p1: float, v_max: float, a_max: float) -> Shape:
    """Rest at ``p0`` to rest at ``p1``; then hold ``p1``."""
    d = p1 - p0
    sign = 1.0 if d >= 0 else -1.0
    dist = abs(d)
    if dist * a_max <= v_max * v_max:
        ta = math.sqrt(dist / a_max)
        tc = 0.0
    else:
        ta = v_max / a_max
        tc = (dist - v_max * ta) / v_max
    vp = a_max * ta
    t_end = 2.0 * ta + tc
    x_acc = 0.5 * a_max * ta * ta

    def shape(t: float) -> tuple[float, float, float]:
        if t <= 0.0:
            return p0, 0.0, 0.0
        if t >= t_end:
            return p1, 0.0, 0.0
        if t < ta:
            return p0 + sign * 0.5 * a_max * t * t, sign * a_max * t, sign * a_max
        if t < ta + tc:
            return p0 + sign * (x_acc + vp * (t - ta)), sign * vp, 0.0
        rem = t_end - t
        return p1 - sign * 0.5 * a_max * rem * rem, sign * a_max * rem, -sign * a_max
    return shape


def stop_duration(v0: float, a_max: float) -> float:
    return _W1_MAX * abs(v0) / a_max


def stop_shape(p0: float, v0: float, a_max: float) -> Shape:
    """Velocity ``v0 (1 - w(s))``, ``s = tau / T``: peak deceleration ``a_max``, rest after ``T``."""
    big_t = stop_duration(v0, a_max)
    if big_t <= 0.0:
        return lambda t: (p0, 0.0, 0.0)
    p_end = p0 + 0.5 * v0 * big_t

    def shape(t: float) -> tuple[float, float, float]:
        if t <= 0.0:
            return p0, v0, 0.0
        if t >= big_t:
            return p_end, 0.0, 0.0
        s = t / big_t
        s2 = s * s
        w = s2 * s * (10.0 - 15.0 * s + 6.0 * s2)
        w1 = 30.0 * s2 * (1.0 - 2.0 * s + s2)
        integral = s2 * s2 * (2.5 - 3.0 * s + s2)          # int_0^s w
        return p0 + v0 * big_t * (s - integral), v0 * (1.0 - w), -v0 * w1 / big_t
    return shape


def blend_to(old: Callable[[float], tuple[float, float, float]], target: float, t0: float,
             span: float) -> Shape:
    """From a running reference ``old(t)`` (absolute time) to rest at ``target`` over ``span``.

    ``r = (1 - w) old + w target`` with the quintic weight w: position and velocity stay
    continuous even when ``old`` is moving (a scan interrupted by SIGTERM), and the reference
    is at rest at ``target`` after ``span``. The shape takes time since ``t0``.
    """
    def shape(tau: float) -> tuple[float, float, float]:
        if tau >= span:
            return target, 0.0, 0.0
        p, v, a = old(t0 + tau)
        w, w1, w2 = smoothstep(tau / span)
        w1 /= span
        w2 /= span * span
        gap = target - p
        return p + w * gap, v + w1 * gap - w * v, a + w2 * gap - 2.0 * w1 * v - w * a
    return shape
