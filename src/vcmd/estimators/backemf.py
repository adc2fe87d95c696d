"""``backemf``: the paper's eq. 3, done right.

    x(t) = (1/alpha) [ integral (v - R i) dt - L (i(t) - i(0)) ]

The voltage drop is integrated with the trapezoid rule; the inductive term
integrates exactly, so the current is never differentiated. It is exact
only with perfect converters and a perfectly known, constant R: every error
in either integrates into drift (docs/architecture.md). It is kept as the paper's
method, as a baseline, and for stages without a spring.
"""

from __future__ import annotations

from ..config import CoilConfig


class BackEmfEstimator:
    kind = "backemf"

    def __init__(self, coil: CoilConfig, dt: float):
        self.dt = dt
        self.alpha = coil.force_constant_n_per_a
        self.resistance_ohm = coil.resistance_ohm
        self.inductance = coil.inductance_h
        self.v_offset = 0.0
        self.i_offset = 0.0
        self.innovation = 0.0
        self.velocity = 0.0
        self.started = False

    def reset(self, v: float, i: float, x0: float | None = None) -> None:
        self.position = 0.0 if x0 is None else x0
        self.v_prev, self.i_prev = v - self.v_offset, i - self.i_offset
        self.started = True

    def set_offsets(self, voltage_v: float, current_a: float) -> None:
        self.v_offset, self.i_offset = voltage_v, current_a

    def set_interval(self, h: float) -> None:
        """Integrate the next samples over ``h`` s instead of dt (a late tick's sample is late;
        see :meth:`KalmanEstimator.set_interval`)."""
        self.dt = h

    def update(self, v: float, i: float) -> float:
        if not self.started:
            self.reset(v, i)
            return self.position
        v -= self.v_offset
        i -= self.i_offset
        dt = self.dt
        # d(alpha x) = dt/2 [(v - R i)(n) + (v - R i)(n-1)] - L (i(n) - i(n-1))
        dpsi = 0.5 * dt * (v + self.v_prev - self.resistance_ohm * (i + self.i_prev)) \
            - self.inductance * (i - self.i_prev)
        step = dpsi / self.alpha
        self.velocity = step / dt
        self.position += step
        self.v_prev, self.i_prev = v, i
        return self.position
