"""systemd's notify protocol against a real datagram socket given as NOTIFY_SOCKET.

The loop is stopped with the daemon's injected stall (``vcmctl stall S``, simulator
configs only) rather than SIGSTOP: a stall stops the *loop thread* while the
server thread keeps answering, which shows the pings come from the loop and
nowhere else (SIGSTOP would freeze every thread and show less).
"""

from __future__ import annotations

import os
import socket
import time

import numpy as np
import pytest

from tests.daemon_rig import Daemon, NotifyListener
from vcmd.notify import Notifier

WATCHDOG_USEC = 200_000          # pings expected every 0.1 s


def test_ready_watchdog_period_stall_and_stopping(tmp_path):
    listener = NotifyListener(str(tmp_path / "notify.sock"))
    d = Daemon(tmp_path, env={"NOTIFY_SOCKET": listener.path, "WATCHDOG_USEC": str(WATCHDOG_USEC)})
    try:
        assert listener.has("READY=1") and listener.has("STATUS=running")
        time.sleep(1.5)
        pings = np.array(listener.times("WATCHDOG=1"))
        steady = np.diff(pings[pings > pings[0] + 0.2])
        period = float(np.median(steady))
        print(f"watchdog ping period {period * 1e3:.1f} ms (expected 100), max gap {steady.max() * 1e3:.1f} ms")
        assert period == pytest.approx(WATCHDOG_USEC / 2e6, rel=0.1)
        assert steady.max() < 0.18                   # well inside WatchdogSec while the loop runs
        # stall the loop for 1 s: the server still answers, the pings stop
        t_before = time.monotonic()
        out = d.vcmctl("stall", "1s")
        assert out.returncode == 0, out.stderr
        time.sleep(0.3)
        s = d.request("status")                      # answered by the server thread mid-stall
        t_mid = time.monotonic()
        age = s["loop"]["last_tick_age_s"]
        assert age > 0.2, "the loop was not stalled"
        time.sleep(1.2)
        pings = np.array(listener.times("WATCHDOG=1"))
        # from the last tick before the stall to the status reply, the loop did not tick: no ping
        quiet = pings[(pings > t_mid - age + 0.005) & (pings < t_mid)]
        assert len(quiet) == 0, f"{len(quiet)} pings while the loop was stalled"
        around = pings[pings > t_before - 0.2]
        gaps = np.diff(around)
        gap = float(gaps.max())
        print(f"gap in pings across a 1 s stall: {gap:.3f} s")
        assert 0.95 < gap < 1.3
        resumed = around[int(np.argmax(gaps)) + 1]
        assert resumed > t_mid and (around >= resumed).sum() >= 3, "pings did not resume after the stall"
        code, seconds = d.terminate()
        assert code == 0 and seconds < 2.0
        assert listener.has("STOPPING=1")
        stop_t = listener.times("STOPPING=1")[0]
        assert stop_t >= pings[-1] - 0.2
    finally:
        d.kill()
        listener.close()


def test_notifier_abstract_address_and_watchdog_pid(tmp_path):
    name = f"vcmd-test-{os.getpid()}"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(b"\0" + name.encode())
    rx.settimeout(1.0)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "3000000"})
        assert n.ping_interval_s == 1.5
        assert n.ready("up")
        assert rx.recv(100) == b"READY=1\nSTATUS=up"
        assert n.watchdog()
        assert rx.recv(100) == b"WATCHDOG=1"
        n.close()
    finally:
        rx.close()
    other = Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"})
    assert other.watchdog_s is None                  # meant for another process
    assert not Notifier({}).enabled and not Notifier({}).ready("x")
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert not gone.watchdog() and gone.failed == 1  # never raises
