"""``vcmd run`` end to end on config/can-emulated.yaml: the paper's 2 mm circle at 0.15 Hz.

The full 10 s run takes a few seconds of wall time (virtual time, lockstep with
the emulated drives), so the test runs all of it, through the real CLI.
"""

from __future__ import annotations

import json
import subprocess
import sys

from .can402_rig import CONFIG, ROOT


def test_circle_on_emulated_drives_tracks_within_5_um():
    proc = subprocess.run([sys.executable, "-m", "vcmd.cli.main", "run", str(CONFIG),
                           "--scan", "circle:diameter=2mm,frequency=0.15Hz", "--duration", "10", "--json"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["faults"] == []
    from vcmd import config
    from vcmd.controller import rest_window_ticks

    cfg = config.load(CONFIG)
    settle = max(rest_window_ticks(a, cfg.loop.settle_s, cfg.dt) for a in cfg.axes.values())
    assert summary["ticks"] == settle + 10000 and summary["virtual_time"] is True
    for axis in ("x", "y"):
        stats = summary["axes"][axis]
        assert stats["samples"] == 10000
        assert stats["tracking_error_rms_m"] <= 5e-6, (axis, stats)



def test_a_brisk_lissajous_on_emulated_drives_holds_its_path():
    """A 0.8 mm Lissajous at 3/2 Hz at 1 kHz. Without the amplifier's response modelled (this
    config) the force-step detector took the sampled model's L di error for steps and left the
    stage 299 um off its path, unseen; estimator.track_force now defaults off there."""
    proc = subprocess.run([sys.executable, "-m", "vcmd.cli.main", "run", str(CONFIG),
                           "--scan", "lissajous:amplitude=0.8mm,fx=3Hz,fy=2Hz", "--duration", "6", "--json"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["faults"] == []
    for axis in ("x", "y"):
        stats = summary["axes"][axis]
        assert stats["tracking_error_max_m"] <= 10e-6, (axis, stats)       # measured 5.3 / 3.8 um


def test_the_amplifier_model_holds_the_command_a_drive_acts_on_a_sync_late(tmp_path):
    """A CiA 402 drive latches a target at the next SYNC, after that SYNC's sample
    (can402's command_delay_ticks): the current between two samples answers the command before
    the last. With the amplifier modelled, a 5/4 Hz Lissajous tripped "current off its command"
    while the model was fed the last command; fed the one the coil held, nothing trips, the
    force-step detector is on (the model is there) and the stage keeps its path."""
    text = CONFIG.read_text(encoding="utf-8").replace(
        "    estimator: {kind: kalman}\n",
        "    amplifier: {bandwidth_hz: 2000.0, damping_ratio: 1.0, supply_v: 24.0}\n    estimator: {kind: kalman}\n")
    assert text.count("damping_ratio") == 2
    cfg = tmp_path / "can-amp.yaml"
    cfg.write_text(text, encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "vcmd.cli.main", "run", str(cfg),
                           "--scan", "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz", "--duration", "4", "--json"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["faults"] == []
    for axis in ("x", "y"):
        assert summary["axes"][axis]["tracking_error_max_m"] <= 20e-6, axis   # measured 11.7 / 7.6 um (12 s)
