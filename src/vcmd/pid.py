"""PID on the position estimate, in the manner of simple-pid.

* Derivative on the measurement, not the error, so a setpoint step does not
  kick the output; it passes a first-order low-pass because the estimate is
  sampled at 10 kHz and differencing it amplifies its noise. When the
  reference moves, its *analytic* velocity (from the trajectory, never
  differentiated) is given as ``setpoint_rate`` and the D term damps motion
  relative to the trajectory, ``kd (r' - x')``: derivative on the measurement
  alone would brake every commanded motion (at 5 Hz and 1 mm on the biflex
  stage it costs 200 um of tracking). This is LinuxCNC's velocity
  feedforward (FF1) folded into the D term.
* The integral is clamped to the room left in the output limits
  (anti-windup), and those limits are given per call because the model
  feedforward uses part of the current budget.
* Bumpless: :meth:`reset` starts the integral at zero and the derivative
  memory at the present measurement, so enabling does not jolt the stage.
* ``p``, ``i`` and ``d`` (the three terms of the last output) are kept for
  telemetry.

Units: measurement [m], output [A]; kp [A/m], ki [A/(m s)], kd [A s/m].
"""

from __future__ import annotations

import math

from .kernel.views import KernelState, scalar
from .kernel import layout as L
from .kernel.pid import pid_reset, pid_update


class PID(KernelState):
    """The PID's Python face; its numbers live in an axis block, updated by the compiled tick
    (:func:`vcmd.kernel.pid.pid_update`)."""

    p = scalar(L.PID_P, "the proportional term of the last output [A]")
    i = scalar(L.PID_I, "the integral term [A]")
    d = scalar(L.PID_D, "the filtered derivative term [A]")
    _last = scalar(L.PID_LAST)
    kp = scalar(L.PID_KP)
    ki = scalar(L.PID_KI)
    kd = scalar(L.PID_KD)
    dt = scalar(L.PID_DT)
    integral_limit = scalar(L.PID_ILIM, "the integral clamp [A]")
    _beta = scalar(L.PID_BETA)

    def __init__(self, kp: float, ki: float, kd: float, dt: float, *,
                 derivative_filter_hz: float = 500.0, integral_limit: float = math.inf):
        super().__init__()
        self.kp, self.ki, self.kd = kp, ki, kd
        self.dt = dt
        self.integral_limit = integral_limit
        self.derivative_filter_hz = derivative_filter_hz
        # first-order low-pass, exact for a sampled input: beta = 1 - exp(-2 pi f dt)
        self._beta = 1.0 - math.exp(-2.0 * math.pi * derivative_filter_hz * dt)
        self.reset(0.0)

    def set_gains(self, kp: float, ki: float, kd: float) -> None:
        """Change gains without a bump: the integral term keeps its value in amperes."""
        self.kp, self.ki, self.kd = kp, ki, kd

    def reset(self, measurement: float) -> None:
        pid_reset(self._ws, self._b, float(measurement))

    def update(self, setpoint: float, measurement: float, low: float = -math.inf,
               high: float = math.inf, setpoint_rate: float = 0.0) -> float:
        """One tick. ``low``/``high`` bound the PID's own share of the output."""
        return pid_update(self._ws, self._b, float(setpoint), float(measurement), float(low), float(high),
                          float(setpoint_rate))
