"""The simulator, one tick: every channel's plant stepped, then the converters sampled.

The physics and why each step is exact are in :mod:`vcmd.hal.plant` and :mod:`vcmd.hal.sim`;
this is their arithmetic over a sim workspace ``sw`` (:mod:`.layout`, ``SIM_*``/``PL_*``),
in the same order, drawing from the same noise buffer, so a compiled run and a plain one
give the same recording to the bit.

The kernel cannot call the random generator or rediscretise the plant (scipy's ``expm``);
it asks Python to. The noise stream is cut in blocks of ``NOISE_BLOCK`` draws, and a sample
that would straddle two jumps to the next block's start (the rest is left unused);
:func:`noise_room` says whether the buffer holds a whole tick's draws, and Python draws more
(``SimDriver.ensure_noise``). A plant whose resistance has moved raises ``PL_REDISC``.
"""

from __future__ import annotations

import numpy as np

from . import kernel, tick_kernel
from .layout import (DIST_NOISE, DIST_RAMP, DIST_STEP, DIST_WORDS, NOISE_BLOCK, PL_CLIP, PL_COEF, PL_DISC_R,
                     PL_DIST, PL_DIST_N, PL_HEATS, PL_I, PL_KI, PL_KP, PL_NONLIN, PL_R_COLD, PL_REDISC,
                     PL_REDISC_TOL, PL_STEPS, PL_SUPPLY, PL_V, PL_W, PL_X, PL_XD, PL_Z, PLANT_BLOCK, SIM_AT,
                     SIM_CHANNEL_WORDS, SIM_CMD, SIM_COUPLING, SIM_DISTURBED, SIM_FILLED, SIM_FORCE,
                     SIM_HEADER, SIM_LSB_I, SIM_LSB_V, SIM_N, SIM_NOISE_I, SIM_NOISE_V, SIM_OFFSET_I,
                     SIM_OFFSET_V, SIM_PAIR_X, SIM_PAIR_Y, SIM_RANGE_I, SIM_RANGE_V, SIM_SCRATCH, SIM_TICKS,
                     SIM_VIB, SIM_VIB_A, SIM_VIB_B)
from .plant_rk4 import coil_heating, rk4_step


@kernel
def plant_step(pw, p, i_cmd, force_n):
    """Advance one plant (at ``pw[p:]``) one tick with ``i_cmd`` and ``force_n`` held: the exact
    linear step, or, for a channel with a bench imperfection on, :func:`.plant_rk4.rk4_step`."""
    if pw[p + PL_NONLIN] != 0.0:
        rk4_step(pw, p, i_cmd, force_n)
        pw[p + PL_STEPS] += 1.0
        return
    x = pw[p + PL_X]
    xd = pw[p + PL_XD]
    i = pw[p + PL_I]
    z = pw[p + PL_Z]
    w = pw[p + PL_W]
    kp = pw[p + PL_KP]
    ki = pw[p + PL_KI]
    v = kp * (w - i) + ki * z
    vs = pw[p + PL_SUPPLY]
    if -vs <= v <= vs:
        c = p + PL_COEF
        # rows 0-3 of Phi, Gamma in full; row 4 is the DAC filter alone (hal/plant.py)
        nx = pw[c] * x + pw[c + 1] * xd + pw[c + 2] * i + pw[c + 3] * z + pw[c + 4] * w \
            + pw[c + 5] * i_cmd + pw[c + 6] * force_n
        nxd = pw[c + 7] * x + pw[c + 8] * xd + pw[c + 9] * i + pw[c + 10] * z + pw[c + 11] * w \
            + pw[c + 12] * i_cmd + pw[c + 13] * force_n
        i_new = pw[c + 14] * x + pw[c + 15] * xd + pw[c + 16] * i + pw[c + 17] * z + pw[c + 18] * w \
            + pw[c + 19] * i_cmd + pw[c + 20] * force_n
        nz = pw[c + 21] * x + pw[c + 22] * xd + pw[c + 23] * i + pw[c + 24] * z + pw[c + 25] * w \
            + pw[c + 26] * i_cmd + pw[c + 27] * force_n
        nw = pw[c + 28] * w + pw[c + 29] * i_cmd
    else:
        # the supply clips: v at the rail is the input, the current-loop integrator holds
        rail = vs if v > 0 else -vs
        c = p + PL_CLIP
        out0 = 0.0
        out1 = 0.0
        out2 = 0.0
        out3 = 0.0
        out4 = 0.0
        for row in range(5):
            pr = c + 5 * row
            gr = c + 25 + 3 * row
            val = (pw[pr] * x + pw[pr + 1] * xd + pw[pr + 2] * i + pw[pr + 3] * z + pw[pr + 4] * w
                   + pw[gr] * i_cmd + pw[gr + 1] * force_n + pw[gr + 2] * rail)
            if row == 0:
                out0 = val
            elif row == 1:
                out1 = val
            elif row == 2:
                out2 = val
            elif row == 3:
                out3 = val
            else:
                out4 = val
        nx, nxd, i_new, nz, nw = out0, out1, out2, out3, out4
    pw[p + PL_X] = nx
    pw[p + PL_XD] = nxd
    pw[p + PL_I] = i_new
    pw[p + PL_Z] = nz
    pw[p + PL_W] = nw
    if pw[p + PL_HEATS] != 0.0:
        # coil heating: a first-order thermal model; R follows the temperature
        res = coil_heating(pw, p, 0.5 * (i * i + i_new * i_new))
        if abs(res - pw[p + PL_DISC_R]) > pw[p + PL_REDISC_TOL] * pw[p + PL_R_COLD]:
            pw[p + PL_REDISC] = 1.0
    v = kp * (nw - i_new) + ki * nz
    pw[p + PL_V] = vs if v > vs else (-vs if v < -vs else v)
    pw[p + PL_STEPS] += 1.0


@kernel
def disturbance_force(pw, p, noise, at):
    """The disturbances' force on one channel over the step starting now (tick ``PL_STEPS``),
    held over it; returns ``(force, at)``. A noise disturbance draws once per tick while on."""
    m = pw[p + PL_STEPS]
    total = 0.0
    for j in range(int(pw[p + PL_DIST_N])):
        d = p + PL_DIST + DIST_WORDS * j
        kind = pw[d]
        start = pw[d + 1]
        end = pw[d + 2]
        if m < start:
            continue
        if kind == DIST_STEP:
            if m < end:
                total += pw[d + 3]
        elif kind == DIST_RAMP:
            # a trapezoid: up over the rise time from the start, down over it from the end
            up = (m - start) * pw[d + 4]
            down = 1.0 - (m - end) * pw[d + 4] if m >= end else 1.0
            frac = up if up < down else down
            if frac > 1.0:
                frac = 1.0
            if frac > 0.0:
                total += pw[d + 3] * frac
        elif kind == DIST_NOISE:
            if m < end:
                # white noise through two first-order low-passes (b scales it to the rms)
                a = pw[d + 5]
                s1 = a * pw[d + 7] + pw[d + 6] * noise[at]
                at += 1
                s2 = a * pw[d + 8] + (1.0 - a) * s1
                pw[d + 7] = s1
                pw[d + 8] = s2
                total += s2
    return total, at


@kernel
def noise_room(sw, noise):
    """True when a whole tick's draws are in the buffer: the block being drawn from and the
    next (a sample that jumps lands at its start)."""
    return (int(sw[SIM_AT]) // NOISE_BLOCK + 2) * NOISE_BLOCK <= int(sw[SIM_FILLED])


@kernel
def _next_block(at):
    return (at // NOISE_BLOCK + 1) * NOISE_BLOCK


@kernel
def sim_step(sw, noise):
    """Advance every channel one tick under its command and external force.

    The force is what tests and faults inject, plus ground vibration (a first-order
    low-pass of white noise, one draw per channel, before the converter noise), the
    configured disturbances (:func:`disturbance_force`) and the XY flexure coupling.
    """
    n = int(sw[SIM_N])
    at = int(sw[SIM_AT])
    ch = SIM_HEADER
    plants = SIM_HEADER + SIM_CHANNEL_WORDS * n + 3 * n
    vib_b = sw[SIM_VIB_B]
    pair_x = int(sw[SIM_PAIR_X])
    for k in range(n):
        sw[ch + SIM_CHANNEL_WORDS * k + SIM_SCRATCH] = sw[ch + SIM_CHANNEL_WORDS * k + SIM_FORCE]
    if vib_b != 0.0:
        vib_a = sw[SIM_VIB_A]
        for k in range(n):
            c = ch + SIM_CHANNEL_WORDS * k
            vib = vib_a * sw[c + SIM_VIB] + vib_b * noise[at]
            sw[c + SIM_VIB] = vib
            at += 1
            sw[c + SIM_SCRATCH] += vib
    if sw[SIM_DISTURBED] != 0.0:
        for k in range(n):
            force, at = disturbance_force(sw, plants + PLANT_BLOCK * k, noise, at)
            sw[ch + SIM_CHANNEL_WORDS * k + SIM_SCRATCH] += force
    if pair_x >= 0:
        pair_y = int(sw[SIM_PAIR_Y])
        kc = sw[SIM_COUPLING]
        cx = ch + SIM_CHANNEL_WORDS * pair_x
        cy = ch + SIM_CHANNEL_WORDS * pair_y
        xy = sw[plants + PLANT_BLOCK * pair_y + PL_X]
        xx = sw[plants + PLANT_BLOCK * pair_x + PL_X]
        sw[cx + SIM_SCRATCH] -= kc * xy
        sw[cy + SIM_SCRATCH] -= kc * xx
    for k in range(n):
        c = ch + SIM_CHANNEL_WORDS * k
        plant_step(sw, plants + PLANT_BLOCK * k, sw[c + SIM_CMD], sw[c + SIM_SCRATCH])
    sw[SIM_AT] = at


@kernel
def sim_sample(sw, noise):
    """Sample every channel: v and i with offset and noise, quantised, clipped; the true x."""
    n = int(sw[SIM_N])
    at = int(sw[SIM_AT])
    sw[SIM_TICKS] += 1.0
    end = _next_block(at - 1)                  # where the block being drawn from ends
    if at + 2 * n > end:
        at = end                               # the rest of the block is left unused
    sv = sw[SIM_NOISE_V]
    si = sw[SIM_NOISE_I]
    ov = sw[SIM_OFFSET_V]
    oi = sw[SIM_OFFSET_I]
    lv = sw[SIM_LSB_V]
    li = sw[SIM_LSB_I]
    rv = sw[SIM_RANGE_V]
    ri = sw[SIM_RANGE_I]
    out = SIM_HEADER + SIM_CHANNEL_WORDS * n
    plants = out + 3 * n
    for k in range(n):
        p = plants + PLANT_BLOCK * k
        v = sw[p + PL_V] + ov + sv * noise[at]
        i = sw[p + PL_I] + oi + si * noise[at + 1]
        at += 2
        if lv != 0.0:
            # quantise, then clip. Half to even, as Python's round(); its integer result has no
            # sign of zero, so -0.0 + 0.0 (= +0.0) gives what round(x) * lsb gives
            v = (np.rint(v / lv) + 0.0) * lv
            i = (np.rint(i / li) + 0.0) * li
        sw[out] = rv if v > rv else (-rv if v < -rv else v)
        sw[out + 1] = ri if i > ri else (-ri if i < -ri else i)
        sw[out + 2] = sw[p + PL_X]
        out += 3
    sw[SIM_AT] = at


@kernel
def sim_read(sw, noise):
    """A healthy tick of the simulator's read(): step (not before the first sample), sample."""
    if sw[SIM_TICKS] != 0.0:
        sim_step(sw, noise)
    sim_sample(sw, noise)


#: what sim_read_into returns: nothing done (the buffer lacks this tick's draws), done, and
#: done with the buffer running low (Python draws a few more now, not a block mid-tick later)
NO_NOISE, READ, READ_LOW = 0, 1, 2
#: draws kept ahead while ticking one by one (noise_room needs two blocks at most)
NOISE_AHEAD = 3 * NOISE_BLOCK


@tick_kernel
def sim_read_into(sw, noise, ws, at):
    """:func:`sim_read`, and the sample copied into the controller's workspace at ``at``."""
    if not noise_room(sw, noise):
        return NO_NOISE
    sim_read(sw, noise)
    n = int(sw[SIM_N])
    out = SIM_HEADER + SIM_CHANNEL_WORDS * n
    for j in range(3 * n):
        ws[at + j] = sw[out + j]
    if int(sw[SIM_FILLED]) - int(sw[SIM_AT]) < NOISE_AHEAD:
        return READ_LOW
    return READ
