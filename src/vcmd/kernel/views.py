"""Python faces onto kernel state: attributes that read and write an axis block's floats.

An estimator (or the PID) is made on its own, with a block of its own, and the controller
then :meth:`KernelState.bind`\\ s it into its workspace, where the compiled tick updates the
same numbers the object shows. The descriptors below make ``est.position`` or
``est.s = [...]`` read and write those floats, so code and tests written against the objects
keep working, and nothing is copied per tick.
"""

from __future__ import annotations

import numpy as np

from .layout import AXIS_BLOCK


class KernelState:
    def __init__(self) -> None:
        self._ws = np.zeros(AXIS_BLOCK)
        self._b = 0

    def bind(self, workspace: np.ndarray, base: int, offsets: range) -> None:
        """Copy this object's floats at ``offsets`` into ``workspace`` and live there from now on."""
        for k in offsets:
            workspace[base + k] = self._ws[self._b + k]
        self._ws, self._b = workspace, base


def scalar(at: int, doc: str = ""):
    def get(self) -> float:
        return float(self._ws[self._b + at])

    def put(self, value: float) -> None:
        self._ws[self._b + at] = value
    return property(get, put, doc=doc or None)


def counter(at: int, doc: str = ""):
    def get(self) -> int:
        return int(self._ws[self._b + at])

    def put(self, value: int) -> None:
        self._ws[self._b + at] = value
    return property(get, put, doc=doc or None)


def flag(at: int, doc: str = ""):
    def get(self) -> bool:
        return bool(self._ws[self._b + at] != 0.0)

    def put(self, value: bool) -> None:
        self._ws[self._b + at] = 1.0 if value else 0.0
    return property(get, put, doc=doc or None)


def vector(at: int, size: int, doc: str = ""):
    def get(self) -> list[float]:
        return self._ws[self._b + at:self._b + at + size].tolist()

    def put(self, value) -> None:
        self._ws[self._b + at:self._b + at + size] = value
    return property(get, put, doc=doc or None)
