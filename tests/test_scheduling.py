"""``loop.realtime``: what the loop asks of the kernel is granted or reported, and undone after."""

from __future__ import annotations

import os

import pytest

from vcmd import config
from vcmd.clock import apply_realtime, release_realtime
from vcmd.config import RealtimeConfig
from vcmd.errors import ConfigError
from vcmd.telemetry_process import ProcessTelemetry

from .conftest import SMALL_XY

two_cpus = pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="pinning needs two CPUs to tell apart")


@two_cpus
def test_the_loop_thread_is_pinned_and_released():
    before = os.sched_getaffinity(0)
    cpu = min(before)
    report = apply_realtime(RealtimeConfig(priority=0, lock_memory=False, cpus=(cpu,)))
    try:
        assert os.sched_getaffinity(0) == {cpu}
        assert report.as_dict()["cpus"] == [cpu]
    finally:
        release_realtime(report)
    assert os.sched_getaffinity(0) == before


def test_a_cpu_the_machine_does_not_have_is_a_note_not_a_crash():
    before = os.sched_getaffinity(0)
    report = apply_realtime(RealtimeConfig(priority=0, lock_memory=False, cpus=(4095,)))
    release_realtime(report)
    assert report.cpus is None
    assert any("CPU affinity [4095] refused" in n for n in report.notes), report.notes
    assert os.sched_getaffinity(0) == before


@two_cpus
def test_the_telemetry_writer_keeps_off_the_loop_cpu():
    before = os.sched_getaffinity(0)
    cpu = min(before)
    report = apply_realtime(RealtimeConfig(priority=0, lock_memory=False, cpus=(cpu,)))
    telemetry = ProcessTelemetry(["x"], 1000)
    telemetry.writer_cpus = report.other_cpus
    try:
        telemetry.start()                 # returns after the writer has answered its first request
        writer_cpus = os.sched_getaffinity(telemetry._proc.pid)
    finally:
        telemetry.stop()
        release_realtime(report)
    assert writer_cpus == before - {cpu}


def test_an_unpinned_loop_leaves_the_writer_where_it_is_started():
    """Only loop.realtime.cpus moves the writer: an affinity given from outside (taskset,
    systemd's CPUAffinity=) is the whole process's, and the writer stays inside it."""
    report = apply_realtime(RealtimeConfig(priority=0, lock_memory=False))
    assert report.other_cpus is None
    telemetry = ProcessTelemetry(["x"], 1000)
    telemetry.writer_cpus = report.other_cpus
    try:
        telemetry.start()
        writer_cpus = os.sched_getaffinity(telemetry._proc.pid)
    finally:
        telemetry.stop()
        release_realtime(report)
    assert writer_cpus == os.sched_getaffinity(0)


def test_the_writer_survives_a_ctrl_c_to_the_process_group_and_drains(tmp_path):
    """Ctrl-C reaches every process of the terminal's group; the writer must finish its file."""
    import signal

    telemetry = ProcessTelemetry(["x"], 1000)
    telemetry.record_to(str(tmp_path / "r.csv"))
    telemetry.start()                     # returns once the writer has answered: its handlers are set
    proc = telemetry._proc
    try:
        for k in range(100):
            telemetry.row[0] = k * 1e-4
            telemetry.push()
        os.kill(proc.pid, signal.SIGINT)
        os.kill(proc.pid, signal.SIGTERM)
    finally:
        telemetry.stop()
    assert telemetry.rows_recorded == 100
    assert proc.wait(5) == 0


@pytest.mark.parametrize("value, words", [("[-1]", "must be >= 0"), ("0", "must be a list"),
                                          ("[x]", "must be a whole number")])
def test_bad_cpus_are_one_line_errors(write_config, value, words):
    text = SMALL_XY.replace("loop:\n", f"loop:\n  realtime: {{cpus: {value}}}\n", 1)
    with pytest.raises(ConfigError, match=words) as err:
        config.load(write_config(text))
    assert "loop.realtime.cpus" in str(err.value) and "\n" not in str(err.value)
