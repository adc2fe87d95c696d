"""The one loop runtime (vcmd.realtime.RealtimeSession): its overrun rule and its process settings.

All in virtual time: a scripted clock reports the latenesses a loaded machine would, and
nothing sleeps.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import inspect
import sys

import pytest

from vcmd import bench, config, daemon, job
from vcmd.clock import DevicePacedClock, RealClock, VirtualClock, make_clock
from vcmd.config import RealtimeConfig
from vcmd.controller import Controller, build_devices
from vcmd.realtime import RESYNC_PERIODS, RealtimeSession
from vcmd.supervisor import FaultCause
from vcmd.telemetry import Telemetry

from .conftest import SMALL_XY

DT = 1e-3
LIMIT = 5
#: the session's settings, asked of the kernel without privileges (none of them is refused)
UNPRIVILEGED = RealtimeConfig(priority=0, lock_memory=False)


class ScriptedClock:
    """A real-time clock in name: wait(n) returns the next scripted lateness at once."""

    realtime = True
    woke_at = None

    def __init__(self, latenesses, dt: float = DT):
        self.dt = dt
        self.latenesses = list(latenesses)
        self.resyncs: list[int] = []
        self.started = 0

    def start(self) -> None:
        self.started += 1

    def wait(self, n: int) -> float:
        return self.latenesses[n] if n < len(self.latenesses) else 0.0

    def resync(self, periods: int) -> int:
        self.resyncs.append(periods)
        return periods


class Axis:
    def __init__(self, name: str, enabled: bool):
        self.name, self.enabled = name, enabled


class StubController:
    """What the rule needs of a controller: its faults, its axes' enabled flags, and trip()."""

    def __init__(self, enabled: bool):
        self.axes = [Axis("x", enabled), Axis("y", False)]
        self.faults: list = []

    def trip(self, axis: str, cause, detail: str = ""):
        self.faults.append((axis, cause, detail))
        for a in self.axes:
            a.enabled = False


def run(session: RealtimeSession, ticks: int, on_tick=None) -> list[float]:
    session.start()
    out = []
    for n in range(ticks):
        out.append(session.wait(n))
        if on_tick is not None:
            on_tick(n)
    return out


def late_periods(k: float) -> float:
    return k * DT


# -- the rule ---------------------------------------------------------------------------------

def test_every_overrun_is_counted_and_a_run_trips_an_enabled_loop():
    clock = ScriptedClock([0.0, late_periods(2), 0.0] + [late_periods(1.5)] * 10)
    ctl = StubController(enabled=True)
    lost = []
    s = RealtimeSession(clock, max_consecutive_overruns=LIMIT, controller=ctl, on_rate_lost=lost.append)
    run(s, 13)
    assert s.overruns == 11                            # the blemish at tick 1 counts too
    assert len(ctl.faults) == 1                        # latched once, at the run's 5th tick
    axis, cause, detail = ctl.faults[0]
    assert (axis, cause) == ("all", FaultCause.LOOP_OVERRUN) and cause == "loop overrun"
    assert "5 ticks in a row" in detail
    assert lost and "5 ticks in a row" in lost[0] and len(lost) == 1
    assert s.missed_ticks == 0 and clock.resyncs == []


def test_trips_at_the_limit_and_not_before():
    ctl = StubController(enabled=True)
    s = RealtimeSession(ScriptedClock([late_periods(2)] * LIMIT), max_consecutive_overruns=LIMIT, controller=ctl)
    tripped_at = []
    run(s, LIMIT, lambda n: tripped_at.append(n) if ctl.faults and not tripped_at else None)
    assert tripped_at == [LIMIT - 1]


def test_a_disabled_loop_counts_and_reports_but_does_not_trip():
    """Nothing is driven while disabled: a lost rate is reported, not latched as a fault."""
    ctl = StubController(enabled=False)
    lost = []
    s = RealtimeSession(ScriptedClock([late_periods(2)] * 50), max_consecutive_overruns=LIMIT,
                        controller=ctl, on_rate_lost=lost.append)
    run(s, 50)
    assert ctl.faults == [] and s.overruns == 50
    assert len(lost) == 1                              # once per run, when it reaches the limit


def test_enabling_during_a_run_trips_at_the_next_late_tick():
    ctl = StubController(enabled=False)
    s = RealtimeSession(ScriptedClock([late_periods(2)] * 30), max_consecutive_overruns=LIMIT, controller=ctl)

    def enable_at_20(n):
        if n == 20:
            ctl.axes[0].enabled = True
    run(s, 30, enable_at_20)
    assert len(ctl.faults) == 1
    assert "22 ticks in a row" in ctl.faults[0][2]     # tick 21, the first late one enabled


def test_one_on_time_tick_ends_the_run():
    ctl = StubController(enabled=True)
    pattern = ([late_periods(2)] * (LIMIT - 1) + [0.0]) * 10
    s = RealtimeSession(ScriptedClock(pattern), max_consecutive_overruns=LIMIT, controller=ctl)
    run(s, len(pattern))
    assert ctl.faults == [] and s.overruns == 10 * (LIMIT - 1)


def test_a_late_tick_of_exactly_one_period_is_not_an_overrun():
    s = RealtimeSession(ScriptedClock([DT] * 20), max_consecutive_overruns=LIMIT,
                        controller=StubController(enabled=True))
    run(s, 20)
    assert s.overruns == 0 and s.controller.faults == []


def test_a_long_stall_resyncs_instead_of_bursting_and_is_one_late_tick():
    """A 0.2 s stall at 1 kHz: the 200 deadlines it missed are given up, in phase; the loop is
    then on time, so the stall is one overrun, not a run that trips."""
    ctl = StubController(enabled=True)
    clock = ScriptedClock([0.0] * 10 + [0.2005] + [0.0] * 10)
    s = RealtimeSession(clock, max_consecutive_overruns=LIMIT, controller=ctl)
    run(s, 21)
    assert clock.resyncs == [200] and s.missed_ticks == 200
    assert s.overruns == 1 and ctl.faults == []
    assert s.monitor.worst_s == pytest.approx(0.2005)


def test_no_resync_up_to_the_resync_lateness():
    clock = ScriptedClock([RESYNC_PERIODS * DT, (RESYNC_PERIODS + 1) * DT])
    s = RealtimeSession(clock, max_consecutive_overruns=LIMIT)
    run(s, 2)
    assert clock.resyncs == [RESYNC_PERIODS + 1]


def test_a_loop_too_slow_for_its_rate_still_trips_through_resyncs():
    """Every tick takes three periods: lateness grows, resyncs, and never gets back on time."""
    late, lateness = [], 0.0
    for _ in range(200):
        lateness += 2 * DT
        late.append(lateness)
        if lateness > RESYNC_PERIODS * DT:
            lateness -= int(lateness / DT) * DT        # what the resync does to the next deadline
    ctl = StubController(enabled=True)
    clock = ScriptedClock(late)
    s = RealtimeSession(clock, max_consecutive_overruns=100, controller=ctl)
    run(s, 200)
    assert clock.resyncs, "never resynced"
    assert len(ctl.faults) == 1 and "100 ticks in a row" in ctl.faults[0][2]


def test_without_a_controller_the_rule_only_counts():
    s = RealtimeSession(ScriptedClock([late_periods(2)] * 20), max_consecutive_overruns=LIMIT)
    run(s, 20)
    assert s.overruns == 20


def test_the_rule_trips_a_real_controller_and_zeroes_it(write_config):
    """With vcmd's own controller (the simulator, virtual time): the trip disables every axis."""
    cfg = config.load(write_config(SMALL_XY))
    devices = build_devices(cfg)
    ctl = Controller(cfg, devices, Telemetry(list(cfg.axes), 1024, lossless=False))   # no writer
    for dev in devices.values():
        dev.open()
    try:
        while ctl.n < ctl.settle_ticks:
            ctl.tick()
        ctl.enable()
        s = RealtimeSession(ScriptedClock([2 * cfg.dt] * 10, dt=cfg.dt), max_consecutive_overruns=3,
                            controller=ctl)
        s.start()
        for n in range(10):
            s.wait(n)
            ctl.tick(None)
        assert [(f.axis, f.cause) for f in ctl.faults] == [("all", FaultCause.LOOP_OVERRUN)]
        assert not any(a.enabled for a in ctl.axes) and all(a.u == 0.0 for a in ctl.axes)
    finally:
        for dev in devices.values():
            dev.close()


# -- the process settings -----------------------------------------------------------------------

def _timer_slack_ns() -> int:
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    return int(libc.prctl(30, 0, 0, 0, 0))            # PR_GET_TIMERSLACK, this thread's


def _process_state():
    return sys.getswitchinterval(), gc.get_freeze_count(), _timer_slack_ns()


def test_the_session_applies_and_gives_back_its_settings():
    before = _process_state()
    assert before[1] == 0, "the heap was frozen before the test"
    session = RealtimeSession(ScriptedClock([]), max_consecutive_overruns=LIMIT, realtime=UNPRIVILEGED,
                              switch_interval_s=0.000123)
    assert _process_state() == before                  # constructing changes nothing
    with session as s:
        assert sys.getswitchinterval() == pytest.approx(0.000123)
        assert gc.get_freeze_count() > 0
        assert s.scheduling.timer_slack_ns == UNPRIVILEGED.timer_slack_ns != before[2]
    assert _process_state() == before
    session.close()                                    # again: nothing left to give back
    assert _process_state() == before


def test_the_session_gives_back_its_settings_when_the_loop_raises():
    before = _process_state()
    with pytest.raises(RuntimeError):
        with RealtimeSession(ScriptedClock([]), max_consecutive_overruns=LIMIT, realtime=UNPRIVILEGED):
            assert _process_state() != before
            raise RuntimeError("a bug in the loop")
    assert _process_state() == before


def test_a_failing_enter_gives_back_what_it_took(monkeypatch):
    import vcmd.realtime as rt

    released = []
    real_release = rt.release_realtime

    def release(report):
        released.append(report)
        real_release(report)
    monkeypatch.setattr(rt, "release_realtime", release)

    def refuse():
        raise MemoryError("gc.freeze")
    monkeypatch.setattr(rt.gc, "freeze", refuse)
    before = _process_state()
    with pytest.raises(MemoryError):
        with RealtimeSession(ScriptedClock([]), max_consecutive_overruns=LIMIT, realtime=UNPRIVILEGED):
            pytest.fail("entered")
    assert _process_state() == before and len(released) == 1


@pytest.mark.parametrize("clock, realtime", [(VirtualClock(DT), UNPRIVILEGED), (ScriptedClock([]), None)])
def test_virtual_time_and_nested_sessions_leave_the_process_alone(clock, realtime, monkeypatch):
    import vcmd.realtime as rt

    monkeypatch.setattr(rt, "apply_realtime", lambda cfg: pytest.fail("scheduling applied"))
    before = _process_state()
    with RealtimeSession(clock, max_consecutive_overruns=LIMIT, realtime=realtime) as s:
        assert _process_state() == before
    assert s.scheduling.policy == ("virtual time" if not clock.realtime else "SCHED_OTHER")


def test_run_serve_and_bench_use_the_session_and_nothing_else():
    """One runtime: none of the three loops sets scheduling, the switch interval or the
    collector itself, nor counts overruns on its own."""
    for module in (job, daemon, bench):
        src = inspect.getsource(module)
        assert "RealtimeSession(" in src, module.__name__
        for own in ("apply_realtime(", "release_realtime(", "setswitchinterval(", "gc.freeze(",
                    "OverrunMonitor(", "resync("):
            assert own not in src, (module.__name__, own)


# -- the clocks ---------------------------------------------------------------------------------

class PacingDevice:
    paces_loop = True
    pacing = True

    def frame_lateness_s(self) -> float:
        return 0.0004


def test_make_clock_picks_the_loops_clock():
    rt = RealtimeConfig()
    assert isinstance(make_clock(True, DT, rt, [PacingDevice()]), VirtualClock)
    assert isinstance(make_clock(False, DT, rt, [object()]), RealClock)
    paced = make_clock(False, DT, rt, [object(), PacingDevice()])
    assert isinstance(paced, DevicePacedClock) and paced.wait(0) == 0.0004


def test_clocks_resync():
    real = RealClock(DT)
    t0 = real.t0
    assert real.resync(7) == 7 and real.t0 == pytest.approx(t0 + 7 * DT)
    assert VirtualClock(DT).resync(7) == 0
    paced = DevicePacedClock(DT, [PacingDevice()])
    assert paced.resync(7) == 0                        # the board's frames are the ticks
