"""`vcmd run` end to end on the simulator, in virtual time."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vcmd import config, recording
from vcmd.job import resolve_scan, run_job

from .conftest import CONFIG, SMALL_XY, run_cli

CIRCLE = "circle:diameter=2mm,frequency=0.15Hz"


def open_controller(cfg, *, open_devices: bool = True):
    """A Controller on cfg's own devices, opened, with a ring big enough for a test (no writer)."""
    from vcmd.controller import Controller, build_devices
    from vcmd.telemetry import Telemetry

    devices = build_devices(cfg)
    ctl = Controller(cfg, devices, Telemetry(list(cfg.axes), 10000, lossless=False))
    if open_devices:
        for d in devices.values():
            d.open()
    return ctl, devices


def test_circle_json_summary_and_accuracy(tmp_path):
    proc = run_cli("run", str(CONFIG / "sim-xy.yaml"), "--scan", CIRCLE, "--duration", "10", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)            # exactly one JSON object on stdout
    for key in ("axes", "ticks", "overruns", "sim_time_s", "wall_time_s", "faults"):
        assert key in summary
    assert summary["faults"] == []
    from vcmd.controller import rest_window_ticks
    settle = rest_window_ticks(config.load(CONFIG / "sim-xy.yaml").axes["x"], 0.05, 1e-4)
    assert summary["ticks"] == settle + 100_000       # settle (1.5 resonance periods) + 10 s
    for axis in ("x", "y"):
        a = summary["axes"][axis]
        for key in ("estimate_error_rms_m", "estimate_error_max_m", "tracking_error_rms_m",
                    "tracking_error_max_m", "accuracy_percent"):
            assert isinstance(a[key], float)
        assert a["tracking_error_rms_m"] <= 5e-6     # the paper: 5-10 um on this path
        assert a["accuracy_percent"] > 99.0


def test_same_run_twice_gives_identical_recordings(tmp_path):
    cfg = config.load(CONFIG / "sim-xy.yaml")
    paths = [tmp_path / "a.csv", tmp_path / "b.csv"]
    for p in paths:
        run_job(cfg, resolve_scan(cfg, "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz", 0.5), record=str(p))
    a, b = (p.read_bytes() for p in paths)
    assert len(a) > 100_000 and a == b


def test_recording_is_complete_and_in_si(tmp_path):
    cfg = config.load(CONFIG / "sim-xy.yaml")
    out = tmp_path / "rec.csv"
    result = run_job(cfg, resolve_scan(cfg, CIRCLE, 0.3), record=str(out))
    rec = recording.read(out)
    assert rec.columns[0] == "t_s"
    assert "x.v_V" in rec.columns and "y.xhat_m" in rec.columns and "x.pterm_A" not in rec.columns
    assert len(rec.data) == result.summary["ticks"] == result.summary["recorded_rows"]
    t, dt = rec.time_axis()
    assert dt == pytest.approx(1e-4)
    enabled = rec.find("enabled", "x")
    assert enabled[0] == 0.0 and enabled[-1] == 1.0     # starts disabled, enables after settle


def test_start_is_smooth_and_bumpless(tmp_path):
    """On enable the reference starts at the estimate: no jump in reference or command."""
    cfg = config.load(CONFIG / "sim-xy.yaml")
    out = tmp_path / "rec.csv"
    run_job(cfg, resolve_scan(cfg, CIRCLE, 0.5), record=str(out))
    rec = recording.read(out)
    on = int(np.argmax(rec.find("enabled", "x") > 0.5))
    r = rec.find("r", "x")
    xhat = rec.find("xhat", "x")
    u = rec.find("u", "x")
    assert r[on] == pytest.approx(xhat[on], abs=1e-9)            # starts where the estimate is
    assert np.max(np.abs(np.diff(r[on:on + 5]))) < 1e-12        # starts at rest: no velocity jump
    assert np.max(np.abs(np.diff(r[on:on + 2000], 2))) < 5e-10  # nor an acceleration jump
    assert np.max(np.abs(np.diff(u[on - 1:on + 50]))) < 5e-3    # no current kick


def test_following_error_latches_and_zeroes_in_the_same_tick(write_config, tmp_path):
    # a tiny following-error limit that the ramp-in will break
    text = SMALL_XY.replace("following_error_m: 0.0005", "following_error_m: 0.000000001", 1)
    cfg = config.load(write_config(text))
    out = tmp_path / "rec.csv"
    result = run_job(cfg, resolve_scan(cfg, "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz", 1.0), record=str(out))
    assert not result.ok
    fault = result.faults[0]
    assert fault.axis == "x" and fault.cause == "following error"
    rec = recording.read(out)
    assert len(rec.data) == result.summary["ticks"]          # recording kept past the fault
    tick = fault.tick
    for axis in ("x", "y"):
        u = rec.find("u", axis)
        assert np.all(u[tick:] == 0.0)                        # zero from the fault tick on
        assert np.all(rec.find("enabled", axis)[tick:] == 0.0)
    assert np.any(rec.find("u", "x")[:tick] != 0.0)


def test_fault_exit_code_and_message(write_config):
    text = SMALL_XY.replace("following_error_m: 0.0005", "following_error_m: 0.000000001", 1)
    proc = run_cli("run", str(write_config(text)), "--scan", "sine:axis=x,amplitude=1mm,frequency=2Hz",
                   "--duration", "1")
    assert proc.returncode == 3
    assert "FAULT axis x: following error" in proc.stdout


@pytest.mark.parametrize("spec,words", [
    ("circle:diameter=2mm", "missing parameter 'frequency'"),
    ("circel:diameter=2mm,frequency=1Hz", "did you mean 'circle'"),
    ("sine:axis=q,amplitude=1mm,frequency=1Hz", "not an axis"),
    ("sine:amplitude=1Hz,frequency=1Hz", "expected a length"),
    ("lissajous:amplitude=1mm,fx=5Hz,fy=4Hz,fz=3Hz", "unknown parameter 'fz'"),
])
def test_bad_scan_spec_is_one_line(spec, words):
    proc = run_cli("run", str(CONFIG / "sim-xy.yaml"), "--scan", spec)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr


@pytest.mark.parametrize("spec,words", [
    ("circle:diameter=14mm,frequency=0.15Hz", "7 mm is outside axis x's limits"),
    ("circle:diameter=2,frequency=0.15Hz", "diameter=2: give a unit, e.g. 2mm"),
    ("sine:axis=x,amplitude=1mm,frequency=200Hz", "above its 2 A limit"),
    ("sine:axis=x,amplitude=4mm,frequency=0.1Hz,phase=90deg,ramp=5ms", "(blend-in)"),
])
def test_a_scan_the_limits_refuse_is_refused_before_any_current_flows(spec, words, tmp_path):
    rec = tmp_path / "rec.csv"
    proc = run_cli("run", str(CONFIG / "sim-xy.yaml"), "--scan", spec, "--record", str(rec))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr
    assert not rec.exists()                      # nothing opened, nothing driven, nothing recorded


def test_duration_takes_a_unit_as_a_scan_spec_does():
    """--duration 500ms is --duration 0.5 (seconds), as duration=500ms is in a spec."""
    times = []
    for value in ("500ms", "0.5", "0.5s"):
        proc = run_cli("run", str(CONFIG / "sim-dpf.yaml"), "--duration", value, "--json")
        assert proc.returncode == 0, proc.stderr
        times.append(json.loads(proc.stdout)["sim_time_s"])
    assert times[0] == times[1] == times[2]


@pytest.mark.parametrize("value,words", [
    ("2x", "--duration='2x': unknown unit 'x'"),
    ("2Hz", "is a frequency, expected a time"),
    ("0ms", "--duration must be a positive number of seconds"),
])
def test_a_bad_duration_is_one_line(value, words):
    proc = run_cli("run", str(CONFIG / "sim-dpf.yaml"), "--duration", value)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr


def test_run_job_checks_the_scan_before_opening_a_device(monkeypatch):
    from vcmd.errors import Refused
    from vcmd.hal.sim import SimDriver

    opened = []
    monkeypatch.setattr(SimDriver, "open", lambda self: opened.append(self))
    cfg = config.load(CONFIG / "sim-xy.yaml")
    with pytest.raises(Refused, match="outside axis x's limits"):
        run_job(cfg, resolve_scan(cfg, "circle:diameter=14mm,frequency=0.15Hz", 1.0))
    assert opened == []


def test_estimate_reproduces_the_live_estimate(tmp_path):
    """`vcmd estimate --causal` on a `vcmd run` recording gives back the loop's own xhat, bit for bit
    (without --causal the estimate is smoothed: tests/test_smoother.py)."""
    rec_path = tmp_path / "rec.csv"
    proc = run_cli("run", str(CONFIG / "sim-xy.yaml"), "--scan", "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz",
                   "--duration", "0.5", "--record", str(rec_path))
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "x.csv"
    proc = run_cli("estimate", str(CONFIG / "sim-xy.yaml"), str(rec_path), "--axis", "y", "--causal", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    live = recording.read(rec_path)
    offline = recording.read(out)
    assert offline.columns == ["t_s", "x_m"]
    assert len(offline.data) == len(live.data)
    # v and i went through the CSV at 9 significant digits: agreement to 0.01 nm is that rounding
    np.testing.assert_allclose(offline.data[:, 1], live.find("xhat", "y"), rtol=0, atol=1e-11)


def test_open_loop_excitation_drives_the_current(tmp_path):
    """Commissioning hook: an axis driven open loop gets exactly its excitation, clamped."""
    cfg = config.load(CONFIG / "sim-xy.yaml")
    ctl, devices = open_controller(cfg)
    for _ in range(600):
        ctl.tick()
    ctl.enable(["x"])
    ctl.set_excitation("x", lambda t: 0.2)
    for _ in range(1000):
        ctl.tick()
    assert ctl.by_name["x"].u == 0.2
    assert devices["plant"].plants[0].current_a == pytest.approx(0.2, rel=0.01)
    ctl.set_excitation("x", lambda t: 5.0)
    ctl.tick()
    assert ctl.by_name["x"].u == cfg.axes["x"].limits.current_a          # clamped
    ctl.set_excitation("x", None)                                         # back to closed loop
    held = ctl.by_name["x"].xhat
    ctl.tick()
    assert ctl.by_name["x"].r == held                                     # bumpless: holds where it was
    assert not ctl.faults


def test_enable_refused_without_a_valid_reading():
    """Enabling on a NaN sample (a driver error last tick) would seed the estimator with NaN."""
    from vcmd.errors import SafetyTrip

    cfg = config.load(CONFIG / "sim-xy.yaml")
    ctl, devices = open_controller(cfg, open_devices=False)
    with pytest.raises(SafetyTrip, match="no valid reading"):
        ctl.enable()                              # before the first tick: nothing read yet
    for d in devices.values():
        d.open()
    ctl.tick()
    ctl.enable()
    assert all(a.enabled for a in ctl.axes)


def test_a_ringing_stage_is_not_taken_for_rest():
    """Offsets are zeroed only from a window where the stage was at rest (no back-EMF)."""
    cfg = config.load(CONFIG / "sim-xy.yaml")
    ctl, devices = open_controller(cfg)
    devices["plant"].plants[0].s[0] = 1e-3            # x released 1 mm off: it rings at 3.84 Hz
    for _ in range(ctl.settle_ticks + 10):
        ctl.tick()
    assert ctl.by_name["x"].at_rest() is False
    assert ctl.by_name["y"].at_rest() is True
    assert not ctl.at_rest()
    ctl.enable()
    assert ctl.by_name["x"].est.v_offset == 0.0      # not zeroed from a moving stage
    assert ctl.by_name["y"].est.v_offset != 0.0


def test_a_failing_drive_only_device_faults_its_axis(write_config):
    """An axis that reads one device and drives another must fault when the drive side fails."""
    from vcmd.errors import LinkLost

    text = SMALL_XY.replace("devices:\n  plant:", "devices:\n  amp:\n    driver: sim\n    stage: biflex-xy\n  plant:", 1)
    text = text.replace("drive: {device: plant, channel: x}", "drive: {device: amp, channel: x}", 1)
    cfg = config.load(write_config(text))
    ctl, devices = open_controller(cfg)
    for _ in range(ctl.settle_ticks + 1):
        ctl.tick()
    ctl.enable()

    def dead():
        raise LinkLost("amplifier link gone")
    devices["amp"].read = dead
    ctl.tick()
    assert any(f.axis == "x" and f.cause == "link lost" for f in ctl.faults)
    assert not any(a.enabled for a in ctl.axes)


def test_after_a_fault_no_stale_window_says_at_rest():
    cfg = config.load(CONFIG / "sim-xy.yaml")
    ctl, devices = open_controller(cfg)
    for _ in range(ctl.settle_ticks + 1):
        ctl.tick()
    assert ctl.at_rest()
    ctl.enable()
    ctl.trip("x", "test", "")
    ctl.clear_faults()
    assert not ctl.at_rest()                 # a fresh disabled window is needed first
