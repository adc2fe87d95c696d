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
