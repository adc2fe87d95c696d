"""``vcmd serve config/sim-xy.yaml`` as a real subprocess, in real time, driven by socket and vcmctl.

One daemon for the module, at the rig's test rate; the last test stops it with
SIGTERM. Each test puts the daemon in the state it needs (``_ready``), and the
``daemon`` fixture hands every test a healthy one - started again if it died,
its faults cleared if a failed test left one latched - so one failing test
cannot take its neighbours down. The simulator returns the true stage position,
which status reports beside the estimate, so tracking is scored against the truth.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pandas as pd
import pytest

from tests.daemon_rig import DT, Daemon
from vcmd.telemetry import header

#: the core issue's bound on tracking (reference vs true position) and estimate error
TRACK_BOUND_M = 5e-6
CIRCLE = "circle:diameter=2mm,frequency=0.15Hz"


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    holder = {"daemon": Daemon(tmp_path_factory.mktemp("daemon"))}
    yield holder
    holder["daemon"].kill()


@pytest.fixture
def daemon(shared, tmp_path_factory):
    """The module's daemon, healthy, whatever the test before it left behind."""
    d = shared["daemon"]
    if d.proc.poll() is not None:
        d.kill()
        d = shared["daemon"] = Daemon(tmp_path_factory.mktemp("daemon"))
    elif d.request("status")["faults"]:
        d.request("clear")                     # a failed test's fault: start from disabled, as after a clear
    return d


def _ready(daemon) -> None:
    """Both axes enabled, holding, closed loop: the state a motion test starts from."""
    out = daemon.vcmctl("enable")
    assert out.returncode == 0, out.stderr
    daemon.request("stop")
    for axis in ("x", "y"):
        _wait_hold(daemon, axis)


def test_starts_with_every_axis_disabled(daemon):
    s = daemon.vcmctl_json("status")
    assert s["ok"] and s["version"] == 1 and s["state"] == "running"
    assert not s["faults"]
    assert all(not a["enabled"] and a["current_a"] == 0.0 for a in s["axes"].values())
    human = daemon.vcmctl("status")
    assert human.returncode == 0 and "disabled" in human.stdout and "loop" in human.stdout


def test_setpoints_beyond_limits_are_refused_not_clamped(daemon):
    assert daemon.vcmctl("enable").returncode == 0
    out = daemon.vcmctl("move", "x=7mm")
    assert out.returncode == 1 and "outside" in out.stderr and "not clamped" in out.stderr
    out = daemon.vcmctl("scan", "circle:diameter=14mm,frequency=0.15Hz")
    assert out.returncode == 1 and "outside" in out.stderr
    s = daemon.request("status")
    assert all(a["activity"] == "hold" for a in s["axes"].values())


def test_move_is_velocity_limited_and_arrives(daemon):
    _ready(daemon)
    r = daemon.vcmctl_json("move", "x=1mm", "--velocity", "5mm/s", "--acceleration", "50mm/s2")
    m = r["moves"]["x"]
    dur = m["duration_s"]
    assert m["to_m"] == 1e-3 and abs(m["from_m"]) < 5e-6               # from the reference at enable
    assert dur == pytest.approx((1e-3 - m["from_m"]) / 5e-3 + 5e-3 / 50e-3, rel=1e-9)   # d/v + v/a
    time.sleep(dur)
    a = _wait_hold(daemon, "x")
    assert abs(a["true_position_m"] - 1e-3) < TRACK_BOUND_M
    assert daemon.vcmctl("move", "x=0mm").returncode == 0
    _wait_hold(daemon, "x")


def _wait_hold(daemon, axis: str, timeout: float = 5.0) -> dict:
    """Poll status until the axis holds: loop time may lag wall time when ticks were missed."""
    deadline = time.monotonic() + timeout
    while True:
        a = daemon.request("status")["axes"][axis]
        if a["activity"] == "hold" or time.monotonic() > deadline:
            assert a["activity"] == "hold", a
            time.sleep(0.1)
            return daemon.request("status")["axes"][axis]
        time.sleep(0.05)


def test_circle_tracks_gains_take_effect_and_recording_is_complete(daemon):
    _ready(daemon)
    rec = daemon.tmp / "circle.csv"                 # a name: recordings go to the recordings dir only
    assert daemon.vcmctl("record", "start", rec.name).returncode == 0
    out = daemon.vcmctl("scan", CIRCLE)
    assert out.returncode == 0, out.stderr
    time.sleep(1.2)                                  # past the 1 s blend-in
    worst_track = worst_est = 0.0
    live_rows = []
    for _ in range(10):
        s = daemon.request("status")
        assert not s["faults"]
        live_rows.append(s["recording"]["rows"])
        for a in s["axes"].values():
            assert a["activity"] == "scan"
            worst_track = max(worst_track, abs(a["tracking_error_m"]), a["recent"]["tracking_error_max_m"])
            worst_est = max(worst_est, abs(a["estimate_error_m"]), a["recent"]["estimate_error_max_m"])
        time.sleep(0.15)
    print(f"circle in the daemon: tracking max {worst_track * 1e6:.2f} um, estimate max {worst_est * 1e6:.2f} um")
    assert worst_track < TRACK_BOUND_M and worst_est < TRACK_BOUND_M
    # the row count in status is the writer's live count: over a second in, and growing
    assert live_rows[0] > 0 and live_rows == sorted(live_rows) and live_rows[-1] > live_rows[0], live_rows
    # gains at run time: the P term in the recording is the new kp times the error
    g = daemon.vcmctl_json("gains", "--axis", "x", "--kp", "6000")
    assert set(g["gains"]) == {"x"} and g["gains"]["x"]["kp"] == 6000.0
    assert daemon.request("status")["axes"]["y"]["gains"]["kp"] == 10900.0
    bad = daemon.vcmctl("gains", "--kp", "-1")
    assert bad.returncode == 1 and "axes.x.pid.kp" in bad.stderr and ">= 0" in bad.stderr
    time.sleep(0.4)
    stop = daemon.vcmctl_json("record", "stop")
    rows = stop["rows"]
    df = pd.read_csv(rec)
    assert list(df.columns) == header(["x", "y"])
    assert len(df) == rows and rows * DT > 2.0 and stop["dropped_rows"] == 0
    t = df["t_s"].to_numpy()
    assert np.allclose(np.diff(t), DT, atol=1e-9), "a gap or a repeat in the recording"
    assert not df.isna().to_numpy().any()
    # rows after the change: p = kp (r - xhat) with kp = 6000 on x, 10900 still on y
    tail = df.iloc[-2000:]
    for axis, kp in (("x", 6000.0), ("y", 10900.0)):
        err = tail[f"{axis}.r_m"] - tail[f"{axis}.xhat_m"]
        ok = err.abs() > 2e-8
        ratio = tail[f"{axis}.p_A"][ok] / err[ok]
        assert np.allclose(ratio, kp, rtol=1e-4), (axis, ratio.describe())
    assert daemon.vcmctl("gains", "--axis", "x", "--kp", "10900").returncode == 0


def test_watch_streams_at_the_decimation(daemon):
    _ready(daemon)
    out = daemon.vcmctl("--json", "watch", "--decimation", "100", "--count", "20")
    assert out.returncode == 0, out.stderr
    lines = [json.loads(x) for x in out.stdout.splitlines()]
    rows = [x["watch"] for x in lines if "watch" in x]
    assert len(rows) == 20
    t = np.array([r["t_s"] for r in rows])
    assert np.allclose(np.diff(t), 100 * DT, atol=1e-9)
    human = daemon.vcmctl("watch", "--decimation", "1000", "--count", "3")
    assert human.returncode == 0 and human.stdout.count("t=") == 3
    assert human.stdout.count("x ON ") == 3 and "FAULT" not in human.stdout     # enabled, no fault
    assert all(r["fault"] is None for r in rows)


def test_several_clients_at_once_and_a_cap_on_them(daemon):
    watcher = daemon.conn()
    first = watcher.request("watch", decimation=100)
    assert first["ok"] and first["watching"]
    others = [daemon.conn() for _ in range(5)]
    for _ in range(3):
        for c in others:
            assert c.request("status")["state"] == "running"
    rows = [watcher.receive() for _ in range(10)]                   # the stream went on meanwhile
    assert all("watch" in r for r in rows)
    # the daemon's cap (daemon.max_clients, 16) holds, yet a newcomer is always served: the
    # least recently active idle connection (others[0], whose last reply is the oldest) is
    # told so and closed to make room; the watch stream is not idle and goes on
    extra = [daemon.conn() for _ in range(16 - 1 - len(others))]
    for c in extra:
        assert c.request("status")["state"] == "running"      # 16 connected, all served
    over = daemon.conn()
    assert over.request("status")["state"] == "running"
    reply = others[0].receive()
    assert reply["ok"] is False and reply["error"]["code"] == "busy"
    assert "make room" in reply["error"]["message"]
    with pytest.raises(ConnectionError):
        others[0].receive()
    for c in [*others[1:], *extra]:                            # nobody else was closed
        assert c.request("status")["state"] == "running"
    assert "watch" in watcher.receive()
    for c in [watcher, *others, *extra, over]:
        c.close()
    time.sleep(0.1)
    assert daemon.request("status")["ok"]


def test_identify_runs_the_excitation_and_records_it(daemon):
    _ready(daemon)
    out = daemon.vcmctl("identify", "x", "nonsense")
    assert out.returncode == 1 and ("unknown test" in out.stderr or "not available" in out.stderr)
    rec = daemon.tmp / "x-electrical.csv"
    r = daemon.vcmctl_json("identify", "x", "electrical", "--record", rec.name)
    assert r["recording"] == str(rec) and r["duration_s"] > 0
    assert daemon.request("status")["axes"]["x"]["activity"] == "identify"
    _wait_hold(daemon, "x", timeout=r["duration_s"] + 5)
    deadline = time.monotonic() + 3
    while daemon.request("status")["recording"]["path"] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert daemon.request("status")["recording"]["path"] is None      # closed when the test ended
    df = pd.read_csv(rec)
    assert len(df) * DT > r["duration_s"] - 0.05
    assert np.allclose(np.diff(df["t_s"].to_numpy()), DT, atol=1e-9)
    u = df["x.u_A"].to_numpy()
    assert u.max() > 0.05 and u.min() < -0.05                       # the square wave was driven


def test_fault_latches_status_exits_3_and_clear_leaves_disabled(daemon):
    assert daemon.vcmctl("enable").returncode == 0
    before = daemon.request("status")["loop"]["ticks"]
    assert daemon.vcmctl("limits", "--axis", "y", "--following-error", "1nm").returncode == 0
    # at rest the estimate holds the reference to ~0.3 nm, so a move makes the 1 nm limit trip
    y = daemon.request("status")["axes"]["y"]["reference_m"]
    daemon.request("move", positions_m={"y": y + 1e-4})
    t0 = time.monotonic()
    while not daemon.request("status")["faults"] and time.monotonic() < t0 + 3.0:
        time.sleep(0.02)
    s = daemon.request("status")
    print(f"fault seen after {time.monotonic() - t0:.3f} s, {s['loop']['ticks'] - before} ticks; {s['faults']}")
    out = daemon.vcmctl("status")
    assert out.returncode == 3 and "FAULT axis y: following error" in out.stdout
    s = daemon.request("status")
    assert all(not a["enabled"] and a["current_a"] == 0.0 for a in s["axes"].values())
    assert daemon.vcmctl("enable").returncode == 1                   # refused while latched
    # every refusal names the latched fault and the way out; watch shows it on every row
    out = daemon.vcmctl("scan", CIRCLE)
    assert out.returncode == 1 and "FAULT axis y: following error" in out.stderr
    assert "vcmctl clear" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    out = daemon.vcmctl("watch", "--decimation", "100", "--count", "2")
    rows = out.stdout.strip().splitlines()
    assert out.returncode == 0 and len(rows) == 2
    assert all("x off" in r and "y off" in r and "FAULT axis y: following error" in r for r in rows), rows
    assert daemon.vcmctl("clear").returncode == 0
    assert daemon.vcmctl("limits", "--axis", "y", "--following-error", "0.5mm").returncode == 0
    s = daemon.request("status")
    assert not s["faults"] and all(not a["enabled"] for a in s["axes"].values())
    assert daemon.vcmctl("enable").returncode == 0


def test_sigterm_ramps_to_zero_and_exits_0_within_2s(daemon):
    _ready(daemon)
    rec = daemon.tmp / "last.csv"
    assert daemon.vcmctl("record", "start", rec.name).returncode == 0
    assert daemon.vcmctl("scan", "circle:diameter=2mm,frequency=1Hz", "--duration", "0").returncode == 0
    time.sleep(1.5)
    moving = daemon.request("status")["axes"]
    assert max(abs(a["current_a"]) for a in moving.values()) > 0.05
    code, seconds = daemon.terminate()
    print(f"SIGTERM -> exit {code} in {seconds:.3f} s")
    assert code == 0 and seconds < 2.0
    df = pd.read_csv(rec)
    last = df.iloc[-1]
    for axis in ("x", "y"):
        assert last[f"{axis}.u_A"] == 0.0 and last[f"{axis}.enabled"] == 0.0
        # a ramp, not a cut: the current fell over several ms before the disable
        u = df[f"{axis}.u_A"].to_numpy()
        on = df[f"{axis}.enabled"].to_numpy() > 0.5
        last_on = np.nonzero(on)[0][-1]
        assert abs(u[last_on]) < 0.01
    assert np.allclose(np.diff(df["t_s"].to_numpy()), DT, atol=1e-9)
    log = daemon.log_text()
    assert "stopping" in log and "Traceback" not in log
