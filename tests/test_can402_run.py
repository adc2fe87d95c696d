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




def _run(scan: str, seconds: float) -> dict:
    proc = subprocess.run([sys.executable, "-m", "vcmd.cli.main", "run", str(CONFIG), "--scan", scan,
                           "--duration", f"{seconds:g}", "--json"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_a_brisk_lissajous_on_emulated_drives_holds_its_path():
    """A 0.8 mm Lissajous at 3/2 Hz at 1 kHz, the force-step detector on (the amplifier is
    modelled). Without the model the detector took the sampled model's L di error for steps and
    left the stage 299 um off its path, unseen (it now defaults off there: docs/estimator.md)."""
    summary = _run("lissajous:amplitude=0.8mm,fx=3Hz,fy=2Hz", 6.0)
    assert summary["faults"] == []
    for axis in ("x", "y"):
        stats = summary["axes"][axis]
        assert stats["tracking_error_max_m"] <= 10e-6, (axis, stats)       # measured 4.4 / 3.2 um


def test_the_amplifier_model_holds_the_command_a_drive_acts_on_a_sync_late():
    """A CiA 402 drive latches a target at the next SYNC, after that SYNC's sample
    (can402's command_delay_ticks): the current between two samples answers the command before
    the last. While the model was fed the last command, a 5/4 Hz Lissajous tripped "current off
    its command"; fed the one the coil held, nothing trips and the stage keeps its path."""
    summary = _run("lissajous:amplitude=1mm,fx=5Hz,fy=4Hz", 4.0)
    assert summary["faults"] == []
    for axis in ("x", "y"):
        assert summary["axes"][axis]["tracking_error_max_m"] <= 20e-6, axis   # measured 11.7 / 7.6 um (12 s)
