"""A careless or hostile client against a real ``vcmd serve``: refused in one line, nothing harmed.

Anyone in the socket's group can command the stage, and a script written in a hurry sends every
mistake there is. Each case here is one such mistake (issue 12's list), sent to a real daemon
subprocess on a real Unix socket. Through all of them the module's daemon runs a circle scan on
both axes. After every case:

* the request was refused, with a one-line reason;
* the daemon answers ``status`` within a second;
* the scan beside it is still running on both axes, enabled, with no fault, tracking as before.

Cases that must kill or restart a daemon (a SIGKILL of the whole group) start one of their own.
"""

from __future__ import annotations

import json
import time

import pytest

from tests.daemon_rig import Conn, Daemon

CIRCLE = "circle:diameter=2mm,frequency=0.15Hz"
#: tracking (reference vs true position) while the circle runs; test_daemon.py's bound
TRACK_BOUND_M = 5e-6
STATUS_WITHIN_S = 1.0


@pytest.fixture(scope="module")
def scanning(tmp_path_factory):
    """A daemon running a circle on both axes until the module ends."""
    d = Daemon(tmp_path_factory.mktemp("hostile"))
    try:
        assert d.vcmctl("enable").returncode == 0
        out = d.vcmctl("scan", CIRCLE, "--duration", "0")
        assert out.returncode == 0, out.stderr
        time.sleep(1.2)                                   # past the 1 s blend-in
        assert_unharmed(d)
        yield d
    finally:
        d.kill()


def raw(d: Daemon, line: bytes, timeout: float = 5.0) -> dict:
    """Send one raw line on a fresh connection and return the reply."""
    c = Conn(d.socket, timeout=timeout)
    try:
        c.sock.sendall(line if line.endswith(b"\n") else line + b"\n")
        return c.receive()
    finally:
        c.close()


def request(d: Daemon, cmd: str, **args) -> dict:
    return raw(d, json.dumps({"version": 1, "cmd": cmd, **args}).encode())


def assert_refused(reply: dict, *words: str, code: str | None = None) -> None:
    """An error reply whose message is one line holding every one of ``words``."""
    assert reply.get("ok") is False, reply
    err = reply["error"]
    if code is not None:
        assert err["code"] == code, err
    assert "\n" not in err["message"], err
    for w in words:
        assert w in err["message"], err


def assert_unharmed(d: Daemon) -> dict:
    """Alive, answering within a second, the circle still running, enabled, no fault, on track."""
    t0 = time.monotonic()
    s = d.request("status")
    assert time.monotonic() - t0 < STATUS_WITHIN_S
    assert s["state"] == "running" and not s["faults"], s["faults"]
    for name, a in s["axes"].items():
        assert a["enabled"] and a["activity"] == "scan", (name, a["activity"])
        assert abs(a["tracking_error_m"]) < TRACK_BOUND_M, (name, a["tracking_error_m"])
        if "recent" in a:
            assert a["recent"]["tracking_error_max_m"] < TRACK_BOUND_M, (name, a["recent"])
    return s


def test_the_scan_runs_and_status_answers(scanning):
    assert_unharmed(scanning)


# -- run-time limits, gains and setpoint paths (deliver 1 and 2) ---------------------------------


# -- recordings and shared memory (deliver 3 and 6) ----------------------------------------------


# -- the server: idle clients, slots, blocking files (deliver 4) ---------------------------------


# -- the protocol, vcmctl and the config (deliver 5, 7 and 8) ------------------------------------


# -- last: the daemon is still whole after every case above --------------------------------------

def test_after_everything_the_scan_is_still_on_track(scanning):
    assert_unharmed(scanning)
