"""The daemon's move, stop and shutdown references (vcmd.motion), in virtual time: no daemon needed."""

from __future__ import annotations

import numpy as np
import pytest

from vcmd.motion import blend_to, move_duration, move_shape, stop_duration, stop_shape
from vcmd.protocol import RequestError, decode


def _sample(shape, t_end, n=20001):
    t = np.linspace(0.0, t_end, n)
    r = np.array([shape(x) for x in t])
    return t, r[:, 0], r[:, 1], r[:, 2]


@pytest.mark.parametrize("p0,p1", [(0.0, 1e-3), (1e-3, -2e-3), (0.0, 1e-5)])
def test_move_respects_limits_and_arrives(p0, p1):
    v, a = 5e-3, 50e-3
    span = move_duration(p1 - p0, v, a)
    t, r, rd, rdd = _sample(move_shape(p0, p1, v, a), span * 1.1)
    assert r[0] == p0 and r[-1] == pytest.approx(p1, abs=1e-15)
    assert np.abs(rd).max() <= v * (1 + 1e-9) and np.abs(rdd).max() <= a * (1 + 1e-9)
    # the velocity is the derivative of the position (no jumps in r)
    assert np.allclose(np.gradient(r, t), rd, atol=a * (t[1] - t[0]) * 2)


def test_stop_is_smooth_and_within_the_deceleration():
    v0, a = 2e-3, 50e-3
    span = stop_duration(v0, a)
    t, r, rd, rdd = _sample(stop_shape(1e-3, v0, a), span * 1.2)
    assert rd[0] == v0 and rd[-1] == 0.0 and np.abs(rdd).max() <= a * (1 + 1e-6)
    assert r[-1] == pytest.approx(1e-3 + 0.5 * v0 * span)
    assert np.allclose(np.gradient(r, t), rd, atol=1e-7)


def test_blend_to_rest_keeps_position_and_velocity_continuous():
    old = lambda t: (1e-3 * np.cos(t), -1e-3 * np.sin(t), -1e-3 * np.cos(t))  # noqa: E731
    t0, span = 0.7, 0.24
    shape = blend_to(old, 0.0, t0, span)
    assert shape(0.0) == pytest.approx(old(t0))
    assert shape(span) == (0.0, 0.0, 0.0)
    t, r, rd, _ = _sample(shape, span)
    assert np.allclose(np.gradient(r, t), rd, atol=1e-6)


@pytest.mark.parametrize("line", [b'{"version":1,"cmd":"move","positions_m":{"x":NaN}}', b"[]", b"",
                                  b'{"version":1,"cmd":"status","x":1}', b'{"version":true,"cmd":"status"}',
                                  b"[" * 100 + b"]" * 100, b"\xff"])
def test_decode_refuses(line):
    with pytest.raises(RequestError):
        decode(line)
