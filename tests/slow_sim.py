"""Sim drivers for the real-time tests: reads that stall from a given tick on (a loop that has lost
its rate), and a signal that arrives while a job makes the bench safe (test helpers)."""

from __future__ import annotations

import os
import signal
import time

from vcmd.hal.sim import SimDriver

STALL_FROM_TICK = 300
STALL_S = 0.003


class StallingSim(SimDriver):
    simulated = False          # real time: stalls only mean something on a real clock

    def read(self):
        if self.ticks >= STALL_FROM_TICK:
            time.sleep(STALL_S)
        return super().read()


#: what every read of SlowSim takes [s]: five periods at 10 kHz
SLOW_READ_S = 0.0005


class SlowSim(SimDriver):
    """The simulator on a machine too slow for 10 kHz: every read takes SLOW_READ_S, in virtual
    time and real time alike, so the rate check measures a tick the period cannot hold."""

    def read(self):
        time.sleep(SLOW_READ_S)
        return super().read()


class SignalOnDisableSim(SimDriver):
    """A sim driver that sends its own process ``SIGNAL`` the first time the job's ``finally``
    disables it: a kill (or a second Ctrl-C) arriving while the job makes the bench safe.
    It counts what the finally did to it after that (test helper)."""

    SIGNAL = signal.SIGTERM
    instances: list["SignalOnDisableSim"] = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.signalled = False
        self.disables_after_signal = 0
        self.closed = False
        SignalOnDisableSim.instances.append(self)

    def disable(self) -> None:
        if self.ticks and not self.signalled:     # not open()'s own disable: the job's teardown
            self.signalled = True
            os.kill(os.getpid(), self.SIGNAL)
        elif self.signalled:
            self.disables_after_signal += 1
        super().disable()

    def close(self) -> None:
        super().close()
        self.closed = True
