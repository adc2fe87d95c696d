"""PID and model feedforward, one tick (vcmd.pid holds the Python face and the why)."""

from __future__ import annotations

from . import kernel
from .layout import PID_BETA, PID_D, PID_DT, PID_I, PID_ILIM, PID_KD, PID_KI, PID_KP, PID_LAST, PID_P


@kernel
def pid_update(ws, b, setpoint, measurement, low, high, setpoint_rate):
    """One tick; ``low``/``high`` bound the PID's own share of the output [A]."""
    dt = ws[b + PID_DT]
    error = setpoint - measurement
    p = ws[b + PID_KP] * error
    ws[b + PID_P] = p
    lim = ws[b + PID_ILIM]
    integral = ws[b + PID_I] + ws[b + PID_KI] * error * dt
    integral = lim if integral > lim else (-lim if integral < -lim else integral)      # anti-windup
    integral = high if integral > high else (low if integral < low else integral)
    ws[b + PID_I] = integral
    d_raw = ws[b + PID_KD] * (setpoint_rate - (measurement - ws[b + PID_LAST]) / dt)
    d = ws[b + PID_D]
    d = d + ws[b + PID_BETA] * (d_raw - d)                                              # low-pass
    ws[b + PID_D] = d
    ws[b + PID_LAST] = measurement
    out = p + integral + d
    return high if out > high else (low if out < low else out)


@kernel
def pid_reset(ws, b, measurement):
    ws[b + PID_P] = 0.0
    ws[b + PID_I] = 0.0
    ws[b + PID_D] = 0.0
    ws[b + PID_LAST] = measurement
