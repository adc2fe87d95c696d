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

#: the watchdog's period and a stall are measured on the wall clock;
#: under pytest -n this module runs alone (tests/conftest.py)
pytestmark = pytest.mark.realtime

#: WatchdogSec for the test (systemd/vcmd.service has 2 s): pings every 0.5 s. At 0.2 s (pings
#: every 0.1 s, a gap asked under 0.18 s) the bound was the machine's: under two CPU hogs the
#: widest gap in 8 runs was 0.16 s (the SCHED_FIFO loop held off, and the listener thread, in the
#: test's own process at normal priority, late to take the datagram in); the 2 kHz daemon loop of
#: test_daemon_fuzz was held off 0.1-0.23 s in some runs by the machine alone.
WATCHDOG_USEC = 1_000_000
PING_S = WATCHDOG_USEC / 2e6
#: the most a ping may come after it was due, from the loop held off and the listener's lateness
#: together (0.06 s seen at worst, beside 0.1-0.23 s hold-offs of a loop at SCHED_FIFO)
PING_SLACK_S = 0.3
STALL_S = 2.0                    # longer than the ping period, so the stall shows as a gap


def test_ready_watchdog_period_stall_and_stopping(tmp_path):
    listener = NotifyListener(str(tmp_path / "notify.sock"))
    d = Daemon(tmp_path, env={"NOTIFY_SOCKET": listener.path, "WATCHDOG_USEC": str(WATCHDOG_USEC)})
    try:
        assert listener.has("READY=1") and listener.has("STATUS=running")
        time.sleep(6 * PING_S)
        pings = np.array(listener.times("WATCHDOG=1"))
        steady = np.diff(pings[pings > pings[0] + 0.2])
        assert len(steady) >= 3, pings
        period = float(np.median(steady))
        print(f"watchdog ping period {period * 1e3:.1f} ms (expected {PING_S * 1e3:g}), "
              f"max gap {steady.max() * 1e3:.1f} ms")
        assert period == pytest.approx(PING_S, rel=0.1)
        assert steady.max() < PING_S + PING_SLACK_S        # well inside WatchdogSec while the loop runs
        # stall the loop: the server still answers, the pings stop
        t_before = time.monotonic()
        out = d.vcmctl("stall", f"{STALL_S:g}s")
        assert out.returncode == 0, out.stderr
        time.sleep(0.3)
        s = d.request("status")                      # answered by the server thread mid-stall
        t_mid = time.monotonic()
        age = s["loop"]["last_tick_age_s"]
        assert age > 0.2, "the loop was not stalled"
        time.sleep(STALL_S + 4 * PING_S)
        pings = np.array(listener.times("WATCHDOG=1"))
        # from the last tick before the stall to the status reply, the loop did not tick: no ping
        quiet = pings[(pings > t_mid - age + 0.005) & (pings < t_mid)]
        assert len(quiet) == 0, f"{len(quiet)} pings while the loop was stalled"
        around = pings[pings > t_before - PING_S - PING_SLACK_S]
        gaps = np.diff(around)
        gap = float(gaps.max())
        print(f"gap in pings across a {STALL_S:g} s stall: {gap:.3f} s")
        # at least the stall; at most the stall, plus the part of a ping period before it began
        # (the first tick after it is due to ping at once), plus the slack
        assert STALL_S - 0.05 < gap < STALL_S + PING_S + PING_SLACK_S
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
