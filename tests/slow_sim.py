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
