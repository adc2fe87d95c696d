"""The supervisor: limits, and the one way a fault happens.

Checks, per axis and tick:

* readings: NaN/inf, or a converter at the end of its range (a clipped
  reading is a wrong reading, and the estimate built on it is wrong too);
* soft position limits on the estimate;
* following error ``|reference - estimate|`` while enabled;
* the current command is clamped to ``limits.current_a`` (a clamp, not a fault).

A trip goes through :meth:`Supervisor.trip` only (Klipper's single
``shutdown(reason)`` path): it latches a :class:`Fault` naming the axis, the
cause and the tick, and the controller zeroes and disables every amplifier
in that same tick. Only :meth:`clear` resets faults, and after a clear every
axis is still disabled.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Fault:
    axis: str
    cause: str
    detail: str
    tick: int
    t_s: float

    def as_dict(self) -> dict:
        return asdict(self)

    def __str__(self) -> str:
        return f"axis {self.axis}: {self.cause} at t={self.t_s:.4f} s (tick {self.tick})" + \
            (f": {self.detail}" if self.detail else "")


class Supervisor:
    def __init__(self) -> None:
        self.faults: list[Fault] = []

    @property
    def tripped(self) -> bool:
        return bool(self.faults)

    def trip(self, axis: str, cause: str, detail: str, tick: int, t_s: float) -> Fault:
        """Latch a fault. The caller zeroes the outputs in the same tick."""
        fault = Fault(axis, cause, detail, tick, t_s)
        self.faults.append(fault)
        return fault

    def clear(self) -> list[Fault]:
        cleared, self.faults = self.faults, []
        return cleared

    @staticmethod
    def reading_problem(v: float, i: float, v_range: float, i_range: float) -> str | None:
        """Why a (v, i) sample cannot be trusted, or None."""
        if not (math.isfinite(v) and math.isfinite(i)):
            return "reading not a number"
        if abs(v) >= v_range or abs(i) >= i_range:
            return "reading out of range"
        return None
