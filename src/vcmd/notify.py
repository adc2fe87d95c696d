"""systemd's notify protocol, by hand: datagrams of ``KEY=value`` lines to ``$NOTIFY_SOCKET``.

No libsystemd binding is needed for this: the protocol is one AF_UNIX
SOCK_DGRAM ``sendto`` per message (see sd_notify(3)). A path starting with
``@`` is an abstract socket (a leading NUL byte on the wire).

The watchdog is the point of the whole exercise: systemd kills and restarts
the service when ``WATCHDOG=1`` stops arriving within ``WatchdogSec``. So
:meth:`Notifier.watchdog` is called *only* from the control loop, after a
good tick (docs/architecture.md, "Safety model"): a stalled loop stops the pings even
while every other thread of the daemon is alive. Sends never block and
never raise - a notify socket that went away must not stop the loop.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Messages to the service manager; every method is a no-op without ``$NOTIFY_SOCKET``."""

    def __init__(self, environ: dict | None = None):
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self.address: str | bytes | None = None
        if path.startswith("@"):
            self.address = b"\0" + path[1:].encode()
        elif path.startswith("/"):
            self.address = path
        self._sock: socket.socket | None = None
        if self.address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)
        #: the watchdog interval asked for [s], or None (no WatchdogSec, or meant for another pid)
        self.watchdog_s: float | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_s = int(usec) / 1e6
        self.sent = 0
        self.failed = 0

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    @property
    def ping_interval_s(self) -> float | None:
        """Half the watchdog interval, as sd_watchdog_enabled(3) advises."""
        return None if self.watchdog_s is None else self.watchdog_s / 2.0

    def send(self, message: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto(message.encode("utf-8", "replace"), self.address)
        except OSError:
            self.failed += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str) -> bool:
        return self.send(f"READY=1\nSTATUS={_one_line(status)}")

    def status(self, status: str) -> bool:
        return self.send(f"STATUS={_one_line(status)}")

    def extend_start(self, seconds: float, status: str) -> bool:
        """Ask for ``seconds`` more before READY=1 (systemd 236+: EXTEND_TIMEOUT_USEC), for a
        start that is slow for a known reason: the unit's TimeoutStartSec is for a hung start."""
        return self.send(f"EXTEND_TIMEOUT_USEC={int(seconds * 1e6)}\nSTATUS={_one_line(status)}")

    def watchdog(self) -> bool:
        """Only the control loop calls this, after a good tick."""
        return self.send("WATCHDOG=1")

    def stopping(self, status: str) -> bool:
        return self.send(f"STOPPING=1\nSTATUS={_one_line(status)}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(str(text).split())
