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
import subprocess
import sys
import time

import pytest

from tests.daemon_rig import ROOT, SIM_XY_TEXT, Conn, Daemon
from vcmd.config import DaemonConfig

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

#: the default daemon.max_clients, which the module's daemon runs with (sim-xy has no daemon section)
MAX_CLIENTS = DaemonConfig().max_clients

@pytest.mark.parametrize("line", [
    b'{"version": 1, "cmd": "status", "cmd": "enable"}',                  # issue 12 case 8
    b'{"version": 1, "cmd": "status", "cmd": "disable"}',                 # would stop the scan
    b'{"version": 1, "cmd": "stop", "axes": ["x"], "axes": ["y"]}',
    b'{"version": 1, "cmd": "limits", "axes": ["x"], "position_m": [-0.006, 0.006], '
    b'"current_a": 2.0, "current_a": 0.01}',
], ids=["status-enable", "status-disable", "stop-axes", "limits-current"])
def test_case8_a_key_given_twice_is_bad_request_and_nothing_is_applied(scanning, line):
    before = scanning.request("status")["loop"]["commands_applied"]
    reply = raw(scanning, line)
    assert_refused(reply, "given twice", code="bad_request")
    s = assert_unharmed(scanning)
    assert s["loop"]["commands_applied"] == before          # nothing reached the loop
    assert all(a["limits"]["current_a"] == 2.0 for a in s["axes"].values())


def test_case8_a_nested_duplicate_is_refused_too(scanning):
    reply = raw(scanning, b'{"version": 1, "cmd": "move", "positions_m": {"x": 0.0, "x": 0.004}}')
    assert_refused(reply, "'x' given twice", code="bad_request")
    assert_unharmed(scanning)


def test_a_move_to_1e308_is_refused_in_finite_words(scanning):
    reply = request(scanning, "move", positions_m={"x": 1e308})
    assert_refused(reply, "1e+308 m is outside axis x's limits [-6, 6] mm", code="refused")
    assert "inf" not in reply["error"]["message"]
    out = scanning.vcmctl("move", "x=-1e308m")
    assert out.returncode == 1 and out.stdout == ""
    assert out.stderr == ("vcmctl: refused: move: -1e+308 m is outside axis x's limits [-6, 6] mm "
                          "(refused, not clamped)\n")
    assert_unharmed(scanning)


def test_vcmctl_options_go_before_or_after_the_command(scanning):
    for args in (("status", "--json"), ("--json", "status"), ("status", "--json", "--timeout", "5")):
        out = scanning.vcmctl(*args)
        assert out.returncode == 0, (args, out.stderr)
        assert json.loads(out.stdout)["state"] == "running"
    assert_unharmed(scanning)


def _status_once_there_is_room(d: Daemon, within_s: float = 5.0) -> dict:
    """Status on a fresh connection, once the daemon has seen the closes of connections a test
    just let go (until then it may still count them against max_clients and answer busy)."""
    deadline = time.monotonic() + within_s
    while True:
        reply = raw(d, b'{"version": 1, "cmd": "status"}')
        if reply.get("ok") or time.monotonic() > deadline:
            return reply


def test_busy_is_exit_6_whichever_way_it_comes(scanning):
    """Every client slot taken, vcmctl connects. A daemon that refuses the newcomer answers
    busy and closes, and whether that close comes before or after vcmctl writes its request
    (exit 1 or exit 5 before issue 12) vcmctl exits 6 with one line; tried five times to meet
    both orders. A daemon that makes room instead (closing its least active client) serves it."""
    assert _status_once_there_is_room(scanning)["ok"]
    held = []
    try:
        for _ in range(4 * MAX_CLIENTS):                   # a slot counts once it has been answered
            if len(held) == MAX_CLIENTS:
                break
            c = Conn(scanning.socket)
            if c.request("status").get("ok"):
                held.append(c)
            else:
                c.close()
        assert len(held) == MAX_CLIENTS
        probe = Conn(scanning.socket)
        refuses_newcomers = probe.request("status").get("ok") is False
        probe.close()
        for attempt in range(5):
            out = scanning.vcmctl("enable") if attempt % 2 else scanning.vcmctl("status", "--json")
            if refuses_newcomers:
                assert out.returncode == 6, (out.returncode, out.stdout, out.stderr)
                if attempt % 2:
                    assert out.stderr == f"vcmctl: busy: too many clients (at most {MAX_CLIENTS})\n"
                else:
                    assert json.loads(out.stdout)["error"]["code"] == "busy" and out.stderr == ""
            else:
                assert out.returncode == 0, (out.returncode, out.stdout, out.stderr)
    finally:
        for c in held:
            c.close()
    assert _status_once_there_is_room(scanning)["ok"]
    assert_unharmed(scanning)


def test_case11_serve_refuses_a_world_writable_socket_mode(tmp_path):
    config = tmp_path / "wide.yaml"
    config.write_text(SIM_XY_TEXT + "\ndaemon: {socket_mode: 0777}\n")
    sock = tmp_path / "s.sock"
    out = subprocess.run([sys.executable, "-m", "vcmd.cli.main", "serve", str(config), "--socket", str(sock)],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "daemon.socket_mode: 0777 lets every local user command the stage (o+w)" in lines[0]
    assert "unsafe_world_writable_socket: true" in lines[0]
    assert not sock.exists()



# -- last: the daemon is still whole after every case above --------------------------------------

def test_after_everything_the_scan_is_still_on_track(scanning):
    assert_unharmed(scanning)
