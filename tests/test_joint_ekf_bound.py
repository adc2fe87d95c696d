"""benchmarks/joint_ekf_bound.py: the offline reference filter learns a stiffness error the live
estimator holds, and a wrong input is one line."""

from __future__ import annotations

import subprocess
import sys

import yaml

from vcmd import config
from vcmd.job import resolve_scan, run_job

from .conftest import ROOT, SMALL_XY

SCRIPT = ROOT / "benchmarks" / "joint_ekf_bound.py"


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


def rows(stdout: str) -> dict:
    """``{filter: cells}`` of the printed table."""
    out = {}
    for line in stdout.splitlines():
        if line.startswith("| ") and not line.startswith("| filter"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            out[cells[0]] = cells[1:]
    return out


def test_a_stiffer_stage_is_learned_as_dk_and_the_estimate_follows(tmp_path):
    # the true plant 5 % stiffer than the model, on a 2 Hz circle: the live estimate (dk held)
    # is off by the scale, the joint filter's dk climbs towards +184 N/m and its error falls
    data = yaml.safe_load(SMALL_XY)
    data["devices"]["plant"]["channels"] = {a: {"stage": {"stiffness_n_per_m": 3688.0 * 1.05}} for a in ("x", "y")}
    for axis in data["axes"].values():                       # (the live estimate with dk held)
        axis["estimator"] = {**axis["estimator"], "track_stiffness": False}
    cfg_path = tmp_path / "stiff.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    cfg = config.load(cfg_path)
    rec = tmp_path / "rec.csv"
    run_job(cfg, resolve_scan(cfg, "circle:diameter=1mm,frequency=2Hz", 3.0), record=str(rec), virtual=True)
    proc = run(cfg_path, rec, "--axis", "x")
    assert proc.returncode == 0, proc.stderr
    table = rows(proc.stdout)
    live = float(table["the recording's own estimate"][0])
    held = float(table["joint EKF, dk held"][0])
    learned = table["joint EKF, dk a state"]
    assert held > 10.0 and live > 10.0, table                 # 5 % of 0.5 mm: some 25 um off
    assert float(learned[0]) < 0.5 * held, table
    assert 0.5 * 184.4 < float(learned[5]) < 1.5 * 184.4, table   # dk at the end [N/m]


def test_a_recording_without_the_truth_or_a_wrong_axis_is_one_line(tmp_path):
    rec = tmp_path / "rec.csv"
    rec.write_text("t_s,v_V,i_A\n0,0,0\n0.001,0,0\n")
    cfg_path = ROOT / "config" / "sim-xy.yaml"
    proc = run(cfg_path, rec, "--axis", "z")
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and "--axis 'z'" in proc.stderr, proc.stderr
    proc = run(cfg_path, tmp_path / "missing.csv")
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and "missing.csv" in proc.stderr, proc.stderr
