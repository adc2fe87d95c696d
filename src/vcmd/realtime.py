"""One loop runtime for ``vcmd run``, ``vcmd serve`` and ``vcmd bench``: :class:`RealtimeSession`.

A real-time loop needs the same things wherever it runs: the scheduling the config asks for
(:mod:`vcmd.scheduling`), a short interpreter switch interval, the heap out of the collector's
sight, a clock (:mod:`vcmd.clock`), and one rule for ticks that come late. The session does
all of it, and gives the process back what it took on every exit path, so no caller wires
its own.

**The overrun rule** (docs/architecture.md, "Late ticks"):

1. Every tick's lateness is measured against its absolute deadline. A tick that starts more
   than one period late is an overrun; every overrun is counted, by size
   (:class:`OverrunMonitor`).
2. A tick more than :data:`RESYNC_PERIODS` periods late gives up the deadlines it missed
   (counted in :attr:`RealtimeSession.missed_ticks`) and keeps the phase. Racing through the
   backlog back to back is not control at the tuned rate either (the PID and the estimators
   assume a period between samples), and it would turn one stall into a long run of late
   ticks that rule 3 would take for a loop too slow for its rate.
3. ``loop.max_consecutive_overruns`` ticks in a row over a period late mean the loop has lost
   its rate: that is reported once per run (``on_rate_lost``), and while an axis is enabled
   it trips "loop overrun" on every axis. A disabled loop commands no current and has
   nothing to lose control of; it goes on ticking (status, recording, watchdog), and an axis
   enabled while the run lasts trips at the next late tick. A loop really too slow for its
   rate never gets back on time after a resync, so its run goes on and trips.

A single stall, however long, is one late tick under this rule. What stops the stage then is
what guards against any silence of the loop: the following-error and position checks when
it resumes, no watchdog ping for a tick over 20 ms late (``vcmd serve``), and the hardware's
own watchdogs (docs/faults.md).
"""

from __future__ import annotations

import gc
import sys
from typing import Callable

from .config import RealtimeConfig
from .scheduling import SchedulingReport, apply_realtime, release_realtime
from .supervisor import FaultCause

#: further behind than this many periods (5 ms at 10 kHz), the loop gives up the missed
#: deadlines instead of racing through them (rule 2)
RESYNC_PERIODS = 50
#: how long another Python thread may hold the GIL before the loop can take it back
SWITCH_INTERVAL_S = 0.0002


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
            return self.reason(late_s)
        return None

    def reason(self, late_s: float) -> str:
        return (f"{self.consecutive} ticks in a row started over a period late "
                f"(latest {late_s * 1e3:.2f} ms)")

    def as_dict(self) -> dict:
        labels = [f"<={e * 1e3:g}ms" for e in self.EDGES_S] + [f">{self.EDGES_S[-1] * 1e3:g}ms"]
        return {"count": self.count, "worst_s": self.worst_s,
                "histogram": {lab: c for lab, c in zip(labels, self.histogram) if c},
                "first": [{"tick": n, "late_s": late} for n, late in self.events[:50]]}


class RealtimeSession:
    """The loop's clock, its overrun rule, and the process settings a real-time loop needs.

    ``with RealtimeSession(clock, ...) as s:`` applies, when the clock is a real one and
    ``realtime`` is given: the config's scheduling for the calling thread (threads started
    later inherit it), ``switch_interval_s``, and a collection followed by ``gc.freeze()``, so
    that what is loaded by then (numpy, scipy, the config, the devices) is out of the
    collector's sight and a full collection inside the loop stays short. Leaving the block,
    by any path, unfreezes, restores the switch interval and releases the scheduling.
    :meth:`close` does the same and may be called more than once. Constructing a session
    changes nothing; a virtual clock, or ``realtime=None`` (a loop measured inside another
    session), leaves the process alone.

    In the loop, ``late = s.wait(n)`` waits for tick ``n`` and applies the overrun rule (this
    module's docstring); with a ``controller``, a lost rate trips it while an axis is enabled.
    """

    def __init__(self, clock, *, max_consecutive_overruns: int, realtime: RealtimeConfig | None = None,
                 switch_interval_s: float = SWITCH_INTERVAL_S, controller=None,
                 on_rate_lost: Callable[[str], None] | None = None, resync_periods: int = RESYNC_PERIODS):
        self.clock = clock
        self.dt = clock.dt
        self.realtime = realtime
        self.switch_interval_s = switch_interval_s
        self.controller = controller
        self.on_rate_lost = on_rate_lost
        self.max_consecutive = max_consecutive_overruns
        self.resync_s = resync_periods * clock.dt
        self.monitor = OverrunMonitor(clock.dt, max_consecutive_overruns)
        #: deadlines given up after a long stall (rule 2), never run
        self.missed_ticks = 0
        self.scheduling = SchedulingReport(policy="SCHED_OTHER" if clock.realtime else "virtual time")
        self._applied: SchedulingReport | None = None
        self._switch_interval: float | None = None
        self._frozen = False

    # -- the process settings ------------------------------------------------------------------
    def __enter__(self) -> "RealtimeSession":
        if self.realtime is None or not self.clock.realtime:
            return self
        try:
            self._applied = self.scheduling = apply_realtime(self.realtime)
            self._switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval_s)
            gc.collect()
            gc.freeze()
            self._frozen = True
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Give back what :meth:`__enter__` took, each step whatever the others do."""
        try:
            if self._frozen:
                self._frozen = False
                gc.unfreeze()
        finally:
            try:
                if self._switch_interval is not None:
                    sys.setswitchinterval(self._switch_interval)
                    self._switch_interval = None
            finally:
                if self._applied is not None:
                    applied, self._applied = self._applied, None
                    release_realtime(applied)

    # -- the loop ------------------------------------------------------------------------------
    def start(self) -> None:
        """Tick 0 is due now."""
        self.clock.start()

    def wait(self, n: int) -> float:
        """Wait for tick ``n``; count it, apply the overrun rule, resync after a long stall.
        Returns the tick's lateness [s]."""
        late = self.clock.wait(n)
        monitor = self.monitor
        lost = monitor.observe(n, late)
        if lost is not None and self.on_rate_lost is not None:
            self.on_rate_lost(lost)
        if monitor.consecutive >= self.max_consecutive and self.controller is not None:
            self._trip(late)
        if late > self.resync_s:
            self.missed_ticks += self.clock.resync(int(late / self.dt))
        return late

    def _trip(self, late: float) -> None:
        ctl = self.controller
        if not ctl.faults and any(a.enabled for a in ctl.axes):
            ctl.trip("all", FaultCause.LOOP_OVERRUN, self.monitor.reason(late))

    @property
    def overruns(self) -> int:
        return self.monitor.count
