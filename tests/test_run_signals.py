"""About real time: a signal ends a job that drives the stage the way Ctrl-C does.

``kill`` (SIGTERM) and a closed terminal (SIGHUP) must go through the job's ``finally``, which
zeroes the outputs and flushes the recording; the default action would end the process on the
spot and leave the coils to the hardware's own watchdogs. Both commands that drive the stage
are checked: a scan, and the open-loop commissioning excitation of ``--identify``. A signal
that arrives while that ``finally`` runs must not cut it short either (the last test, in
virtual time).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vcmd import config, recording
from vcmd.cli.common import signals_interrupt
from vcmd.job import resolve_scan, run_job

from .conftest import ROOT, SMALL_XY
from .slow_sim import SignalOnDisableSim

JOBS = {
    "scan": ["--scan", "circle:diameter=2mm,frequency=0.15Hz", "--json"],
    "identify": ["--identify", "step", "--axis", "x", "-o", "{out}"],
}
#: The rate the jobs run at here: what is checked is the signal's path, not the loop's speed.
#: At sim-xy.yaml's 10 kHz, under two CPU hogs on the 2-CPU VM, the loop lost its rate (200
#: ticks in a row over a period late: "loop overrun", the job ends) in 1 of 4 runs of 3 s
#: (runs of 136, 34, 15 and 824 late ticks); at 1 kHz the longest run was 2 ticks, as a stall
#: must then last about 0.2 s to trip it. sim-xy's gains hold at 1 kHz (tests/test_overrun.py).
RATE_HZ = 1000
#: from the start of ``vcmd run`` to the coil driven: python, numpy and scipy start in ~4 s on a
#: loaded 2-CPU VM, and took up to 18 s once
START_TIMEOUT_S = 60.0


def sim_xy_at(tmp_path: Path, rate_hz: int) -> Path:
    text = SMALL_XY.replace("rate_hz: 10000 ", f"rate_hz: {rate_hz} ")
    assert text != SMALL_XY
    path = tmp_path / "sim-xy.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def driving(rec: Path, axis: str = "x") -> bool:
    """The recording's last complete row has ``axis`` enabled and a current commanded (after the
    settle, which records too, disabled and at zero)."""
    try:
        with open(rec, "rb") as f:
            header = f.readline().decode().strip().split(",")
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 4096))
            lines = f.read().split(b"\n")
    except FileNotFoundError:
        return False
    if len(lines) < 3:                      # [partial or header, complete row, partial or empty]
        return False
    row = dict(zip(header, lines[-2].decode().split(",")))
    try:
        return float(row[f"{axis}.enabled"]) == 1.0 and float(row[f"{axis}.u_A"]) != 0.0
    except (KeyError, ValueError):          # the header itself: no row yet
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
@pytest.mark.parametrize("job", list(JOBS))
def test_a_signal_ends_a_real_time_job_like_ctrl_c(job, sig, tmp_path):
    rec = tmp_path / "r.csv"
    extra = [a.replace("{out}", str(tmp_path / "r.yaml")) for a in JOBS[job]]
    proc = subprocess.Popen([sys.executable, "-m", "vcmd.cli.main", "run", str(sim_xy_at(tmp_path, RATE_HZ)),
                             "--realtime", "--duration", "30", "--record", str(rec), *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not driving(rec):                                       # the coil is driven: now
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, (proc.returncode, err)           # not -15 / -1: it went through finally
    assert "Traceback" not in err
    r = recording.read(rec)
    assert not r.dropped_partial_line
    assert np.any(r.find("u", "x") != 0.0)                           # flushed past what the test saw
    if job == "scan":
        summary = json.loads(out)
        assert summary["interrupted"] is True and summary["recorded_rows"] == summary["ticks"] == len(r.data)
        assert summary["rate_hz"] == RATE_HZ and not summary["faults"]
    else:
        assert "interrupted: outputs zeroed" in out and "FAULT" not in out
        assert not (tmp_path / "r.yaml").exists()                    # nothing identified from half a test


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_while_the_job_makes_the_bench_safe_does_not_cut_that_short(sig, write_config, tmp_path,
                                                                             monkeypatch):
    """A kill (or a second Ctrl-C) that arrives while the job's ``finally`` zeroes the outputs:
    every step of it still runs (each device disabled and closed, the recording drained, the
    shared-memory ring released), and the job ends as interrupted. Virtual time: the signal is
    sent by the driver's first disable in that ``finally``, so no timing is involved."""
    text = SMALL_XY.replace("driver: sim", "driver: tests.slow_sim:SignalOnDisableSim")
    cfg = config.load(write_config(text))
    monkeypatch.setattr(SignalOnDisableSim, "SIGNAL", sig)
    monkeypatch.setattr(SignalOnDisableSim, "instances", [])
    rings = []
    import vcmd.job

    class Ring(vcmd.job.ProcessTelemetry):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            rings.append(self)

    monkeypatch.setattr(vcmd.job, "ProcessTelemetry", Ring)
    rec = tmp_path / "r.csv"
    # Ctrl-C's own handler, whatever started pytest (a shell starts a background job with SIGINT
    # ignored, and Python then leaves it ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with signals_interrupt():
            try:
                result = run_job(cfg, resolve_scan(cfg, "hold", 0.1), record=str(rec))
            except KeyboardInterrupt:
                pytest.fail("the signal cut the job's finally short: KeyboardInterrupt out of run_job")
    finally:
        signal.signal(signal.SIGINT, previous)
    [dev] = SignalOnDisableSim.instances
    assert dev.signalled and dev.disables_after_signal >= 1 and dev.closed and not dev.enabled
    [ring] = rings
    assert ring._mm is None and ring.writer_state == "stopped"   # writer stopped, shared memory released
    s = result.summary
    assert s["interrupted"] is True
    assert s["recorded_rows"] == s["ticks"] == len(recording.read(rec).data) > 0
