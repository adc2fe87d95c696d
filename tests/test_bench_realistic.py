"""benchmarks/bench_realistic.py changes only the true plant, refuses unknown estimator keys, times
a pull's edges from the recording, and prints its table (the figures themselves are in benchmarks/)."""

from __future__ import annotations

import copy
import importlib.util
import subprocess
import sys

import numpy as np
import pytest
import yaml

from vcmd.row import AXIS_COLUMNS, header

from .conftest import CONFIG, ROOT

SCRIPT = ROOT / "benchmarks" / "bench_realistic.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_realistic", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module              # its dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


def _without_true_plant(data: dict) -> dict:
    """The config with the sim device's true-plant keys taken out."""
    out = copy.deepcopy(data)
    for dev in out["devices"].values():
        if dev.get("driver") == "sim":
            for key in ("channels", "heating", "vibration", "faults"):
                dev.pop(key, None)
    return out


def test_every_case_changes_the_true_plant_only(bench):
    path = CONFIG / "sim-xy.yaml"
    base = yaml.safe_load(path.read_text(encoding="utf-8"))
    plant = bench.true_plant(path)
    timing = bench.Timing()
    for case in bench.cases(path.stem):
        data = bench.build_config(base, case, plant, timing, {})
        assert data["axes"] == base["axes"], case.name            # the model untouched
        assert _without_true_plant(data) == _without_true_plant(base), case.name
        if case.deviation is not None:
            assert data != base, case.name
    stiff = next(c for c in bench.cases(path.stem) if c.name == "circle-stiffness+2%")
    data = bench.build_config(base, stiff, plant, timing, {"track_resistance": False})
    for name, axis in data["axes"].items():
        assert axis["estimator"] == {**base["axes"][name]["estimator"], "track_resistance": False}
        assert {k: v for k, v in axis.items() if k != "estimator"} == \
            {k: v for k, v in base["axes"][name].items() if k != "estimator"}
    assert data["devices"]["plant"]["channels"]["x"]["stage"]["stiffness_n_per_m"] == pytest.approx(3688.0 * 1.02)


def test_an_estimator_key_this_checkout_lacks_is_named(bench):
    with pytest.raises(SystemExit, match="variant 'adaptive'.*no key 'no_such_key'"):
        bench.check_variants({"today": {}, "adaptive": {"no_such_key": True}})


def test_settle_time_after_each_edge(bench, tmp_path):
    dt = 1e-3
    t = np.arange(0.0, 3.0, dt)
    x = np.zeros_like(t)
    x[(t >= 1.0) & (t < 1.2)] = 10e-6          # off 10 um for 0.2 s after the first edge
    x[t >= 2.0] = 5e-6                          # and never back after the second
    cols = header(["x"])
    rows = np.zeros((len(t), len(cols)))
    rows[:, 0] = t
    rows[:, 1 + AXIS_COLUMNS.index("x_m")] = x
    rows[:, 1 + AXIS_COLUMNS.index("enabled")] = 1.0
    path = tmp_path / "rec.csv"
    np.savetxt(path, rows, delimiter=",", header=",".join(cols), comments="", fmt="%.9g")
    on, off = bench.settle_times(path, [1.0, 2.0], 3.0)
    assert on == pytest.approx(0.2, abs=1.5 * dt) and off is None


def test_quick_case_prints_a_table():
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--cases", "circle-base", "--variants", "today"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "| case | variant | track RMS um |" in proc.stdout
    row = next(line for line in proc.stdout.splitlines() if line.startswith("| circle-base | today |"))
    rms = float(row.split("|")[3])
    assert 0.0 < rms < 5.0
    assert "[1/1] circle-base today" in proc.stderr


def test_unknown_case_is_refused():
    proc = subprocess.run([sys.executable, str(SCRIPT), "--cases", "no-such-case"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "no case matches 'no-such-case'" in proc.stderr


def test_a_variant_of_ones_own_runs_beside_today():
    """--variant NAME=KEYS: the keys reach the estimator (a 10 mN disturbance follows the floor's
    vibration closer than the shipped 1 mN: 0.87 against 2.27 um over 20 s), in the same table."""
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--cases", "circle-vibration-5mN", "--variants",
                           "today", "--variant", "f10=disturbance_force_n: 0.01"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rms = {line.split("|")[2].strip(): float(line.split("|")[3]) for line in proc.stdout.splitlines()
           if line.startswith("| circle-vibration-5mN |")}
    assert set(rms) == {"today", "f10"}
    assert rms["f10"] < 0.8 * rms["today"], rms


@pytest.mark.parametrize("spec, words", [
    ("f10", "NAME=KEYS"),
    ("f10=disturbance_force_n: [", "YAML flow style"),
    ("today=track_force: false", "a variant 'today' is in the run already"),
])
def test_a_bad_variant_is_one_line(spec, words):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--variants", "today", "--variant", spec],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and words in proc.stderr and "Traceback" not in proc.stderr
