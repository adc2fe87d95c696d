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
    try:
        telemetry.start()                 # returns after the writer has answered its first request
        writer_cpus = os.sched_getaffinity(telemetry._proc.pid)
    finally:
        telemetry.stop()
        release_realtime(report)
    assert cpu not in writer_cpus and writer_cpus


@pytest.mark.parametrize("value, words", [("[-1]", "must be >= 0"), ("0", "must be a list"),
                                          ("[x]", "must be a whole number")])
def test_bad_cpus_are_one_line_errors(write_config, value, words):
    text = SMALL_XY.replace("loop:\n", f"loop:\n  realtime: {{cpus: {value}}}\n", 1)
    with pytest.raises(ConfigError, match=words) as err:
        config.load(write_config(text))
    assert "loop.realtime.cpus" in str(err.value) and "\n" not in str(err.value)
