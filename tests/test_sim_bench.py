"""config/sim-bench.yaml: a bench a month after commissioning, its model from
benchmarks/commission_bench.py (rerunning the whole commissioning takes a minute: it is a
benchmark, `python benchmarks/commission_bench.py --check`; here what the file must be)."""

from __future__ import annotations

import importlib.util
import sys

import pytest
import yaml

from vcmd import config
from vcmd.job import resolve_scan, run_job

from .conftest import CONFIG, ROOT

BENCH = CONFIG / "sim-bench.yaml"


@pytest.fixture(scope="module")
def commission():
    spec = importlib.util.spec_from_file_location("commission_bench", ROOT / "benchmarks" / "commission_bench.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


def test_the_axes_block_is_the_scripts_own_output(commission):
    """Between its markers the file holds exactly what commission_bench.py writes for the values
    it holds: nothing in the model was edited by hand."""
    text = BENCH.read_text(encoding="utf-8")
    data = yaml.safe_load(text)
    measured = {name: {k: axis[k] for k in ("coil", "stage", "amplifier", "nonlinear")}
                for name, axis in data["axes"].items()}
    block = text.split(commission.BEGIN, 1)[1].split(commission.END, 1)[0]
    assert block.strip() == commission.axes_text(data, measured).strip()


def test_commissioning_sees_the_bench_without_its_payload_and_from_the_datasheet(commission):
    data = yaml.safe_load(BENCH.read_text(encoding="utf-8"))
    assert data["devices"]["plant"]["payload"]                 # mounted since commissioning
    copy = commission.commissioning_copy(data)
    assert "payload" not in copy["devices"]["plant"]
    for axis in copy["axes"].values():
        assert axis["coil"] == commission.DATASHEET["coil"] and axis["stage"] == commission.DATASHEET["stage"]
        assert "nonlinear" not in axis and "amplifier" not in axis
    assert copy["devices"]["plant"]["channels"] == data["devices"]["plant"]["channels"]   # the true plant kept


def test_the_model_is_near_the_true_plant_but_not_it():
    """Commissioning measured the bench, so the model is within 1 % of the true alpha, k and R;
    it is not the true plant (the eddy branch reads as resistance, the mass is as weighed)."""
    cfg = config.load(BENCH)
    data = yaml.safe_load(BENCH.read_text(encoding="utf-8"))
    for name, axis in cfg.axes.items():
        true = data["devices"]["plant"]["channels"][name]
        for part, key in (("coil", "resistance_ohm"), ("coil", "force_constant_n_per_a"),
                          ("stage", "stiffness_n_per_m")):
            model = getattr(getattr(axis, part), key)
            assert model == pytest.approx(true[part][key], rel=0.01), (name, key)
            assert model != true[part][key]
        assert not axis.nonlinear.is_linear


def test_the_circle_on_sim_bench_meets_its_target():
    """Issue 14's target: RMS <= 2 um, max <= 10 um over 20 s (measured x 1.91 / 4.41 um, y 1.29 / 3.48)."""
    cfg = config.load(BENCH)
    result = run_job(cfg, resolve_scan(cfg, "circle:diameter=2mm,frequency=0.15Hz", 20.0), virtual=True)
    assert result.faults == [], str(result.faults[0])
    for axis in ("x", "y"):
        assert result.summary["axes"][axis]["tracking_error_rms_m"] <= 2e-6, axis
        assert result.summary["axes"][axis]["tracking_error_max_m"] <= 10e-6, axis


def test_the_lissajous_on_sim_bench_meets_its_target_with_the_stiffness_tracked():
    """The 5/4 Hz Lissajous, above sim-bench's 3.8 Hz resonance, where the payload (+4 % mass
    since commissioning) is a force the model lacks: with track_stiffness on, dk learns it as a
    stiffness error at the scan's frequency. 4.0 um RMS over 20 s, no fault (issue 14: <= 5).
    With dk held it runs 50 um off and trips "model inconsistent" at 1.4 s; before dk's lag
    (docs/estimator.md) its updates rang the 380 Hz coil mode into a 2.4 N "step" at 0.73 s."""
    data = yaml.safe_load(BENCH.read_text())
    for axis in data["axes"].values():
        axis["estimator"] = {**axis["estimator"], "track_stiffness": True}
    cfg = config.loads(yaml.safe_dump(data))
    result = run_job(cfg, resolve_scan(cfg, "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz", 20.0), virtual=True)
    assert result.faults == [], str(result.faults[0])
    assert max(result.summary["axes"][a]["tracking_error_rms_m"] for a in cfg.axes) <= 5e-6
