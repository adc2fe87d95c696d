"""``vcmd run --identify nonlinear`` and ``vcmd identify --test nonlinear``: alpha(x) and k(x)
from v and i alone, measured on a simulated stage whose true polynomials are known, then pasted
into the config and held."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from vcmd import config, identify
from vcmd.job import resolve_scan, run_job

from .conftest import CONFIG, run_cli
from .test_identify import _one_line_error

#: the true plant's polynomials: alpha 2.5 % down and k 1 % up at 1 mm, alpha tilted
TRUE = {"reference_excursion_m": 0.001, "force_constant_coefficients": [-0.005, -0.02],
        "stiffness_coefficients": [0.0, 0.01]}


def _bench_text() -> str:
    data = yaml.safe_load((CONFIG / "sim-xy.yaml").read_text())
    data["devices"]["plant"]["channels"] = {axis: {"nonlinear": copy.deepcopy(TRUE)} for axis in ("x", "y")}
    return yaml.safe_dump(data, sort_keys=False)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """One live commissioning run through the real CLI, its result and recording kept."""
    base = tmp_path_factory.mktemp("nonlinear")
    cfg_path = base / "bench.yaml"
    cfg_path.write_text(_bench_text())
    out, rec = base / "nl.yaml", base / "nl.csv"
    proc = run_cli("run", str(cfg_path), "--identify", "nonlinear", "--axis", "x", "-o", str(out),
                   "--record", str(rec))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return cfg_path, out, rec, proc


def test_live_commissioning_measures_the_true_polynomials(live):
    """Measured: alpha [-0.00502, -0.02008], k [0.00004, 0.00992] against [-0.005, -0.02] and
    [0, 0.01]: the force constant within 0.01 % and the spring within 0.01 % at 1 mm."""
    _, out, _, proc = live
    doc = yaml.safe_load(out.read_text())
    nl = doc["nonlinear"]
    assert nl["reference_excursion_m"] == 0.001
    assert np.allclose(nl["force_constant_coefficients"], TRUE["force_constant_coefficients"], atol=1.5e-3)
    assert np.allclose(nl["stiffness_coefficients"], TRUE["stiffness_coefficients"], atol=1e-3)
    assert len(doc["details"]["levels"]) == 7
    lo, hi = doc["details"]["range_m"]
    assert lo < -1.5e-3 and hi > 1.5e-3                   # 30 % of the 6 mm limit, each side
    assert "nonlinear.force_constant_coefficients" in proc.stdout
    config.NonlinearConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in nl.items()}).validate()


def test_the_pasted_result_holds_the_nonlinear_stage(live):
    """The result's section under axes.x: the circle's estimate within 0.5 um RMS (without it,
    15 um: tests/test_nonlinear_model.py)."""
    cfg_path, out, _, _ = live
    data = yaml.safe_load(cfg_path.read_text())
    data["axes"]["x"]["nonlinear"] = yaml.safe_load(out.read_text())["nonlinear"]
    cfg = config.loads(yaml.safe_dump(data))
    result = run_job(cfg, resolve_scan(cfg, "circle:diameter=2mm,frequency=0.15Hz", 8.0), virtual=True)
    assert result.faults == []
    assert result.summary["axes"]["x"]["estimate_error_rms_m"] < 0.5e-6
    assert result.summary["axes"]["y"]["estimate_error_rms_m"] > 5e-6     # y was not commissioned


def test_the_levels_are_found_from_the_current_alone():
    dt = 1e-3
    t = np.arange(0.0, 30.0, dt)
    dc = np.where(t < 10, 0.0, np.where(t < 12, 0.1 * (t - 10), 0.2))     # a ramp between two levels
    dc = np.where(t > 24, 0.2 - 0.2 * np.clip(t - 24, 0, 1), dc)
    chirp = 0.01 * np.sin(2 * np.pi * (2 + 0.2 * t) * t)       # 5 % of the span, from 2 Hz
    levels = identify.find_levels(dc + chirp, dt)
    assert len(levels) == 2
    (a0, a1, d0), (b0, b1, d1) = levels
    assert d0 == pytest.approx(0.0, abs=2e-3) and d1 == pytest.approx(0.2, abs=2e-3)
    assert a1 * dt <= 10.0 and b0 * dt >= 12.0 and b1 * dt <= 24.0


def test_a_recording_of_one_level_is_refused_in_one_line(tmp_path):
    cfg_path = CONFIG / "sim-xy.yaml"
    cfg = config.load(cfg_path)
    plan = identify.plan_excitation("sweep", cfg.axes["x"], cfg.loop.rate_hz)
    rec = tmp_path / "sweep.csv"
    assert run_job(cfg, resolve_scan(cfg, "hold", plan.duration_s), record=str(rec),
                   excitations={"x": plan.current}).ok
    proc = run_cli("identify", str(cfg_path), str(rec), "--axis", "x", "--test", "nonlinear", "-o",
                   str(tmp_path / "o.yaml"))
    _one_line_error(proc, "too little excitation for the nonlinear test")


def test_a_bad_degree_and_an_overdamped_stage_are_one_line(tmp_path):
    proc = run_cli("run", str(CONFIG / "sim-xy.yaml"), "--identify", "nonlinear", "--axis", "x",
                   "--degree", "7", "-o", str(tmp_path / "o.yaml"))
    _one_line_error(proc, "--degree must be 1 to 4")
    proc = run_cli("run", str(CONFIG / "sim-dpf.yaml"), "--identify", "nonlinear", "--axis", "x",
                   "-o", str(tmp_path / "o.yaml"))
    _one_line_error(proc, "overdamped")
