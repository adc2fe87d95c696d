"""One control tick of every axis: estimate, reference, feedforward, PID, clamp, protect, record.

::

    ws[sense] -> estimator_update -> xhat
    reference_at(t) -> r, r', r'' -> pid(r - xhat) + feedforward(r) -> u
    clamp(u), protections -> ws[drive] = u ; ring[slot] = the telemetry row

The samples are in the workspace already (Python copied each device's read() there), and
the commands are left in it for Python to write. A protection that trips records an event
(axis, cause code, two values for the message) and does at once what the fault means:
every axis disabled, every output zero in this very tick (docs/faults.md). Python latches
the events as :class:`~vcmd.supervisor.Fault` after the call. A cause already latched for an
axis is not reported again (limits and reading checks stay true tick after tick).
"""

from __future__ import annotations

import math

from . import kernel, tick_kernel
from .estimator import estimator_update
from .layout import (AXIS_BLOCK, AX_DELAYED, AX_DRIVE_AT, AX_ENABLED, AX_FF_C, AX_FF_K, AX_FF_M, AX_FF_ON, AX_FOLLOW,
                     AX_I_MAX, AX_I_RANGE, AX_OPEN_LOOP, AX_R, AX_SENSE_AT, AX_U, AX_U_EXC, AX_U_OLD, AX_V_RANGE,
                     AX_XHAT, AX_X_HIGH, AX_X_LOW, EST_ALPHA_X, EST_NL_ON, EST_AMP_D, EST_AMP_I, EST_AMP_ON,
                     EST_DF_MAX, EST_INNOVATION, EST_I_OFFSET, EST_L, EST_MV_A, EST_MV_FRACTION, EST_MV_Z,
                     EST_DK_BAD, EST_POSITION, EST_RESISTANCE, EST_STARTED, EST_STEP_BAD, EST_VELOCITY, EST_V_OFFSET, EVENT_SIZE,
                     LATCH, MAX_EVENTS, PID_D, PID_I, PID_P, PR_AMP_DECAY, PR_AMP_FRAC, PR_AMP_MISS, PR_AMP_N,
                     PR_AMP_PEAK, PR_AMP_SUPPLY, PR_AMP_TICKS, PR_FROZEN_N, PR_FROZEN_TICKS, PR_I2T, PR_I2T_GAIN,
                     PR_I2T_LIMIT, PR_LAST_I, PR_LAST_V, PR_MC, PR_MC_GAIN, PR_MC_LIMIT, PR_MC_MISS, PR_MC_SLEW,
                     PR_MV_LIMIT, PR_V_MAX, RW_I, RW_N, RW_OK, RW_TICKS, RW_V, RW_V2, RW_WIN_I, RW_WIN_N, RW_WIN_V,
                     RW_WIN_V2, WS_CMD_AT, WS_CMD_N, WS_EVENT0, WS_EVENTS, WS_HEADER, WS_NAXES)
from ..row import AXIS_WIDTH, D, ENABLED, FF, FIRST_AXIS, ITERM, P, RES, T, U, V, X, XHAT
from ..row import I as I_
from ..row import R as R_
from .pid import pid_update
from .poly import model_scales
from .trajectory import reference_at

# FaultCause.code of the causes the kernel finds (vcmd.supervisor; a test holds them equal)
POSITION_LIMIT = 1
FOLLOWING_ERROR = 2
COMMAND_NAN = 3
READING_NAN = 4
READING_RANGE = 5
I2T = 6
OVERSPEED = 7
FROZEN = 8
MODEL = 9
DAQ_TIMEOUT = 10
LINK_LOST = 11
FRAME_ERROR = 12
DRIVER_ERROR = 13
FORCE_IMPLAUSIBLE = 15
AMP_SATURATED = 16
SUPPLY_LOST = 17
CURRENT_MISMATCH = 18
NOT_MOVING = 19


@kernel
def trip_all(ws):
    """What a fault does to the loop, in the tick it is found: every axis disabled, every
    command zero, and no earlier disabled window may say the stage is at rest."""
    for k in range(int(ws[WS_NAXES])):
        b = WS_HEADER + k * AXIS_BLOCK
        ws[b + AX_ENABLED] = 0.0
        ws[b + AX_U] = 0.0
        ws[b + AX_U_OLD] = 0.0                 # (a delayed drive is disabled at once too)
        ws[b + RW_N] = 0.0
        ws[b + RW_V] = 0.0
        ws[b + RW_I] = 0.0
        ws[b + RW_V2] = 0.0
        ws[b + RW_OK] = 0.0
    zero_commands(ws)


@kernel
def zero_commands(ws):
    """Every device's command slots to zero."""
    c0 = int(ws[WS_CMD_AT])
    for j in range(c0, c0 + int(ws[WS_CMD_N])):
        ws[j] = 0.0


@kernel
def report(ws, k, code, a, b2, once):
    """A fault of axis ``k``: an event for Python, then :func:`trip_all`. ``once``: not if this
    axis has this cause latched already."""
    b = WS_HEADER + k * AXIS_BLOCK
    if once and ws[b + LATCH + code] != 0.0:
        return
    ws[b + LATCH + code] = 1.0
    n = int(ws[WS_EVENTS])
    if n < MAX_EVENTS:
        e = WS_EVENT0 + n * EVENT_SIZE
        ws[e] = k
        ws[e + 1] = code
        ws[e + 2] = a
        ws[e + 3] = b2
        ws[WS_EVENTS] = n + 1
    trip_all(ws)


@kernel
def _accumulate_rest(ws, b, v, i):
    """Disabled: sum the readings over windows (the converters' offsets; at rest or not)."""
    ws[b + RW_N] += 1.0
    ws[b + RW_V] += v
    ws[b + RW_I] += i
    ws[b + RW_V2] += v * v
    if ws[b + RW_N] >= ws[b + RW_TICKS]:
        ws[b + RW_WIN_N] = ws[b + RW_N]
        ws[b + RW_WIN_V] = ws[b + RW_V]
        ws[b + RW_WIN_I] = ws[b + RW_I]
        ws[b + RW_WIN_V2] = ws[b + RW_V2]
        ws[b + RW_OK] = 1.0
        ws[b + RW_N] = 0.0
        ws[b + RW_V] = 0.0
        ws[b + RW_I] = 0.0
        ws[b + RW_V2] = 0.0


@kernel
def _check_model(ws, b, k, v, i, repeated):
    """The enabled axis's model-consistency, over-speed and frozen-reading checks.

    Model consistency is an exponential average of "innovation beyond k sigma" (0 or 1),
    the threshold widened while the current slews (docs/faults.md); beside it the force-step
    detector's and the motion check's verdicts (vcmd.kernel.estimator).
    """
    inn = ws[b + EST_INNOVATION]
    di = i - ws[b + PR_LAST_I]
    miss = inn * inn > ws[b + PR_MC_MISS] + ws[b + PR_MC_SLEW] * di * di
    mc = ws[b + PR_MC]
    mc = mc + ((1.0 if miss else 0.0) - mc) * ws[b + PR_MC_GAIN]
    ws[b + PR_MC] = mc
    if mc > ws[b + PR_MC_LIMIT]:
        _model_fault(ws, b, k, v, i, MODEL, mc, 0.0)
    elif ws[b + EST_STEP_BAD] != 0.0:
        # the force-step detector (track_force) measured more than a bench's force: a stuck
        # stage or a coil with no force looks like one, and the step would hide it
        _model_fault(ws, b, k, v, i, FORCE_IMPLAUSIBLE, ws[b + EST_STEP_BAD], ws[b + EST_DF_MAX])
    elif ws[b + EST_DK_BAD] != 0.0:
        # the stiffness filter (track_stiffness) sat on its bound: the stage is further from its
        # model than dk may take up, and nothing else would say so
        _model_fault(ws, b, k, v, i, MODEL, ws[b + EST_DK_BAD], abs(ws[b + EST_DK_BAD]))
    elif ws[b + EST_MV_Z] > ws[b + PR_MV_LIMIT]:
        # the motion check: the back-EMF shows a small share of the motion the model predicts
        _model_fault(ws, b, k, v, i, NOT_MOVING, ws[b + EST_MV_A], ws[b + EST_MV_FRACTION])
    vel = ws[b + EST_VELOCITY]
    v_max = ws[b + PR_V_MAX]
    if not -v_max <= vel <= v_max:
        report(ws, k, OVERSPEED, abs(vel), v_max, True)
    if repeated:
        ws[b + PR_FROZEN_N] += 1.0
        if ws[b + PR_FROZEN_N] >= ws[b + PR_FROZEN_TICKS]:
            report(ws, k, FROZEN, ws[b + PR_FROZEN_N], 0.0, True)
    else:
        ws[b + PR_FROZEN_N] = 0.0


@kernel
def _model_fault(ws, b, k, v, i, code, a, c):
    """Latch a model-level fault, asking the amplifier check (run before the model check) first:
    a current already off what its commands make is the amplifier's fault, named as such in
    this same tick (an open coil is "amplifier saturated", not "external force implausible")."""
    if ws[b + PR_AMP_N] != 0.0:
        code, a, c = _amplifier_verdict(ws, b, v, i)
    report(ws, k, code, a, c, True)


@kernel
def _check_amplifier(ws, b, k, v, i, repeated):
    """The current against the amplifier model's answer to the commands (docs/faults.md).

    A healthy current loop follows its command to the sensor's noise: on the sim within 0.42 mA
    at most against 76 uA of noise, through a 50 ms Lissajous start and commissioning's square
    waves. A saturated or unpowered amplifier cannot: its current falls short of the model's from
    the tick the demand passes what the supply allows. Off the model for ``PR_AMP_TICKS`` ticks
    in a row latches. What the current and the voltage do says which: short of the model with
    the coil at the supply, or with more voltage than the coil needs for the modelled current (an
    open coil: the loop winds up), the amplifier is saturated; short of it with less voltage than
    the coil needs and far from the supply, the supply is lost; the wrong sign, or more than the
    model, is a current that does not follow its command (a reversed or failing sensor, a
    mis-wired drive). A reading that repeats exactly is the frozen check's to judge, not this
    one's.
    """
    if repeated:
        ws[b + PR_AMP_N] = 0.0
        return
    model = ws[b + EST_AMP_I]
    meas = i - ws[b + EST_I_OFFSET]
    e = meas - model
    # the share allowed for the model's own error is of the current's recent peak, not of its
    # value now: a model a little off in phase (a coil with eddy currents, which the loop's
    # second-order response does not describe) is off by most near a zero crossing, where the
    # value is small (a commissioning sweep on such a coil: 2-3 mA off at 0.59 s)
    peak = max(abs(model), ws[b + PR_AMP_PEAK] * ws[b + PR_AMP_DECAY])
    ws[b + PR_AMP_PEAK] = peak
    n = ws[b + PR_AMP_N] + 1.0 if abs(e) > ws[b + PR_AMP_MISS] + ws[b + PR_AMP_FRAC] * peak else 0.0
    ws[b + PR_AMP_N] = n
    if n >= ws[b + PR_AMP_TICKS]:
        code, e, vv = _amplifier_verdict(ws, b, v, i)
        report(ws, k, code, e, vv, True)


@kernel
def feedforward(ws, b, r, rd, rdd):
    """The current the model needs to follow r: (m r'' + c r' + k(r) r) / alpha(r) [A].

    ``AX_FF_*`` are m, c, k0 over alpha0; with the axis's alpha(x) and k(x) (the estimator's
    polynomials, clamped as it clamps them) the spring and the force constant are read at r."""
    ff = ws[b + AX_FF_M] * rdd + ws[b + AX_FF_C] * rd
    if ws[b + EST_NL_ON] == 0.0:
        return ff + ws[b + AX_FF_K] * r
    a_scale, k_scale = model_scales(ws, b, r)
    return (ff + ws[b + AX_FF_K] * k_scale * r) / a_scale


@kernel
def _amplifier_verdict(ws, b, v, i):
    """Which amplifier fault a current off its model is (see _check_amplifier): the cause, the
    current's error [A] and the coil voltage [V] for its detail."""
    model = ws[b + EST_AMP_I]
    meas = i - ws[b + EST_I_OFFSET]
    vv = v - ws[b + EST_V_OFFSET]
    supply = ws[b + PR_AMP_SUPPLY]
    # what the coil needs for the modelled current: R i + L i' + alpha x'
    needed = ws[b + EST_RESISTANCE] * model + ws[b + EST_L] * ws[b + EST_AMP_D] \
        + ws[b + EST_ALPHA_X] * ws[b + EST_VELOCITY]
    if abs(meas) > abs(model) or (meas * model < 0.0 and abs(meas) > ws[b + PR_AMP_MISS]):
        code = CURRENT_MISMATCH                    # (an open coil reads noise about zero: short)
    elif supply > 0.0 and abs(vv) < 0.9 * supply and abs(vv) < abs(needed):
        code = SUPPLY_LOST                         # less voltage than the coil needs, far from the rail
    else:
        code = AMP_SATURATED                       # at the rail, or more than enough and still short
    return code, meas - model, vv


@kernel
def _driver_failed(ws, b):
    return (ws[b + LATCH + DAQ_TIMEOUT] + ws[b + LATCH + LINK_LOST] + ws[b + LATCH + FRAME_ERROR]
            + ws[b + LATCH + DRIVER_ERROR]) != 0.0


@tick_kernel
def control_tick(ws, ring, slot, t):
    """One control period of every axis at time ``t``; the row goes to ``ring[slot]``.

    Returns the number of faults found (their events are in ``ws[WS_EVENT0:]``).
    """
    ws[WS_EVENTS] = 0.0
    row = ring[slot]
    row[T] = t
    base = FIRST_AXIS
    for k in range(int(ws[WS_NAXES])):
        b = WS_HEADER + k * AXIS_BLOCK
        at = int(ws[b + AX_SENSE_AT])
        v = ws[at]
        i = ws[at + 1]
        x_true = ws[at + 2]
        # a NaN fails every comparison, so this one test also catches NaN and inf
        v_range = ws[b + AX_V_RANGE]
        i_range = ws[b + AX_I_RANGE]
        if -v_range < v < v_range and -i_range < i < i_range:
            # the command held since the last sample: the last one written, or for a drive that
            # acts a tick late the one before it
            held = ws[b + AX_U_OLD] if ws[b + AX_DELAYED] != 0.0 else ws[int(ws[b + AX_DRIVE_AT])]
            xhat = estimator_update(ws, b, v, i, held)
            valid = True
        else:
            xhat = ws[b + EST_POSITION] if ws[b + EST_STARTED] != 0.0 else 0.0   # never feed a bad sample
            valid = False
            if not _driver_failed(ws, b):     # a failed driver's NaN placeholders are not another fault
                code = READING_NAN if not (math.isfinite(v) and math.isfinite(i)) else READING_RANGE
                report(ws, k, code, v, i, True)
        ws[b + AX_XHAT] = xhat
        if ws[b + AX_ENABLED] != 0.0:
            i_max = ws[b + AX_I_MAX]
            if ws[b + AX_OPEN_LOOP] != 0.0:
                # open loop: commissioning drives the current (no PID, no following error)
                r = xhat
                u = ws[b + AX_U_EXC]
                ff = 0.0
                p_term = 0.0
                i_term = 0.0
                d_term = 0.0
            else:
                r, rd, rdd = reference_at(ws, b, t)
                ff = feedforward(ws, b, r, rd, rdd) if ws[b + AX_FF_ON] != 0.0 else 0.0
                u = ff + pid_update(ws, b, r, xhat, -i_max - ff, i_max - ff, rd)
                p_term = ws[b + PID_P]
                i_term = ws[b + PID_I]
                d_term = ws[b + PID_D]
                follow = ws[b + AX_FOLLOW]
                if not -follow <= r - xhat <= follow:
                    report(ws, k, FOLLOWING_ERROR, abs(r - xhat), follow, False)
            if not -i_max <= u <= i_max:
                if u != u:                    # NaN passes every clamp: never send it
                    u = 0.0
                    report(ws, k, COMMAND_NAN, r, xhat, False)
                else:
                    u = i_max if u > 0.0 else -i_max
            row[base + R_] = r
            row[base + U] = u
            row[base + FF] = ff
            row[base + P] = p_term
            row[base + ITERM] = i_term
            row[base + D] = d_term
            row[base + ENABLED] = 1.0
        else:
            r = xhat
            u = 0.0
            if valid:
                _accumulate_rest(ws, b, v, i)
            row[base + R_] = r
            row[base + U] = 0.0
            row[base + FF] = 0.0
            row[base + P] = 0.0
            row[base + ITERM] = 0.0
            row[base + D] = 0.0
            row[base + ENABLED] = 0.0
        row[base + V] = v
        row[base + I_] = i
        row[base + X] = x_true
        row[base + XHAT] = xhat
        row[base + RES] = ws[b + EST_RESISTANCE]
        ws[b + AX_R] = r
        ws[b + AX_U] = u
        if valid:
            # protections (docs/faults.md): a few multiply-adds per tick
            i2t = ws[b + PR_I2T]
            i2t = i2t + (i * i - i2t) * ws[b + PR_I2T_GAIN]
            ws[b + PR_I2T] = i2t
            if i2t > ws[b + PR_I2T_LIMIT]:
                report(ws, k, I2T, i2t, ws[b + PR_I2T_LIMIT], True)
            if ws[b + AX_ENABLED] != 0.0:     # (not if a trip earlier in this tick disabled it)
                # the same (v, i) as last tick: the frozen check counts it, the amplifier check skips it
                repeated = v == ws[b + PR_LAST_V] and i == ws[b + PR_LAST_I]
                if ws[b + PR_AMP_TICKS] != 0.0 and ws[b + EST_AMP_ON] != 0.0:
                    _check_amplifier(ws, b, k, v, i, repeated)      # first: the model check may ask it
                if ws[b + AX_ENABLED] != 0.0:
                    _check_model(ws, b, k, v, i, repeated)
            else:
                ws[b + PR_AMP_N] = 0.0
            ws[b + PR_LAST_V] = v
            ws[b + PR_LAST_I] = i
        if not ws[b + AX_X_LOW] <= xhat <= ws[b + AX_X_HIGH]:
            report(ws, k, POSITION_LIMIT, xhat, 0.0, True)
        drive_at = int(ws[b + AX_DRIVE_AT])
        ws[b + AX_U_OLD] = ws[drive_at]
        ws[drive_at] = u
        base += AXIS_WIDTH
    n = int(ws[WS_EVENTS])
    if n:
        # a trip anywhere this tick: every output is zero in this very tick, and the row says so
        for k in range(int(ws[WS_NAXES])):
            row[FIRST_AXIS + k * AXIS_WIDTH + U] = 0.0
            row[FIRST_AXIS + k * AXIS_WIDTH + ENABLED] = 0.0
        zero_commands(ws)                      # (the tripping axis wrote its u after the trip)
    return n
