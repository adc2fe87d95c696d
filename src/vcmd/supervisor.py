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

import enum
import math
from dataclasses import asdict, dataclass


class FaultCause(str, enum.Enum):
    """Why an axis tripped: one name per cause, used by every module (docs/faults.md).

    A ``str`` enum, so a cause is its own words in JSON, logs and comparisons (``cause ==
    "following error"`` holds). ``code`` is the small integer the compiled kernel
    (:mod:`vcmd.kernel`) returns for the causes it detects; 0 is "no fault".
    """

    POSITION_LIMIT = "position limit"
    FOLLOWING_ERROR = "following error"
    COMMAND_NAN = "command not a number"
    READING_NAN = "reading not a number"
    READING_RANGE = "reading out of range"
    I2T = "coil I2t"
    OVERSPEED = "over-speed"
    FROZEN = "frozen reading"
    MODEL = "model inconsistent"
    DAQ_TIMEOUT = "daq timeout"
    LINK_LOST = "link lost"
    FRAME_ERROR = "frame error"
    DRIVER_ERROR = "driver error"
    LOOP_OVERRUN = "loop overrun"
    FORCE_IMPLAUSIBLE = "external force implausible"
    AMP_SATURATED = "amplifier saturated"
    SUPPLY_LOST = "supply lost"
    CURRENT_MISMATCH = "current off its command"
    NOT_MOVING = "stage not moving"

    def __str__(self) -> str:
        return self.value

    @property
    def code(self) -> int:
        return _CODES[self]

    @classmethod
    def from_code(cls, code: int) -> "FaultCause":
        return _BY_CODE[code]


_BY_CODE = {k + 1: c for k, c in enumerate(FaultCause)}
_CODES = {c: k for k, c in _BY_CODE.items()}


@dataclass(frozen=True)
class Fault:
    axis: str
    cause: FaultCause | str
    detail: str
    tick: int
    t_s: float

    def as_dict(self) -> dict:
        d = asdict(self)
        d["cause"] = str(self.cause)          # plain words in JSON, whatever the enum
        return d

    def __str__(self) -> str:
        return f"axis {self.axis}: {self.cause} at t={self.t_s:.4f} s (tick {self.tick})" + \
            (f": {self.detail}" if self.detail else "")


class Supervisor:
    def __init__(self) -> None:
        self.faults: list[Fault] = []

    @property
    def tripped(self) -> bool:
        return bool(self.faults)

    def trip(self, axis: str, cause: FaultCause, detail: str, tick: int, t_s: float) -> Fault:
        """Latch a fault. The caller zeroes the outputs in the same tick."""
        fault = Fault(axis, cause, detail, tick, t_s)
        self.faults.append(fault)
        return fault

    def clear(self) -> list[Fault]:
        cleared, self.faults = self.faults, []
        return cleared

    @staticmethod
    def reading_problem(v: float, i: float, v_range: float, i_range: float) -> FaultCause | None:
        """Why a (v, i) sample cannot be trusted, or None."""
        if not (math.isfinite(v) and math.isfinite(i)):
            return FaultCause.READING_NAN
        if abs(v) >= v_range or abs(i) >= i_range:
            return FaultCause.READING_RANGE
        return None
