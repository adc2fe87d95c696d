"""About real time: a signal ends a job that drives the stage the way Ctrl-C does.

``kill`` (SIGTERM) and a closed terminal (SIGHUP) must go through the job's ``finally``, which
zeroes the outputs and flushes the recording; the default action would end the process on the
spot and leave the coils to the hardware's own watchdogs. Both commands that drive the stage
are checked: a scan, and the open-loop commissioning excitation of ``--identify``.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from vcmd import recording

from .conftest import CONFIG, ROOT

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
