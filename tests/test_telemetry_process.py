"""The telemetry writer in a process of its own: what the loop pushes is written, and a fault fsyncs."""

from __future__ import annotations

from vcmd import recording
from vcmd.telemetry import Telemetry
from vcmd.telemetry_process import ProcessTelemetry, drain_published, next_sleep_s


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


class BusyLoop(Telemetry):
    """A ring whose loop publishes a row during every drain (a tick no longer than a drain, as at
    10 kHz), for 1000 drains."""

    def _consume(self, block):
        super()._consume(block)
        if self.head < 1300:
            self.head += 1


def test_the_writer_drains_what_was_published_and_then_sleeps_while_the_loop_goes_on():
    ring = BusyLoop(["x"], 2048, lossless=False)
    ring.head = 300
    assert drain_published(ring) == 300          # (draining until empty: 1300, a drain per row)
    assert ring.tail == 300 and ring.head > 300  # the rows published meanwhile wait for the next poll


def test_the_writer_sleeps_as_long_as_an_eighth_of_the_ring_takes_to_fill():
    capacity = 20_000                                # 2 s of rows at 10 kHz
    # real time at 10 kHz: 50 rows came in 5 ms; an eighth of the ring is 250 ms away: the longest sleep
    assert next_sleep_s(50, 0.005, capacity) == 0.05
    # 5 kHz rows into a 4096-row ring: 512 rows take 0.1024 s, still over the longest sleep
    assert next_sleep_s(500, 0.1, 4096) == 0.05
    # 100 kHz into a 20 000-row ring: 2500 rows in 25 ms
    assert abs(next_sleep_s(1000, 0.01, capacity) - 0.025) < 1e-12
    # virtual time, a million rows a second: the shortest sleep, as before
    assert next_sleep_s(20_000, 0.02, capacity) == 0.005
    # nothing seen yet (the loop has not started): the shortest, so that a fast start is not held up
    assert next_sleep_s(0, 0.05, capacity) == 0.005
    # no rows since the last drain (a loop paused): the sleep stays as it was
    assert next_sleep_s(0, 0.05, capacity, previous_s=0.05) == 0.05


def test_every_pushed_row_is_written_and_a_healthy_run_never_fsyncs(tmp_path):
    telemetry, rec = run_writer(tmp_path, "ok.csv", fault=False)
    assert telemetry.rows_recorded == 1000 == len(rec.data)
    assert telemetry.fsyncs == 0


def test_the_recorded_row_count_is_live_while_recording(tmp_path):
    """What a daemon's status reads mid-recording: the writer's count, not the last reply's 0."""
    import os
    import time

    telemetry = ProcessTelemetry(["x"], 10_000)
    telemetry.start()
    try:
        telemetry.record_to(str(tmp_path / "live.csv"))
        push_rows(telemetry, 700)
        deadline = time.monotonic() + 10.0         # the writer polls every 5 ms: far inside this
        while telemetry.rows_recorded < 700 and time.monotonic() < deadline:
            os.sched_yield()                       # a condition to wait for, not a time to sleep
        assert telemetry.rows_recorded == 700
        assert telemetry.path == str(tmp_path / "live.csv")        # still recording
    finally:
        telemetry.stop()
    assert telemetry.rows_recorded == 700                          # and the count outlives the ring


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


def test_a_sigkill_of_a_jobs_whole_process_group_leaves_nothing_in_dev_shm(tmp_path):
    """`vcmd run` shares the daemon's ring: nameless, so a cgroup kill (no finally runs in any of
    the processes) leaves no /dev/shm entry behind, as a named ring did."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from .conftest import CONFIG, ROOT
    from .shm_rig import gone, leftovers, maps_memfd, named_shm, session_pids, shm_names

    before = shm_names()
    job = subprocess.Popen([sys.executable, "-m", "vcmd.cli.main", "run", str(CONFIG / "sim-xy.yaml"),
                            "--scan", "circle:diameter=2mm,frequency=0.15Hz", "--duration", "600",
                            "--record", str(tmp_path / "job.csv")],
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30.0
        while True:                              # the job and its writer, the ring mapped in both
            pids = session_pids(job.pid)
            if len(pids) == 2 and all(maps_memfd(p, "vcmd-telemetry") for p in pids):
                break
            assert job.poll() is None and time.monotonic() < deadline, pids
            time.sleep(0.05)
        assert not any(named_shm(p) for p in pids)
        os.killpg(job.pid, signal.SIGKILL)
        assert job.wait(5) == -signal.SIGKILL
        deadline = time.monotonic() + 5.0
        while not all(gone(p) for p in pids):
            assert time.monotonic() < deadline, "a process of the job outlived SIGKILL"
            time.sleep(0.02)
    finally:
        if job.poll() is None:
            os.killpg(job.pid, signal.SIGKILL)
            job.wait(5)
    assert leftovers(before) == set()


def test_stop_releases_the_ring_and_ends_the_writer_even_when_interrupted(tmp_path, monkeypatch):
    """A KeyboardInterrupt while stop() waits for the writer's reply: the writer still ends
    (drained, the file closed) and the shared memory is released, not left behind."""
    path = tmp_path / "cut.csv"
    telemetry = ProcessTelemetry(["x"], 10_000)
    telemetry.record_to(str(path))
    telemetry.start()
    push_rows(telemetry, 300)
    proc = telemetry._writer.proc

    def interrupted(request, timeout=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(telemetry._writer, "call", interrupted)
    try:
        telemetry.stop()
    except KeyboardInterrupt:
        pass
    else:
        raise AssertionError("the interrupt was swallowed")
    assert telemetry._mm is None                 # the ring released
    assert proc.wait(5) == 0                     # it saw its pipe close, drained and exited
    assert len(recording.read(path).data) == 300
