"""The loop's clocks: virtual time, host deadlines, or a device's own sample clock.

Every clock answers the same questions for the loop: *wait until tick n is due, and how
late is it*, *when was it sampled* (``woke_at``), and *give up so many missed deadlines*
(``resync``). :func:`make_clock` picks the one a config needs; :class:`vcmd.realtime.
RealtimeSession` owns it while the loop runs.

* :class:`VirtualClock`: the wait returns at once, so a simulated run is as fast as the
  machine allows and exactly repeatable.
* :class:`RealClock`: the deadline of tick n is ``t0 + n dt``, never "now + dt", so lateness
  does not accumulate as drift; it sleeps until shortly before the deadline and spins for the
  last stretch, because ``sleep`` on a stock kernel overshoots by tens of microseconds.
* :class:`DevicePacedClock`: a board that streams one frame per tick paces the loop itself.
"""

from __future__ import annotations

import time

from .config import RealtimeConfig
# Kept importable from here: the emulators (vcmd.hal.emulators) and older callers use these
# names from vcmd.clock. They live with the session that uses them.
from .realtime import OverrunMonitor  # noqa: F401
from .scheduling import SchedulingReport, apply_realtime, release_realtime  # noqa: F401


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

    def resync(self, periods: int) -> int:
        """Nothing is ever late in virtual time: nothing to give up."""
        return 0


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

    def resync(self, periods: int) -> int:
        """Give up ``periods`` deadlines: every later tick is due that much later, in phase."""
        self.t0 += periods * self.dt
        return periods


class DevicePacedClock:
    """Real time paced by a device's own sample clock (a board streaming one frame per tick).

    The samples are taken on the board's clock, one nominal period apart however late the
    host comes for them, so the estimators keep their nominal dt (no ``woke_at``).

    Such a device's ``read()`` blocks until its next frame, so that read *is*
    the wait. Sleeping to host deadlines as well would make two free-running
    clocks fight: the board's crystal and CLOCK_MONOTONIC differ by tens of
    ppm, so frames would either pile up (stale samples, a delay that grows
    for the whole run) or arrive ever later than the host's deadlines
    (overruns that are not the host's fault). A tick's lateness is how long
    its frame had already waited when the loop came for it, which the device
    measures. Once a device stops pacing (its link failed), the clock falls
    back to host deadlines so the after-fault recording keeps its rate.
    """

    realtime = True
    woke_at = None                        # the samples are the board's, on its clock

    def __init__(self, dt: float, devices: list):
        self.dt = dt
        self.devices = devices
        self._fallback = None

    def start(self) -> None:
        self._fallback = None

    def wait(self, n: int) -> float:
        if self._fallback is None:
            if all(d.pacing for d in self.devices):
                return max(d.frame_lateness_s() for d in self.devices)
            self._fallback = RealClock(self.dt, RealtimeConfig().spin_s)
            self._fallback.t0 = time.monotonic() - n * self.dt
        return self._fallback.wait(n)

    def resync(self, periods: int) -> int:
        """While the board paces, its frames are the ticks and none can be skipped here; on
        the host-deadline fallback, as :meth:`RealClock.resync`."""
        return self._fallback.resync(periods) if self._fallback is not None else 0


def make_clock(virtual: bool, dt: float, rt: RealtimeConfig, devices=()):
    """The clock a loop needs: virtual time; else a device's own sample clock when any device
    paces the loop (``paces_loop``); else host deadlines."""
    if virtual:
        return VirtualClock(dt)
    paced = [d for d in devices if getattr(d, "paces_loop", False)]
    return DevicePacedClock(dt, paced) if paced else RealClock(dt, rt.spin_s)
