"""A sim driver whose reads stall from a given tick on: a loop that has lost its rate (test helper)."""

from __future__ import annotations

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
