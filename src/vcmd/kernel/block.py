"""A block of virtual-time ticks in one call: the simulator and the controller, tick after tick.

In virtual time nothing waits, so the only reasons to come back to Python are the things
only Python may do. The block ends after ``count`` ticks (the caller's next command, event,
progress report or recording flush), or early, saying why:

=================  ==============================================================
``BLOCK_DONE``     ``count`` ticks ran
``BLOCK_FAULT``    a protection tripped in the last tick: Python latches and reports it
``BLOCK_RING``     the telemetry ring is full: Python waits for the writer (lossless)
``BLOCK_NOISE``    the simulator's noise buffer needs its next blocks drawn
``BLOCK_REDISC``   a coil's resistance moved: Python rediscretises its plant
=================  ==============================================================

Each tick is exactly what ``Controller.tick`` does with the simulator as its one device:
``SimDriver.read()``, the samples into the workspace, :func:`.tick.control_tick`,
``SimDriver.write()``.
"""

from __future__ import annotations

from . import kernel
from .layout import PL_REDISC, PLANT_BLOCK, SIM_CHANNEL_WORDS, SIM_CMD, SIM_ENABLED, SIM_HEADER, SIM_N
from .plant import noise_room, sim_read
from .tick import control_tick

BLOCK_DONE = 0
BLOCK_FAULT = 1
BLOCK_RING = 2
BLOCK_NOISE = 3
BLOCK_REDISC = 4


@kernel
def run_block(sw, noise, ws, ring, head, room, n0, count, dt, sense_at, cmd_at):
    """Up to ``count`` ticks from tick ``n0``; rows from ring slot ``head % len(ring)`` on, at
    most ``room`` of them. Returns ``(ticks done, BLOCK_* why it stopped)``."""
    cap = ring.shape[0]
    nch = int(sw[SIM_N])
    samples = SIM_HEADER + SIM_CHANNEL_WORDS * nch
    plants = samples + 3 * nch
    done = 0
    while done < count:
        if done >= room:
            return done, BLOCK_RING
        if not noise_room(sw, noise):
            return done, BLOCK_NOISE
        sim_read(sw, noise)
        for j in range(3 * nch):
            ws[sense_at + j] = sw[samples + j]
        events = control_tick(ws, ring, (head + done) % cap, (n0 + done) * dt)
        if sw[SIM_ENABLED] != 0.0:             # disabled, the simulator ignores commands
            for k in range(nch):
                sw[SIM_HEADER + SIM_CHANNEL_WORDS * k + SIM_CMD] = ws[cmd_at + k]
        done += 1
        if events:
            return done, BLOCK_FAULT
        for k in range(nch):
            if sw[plants + PLANT_BLOCK * k + PL_REDISC] != 0.0:
                return done, BLOCK_REDISC
    return done, BLOCK_DONE
