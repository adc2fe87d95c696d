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

import pytest

from vcmd import config, recording
from vcmd.cli.common import signals_interrupt
from vcmd.job import resolve_scan, run_job

from .conftest import CONFIG, ROOT, SMALL_XY
from .slow_sim import SignalOnDisableSim

JOBS = {
    "scan": ["--scan", "circle:diameter=2mm,frequency=0.15Hz", "--json"],
    "identify": ["--identify", "step", "--axis", "x", "-o", "{out}"],
}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
@pytest.mark.parametrize("job", list(JOBS))
def test_a_signal_ends_a_real_time_job_like_ctrl_c(job, sig, tmp_path):
    rec = tmp_path / "r.csv"
    extra = [a.replace("{out}", str(tmp_path / "r.yaml")) for a in JOBS[job]]
    proc = subprocess.Popen([sys.executable, "-m", "vcmd.cli.main", "run", str(CONFIG / "sim-xy.yaml"),
                             "--realtime", "--duration", "30", "--record", str(rec), *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not (rec.exists() and rec.stat().st_size > 200_000):   # rows are being written: it drives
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
    assert not r.dropped_partial_line and len(r.data) > 500
    if job == "scan":
        summary = json.loads(out)
        assert summary["interrupted"] is True and summary["recorded_rows"] == summary["ticks"] == len(r.data)
    else:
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
    assert ring._shm is None and ring._proc is None          # writer stopped, shared memory released
    s = result.summary
    assert s["interrupted"] is True
    assert s["recorded_rows"] == s["ticks"] == len(recording.read(rec).data) > 0
