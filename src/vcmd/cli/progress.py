"""A progress bar on stderr, only on a terminal and only for work that takes a while."""

from __future__ import annotations

import sys
import time


class Progress:
    """``Progress(label)(done, total)``; silent off a terminal and for the first ``delay_s``."""

    def __init__(self, label: str, *, unit: str = "s", stream=None, delay_s: float = 1.5):
        self.label = label
        self.unit = unit
        self.stream = stream or sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()
        self.delay_s = delay_s
        self.shown = False
        self._last = 0.0

    def __call__(self, done: float, total: float) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.t0 < self.delay_s or now - self._last < 0.1:
            return
        self._last = now
        frac = min(1.0, done / total) if total else 0.0
        width = 30
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        rate = done / (now - self.t0)
        eta = (total - done) / rate if rate > 0 else 0.0
        self.stream.write(f"\r{self.label} [{bar}] {frac * 100:5.1f}% {done:.4g}/{total:.4g} {self.unit}"
                          f"  eta {eta:4.0f} s ")
        self.stream.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown:
            self.stream.write("\r" + " " * 79 + "\r")
            self.stream.flush()
