"""SIGKILL of ``vcmd serve`` in the middle of a scan, on real links to emulators in other processes.

Nothing of vcmd runs after a SIGKILL: no ``finally``, no disable. What makes the bench
safe is then the hardware's own watchdog, configured by vcmd at start-up: the serial
board's command timeout, and the CAN drives' SYNC timeout and host-heartbeat consumer.
What keeps the data is the telemetry writer, a process of its own that drains what the
loop had pushed when it sees its parent gone. Both are checked here, in real time, with
wide bounds where the machine's scheduling is involved.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from vcmd import recording

from .daemon_rig import Daemon

#: a daemon holds CAN drives' SYNC and a serial board's period in real time;
#: under pytest -n this module runs alone (tests/conftest.py)
pytestmark = pytest.mark.realtime

SCAN = "circle:diameter=2mm,frequency=0.15Hz"
#: The serial case's rate. At config/serial-emulated.yaml's 2 kHz, under two CPU hogs, the pty
#: link's silences (its kernel worker unscheduled: 10-50 ms several times a minute, once 207 ms,
#: that config says) made the loop's frames 200 periods late in a row - 100 ms - and latched
#: 'loop overrun' before the kill in 2 of 6 runs; at 200 Hz that takes a 1 s silence.
SERIAL_RATE_HZ = 200.0


def wait_until_written(path: Path, timeout: float = 5.0) -> None:
    """The orphaned writer drains the ring and closes the file: wait until the size settles."""
    deadline = time.monotonic() + timeout
    last = -1
    while time.monotonic() < deadline:
        size = path.stat().st_size if path.exists() else -1
        if size == last and size > 0:
            return
        last = size
        time.sleep(0.3)


def scan_then_sigkill(daemon: Daemon, rec: Path, started) -> tuple[float, dict]:
    """Record, scan, wait until ``started()`` says the coils are driven, SIGKILL; (kill time, last status)."""
    assert daemon.vcmctl("record", "start", rec.name).returncode == 0      # rec is in the recordings dir
    out = daemon.vcmctl("enable")                           # it started disabled
    assert out.returncode == 0, (out.stderr, daemon.request("status")["faults"])
    deadline = time.monotonic() + 5.0                      # CiA 402 drives take a few cycles to enable
    while not all(a["enabled"] for a in daemon.request("status")["axes"].values()):
        assert time.monotonic() < deadline, daemon.request("status")
        time.sleep(0.05)
    out = daemon.vcmctl("scan", SCAN, "--duration", "0")
    assert out.returncode == 0, (out.stderr, daemon.request("status")["faults"])
    started()
    time.sleep(1.0)                                         # into the scan: currents flowing
    status = daemon.request("status")
    assert not status["faults"], status["faults"]
    assert max(abs(a["current_a"]) for a in status["axes"].values()) > 1e-3
    daemon.proc.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    daemon.proc.wait(5)
    return killed, status


def assert_recording_up_to(rec: Path, status: dict, rate_hz: float) -> float:
    """Readable, no gap, and reaching the loop time of the last status (at most 1 s lost); the loss [s]."""
    wait_until_written(rec)
    r = recording.read(rec)
    t = r.find("t", None)
    assert len(t) > rate_hz                                 # more than a second of scan
    assert np.allclose(np.diff(t), 1.0 / rate_hz, rtol=1e-6), "a gap or a repeat in the recording"
    lost = status["loop"]["t_s"] - t[-1]
    # the promise is "at most the last second"; what the orphaned writer keeps is all of it: the
    # status was read just before the kill, so the file reaches it but for a tick or two
    assert lost < max(0.05, 3.0 / rate_hz), f"the recording ends {lost:.3f} s before the last status"
    return lost


def test_serial_board_zeroes_its_dacs_and_the_recording_survives(tmp_path):
    pytest.importorskip("serial")
    from .serial_rig import board_factory, make_config, report

    board = board_factory(tmp_path)
    emu = board()
    # the 10 kHz PID gains are not for 200 Hz: feedforward alone moves the stage (what is checked
    # is what the board does with a driven DAC when the host dies, at any rate)
    config = make_config(tmp_path, emu.link, rate_hz=SERIAL_RATE_HZ, command_timeout_s=0.3,
                         axes={"pid": {"kp": 0.0, "ki": 0.0, "kd": 0.0}, "limits": {"following_error_m": 0.005}})
    limit = yaml.safe_load(config.read_text())["devices"]["board"]["command_timeout_s"]
    rate = yaml.safe_load(config.read_text())["loop"]["rate_hz"]
    rec = tmp_path / "scan.csv"
    daemon = None
    try:
        daemon = Daemon(tmp_path, config)
        killed, status = scan_then_sigkill(
            daemon, rec, lambda: emu.wait_for("outputs", timeout=20, where=lambda e: e["enabled"]))
        trip = emu.wait_for("command_timeout", timeout=3, where=lambda e: e["t"] > killed)
        zero = emu.wait_for("dacs_zero", timeout=1,
                            where=lambda e: e["reason"] == "command timeout" and e["t"] > killed)
    finally:
        if daemon is not None:
            daemon.kill()
        for e in board.started:
            e.stop()
    lost = assert_recording_up_to(rec, status, rate)
    report("serve SIGKILL, serial", command_timeout_s=limit, kill_to_zero_s=round(zero["t"] - killed, 4),
           quiet_s=round(trip["quiet_s"], 4), recording_lost_s=round(lost, 4), codes_before=zero["codes_before"])
    assert any(zero["codes_before"].values())               # the DACs were driving until then
    assert zero["t"] - killed < limit + 0.1


def test_can_drives_stop_their_coils_and_the_recording_survives(tmp_path):
    pytest.importorskip("can")
    pytest.importorskip("msgpack", reason="python-can's udp_multicast bus needs msgpack")
    from .serial_rig import report
    from .can402_rig import UDP_RATE_HZ as RATE_HZ, DriveRackProcess, udp_config

    config = udp_config(tmp_path)
    cfg = yaml.safe_load(config.read_text())
    amps = cfg["devices"]["amps"]
    # the drive's first watchdog to run out: no SYNC, or no host heartbeat
    limit = min(amps["sync_timeout_s"], amps["drive_heartbeat_consumer_s"])
    drives = DriveRackProcess(config)
    rec = tmp_path / "scan.csv"
    try:
        daemon = Daemon(tmp_path, config)      # inside: a daemon that fails to start still stops the drives
        try:
            killed, status = scan_then_sigkill(daemon, rec, lambda: [
                drives.wait_for("coil_driven", timeout=20, where=lambda e, n=n: e["node_id"] == n) for n in (5, 6)])
        finally:
            daemon.kill()
        zeros = [drives.wait_for("coil_zero", timeout=3, where=lambda e, n=n: e["node_id"] == n and e["t"] > killed)
                 for n in (5, 6)]
    finally:
        drives.stop()
    lost = assert_recording_up_to(rec, status, RATE_HZ)
    report("serve SIGKILL, CAN", sync_timeout_s=amps["sync_timeout_s"],
           heartbeat_consumer_s=amps["drive_heartbeat_consumer_s"],
           kill_to_zero_s=[round(z["t"] - killed, 4) for z in zeros], reasons=[z["reason"] for z in zeros],
           recording_lost_s=round(lost, 4))
    for z in zeros:
        assert z["reason"].startswith(("SYNC timeout", "host heartbeat lost")) and z["state"] == "FAULT"
        assert z["t"] - killed < limit + 0.1
