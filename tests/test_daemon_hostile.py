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
import os
import select
import socket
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

@pytest.mark.parametrize("limits,words,code", [
    ({"current_a": 1000}, "current_a 1000 A > 2 A", "refused"),
    ({"position_m": [-1e300, 1e300]}, "switches the soft limits off", "invalid"),
    ({"position_m": [-0.5, 0.5]}, "outside [-0.006, 0.006] m", "refused"),
    ({"following_error_m": 1.0}, "following_error_m", None),
    ({"following_error_m": 0.001}, "following_error_m 0.001 m > 0.0005 m", "refused"),
    ({"current_a": 2.5, "axes": ["y"]}, "wider than the config", "refused"),
    ({"current_a": 5e-324}, "would stop it by a fault", "refused"),
])
def test_run_time_limits_can_only_narrow(scanning, limits, words, code):
    """Case 3: limits far wider than the config were taken, and the stage moved past them; and a
    narrowing the scan in progress cannot live with is no protection, only a fault."""
    assert_refused(request(scanning, "limits", **limits), words, code=code)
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


@pytest.mark.parametrize("spec", [
    "raster:width=1e-20mm,height=1mm,frequency=5e-324Hz",     # passed every check, then r = nan: fault
    "hold:ramp=5e-324s",                                       # ramp^2 = 0: r'' = nan, a fault
    "step:axis=x,amplitude=1e-20mm,at=1e308s,rise=1e-300s",    # "internal: ZeroDivisionError"
    "lissajous:amplitude=1mm,fx=5e-324Hz,fy=1Hz",              # "internal: OverflowError"
    "zigzag:amplitude=1mm,fx=1Hz,fy=1e308Hz",                  # "internal: OverflowError"
])
def test_a_spec_whose_numbers_overflow_is_invalid_not_a_fault_or_a_bug(scanning, spec):
    """Each number of these specs is finite, but the path made of them is not (0.5 / 5e-324 Hz is
    inf): some passed the scan check and drove nan from the first tick, the others were answered
    as an internal error. Now each is invalid in one line, before anything is checked or applied."""
    before = scanning.request("status")["loop"]["commands_applied"]
    assert_refused(request(scanning, "scan", spec=spec), "out of range", code="invalid")
    assert scanning.request("status")["loop"]["commands_applied"] == before
    assert_unharmed(scanning)


def test_a_scan_without_a_blend_in_may_not_start_with_a_jump(scanning):
    """Was: ramp=0 skipped the blend-in check, and with it any look at where the axes are: held
    at 4 mm, a sine offset to -3 mm was accepted and its 7 mm step of the reference tripped the
    following error on the first tick. The check runs from the axes' references before the
    loop refuses a busy axis, so the module's circle shows it."""
    s = scanning.request("status")["axes"]
    x = s["x"]["reference_m"]
    far = -0.003 if x > 0 else 0.003
    spec = f"sine:axis=x,amplitude=0.5mm,frequency=1Hz,offset={far * 1e3:g}mm,ramp=0"
    assert_refused(request(scanning, "scan", spec=spec), "without a blend-in", "would jump", code="refused")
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

def _record_start(d: Daemon, name: str, timeout: float = 5.0, **args) -> dict:
    return raw(d, json.dumps({"version": 1, "cmd": "record", "action": "start", "path": name, **args}).encode(),
               timeout=timeout)


def _record_stop_ok(d: Daemon) -> dict:
    reply = request(d, "record", action="stop")
    assert reply.get("ok") is True, reply
    return reply


def _recorder(d: Daemon) -> dict:
    return d.request("status")["recording"]


def _wait_recorder(d: Daemon, ready, timeout: float = 10.0) -> dict:
    """Status's recording entry, once ``ready(entry)``: the recorder answers on its own time."""
    deadline = time.monotonic() + timeout
    while True:
        rec = _recorder(d)
        if ready(rec) or time.monotonic() > deadline:
            return rec
        time.sleep(0.05)


def test_case1_the_shared_memory_ring_has_no_name_a_recording_could_open(scanning):
    """Was: `record start /dev/shm/psm_<ring> --overwrite` truncated the loop's ring: SIGBUS mid-scan."""
    from tests.shm_rig import maps_memfd, named_shm

    writer = _recorder(scanning)["writer_pid"]
    for pid in (scanning.proc.pid, writer):
        assert maps_memfd(pid, "vcmd-telemetry"), pid      # the ring: an anonymous memory file
        assert not named_shm(pid), named_shm(pid)          # and nothing under /dev/shm
    assert_refused(_record_start(scanning, "/dev/shm/psm_0123abcd", overwrite=True), "absolute", code="refused")
    assert_refused(_record_start(scanning, "../../../../dev/shm/psm_0123abcd", overwrite=True), "..", code="refused")
    assert_unharmed(scanning)


def test_case2_a_fifo_is_refused_without_blocking_anything(scanning):
    """Was: `record start` on a FIFO hung the server thread (status, disable, stop timed out)."""
    fifo = scanning.tmp / "pipe.csv"
    os.mkfifo(fifo)
    for args in ({}, {"overwrite": True}):
        t0 = time.monotonic()
        reply = _record_start(scanning, fifo.name, **args)
        assert time.monotonic() - t0 < STATUS_WITHIN_S
        assert_refused(reply, "pipe.csv", "not a regular file", code="refused")
    assert _recorder(scanning)["path"] is None
    assert_unharmed(scanning)


def test_case2_a_stalled_recorder_stalls_nothing_but_the_recording(scanning):
    """The recorder stopped as a dead NFS mount or a full disk would stop it (SIGSTOP): record
    stop gets a one-line timeout, while status answers at once all along, and the scan runs on."""
    import signal
    import threading

    assert _record_start(scanning, "stalled.csv").get("ok") is True
    writer = _recorder(scanning)["writer_pid"]
    os.kill(writer, signal.SIGSTOP)
    try:
        box = {}
        stopper = threading.Thread(target=lambda: box.update(reply=raw(
            scanning, b'{"version": 1, "cmd": "record", "action": "stop"}', timeout=30.0)))
        t0 = time.monotonic()
        stopper.start()
        while stopper.is_alive():
            assert_unharmed(scanning)                      # status within a second, every time
            time.sleep(0.2)
        waited = time.monotonic() - t0
        assert_refused(box["reply"], "did not answer within", code="refused")
        assert 4.0 < waited < 10.0, waited                 # the daemon's 5 s, not the client's 30 s
        assert _recorder(scanning)["writer"] == "not answering"
    finally:
        os.kill(writer, signal.SIGCONT)
    # the late answer closes the recording after all
    rec = _wait_recorder(scanning, lambda r: r["path"] is None and r["writer"] == "running")
    assert rec["path"] is None and rec["writer"] == "running" and rec["writer_pid"] == writer, rec
    assert_unharmed(scanning)


def test_case7_a_name_that_cannot_be_encoded_is_refused_and_the_recorder_lives_on(scanning):
    """Was: the path "\\ud800.csv" (a lone surrogate as a JSON escape) killed the recorder, and
    every later record start failed with "cannot write ...: None" while status said all is well."""
    writer = _recorder(scanning)["writer_pid"]
    line = b'{"version": 1, "cmd": "record", "action": "start", "path": "\\ud800.csv"}'
    assert_refused(raw(scanning, line), "not encodable", code="invalid")
    assert_refused(_record_start(scanning, "a\u0000b.csv"), "NUL", code="invalid")
    assert_refused(_record_start(scanning, "bell\u0007.csv"), "control character", code="invalid")
    rec = _recorder(scanning)
    assert rec["writer"] == "running" and rec["writer_pid"] == writer, rec
    assert _record_start(scanning, "after-surrogate.csv").get("ok") is True
    time.sleep(0.2)
    assert _record_stop_ok(scanning)["rows"] > 0
    assert_unharmed(scanning)


def test_case9_recordings_go_into_the_recordings_dir_and_nowhere_else(scanning, tmp_path):
    """Was: an absolute path anywhere, a symlink leading out, /proc/self/comm, an existing file."""
    outside = tmp_path / "outside"
    outside.mkdir()
    victim = outside / "victim.txt"
    victim.write_text("keep me\n")
    recs = scanning.tmp
    (recs / "out").symlink_to(outside, target_is_directory=True)        # a directory leading out
    (recs / "victim-link.csv").symlink_to(victim)                        # a file leading out
    os.link(victim, recs / "victim-hardlink.csv")                        # the same inode, inside
    (recs / "mine.csv").write_text("an earlier recording\n")
    cases = [
        ((str(outside / "new.csv"), {}), ("absolute",), "refused"),
        ((str(victim), {"overwrite": True}), ("absolute",), "refused"),
        (("/proc/self/comm", {"overwrite": True}), ("absolute",), "refused"),
        (("../outside/new.csv", {}), ("..",), "refused"),
        (("sub/../../x.csv", {}), ("..",), "refused"),
        (("out/new.csv", {}), ("symlink",), "refused"),
        (("out/victim.txt", {"overwrite": True}), ("symlink",), "refused"),
        (("victim-link.csv", {"overwrite": True}), ("symlink",), "refused"),
        (("victim-hardlink.csv", {"overwrite": True}), ("hard links",), "refused"),
        (("mine.csv", {}), ("exists", "overwrite"), "refused"),
        (("no-such-dir/x.csv", {}), ("does not exist",), "refused"),
        (("sub/", {}), ("directory",), "invalid"),
    ]
    for (name, args), words, code in cases:
        assert_refused(_record_start(scanning, name, **args), *words, code=code)
    assert victim.read_text() == "keep me\n" and os.listdir(outside) == ["victim.txt"]
    assert (recs / "mine.csv").read_text() == "an earlier recording\n"
    # what is allowed: a new name, a name in a subdirectory, an own regular file with overwrite
    (recs / "runs").mkdir()
    for name, args in (("runs/a.csv", {}), ("mine.csv", {"overwrite": True})):
        reply = _record_start(scanning, name, **args)
        assert reply.get("ok") is True and reply["recording"] == str(recs / name), reply
        time.sleep(0.1)
        assert _record_stop_ok(scanning)["rows"] > 0
    assert (recs / "mine.csv").read_text().startswith("t_s,")
    assert_unharmed(scanning)


def test_the_recorders_death_is_reported_and_the_next_record_start_restarts_it(scanning):
    """Was: a dead recorder was silent. Now status and the journal say so, and record start restarts it."""
    import signal

    writer = _recorder(scanning)["writer_pid"]
    os.kill(writer, signal.SIGKILL)
    rec = _wait_recorder(scanning, lambda r: r["writer"] != "running")
    assert rec["writer"] == "dead: killed by SIGKILL" and rec["writer_pid"] is None, rec
    deadline = time.monotonic() + 5.0
    while "recorder: the writer process died (killed by SIGKILL)" not in scanning.log_text():
        assert time.monotonic() < deadline, scanning.log_text()[-2000:]
        time.sleep(0.05)
    # the new process imports numpy before it answers: seconds on a loaded machine
    reply = _record_start(scanning, "after-death.csv", timeout=30.0)
    assert reply.get("ok") is True, reply
    rec = _recorder(scanning)
    assert rec["writer"] == "running" and rec["writer_pid"] not in (None, writer), rec
    time.sleep(0.2)
    assert _record_stop_ok(scanning)["rows"] > 0
    assert "restarted as pid" in scanning.log_text()
    assert_unharmed(scanning)


def test_case10_a_sigkill_of_the_whole_process_group_leaves_nothing_in_dev_shm(tmp_path):
    """Was: a cgroup kill (every process at once, no finally) left /dev/shm/psm_* behind."""
    import signal

    from tests.shm_rig import gone, leftovers, maps_memfd, named_shm, session_pids, shm_names

    before = shm_names()
    d = Daemon(tmp_path, new_session=True)
    try:
        assert d.vcmctl("record", "start", "killed.csv").returncode == 0
        pids = session_pids(d.proc.pid)
        writer = d.request("status")["recording"]["writer_pid"]
        assert set(pids) == {d.proc.pid, writer}, pids           # the daemon and its recorder
        for pid in pids:
            assert maps_memfd(pid, "vcmd-telemetry") and not named_shm(pid), pid
        os.killpg(d.proc.pid, signal.SIGKILL)
        assert d.proc.wait(5) == -signal.SIGKILL
        deadline = time.monotonic() + 5.0
        while not gone(writer):
            assert time.monotonic() < deadline, "the recorder outlived SIGKILL"
            time.sleep(0.02)
    finally:
        d.kill()
    assert leftovers(before) == set()


def test_case2_sigterm_with_a_stalled_recorder_exits_within_the_units_stop_timeout(tmp_path):
    """Was: after SIGTERM the daemon never exited while its recording blocked. Now the shutdown
    waits for the recorder a bounded time (3 s) and leaves it to finish the file on its own."""
    import signal

    from tests.shm_rig import gone

    d = Daemon(tmp_path)
    writer = None
    try:
        assert d.vcmctl("record", "start", "last.csv").returncode == 0
        writer = d.request("status")["recording"]["writer_pid"]
        time.sleep(0.3)                                               # some rows in the file
        os.kill(writer, signal.SIGSTOP)
        code, seconds = d.terminate()
        assert code == 0 and seconds < 5.0, (code, seconds)          # TimeoutStopSec=5s
    finally:
        if writer is not None:
            os.kill(writer, signal.SIGCONT)
        d.kill()
    deadline = time.monotonic() + 10.0
    while not gone(writer):                                           # it finishes the file and exits
        assert time.monotonic() < deadline, "the recorder did not finish on its own"
        time.sleep(0.05)
    lines = (tmp_path / "last.csv").read_text().splitlines()
    assert lines[0].startswith("t_s,") and len(lines) > 100
    assert "Traceback" not in d.log_path.read_text()



# -- the server: idle clients, slots, blocking files (deliver 4) ---------------------------------

#: the default daemon.client_idle_s, which the module's daemon runs with
IDLE_S = DaemonConfig().client_idle_s
#: the first line of a request, never finished: half a line holds nothing open
HALF_LINE = b'{"version": 1, "cmd": "status", "pad": "'


def _still_open(c: Conn) -> bool:
    """Nothing received and not closed: the daemon has neither answered nor dropped ``c``."""
    c.sock.setblocking(False)
    try:
        c.sock.recv(1, socket.MSG_PEEK)       # a byte, or b"" for the end: either way, not idle
        return False
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        c.sock.settimeout(5.0)


def _closed_with_busy(c: Conn, *words: str) -> None:
    """``c`` got one ``busy`` line holding ``words``, then the end of the stream."""
    assert_refused(c.receive(), *words, code="busy")
    with pytest.raises((ConnectionError, OSError)):
        c.receive()


def test_disable_gets_through_a_full_table_of_idle_clients(tmp_path):
    # a daemon of its own: the disable would stop the module's scan. Its clients may idle for a
    # minute, so that the idle rule cannot be what frees the slot; the free slot must.
    config = tmp_path / "idle-60s.yaml"
    config.write_text(SIM_XY_TEXT + "\ndaemon:\n  client_idle_s: 60\n", encoding="utf-8")
    d = Daemon(tmp_path, config=config)
    held: list[Conn] = []
    try:
        assert d.vcmctl("enable").returncode == 0
        assert all(a["enabled"] for a in d.request("status")["axes"].values())
        for k in range(DaemonConfig().max_clients):
            c = Conn(d.socket, timeout=5.0)
            if k % 2:
                c.sock.sendall(HALF_LINE)
            held.append(c)
        time.sleep(0.2)                       # the daemon has accepted every one of them
        assert all(_still_open(c) for c in held), "a held connection was closed before the test"
        t0 = time.monotonic()
        out = d.vcmctl("disable")
        took = time.monotonic() - t0
        print(f"vcmctl disable with {len(held)} idle/half-line clients connected: {took:.3f} s")
        assert out.returncode == 0, (out.returncode, out.stdout, out.stderr)
        assert took < 2.0
        # the oldest idle one made room, and only it
        _closed_with_busy(held[0], "make room")
        assert all(_still_open(c) for c in held[1:])
        s = d.request("status")
        assert all(not a["enabled"] and a["activity"] == "disabled" for a in s["axes"].values()), s["axes"]
        assert d.proc.poll() is None and not s["faults"]
    finally:
        for c in held:
            c.close()
        d.kill()


def test_idle_and_half_line_clients_are_dropped_after_client_idle_s(scanning):
    d = scanning
    connected: dict[Conn, float] = {}             # connection -> when we connected it
    for k in range(9):                            # 4 silent, 4 half a line, 1 huge line dribbled
        t = time.monotonic()
        c = Conn(d.socket, timeout=5.0)
        connected[c] = t
        if k >= 4:
            c.sock.sendall(HALF_LINE)
    dribbler = c
    t0 = time.monotonic()
    waiting = {c.sock: c for c in connected}
    dropped_after: dict[Conn, float] = {}
    next_byte = t0
    while waiting and time.monotonic() - t0 < IDLE_S + 3.0:
        assert_unharmed(d)                        # status within 1 s meanwhile, the scan on track
        if dribbler.sock in waiting and time.monotonic() >= next_byte:
            try:
                dribbler.sock.sendall(b"A")
            except OSError:
                pass                              # dropped since we last looked
            next_byte += 0.3
        ready, _, _ = select.select(list(waiting), [], [], 0.2)
        for sock in ready:
            c = waiting.pop(sock)
            dropped_after[c] = time.monotonic() - connected[c]
            _closed_with_busy(c, "client_idle_s")
    assert not waiting, f"{len(waiting)} of 9 idle clients still connected after {IDLE_S + 3.0:g} s"
    figures = sorted(dropped_after.values())
    print(f"idle clients dropped after {figures[0]:.2f}-{figures[-1]:.2f} s (client_idle_s {IDLE_S:g})")
    # never before client_idle_s from connecting (the daemon accepted later still); after it
    # within 2 s: the daemon looks every 0.1 s, this loop every 0.2 s plus a status round trip
    assert IDLE_S <= figures[0] and figures[-1] <= IDLE_S + 2.0
    for c in dropped_after:
        c.close()
    assert_unharmed(d)


def test_a_watch_nobody_reads_neither_stalls_the_server_nor_counts_as_idle(scanning):
    d = scanning
    deaf = Conn(d.socket, timeout=10.0)
    deaf.sock.sendall(b'{"version": 1, "cmd": "watch", "decimation": 2}\n')   # 1000 rows/s, never read
    t0 = time.monotonic()
    worst = 0.0
    while time.monotonic() - t0 < IDLE_S + 2.0:                       # past the idle rule's time
        t = time.monotonic()
        assert_unharmed(d)
        worst = max(worst, time.monotonic() - t)
        time.sleep(0.3)
    # another client's stream still flows while this one's buffers are full
    out = d.vcmctl("--json", "watch", "--decimation", "200", "--count", "5")
    assert out.returncode == 0, out.stderr
    assert sum('"watch"' in line for line in out.stdout.splitlines()) == 5
    # still connected (a watch is not idle): ending the stream is answered, rows were dropped
    deaf.sock.sendall(b'{"version": 1, "cmd": "status"}\n')
    reply = deaf.receive()
    assert reply["ok"] and reply["watching"] is True, reply
    while "watch" in reply or reply.get("watching"):
        reply = deaf.receive()                                       # the rows it had not read
    assert reply["ok"] and reply["watching"] is False, reply
    assert reply["dropped_rows"] > 0
    assert deaf.receive()["state"] == "running"                      # then the status asked for
    print(f"unread watch for {IDLE_S + 2.0:g} s: {reply['dropped_rows']} rows dropped; "
          f"status meanwhile within {worst:.3f} s")
    deaf.close()
    assert_unharmed(d)



#: refused by the scan check, but only after its 20 000-point current grid: 8-16 ms each
COSTLY_SCAN = b'{"version": 1, "cmd": "scan", "spec": "step:axis=x,amplitude=5.9mm,rise=0.3s,at=1e6s"}\n'


def test_a_flood_of_costly_requests_does_not_hold_an_operator_out(scanning):
    """Was: a turn was 32 requests however long they took. 15 clients pipelining scans the check
    refuses after its grid held each pass for 7-12 s: an operator's status timed out after 30 s,
    or was closed as idle before the server had read it. Now a turn ends after about 5 ms, and a
    pass of turns after about 20 ms."""
    import threading

    floods = [Conn(scanning.socket, timeout=30.0) for _ in range(MAX_CLIENTS - 2)]

    def flood(c: Conn) -> None:
        try:
            c.sock.sendall(COSTLY_SCAN * 2000)         # more than the daemon checks in a minute
        except OSError:
            pass                                       # closed at the end of the test
    threads = [threading.Thread(target=flood, args=(c,), daemon=True) for c in floods]
    try:
        for t in threads:
            t.start()
        time.sleep(1.0)                                # every flood connection has requests queued
        took = []
        for _ in range(3):
            t0 = time.monotonic()
            s = request(scanning, "status")
            took.append(time.monotonic() - t0)
            assert s.get("ok") is True, s
        print(f"status beside {len(floods)} floods of costly scans: {', '.join(f'{t:.2f}' for t in took)} s")
        # 2-CPU VM: 0.04-0.08 s since a pass is bounded and a pipeline read again is no new turn
        # (server.PASS_S), with a busy loop on each core too; 1.2-1.9 s before, 2.5-4.7 s beside
        # the suite's other worker; > 30 s before turns were bounded (TURN_S)
        assert max(took) < 2.0, took
    finally:
        for c in floods:
            c.sock.shutdown(socket.SHUT_RDWR)
            c.close()
        for t in threads:
            t.join(5.0)
    assert_unharmed(scanning)


def test_a_request_the_server_has_not_read_yet_is_not_idle(tmp_path):
    """Was: the idle rule looked only at what the server had read. With client_idle_s 0.2 s and
    passes of 0.4 s (14 floods of costly scans, 2-CPU VM), every status sent on connecting was
    closed as "no complete request in 0.2 s" before the server had read it. A daemon of its own:
    the module's runs the default 5 s."""
    import threading

    config = tmp_path / "idle-0.2s.yaml"
    config.write_text(SIM_XY_TEXT + "\ndaemon:\n  client_idle_s: 0.2\n", encoding="utf-8")
    d = Daemon(tmp_path, config=config)
    floods: list[Conn] = []
    try:
        floods = [Conn(d.socket, timeout=30.0) for _ in range(MAX_CLIENTS - 2)]
        for c in floods:
            threading.Thread(target=lambda c=c: _send_quietly(c, COSTLY_SCAN * 2000), daemon=True).start()
        time.sleep(1.0)
        for _ in range(5):
            reply = raw(d, b'{"version": 1, "cmd": "status"}', timeout=10.0)
            assert reply.get("ok") is True, reply
    finally:
        for c in floods:
            c.sock.shutdown(socket.SHUT_RDWR)
            c.close()
        d.kill()


def test_a_closing_connection_that_keeps_sending_and_never_reads_is_still_dropped(scanning):
    """A connection being closed (here after an oversized line) whose replies it never reads waits
    for its output to go; its input is thrown away. Sending on all the while must not count as
    activity: it is dropped after client_idle_s like any connection that takes no output."""
    c = Conn(scanning.socket, timeout=5.0)
    try:
        c.sock.sendall(b'{"version": 1, "cmd": "status"}\n' * 200)    # ~1 MB of replies, never read
        c.sock.sendall(b"x" * 70_000)                                   # oversized: closing
        t0 = time.monotonic()
        closed = False
        while time.monotonic() - t0 < IDLE_S + 3.0:
            try:
                c.sock.sendall(b"y" * 262_144)              # as fast as the daemon reads
            except (BrokenPipeError, ConnectionResetError):
                closed = True
                break
        took = time.monotonic() - t0
        assert closed, f"still connected after {took:.1f} s"
        assert took < IDLE_S + 2.0, took
    finally:
        c.close()
    assert_unharmed(scanning)


def _send_quietly(c: Conn, data: bytes) -> None:
    try:
        c.sock.sendall(data)
    except OSError:
        pass                                           # closed at the end of the test


def test_a_connection_waiting_for_its_reply_cannot_queue_unbounded_requests(scanning):
    """Was: while a connection waited on the recorder (here SIGSTOPped, as a stalled disk stops it)
    or on the loop, the daemon went on reading it with no bound but 100 000 lines: 60 KiB lines
    streamed behind a record start took 1.4 GB into the daemon in 2.5 s. Now past 4 MiB queued
    it answers one busy line and closes that connection; the others go on."""
    import signal

    from vcmd.server import MAX_QUEUED_BYTES

    writer = _recorder(scanning)["writer_pid"]
    line = b'{"version": 1, "cmd": "status", "id": "' + b"a" * 60_000 + b'"}\n'
    cap = 64 * MAX_QUEUED_BYTES
    sent, closed = 0, False
    c = Conn(scanning.socket, timeout=5.0)
    os.kill(writer, signal.SIGSTOP)
    try:
        # the recorder cannot answer: this connection waits (up to the daemon's 5 s) for it
        c.sock.sendall(b'{"version": 1, "cmd": "record", "action": "start", "path": "no-such-dir/q.csv"}\n')
        while sent < cap:
            try:
                c.sock.sendall(line)              # a timeout here (the daemon stopped reading) fails
            except (BrokenPipeError, ConnectionResetError):
                closed = True
                break
            sent += len(line)
        assert closed, f"{sent / 2**20:.0f} MiB taken in on one connection waiting for its reply"
        assert sent < 4 * MAX_QUEUED_BYTES, sent   # the bound, and what the socket buffers hold
        _closed_with_busy(c, "too many requests queued")
        assert_unharmed(scanning)
    finally:
        os.kill(writer, signal.SIGCONT)
        c.close()
    rec = _wait_recorder(scanning, lambda r: r["writer"] == "running")
    assert rec["writer"] == "running" and rec["path"] is None, rec
    assert_unharmed(scanning)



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


@pytest.mark.parametrize("key", ["velocity_m_per_s", "acceleration_m_per_s2"])
def test_a_move_that_would_never_arrive_is_invalid(scanning, key):
    """Was: velocity or acceleration 5e-324 passed "> 0": the move took inf s, was answered with a
    duration of null, never arrived, and held the axis busy (move) until a stop."""
    reply = request(scanning, "move", positions_m={"x": 0.001}, **{key: 5e-324})
    assert_refused(reply, key, "must be >= 1e-09", code="invalid")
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
