"""Log lines for journald: one line per event, a ``<N>`` syslog priority in front.

journald reads a service's stderr and honours a leading ``<N>`` as the
line's priority (sd-daemon(3)), so ``journalctl -p warning`` and the colours
of ``systemctl status`` work without any library. Outside systemd the prefix
is harmless and says how serious a line is.

Two rules keep logging from hurting the control loop:

* the loop never writes: it :meth:`Journal.post`\\s to a deque (an append,
  no lock, no I/O) and another thread calls :meth:`Journal.flush`;
* repetitive events (overruns, a fault cause seen again) are rate-limited
  per key: at most one line per ``interval`` seconds, with the number of
  lines held back reported in the next one.
"""

from __future__ import annotations

import collections
import sys
import time
from typing import TextIO

EMERG, ALERT, CRIT, ERR, WARNING, NOTICE, INFO, DEBUG = range(8)


class Journal:
    def __init__(self, stream: TextIO | None = None, *, prefix: bool = True):
        self.stream = stream if stream is not None else sys.stderr
        self.prefix = prefix
        self._posted: collections.deque = collections.deque(maxlen=10_000)
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def post(self, priority: int, message: str, key: str | None = None, interval: float = 10.0) -> None:
        """Queue a line (any thread, including the loop). ``key`` rate-limits it."""
        self._posted.append((priority, message, key, interval, time.monotonic()))

    def write(self, priority: int, message: str, key: str | None = None, interval: float = 10.0) -> None:
        """Write now, from a thread that may block on I/O (never the loop)."""
        self.post(priority, message, key, interval)
        self.flush()

    def flush(self) -> None:
        while True:
            try:
                priority, message, key, interval, when = self._posted.popleft()
            except IndexError:            # empty (maybe emptied by another thread's flush)
                break
            if key is not None:
                last = self._last.get(key)
                if last is not None and when - last < interval:
                    self._held[key] = self._held.get(key, 0) + 1
                    continue
                self._last[key] = when
                held = self._held.pop(key, 0)
                if held:
                    message += f" ({held} more like this suppressed)"
            self._emit(priority, message)
        try:
            self.stream.flush()
        except (OSError, ValueError):
            pass

    def _emit(self, priority: int, message: str) -> None:
        line = " ".join(message.split())
        try:
            self.stream.write((f"<{priority}>" if self.prefix else "") + line + "\n")
        except (OSError, ValueError):
            pass
