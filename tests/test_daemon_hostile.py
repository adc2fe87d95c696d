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

@pytest.mark.parametrize("limits,words", [
    ({"current_a": 1000}, "current_a 1000 A > 2 A"),
    ({"position_m": [-1e300, 1e300]}, "outside [-0.006, 0.006] m"),
    ({"following_error_m": 1.0}, "following_error_m"),
    ({"following_error_m": 0.001}, "following_error_m 0.001 m > 0.0005 m"),
    ({"current_a": 2.5, "axes": ["y"]}, "wider than the config"),
])
def test_run_time_limits_can_only_narrow(scanning, limits, words):
    """Case 3: limits far wider than the config were taken, and the stage moved past them."""
    assert_refused(request(scanning, "limits", **limits), words, code="refused" if "1.0" not in str(limits)
                   else None)
    s = assert_unharmed(scanning)
    assert all(a["limits"]["current_a"] == 2.0 and a["limits"]["position_m"] == [-0.006, 0.006]
               for a in s["axes"].values())


def test_narrowing_the_current_re_derives_i2t(scanning):
    """Case 3: a narrower current clamp left I2t armed at the old rating."""
    assert request(scanning, "limits", axes=["x"], current_a=1.5)["ok"]
    x = assert_unharmed(scanning)["axes"]["x"]["limits"]
    assert x["current_a"] == 1.5 and x["i2t_rated_current_a"] == 1.5
    assert request(scanning, "limits", axes=["x"], current_a=2.0)["ok"]        # the config's own
    x = assert_unharmed(scanning)["axes"]["x"]["limits"]
    assert x["current_a"] == 2.0 and x["i2t_rated_current_a"] == 2.0


@pytest.mark.parametrize("spec,words", [
    ("sine:axis=x,amplitude=50mm,frequency=999.5Hz,phase=9.828197625208394e-05,duration=1s", "outside"),
    ("sine:axis=x,amplitude=1nm,frequency=999.5Hz,phase=9.828197625208394e-05", "faster than a 2000 Hz loop"),
    ("sine:axis=x,amplitude=4mm,frequency=0.1Hz,phase=90deg,ramp=5ms", "(blend-in): has content at 200 Hz"),
    ("sine:axis=x,amplitude=4mm,frequency=0.1Hz,phase=90deg,ramp=20ms", "(blend-in): needs"),
    ("sine:axis=x,amplitude=0.4mm,frequency=20Hz", "above its 2 A limit"),
])
def test_a_scan_is_checked_over_its_whole_path(scanning, spec, words):
    """Case 5: the pre-check sampled the path (aliased at 999.5 Hz: 15 900 A demanded) and never
    looked at the blend-in (663 A)."""
    assert_refused(request(scanning, "scan", spec=spec), words, code="refused")
    assert_unharmed(scanning)


def test_absurd_gains_are_refused(scanning):
    """Case 6: kp 1e9, ki 1e12, kd 1e6 went bang-bang at the current clamp and tripped nothing."""
    assert_refused(request(scanning, "gains", kp=1e9, ki=1e12, kd=1e6), "commissioned", code="refused")
    assert_refused(request(scanning, "gains", axes=["y"], kd=126.0 * 5), "kd 630 is above 4 x")
    s = assert_unharmed(scanning)
    assert all(a["gains"] == {"kp": 10900.0, "ki": 270000.0, "kd": 126.0} for a in s["axes"].values())


def test_gains_the_model_calls_unstable_are_refused_and_clear_widens_nothing(tmp_path):
    """Within a wider envelope (pid.max_runtime_gain_ratio 20) the model still refuses 15x at 2 kHz,
    where the simulator goes bang-bang (tests/test_stability.py); narrowed limits survive a clear
    narrowed, and nothing a client sends makes them wider than the config."""
    from tests.daemon_rig import SIM_XY_TEXT

    cfg = tmp_path / "wide-gains.yaml"
    cfg.write_text(SIM_XY_TEXT.replace("derivative_filter_hz: 500.0}", "derivative_filter_hz: 500.0, "
                                       "max_runtime_gain_ratio: 20.0}"), encoding="utf-8")
    d = Daemon(tmp_path, config=cfg)
    try:
        reply = request(d, "gains", axes=["x"], kp=15 * 10900.0, ki=15 * 270000.0, kd=15 * 126.0)
        assert_refused(reply, "unstable at 2000 Hz", "|z| = ", code="refused")
        assert request(d, "gains", axes=["x"], kp=3 * 10900.0)["ok"]            # stable, inside the envelope
        assert request(d, "limits", current_a=1.0, following_error_m=0.0002)["ok"]
        assert request(d, "clear")["ok"]
        s = d.request("status")
        assert all(a["limits"]["current_a"] == 1.0 and a["limits"]["following_error_m"] == 0.0002
                   for a in s["axes"].values())
        assert_refused(request(d, "limits", current_a=2.0001), "wider than the config")
    finally:
        d.kill()


# -- recordings and shared memory (deliver 3 and 6) ----------------------------------------------


# -- the server: idle clients, slots, blocking files (deliver 4) ---------------------------------


# -- the protocol, vcmctl and the config (deliver 5, 7 and 8) ------------------------------------


# -- last: the daemon is still whole after every case above --------------------------------------

def test_after_everything_the_scan_is_still_on_track(scanning):
    assert_unharmed(scanning)
