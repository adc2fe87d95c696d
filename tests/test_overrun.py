"""Overload: late ticks are counted with their size, and a run of them is a fault."""

from __future__ import annotations

import numpy as np

from vcmd import config, recording
from vcmd.clock import OverrunMonitor
from vcmd.job import resolve_scan, run_job

from .conftest import SMALL_XY


def test_monitor_counts_sizes_and_faults_on_a_run():
    m = OverrunMonitor(dt=1e-3, max_consecutive=3)
    assert m.observe(0, 0.0) is None
    assert m.observe(1, 0.002) is None          # one late tick: a blemish
    assert m.observe(2, 0.0005) is None         # on time again: the run resets
    assert m.observe(3, 0.004) is None
    assert m.observe(4, 0.004) is None
    reason = m.observe(5, 0.03)
    assert reason and "3 ticks in a row" in reason
    d = m.as_dict()
    assert d["count"] == 4 and d["worst_s"] == 0.03
    assert sum(d["histogram"].values()) == 4
    assert [e["tick"] for e in d["first"]] == [1, 3, 4, 5]


def test_a_stalled_loop_trips_in_real_time(write_config, tmp_path):
    """Real time (this test is about it): reads that take 3 periods each trip after 5 in a row."""
    text = SMALL_XY.replace("driver: sim", "driver: tests.slow_sim:StallingSim") \
                   .replace("rate_hz: 10000 ", "rate_hz: 1000 ") \
                   .replace("settle_s: 0.05 ", "settle_s: 0.05\n  max_consecutive_overruns: 5\n ")
    cfg = config.load(write_config(text))
    out = tmp_path / "rec.csv"
    result = run_job(cfg, resolve_scan(cfg, "hold", 3.0), record=str(out))
    causes = [(f.axis, f.cause) for f in result.faults]
    assert ("all", "loop overrun") in causes
    fault = next(f for f in result.faults if f.cause == "loop overrun")
    # stalls begin at tick 300; the loop is late by the 5th tick after at the latest, with
    # wide bounds for a busy machine
    assert 300 <= fault.tick <= 400
    rec = recording.read(out)
    assert np.all(rec.find("u", "x")[fault.tick:] == 0.0)
    assert result.summary["overrun_detail"]["count"] >= 5
