"""PID behaviour: anti-windup, bumpless reset, no derivative kick, ZN helper."""

from __future__ import annotations

import math

import pytest

from vcmd.config import CoilConfig, StageConfig
from vcmd.pid import PID
from vcmd.tuning import ultimate_gain, ziegler_nichols


def test_integral_is_clamped_to_the_room_left():
    pid = PID(0.0, 1000.0, 0.0, 1e-3)
    for _ in range(10000):
        out = pid.update(1.0, 0.0, -0.5, 0.3)
    assert out == pytest.approx(0.3)
    assert pid.i == pytest.approx(0.3)         # no windup beyond the limit
    out = pid.update(-1.0, 0.0, -0.5, 0.3)     # error reverses: the output comes off the limit at once
    assert out < 0.3


def test_reset_is_bumpless():
    pid = PID(100.0, 10.0, 5.0, 1e-3)
    pid.reset(0.002)
    out = pid.update(0.002, 0.002)
    assert out == 0.0 and pid.p == 0.0 and pid.i == 0.0 and pid.d == 0.0


def test_no_derivative_kick_on_a_setpoint_step():
    pid = PID(0.0, 0.0, 10.0, 1e-3)
    pid.reset(0.0)
    assert pid.update(1.0, 0.0) == 0.0         # setpoint jumped, measurement did not


def test_derivative_damps_motion_relative_to_the_path():
    pid = PID(0.0, 0.0, 10.0, 1e-3, derivative_filter_hz=1e5)
    pid.reset(0.0)
    out = pid.update(0.0, 1e-3, setpoint_rate=1.0)     # moving at 1 m/s, as the path asks
    assert out == pytest.approx(0.0, abs=1e-9)
    pid.reset(0.0)
    out = pid.update(0.0, 1e-3)                         # moving at 1 m/s, path at rest
    assert out == pytest.approx(-10.0, rel=1e-3)


def test_gain_change_keeps_the_integral():
    pid = PID(1.0, 100.0, 0.0, 1e-3)
    for _ in range(100):
        pid.update(1.0, 0.0)
    before = pid.i
    pid.set_gains(2.0, 50.0, 0.0)
    assert pid.i == before


def test_ziegler_nichols_from_the_model():
    coil = CoilConfig(resistance_ohm=9.1, inductance_h=0.0042, force_constant_n_per_a=8.81)
    stage = StageConfig(stiffness_n_per_m=3688.0, damping_n_s_per_m=3.91, mass_kg=6.335)
    ku, tu = ultimate_gain(coil, stage, 10000.0)
    # the loop's delay acts as negative damping c_eff = c - alpha kp tau on this lightly damped
    # stage: P-only goes unstable near kp = c / (alpha tau), tau about 1.5 ticks plus the amplifier
    tau = 1.5e-4 + 1 / (2 * math.pi * 2000.0)
    assert 0.5 * 3.91 / (8.81 * tau) < ku < 3.91 / (8.81 * 1.5e-4)
    omega = math.sqrt((3688.0 + 8.81 * ku) / 6.335)
    assert tu == pytest.approx(2 * math.pi / omega, rel=0.05)
    gains = ziegler_nichols(ku, tu)
    assert gains["kp"] == pytest.approx(0.6 * ku)
    assert gains["ki"] == pytest.approx(gains["kp"] / (0.5 * tu))
    assert gains["kd"] == pytest.approx(gains["kp"] * 0.125 * tu)
    with pytest.raises(ValueError):
        ziegler_nichols(ku, tu, "bogus")
