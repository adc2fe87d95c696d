"""Error statistics, written once: rms and max |e| of an error signal, and the accuracy figure.

``vcmd run``'s summary (the ring's running statistics, :class:`vcmd.telemetry.AxisStats`),
``vcmd plot``'s titles, the daemon's status and the accuracy benchmark all report errors
(estimate ``xhat - x``, tracking ``r - x``, following ``r - xhat``) the same way, so a figure
in one can be compared with the same figure in another to the last bit: the sum of squares
is a dot product per block, the rms its square root over the count.
"""

from __future__ import annotations

import math

import numpy as np


class ErrorStats:
    """rms and max |e| of an error signal, accumulated block by block.

    ``n``, ``sum_sq`` and ``max_abs`` are plain numbers, so the state crosses a process
    boundary as JSON (the recorder's statistics). A NaN in a block makes the rms NaN (a
    diverged estimate is not hidden); the max skips it, as Python's ``max`` does.
    """

    __slots__ = ("n", "sum_sq", "max_abs")

    def __init__(self, n: int = 0, sum_sq: float = 0.0, max_abs: float = 0.0) -> None:
        self.n = n
        self.sum_sq = sum_sq
        self.max_abs = max_abs

    def add(self, err: np.ndarray) -> "ErrorStats":
        """Fold in one block of errors (any length); returns self."""
        if len(err):
            self.n += len(err)
            self.sum_sq += float(err @ err)
            self.max_abs = max(self.max_abs, float(np.abs(err).max()))
        return self

    @property
    def rms(self) -> float | None:
        return math.sqrt(self.sum_sq / self.n) if self.n else None

    @property
    def max(self) -> float | None:
        return self.max_abs if self.n else None


def rms_max(err: np.ndarray) -> tuple[float | None, float | None]:
    """``(rms, max |e|)`` of one error signal; ``(None, None)`` when it is empty."""
    s = ErrorStats().add(np.asarray(err, dtype=np.float64))
    return s.rms, s.max


def accuracy_percent(tracking_max: float | None, r_min: float, r_max: float) -> float | None:
    """``100 (1 - max|r - x| / amplitude)``, the amplitude half the reference's span; None
    without a tracking error or for a reference that does not move."""
    if tracking_max is None:
        return None
    amplitude = 0.5 * (r_max - r_min)
    return 100.0 * (1.0 - tracking_max / amplitude) if amplitude > 0 else None
