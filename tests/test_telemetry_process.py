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
