"""A late tick's sample is a late sample: the estimator steps over the true interval (issue 8).

In host-paced real time the deadlines are absolute, so an overloaded loop runs a stretch of
late ticks (each sample taken more than a period after the one before) and then catches up
with ticks back to back (each sample less than a period after the one before). Everything
here runs in virtual time: a simulator that samples "when read" advances its plant by the
interval the test says has passed, and the controller is given those sample times.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vcmd import config
from vcmd.clock import RealClock
from vcmd.hal.plant import AxisPlant
from vcmd.hal.sim import SimDriver
from vcmd.trajectory import parse_scan

from .conftest import CONFIG, SMALL_XY
from .test_run import open_controller

DT = 1e-4


class LateSampledSim(SimDriver):
    """The simulator as a host-polled DAQ: each read samples the plant ``interval`` s after the
    previous one (None: one nominal period). Vibration and XY coupling are left out."""

    samples_when_read = True

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.interval: float | None = None
        self._steppers: dict[int, list[AxisPlant]] = {}

    def _step_plants(self, noise, at):
        h = self.interval
        if h is None:
            return super()._step_plants(noise, at)
        key = int(round(h * 1e9))
        steppers = self._steppers.get(key)
        if steppers is None:
            steppers = self._steppers[key] = [AxisPlant(p.p, h) for p in self.plants]
        for plant, stepper, cmd, force in zip(self.plants, steppers, self.commands, self.external_force):
            stepper.s[:] = plant.s              # the same plant, discretised for h
            stepper.step(cmd, force)
            plant.s[:] = stepper.s
            plant.v = stepper.v
        return at


def _config(write_config):
    text = SMALL_XY.replace("driver: sim", "driver: tests.test_late_ticks:LateSampledSim")
    text = "\n".join(line for line in text.splitlines() if "vibration" not in line) + "\n"
    return config.load(write_config(text))


def _overload(late_ticks: int, extra_s: float, catch_up_s: float) -> list[float]:
    """Sample intervals of an overload: ``late_ticks`` ticks each ``extra_s`` over a period,
    then back-to-back ticks ``catch_up_s`` apart until the lateness is gone, then one tick
    that lands on its deadline again."""
    intervals = [DT + extra_s] * late_ticks
    late = late_ticks * extra_s
    while late > DT - catch_up_s:
        intervals.append(catch_up_s)
        late -= DT - catch_up_s
    intervals.append(DT - late)
    return intervals


def _run(cfg, intervals: list[float], tell_estimator: bool) -> tuple[np.ndarray, object]:
    """Settle, enable, scan for 0.5 s on time, then the given intervals, then 0.1 s on time.

    Returns |xhat - x| [m] of axis x from the start of the intervals on, and the controller.
    """
    ctl, devices = open_controller(cfg)
    dev = devices["plant"]
    while not ctl.at_rest():
        ctl.tick()
    ctl.enable()
    ctl.start_scan(parse_scan("lissajous:amplitude=1mm,fx=5Hz,fy=4Hz", ["x", "y"]))
    now = 0.0
    errors = []
    schedule = [None] * 5000 + intervals + [None] * 1000
    for k, h in enumerate(schedule):
        dev.interval = h
        now += DT if h is None else h
        ctl.tick(now if tell_estimator else None)
        if k >= 5000:
            axis = ctl.by_name["x"]
            errors.append(abs(axis.xhat - dev.plants[0].s[0]))
    return np.array(errors), ctl


def test_on_time_sample_times_change_nothing(write_config):
    """An on-time loop that reports its sample times gives the nominal estimates, bit for bit."""
    cfg = _config(write_config)
    a, _ = _run(cfg, [], tell_estimator=False)
    b, _ = _run(cfg, [], tell_estimator=True)
    assert np.array_equal(a, b)


def test_late_ticks_are_estimated_over_their_true_interval(write_config):
    """15 ms of ticks 30 us late each, then the catch-up 20 us apart: told the sample times, the
    estimate stays within a fraction of a micrometre; on the nominal dt it is off by tens.

    Afterwards both settle back within a few um: the reference is still evaluated on the
    nominal grid (t = n dt), so the catch-up is a stretch of reference played 5 times too
    fast, which the loop follows with a fast current swing.
    """
    cfg = _config(write_config)
    intervals = _overload(150, 30e-6, 20e-6)
    assert sum(intervals) == pytest.approx(len(intervals) * DT, abs=1e-9)   # back on the grid
    told, ctl = _run(cfg, intervals, tell_estimator=True)
    nominal, _ = _run(cfg, intervals, tell_estimator=False)
    assert not ctl.faults
    during = len(intervals)
    print(f"max |xhat - x| during the overload and catch-up: told {told[:during].max() * 1e6:.2f} um, "
          f"nominal dt {nominal[:during].max() * 1e6:.2f} um; after it: told "
          f"{told[during:].max() * 1e6:.2f} um, nominal dt {nominal[during:].max() * 1e6:.2f} um")
    assert told[:during].max() < 0.5e-6
    assert nominal[:during].max() > 10e-6
    assert told[during:].max() < 3e-6
    # the off-nominal steps are cached by the microsecond: a late step, a catch-up step, the last
    assert len(ctl.by_name["x"].est._steps) <= 3


def test_interval_steps_match_the_design_discretisation(write_config):
    """set_interval(dt) is the nominal step; other intervals use the same FOH discretisation."""
    from vcmd.model import discretise_foh, stage_matrices

    cfg = _config(write_config)
    ctl, _ = open_controller(cfg)
    est = ctl.by_name["x"].est
    est.set_interval(DT + 0.2e-6)
    assert est._step is est._nominal
    est.set_interval(130e-6)
    a, b = stage_matrices(cfg.axes["x"].stage)
    phi, g0, g1 = discretise_foh(a, b, 130e-6)
    p00, p01, p10, p11, b00, b01, b10, b11, h, half, gf0, gf1, lam = est._step
    assert (p00, p01, p10, p11) == tuple(phi.ravel())
    assert (b00, b10) == tuple((g0 - g1)[:, 0]) and (b01, b11) == tuple(g1[:, 0])
    assert h == 130e-6 and half == 65e-6
    assert (gf0, gf1) == tuple(g0[:, 0]) and lam == 1.0     # the force state (track_force) holds f


def test_simulator_and_paced_devices_keep_the_nominal_dt(write_config):
    """The simulator's plant advances one period per read whatever the wall clock says: its
    axes are not host-sampled, so sample times given to the tick leave their estimators alone."""
    cfg = config.load(write_config(SMALL_XY))
    ctl, _ = open_controller(cfg)
    assert not any(a.host_sampled for a in ctl.axes)
    ctl.tick(0.0)
    ctl.tick(0.005)                            # "50 periods late"
    assert all(a.est._step is a.est._nominal for a in ctl.axes)
    # a board streaming frames samples on its own clock too (built, not opened: no board needed)
    pytest.importorskip("serial")
    serial_cfg = config.load(CONFIG / "serial-emulated.yaml")
    board_ctl, _ = open_controller(serial_cfg, open_devices=False)
    assert not any(a.host_sampled for a in board_ctl.axes)


def test_real_clock_says_when_it_woke():
    clock = RealClock(DT)
    clock.start()
    late = clock.wait(0)                       # due at once: no sleep
    assert late >= 0.0 and math.isclose(clock.woke_at, clock.t0 + late, abs_tol=1e-9)
