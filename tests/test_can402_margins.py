"""The PID gains of config/can-emulated.yaml are still stable at 1 kHz with the bus's delay.

They were tuned at 10 kHz on the simulator. Over CAN the loop runs at 1 kHz
and a target reaches the coil one period later (synchronous RPDO, applied at
the next SYNC). This computes the loop gain ``L = C(z) P(z) z^-1`` of the
PID (with its derivative filter) on the true plant - stage, coil and the
drive's current loop - sampled with a zero-order hold, taking the estimate
as the position, and checks classical margins. The estimator's own
dynamics are left out here; the end-to-end run covers them.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from vcmd.config import loads
from vcmd.hal.plant import AxisPlant
from vcmd.hal.sim import SimDriver

from .can402_rig import CONFIG


def loop_gain(rate_hz: float, delay: int, pid) -> tuple[np.ndarray, np.ndarray]:
    dt = 1.0 / rate_hz
    params = SimDriver.plant_params(SimDriver.Options(stage="biflex-xy"), "x")
    a, b = AxisPlant(params, dt).matrices(params.resistance_ohm, False)
    n = a.shape[0]
    block = np.zeros((n + 1, n + 1))
    block[:n, :n], block[:n, n] = a * dt, b[:, 0] * dt       # current command only, ZOH
    e = expm(block)
    phi, gam = e[:n, :n], e[:n, n]
    w = np.logspace(0.0, math.log10(math.pi * rate_hz * 0.999), 4000)
    z = np.exp(1j * w * dt)
    plant = np.array([np.linalg.solve(zz * np.eye(n) - phi, gam)[0] for zz in z])
    beta = 1.0 - math.exp(-2.0 * math.pi * pid.derivative_filter_hz * dt)
    c = pid.kp + pid.ki * dt / (1 - 1 / z) + pid.kd * (1 - 1 / z) / dt * beta / (1 - (1 - beta) / z)
    return w / (2 * math.pi), c * plant * z ** (-delay)


def test_gains_keep_their_margins_at_1_khz_with_one_period_of_delay():
    cfg = loads(CONFIG.read_text(encoding="utf-8"))
    assert cfg.loop.rate_hz == 1000
    f, L = loop_gain(cfg.loop.rate_hz, 1, cfg.axes["x"].pid)
    mag, phase = np.abs(L), np.degrees(np.unwrap(np.angle(L)))
    above = f > 15.0                                       # past the resonance and the integrator
    cross = np.where(np.diff(np.sign(mag[above] - 1.0)))[0]
    assert len(cross) == 1
    k = np.flatnonzero(above)[cross[0]]
    phase_margin = (phase[k] + 180.0) % 360.0
    wrap = np.where(np.diff(np.floor((phase[above] + 180.0) / 360.0)))[0]
    j = np.flatnonzero(above)[wrap[0]]
    gain_margin_db = -20.0 * math.log10(mag[j])
    assert 20.0 < f[k] < 50.0                              # crossover near 30 Hz, as at 10 kHz
    assert phase_margin >= 35.0, phase_margin              # measured: 41 deg (59 deg at 10 kHz)
    assert gain_margin_db >= 8.0, gain_margin_db           # measured: 11.5 dB at 104 Hz


def test_held_tpdos_are_not_taken_for_a_frozen_converter():
    """A missed TPDO repeats the last reading exactly, up to max_missed_tpdo times: the
    frozen-reading check (10 ms = 10 ticks here, 20 at least) must allow that many, and only that many."""
    from .can402_rig import Rig

    rig = Rig(max_missed_tpdo=20)
    assert all(a.frozen_ticks == 22 for a in rig.ctl.axes)     # held 20, then two more repeats
    default = Rig()
    assert all(a.frozen_ticks == 20 for a in default.ctl.axes)  # 1 held: the 20-sample floor rules
