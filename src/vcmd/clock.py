"""The loop's clock: real time with absolute deadlines, or virtual time.

Both clocks answer the same two questions for the loop: *what time is tick
n* and *wait until tick n is due*. In virtual time the wait returns at once,
so a simulated run is as fast as the machine allows and exactly repeatable.
In real time the deadline of tick n is ``t0 + n dt`` - never "now + dt" - so
lateness does not accumulate as drift; the clock sleeps until shortly
before the deadline and spins for the last stretch, because ``sleep`` on a
stock kernel overshoots by tens of microseconds.

:func:`apply_realtime` asks the kernel for what a control loop wants
(SCHED_FIFO, locked memory, minimal timer slack) and reports what it got,
so a run on an unprivileged laptop says so instead of silently jittering.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import time
from dataclasses import dataclass, field

from .config import RealtimeConfig


class VirtualClock:
    """Ticks take no time: ``now`` is ``n dt`` and waiting is free."""

    realtime = False
    #: no wall-clock sample times: every sample is one nominal period after the last
    woke_at = None

    def __init__(self, dt: float):
        self.dt = dt
        self.start_wall = time.perf_counter()

    def start(self) -> None:
        self.start_wall = time.perf_counter()

    def wait(self, n: int) -> float:
        """Return lateness of tick ``n`` [s]: always zero in virtual time."""
        return 0.0


class RealClock:
    """Absolute deadlines on CLOCK_MONOTONIC; sleep, then spin for the last ``spin_s``."""

    realtime = True

    def __init__(self, dt: float, spin_s: float = 0.00005):
        self.dt = dt
        self.spin_s = spin_s
        self.t0 = time.monotonic()
        #: CLOCK_MONOTONIC when the last wait() returned: when that tick's sample is taken
        self.woke_at = self.t0

    def start(self) -> None:
        self.t0 = time.monotonic()

    def wait(self, n: int) -> float:
        """Block until tick ``n`` is due; return how late we woke [s] (>= 0)."""
        deadline = self.t0 + n * self.dt
        now = time.monotonic()
        ahead = deadline - now - self.spin_s
        if ahead > 0:
            time.sleep(ahead)
        while True:
            now = time.monotonic()
            if now >= deadline:
                self.woke_at = now
                return now - deadline


class OverrunMonitor:
    """Counts late ticks, keeps their sizes, and says when the loop has lost its rate.

    An overrun is a tick that started more than one period after its deadline. With
    absolute deadlines the loop catches up by itself, so one late tick is a blemish, but a
    run of them means the stage is being controlled at a lower rate than it was tuned for
    (or not at all): after ``max_consecutive`` in a row, :meth:`observe` returns the reason
    for a fault. Every overrun is kept in a histogram by size, and the first ``keep`` with
    their tick numbers.
    """

    EDGES_S = (1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1, 0.2, 0.5, 1.0)

    def __init__(self, dt: float, max_consecutive: int, keep: int = 1000):
        self.dt = dt
        self.max_consecutive = max_consecutive
        self.keep = keep
        self.count = 0
        self.consecutive = 0
        self.worst_s = 0.0
        self.events: list[tuple[int, float]] = []
        self.histogram = [0] * (len(self.EDGES_S) + 1)

    def observe(self, n: int, late_s: float) -> str | None:
        if late_s > self.worst_s:
            self.worst_s = late_s
        if late_s <= self.dt:
            self.consecutive = 0
            return None
        self.count += 1
        self.consecutive += 1
        if len(self.events) < self.keep:
            self.events.append((n, late_s))
        k = 0
        while k < len(self.EDGES_S) and late_s > self.EDGES_S[k]:
            k += 1
        self.histogram[k] += 1
        if self.consecutive == self.max_consecutive:
            return (f"{self.consecutive} ticks in a row started over a period late "
                    f"(latest {late_s * 1e3:.2f} ms)")
        return None

    def as_dict(self) -> dict:
        labels = [f"<={e * 1e3:g}ms" for e in self.EDGES_S] + [f">{self.EDGES_S[-1] * 1e3:g}ms"]
        return {"count": self.count, "worst_s": self.worst_s,
                "histogram": {lab: c for lab, c in zip(labels, self.histogram) if c},
                "first": [{"tick": n, "late_s": late} for n, late in self.events[:50]]}


def make_clock(virtual: bool, dt: float, rt: RealtimeConfig):
    return VirtualClock(dt) if virtual else RealClock(dt, rt.spin_s)


@dataclass
class SchedulingReport:
    """What the kernel granted. ``notes`` says, in words, what was refused and why."""

    policy: str = "SCHED_OTHER"
    priority: int = 0
    memory_locked: bool = False
    timer_slack_ns: int | None = None
    cpus: list[int] | None = None            # the loop thread's CPUs, when the config pinned it
    notes: list[str] = field(default_factory=list)
    previous_cpus: set[int] | None = field(default=None, repr=False)   # to restore on release

    def as_dict(self) -> dict:
        return {"policy": self.policy, "priority": self.priority, "memory_locked": self.memory_locked,
                "timer_slack_ns": self.timer_slack_ns, "cpus": self.cpus, "notes": list(self.notes)}

    @property
    def other_cpus(self) -> list[int] | None:
        """The CPUs the process had that the loop was not pinned to (for its helpers), or None."""
        if self.cpus is None or self.previous_cpus is None:
            return None
        return sorted(self.previous_cpus - set(self.cpus)) or None


_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def _libc():
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name, use_errno=True) if name else None


def apply_realtime(rt: RealtimeConfig) -> SchedulingReport:
    """Ask for the CPUs, SCHED_FIFO, mlockall and a small timer slack, for the calling thread.

    Never raises: each refusal becomes a note in the report.
    """
    report = SchedulingReport()
    libc = _libc()
    if rt.cpus:
        # Pinned first, so that a refused pin is not left running at SCHED_FIFO on a busy CPU.
        try:
            previous = os.sched_getaffinity(0)
            os.sched_setaffinity(0, set(rt.cpus))
            report.previous_cpus = previous
            report.cpus = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError) as err:
            report.notes.append(f"CPU affinity {list(rt.cpus)} refused ({getattr(err, 'strerror', None) or err}); "
                                f"this machine offers CPUs {sorted(os.sched_getaffinity(0))}")
    if rt.priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.priority))
            report.policy, report.priority = "SCHED_FIFO", rt.priority
        except (PermissionError, OSError, AttributeError) as err:
            report.notes.append(f"SCHED_FIFO {rt.priority} refused ({getattr(err, 'strerror', err)}); "
                                "give the user LimitRTPRIO or CAP_SYS_NICE")
    if rt.lock_memory:
        if libc is not None and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            report.memory_locked = True
        else:
            err = ctypes.get_errno() if libc is not None else 0
            report.notes.append(f"mlockall refused ({os.strerror(err) if err else 'no libc'}); "
                                "raise LimitMEMLOCK")
    if libc is not None:
        if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(rt.timer_slack_ns), 0, 0, 0) == 0:
            report.timer_slack_ns = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
        else:
            report.notes.append("timer slack could not be set")
    return report


def release_realtime(report: SchedulingReport) -> None:
    """Undo :func:`apply_realtime` for the calling thread (for tools that run once and go on)."""
    if report.policy == "SCHED_FIFO":
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    if report.memory_locked:
        libc = _libc()
        if libc is not None:
            libc.munlockall()
    if report.previous_cpus is not None:
        try:
            os.sched_setaffinity(0, report.previous_cpus)
        except OSError:
            pass
