"""The rate check: a machine too slow for the configured rate refuses to enable, in one line."""

from __future__ import annotations

import json

import pytest

from tests.conftest import CONFIG, SMALL_XY, run_cli
from tests.daemon_rig import Daemon
from vcmd import config
from vcmd.preflight import RateCheck, check_rate, stand_in_config

SLOW_XY = SMALL_XY.replace("driver: sim", "driver: tests.slow_sim:SlowSim", 1)


def test_the_rule_and_its_one_line():
    # the slow VM: 56 us p50, 216 us p99 a tick at 10 kHz
    slow = RateCheck(rate_hz=10_000, tick_p50_s=56e-6, tick_p90_s=130e-6, tick_p99_s=216e-6,
                     jitter_p50_s=2e-6, jitter_p90_s=4e-6, includes_driver_io=True)
    assert not slow.ok
    assert slow.suggested_rate_hz() == 5000          # 130 + 4 us fits 200 us, 56 + 2 fits 120 us
    line = slow.message()
    assert "\n" not in line
    assert line.startswith("10 kHz needs a tick under 58 us (60% of the period, less 2 us wake-up), "
                           "90 % of them under 96 us")
    assert ("this machine takes 56 us (p90 130 us, p99 216 us): set loop.rate_hz to 5000 or less, "
            "or see `vcmd bench`") in line
    fast = RateCheck(rate_hz=10_000, tick_p50_s=12e-6, tick_p90_s=20e-6, tick_p99_s=400e-6,
                     jitter_p50_s=1e-6, jitter_p90_s=3e-6, includes_driver_io=True)
    assert fast.ok and fast.suggested_rate_hz() is None and "set loop.rate_hz" not in fast.message()
    slow_median = RateCheck(rate_hz=10_000, tick_p50_s=59e-6, tick_p90_s=60e-6, tick_p99_s=60e-6,
                            jitter_p50_s=2e-6, jitter_p90_s=3e-6, includes_driver_io=True)
    assert not slow_median.ok                        # 59 + 2 us is over 60 % of 100 us
    hopeless = RateCheck(rate_hz=100, tick_p50_s=0.02, tick_p90_s=0.03, tick_p99_s=0.05,
                         jitter_p50_s=0.0, jitter_p90_s=0.0, includes_driver_io=False)
    assert "cannot hold a loop" in hopeless.message()


def test_a_real_device_is_stood_in_for_by_the_simulator_on_the_axes_model():
    cfg = config.load(CONFIG / "serial-emulated.yaml")
    stand_in, every_simulated = stand_in_config(cfg)
    assert not every_simulated and cfg.devices["board"].driver == "serial_adc"
    dev = stand_in.devices["board"]
    assert dev.driver == "sim"
    assert dev.options.channels["x"].stage.mass_kg == cfg.axes["x"].stage.mass_kg
    assert dev.options.channels["y"].coil.resistance_ohm == cfg.axes["y"].coil.resistance_ohm


def test_a_slow_tick_is_measured_as_slow(write_config):
    check = check_rate(config.load(write_config(SLOW_XY)), ticks=200)
    assert check.tick_p50_s >= 0.0005 and not check.ok
    # what it offers depends on this process's wake-up jitter too (at SCHED_OTHER in pytest)
    assert check.suggested_rate_hz() is None or check.suggested_rate_hz() <= 1000


def test_vcmd_run_in_real_time_refuses_before_any_current_flows(write_config, tmp_path):
    rec = tmp_path / "rec.csv"
    proc = run_cli("run", str(write_config(SLOW_XY)), "--realtime", "--scan", "hold", "--duration", "0.2",
                   "--record", str(rec))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "10 kHz needs a tick under" in lines[0], proc.stderr
    assert "set loop.rate_hz to" in lines[0] and not rec.exists()


def test_the_daemon_serves_but_refuses_to_enable_on_a_machine_too_slow(write_config, tmp_path):
    d = Daemon(tmp_path, config=write_config(SLOW_XY))
    try:
        s = d.request("status")
        assert s["state"] == "running" and s["loop"]["rate_check"]["ok"] is False
        out = d.vcmctl("enable")
        assert out.returncode == 1
        assert "10 kHz needs a tick under" in out.stderr and "set loop.rate_hz to" in out.stderr
        assert len(out.stderr.strip().splitlines()) == 1
        s = d.request("status")
        assert not s["faults"] and all(not a["enabled"] for a in s["axes"].values())
        assert "every enable will be refused" in d.log_text()
    finally:
        d.kill()


@pytest.mark.parametrize("where", ["run", "serve"])
def test_unsafe_skip_rate_check_runs_anyway(where, write_config, tmp_path):
    text = SLOW_XY.replace("settle_s: 0.05 ", "settle_s: 0.05\n  unsafe_skip_rate_check: true\n ", 1)
    assert "unsafe_skip_rate_check" in text
    path = write_config(text)
    if where == "run":
        proc = run_cli("run", str(path), "--realtime", "--scan", "hold", "--duration", "0.1", "--json")
        summary = json.loads(proc.stdout)
        assert summary["rate_check"]["ok"] is False and summary["ticks"] > 0
        return
    d = Daemon(tmp_path, config=path)
    try:
        assert d.vcmctl("enable").returncode == 0
        assert "enabling anyway" in d.log_text()
    finally:
        d.kill()
