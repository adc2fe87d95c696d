"""benchmarks/error_spectrum.py: a recording's estimate error is put in the band it is in."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np

from vcmd.row import AXIS_COLUMNS, header

from .conftest import CONFIG, ROOT

SCRIPT = ROOT / "benchmarks" / "error_spectrum.py"
F_RES = math.sqrt(3688.0 / 6.335) / (2 * math.pi)       # sim-xy's model: 3.84 Hz


def write_recording(path, error_m: dict, seconds: float = 12.0, dt: float = 1e-3) -> None:
    """A recording of sim-xy's two axes whose estimate is off the truth by ``error_m[axis](t)``."""
    t = np.arange(0.0, seconds, dt)
    cols = header(["x", "y"])
    rows = np.zeros((len(t), len(cols)))
    rows[:, 0] = t
    width = len(AXIS_COLUMNS)
    for k, axis in enumerate(("x", "y")):
        base = 1 + k * width
        rows[:, base + AXIS_COLUMNS.index("x_m")] = 1e-3 * np.sin(2 * math.pi * 0.15 * t)
        rows[:, base + AXIS_COLUMNS.index("xhat_m")] = rows[:, base + AXIS_COLUMNS.index("x_m")] + error_m[axis](t)
        rows[:, base + AXIS_COLUMNS.index("enabled")] = (t >= 0.5).astype(float)
    np.savetxt(path, rows, delimiter=",", header=",".join(cols), comments="", fmt="%.12g")


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


def band_rows(stdout: str, axis: str) -> dict:
    """``{band: (rms_um, share_percent)}`` of the printed table for ``axis``."""
    out = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 4 and cells[0] == axis and not cells[1].startswith("all"):
            out[cells[1]] = (float(cells[2]), float(cells[3].rstrip(" %")))
    return out


def test_a_ringing_at_the_resonance_is_found_there_and_a_drift_below_it(tmp_path):
    rec = tmp_path / "rec.csv"
    write_recording(rec, {"x": lambda t: 2e-6 * math.sqrt(2) * np.sin(2 * math.pi * F_RES * t),   # 2 um RMS
                          "y": lambda t: 1e-6 * math.sqrt(2) * np.sin(2 * math.pi * 0.2 * t)})
    proc = run(CONFIG / "sim-xy.yaml", rec)
    assert proc.returncode == 0, proc.stderr
    x = band_rows(proc.stdout, "x")
    at_resonance = next(v for k, v in x.items() if float(k.split("-")[0]) < F_RES < float(k.split("-")[1]))
    assert at_resonance[1] > 95.0 and 1.7 < at_resonance[0] < 2.3, x
    y = band_rows(proc.stdout, "y")
    lowest = y[min(y, key=lambda k: float(k.split("-")[0]))]
    assert lowest[1] > 90.0, y                      # 0.2 Hz is in the band under 0.13 of 3.84 Hz


def test_a_recording_without_the_truth_is_one_line(tmp_path):
    rec = tmp_path / "rec.csv"
    rec.write_text("t_s,x.v_V,x.i_A,x.xhat_m,x.enabled\n" + "".join(f"{k * 1e-3},0,0,0,1\n" for k in range(2000)))
    proc = run(CONFIG / "sim-xy.yaml", rec)
    assert proc.returncode == 2 and "no x.x_m column" in proc.stderr and "Traceback" not in proc.stderr
    proc = run(CONFIG / "sim-xy.yaml", rec, "--skip", "nan")
    assert proc.returncode == 2 and "--skip" in proc.stderr and "Traceback" not in proc.stderr
