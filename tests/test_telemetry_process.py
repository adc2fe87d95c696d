"""The telemetry writer in a process of its own: what the loop pushes is written, and a fault fsyncs."""

from __future__ import annotations

from vcmd import recording
from vcmd.telemetry_process import ProcessTelemetry


def push_rows(telemetry: ProcessTelemetry, n: int, t0: int = 0) -> None:
    for k in range(t0, t0 + n):
        telemetry.row[:] = [0.0] * len(telemetry.row)
        telemetry.row[0] = k * 1e-4
        telemetry.push()


def run_writer(tmp_path, name: str, fault: bool) -> tuple[ProcessTelemetry, recording.Recording]:
    path = tmp_path / name
    telemetry = ProcessTelemetry(["x"], 10_000)
    telemetry.record_to(str(path))
    telemetry.start()
    push_rows(telemetry, 500)
    if fault:
        telemetry.flush_soon()                 # what Controller.trip does
    push_rows(telemetry, 500, t0=500)
    telemetry.stop()
    return telemetry, recording.read(path)


def test_every_pushed_row_is_written_and_a_healthy_run_never_fsyncs(tmp_path):
    telemetry, rec = run_writer(tmp_path, "ok.csv", fault=False)
    assert telemetry.rows_recorded == 1000 == len(rec.data)
    assert telemetry.fsyncs == 0


def test_a_fault_has_the_writer_process_fsync_the_recording(tmp_path):
    telemetry, rec = run_writer(tmp_path, "fault.csv", fault=True)
    assert len(rec.data) == 1000
    assert telemetry.fsyncs == 1


def test_a_sigkilled_virtual_time_job_keeps_its_recording(tmp_path):
    """The job is killed mid-run; the orphaned writer still writes what the loop had pushed."""
    import signal
    import subprocess
    import sys
    import time

    from .conftest import CONFIG, ROOT

    path = tmp_path / "killed.csv"
    script = ("import sys\n"
              "from vcmd import config\n"
              "from vcmd.job import resolve_scan, run_job\n"
              f"cfg = config.load({str(CONFIG / 'sim-xy.yaml')!r})\n"
              "def progress(done, total):\n"
              "    print(done, flush=True)\n"
              f"run_job(cfg, resolve_scan(cfg, 'circle:diameter=2mm,frequency=0.15Hz', 60.0), record={str(path)!r},"
              " progress=progress)\n")
    job = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    reached = 0.0
    for line in job.stdout:                      # the loop's own account of how far it got
        reached = float(line)
        if reached > 3.0:
            break
    assert reached > 3.0, "the job ended before it could be killed"
    job.send_signal(signal.SIGKILL)
    assert job.wait(5) == -signal.SIGKILL
    deadline = time.monotonic() + 10
    size = -1
    while time.monotonic() < deadline:           # the writer drains the ring, closes, exits
        time.sleep(0.3)
        if path.stat().st_size == size:
            break
        size = path.stat().st_size
    rec = recording.read(path)
    t = rec.find("t", None)
    print(f"\nSIGKILL at loop time >= {reached:.3f} s: recording ends at {t[-1]:.4f} s, {len(t)} rows")
    assert t[0] == 0.0 and (abs(t[1:] - t[:-1] - 1e-4) < 1e-9).all()   # no gap, no repeat
    # nothing the loop had pushed is lost (the promise is "at most the last second"): every tick
    # before the progress call that printed ``reached`` is in the file
    assert t[-1] >= reached - 2e-4


def test_stop_releases_the_ring_and_ends_the_writer_even_when_interrupted(tmp_path, monkeypatch):
    """A KeyboardInterrupt while stop() waits for the writer's reply: the writer still ends
    (drained, the file closed) and the shared memory is released, not left to __del__."""
    path = tmp_path / "cut.csv"
    telemetry = ProcessTelemetry(["x"], 10_000)
    telemetry.record_to(str(path))
    telemetry.start()
    push_rows(telemetry, 300)
    proc = telemetry._proc

    def interrupted(request):
        raise KeyboardInterrupt

    monkeypatch.setattr(telemetry, "_send", interrupted)
    try:
        telemetry.stop()
    except KeyboardInterrupt:
        pass
    else:
        raise AssertionError("the interrupt was swallowed")
    assert telemetry._shm is None and telemetry._proc is None
    assert proc.poll() == 0                      # it saw its pipe close, drained and exited
    assert len(recording.read(path).data) == 300
