"""`vcmd bench` runs and reports what issue 8 asks for (the figures themselves live in benchmarks/)."""

from __future__ import annotations

import json

from .conftest import CONFIG, run_cli


def test_bench_json_has_the_keys():
    proc = run_cli("bench", str(CONFIG / "sim-xy.yaml"), "--ticks", "2000", "--realtime-seconds", "200ms",
                   "--json")
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    for key in ("p50", "p99", "max"):
        assert r["tick_cost_us"][key] > 0
    rt = r["realtime"]
    assert rt["rate_hz"] == 10000.0
    for part in ("lateness_us", "bare_lateness_us"):
        assert set(rt[part]) >= {"p50", "p99", "p999", "max"}
    assert isinstance(rt["overruns"], int)
    assert r["virtual"]["tick_cost_excluding_read_us"]["p50"] < r["tick_cost_us"]["p50"]
    assert r["virtual"]["faults"] == []
    assert rt["seconds"] == 0.2                                  # 200ms: a time takes its unit


def test_bench_bad_arguments():
    proc = run_cli("bench", str(CONFIG / "sim-xy.yaml"), "--ticks", "5")
    assert proc.returncode == 1 and "at least 100" in proc.stderr
    proc = run_cli("bench", str(CONFIG / "sim-xy.yaml"), "--realtime-seconds", "1x")
    assert proc.returncode == 1 and proc.stderr == "vcmd: error: --realtime-seconds='1x': unknown unit 'x', " \
        "expected s, ms, us, µs, min\n"
