"""alpha(x) and k(x) in the axes' model (axes.<name>.nonlinear): the estimator and the
feedforward read them, and a stage whose force constant falls off and whose flexure stiffens is
held as well as a linear one."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vcmd import config
from vcmd.errors import ConfigError
from vcmd.job import resolve_scan, run_job
from vcmd.kernel import layout as L

from .conftest import SMALL_XY

#: alpha 2.5 % down and k 1 % up at 1 mm: a long-stroke coil and a flexure a month on
POLY = ("{reference_excursion_m: 0.001, force_constant_coefficients: [-0.005, -0.02], "
        "stiffness_coefficients: [0.0, 0.01]}")


def _bench(model: bool, kind: str = "kalman") -> config.Config:
    text = SMALL_XY.replace("    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}",
                            "    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n"
                            f"    channels: {{x: {{nonlinear: {POLY}}}, y: {{nonlinear: {POLY}}}}}", 1)
    if model:
        text = text.replace("    sense: {device: plant, channel: x}",
                            f"    nonlinear: {POLY}\n    sense: {{device: plant, channel: x}}", 1)
        text = text.replace("    sense: {device: plant, channel: y}",
                            f"    nonlinear: {POLY}\n    sense: {{device: plant, channel: y}}", 1)
    text = text.replace("estimator: {kind: kalman}", f"estimator: {{kind: {kind}}}")
    return config.loads(text)


def _circle(cfg, seconds=8.0):
    result = run_job(cfg, resolve_scan(cfg, "circle:diameter=2mm,frequency=0.15Hz", seconds), virtual=True)
    assert result.faults == [], str(result.faults[0])
    return result.summary["axes"]


def test_a_nonlinear_stage_is_held_when_the_model_has_its_polynomials():
    """Unmodelled, alpha(x) and k(x) read as a position-dependent scale error: 15 um RMS on the
    circle (measured 15.3 / 16.1 over 20 s). With them in the model, as a linear stage: 0.21 um."""
    without = _circle(_bench(model=False))
    with_model = _circle(_bench(model=True))
    for axis in ("x", "y"):
        assert without[axis]["estimate_error_rms_m"] > 5e-6, axis
        assert with_model[axis]["estimate_error_rms_m"] < 0.5e-6, axis
        assert with_model[axis]["tracking_error_max_m"] < 1.5e-6, axis


def test_the_backemf_estimator_integrates_with_alpha_at_the_estimate():
    """eq. 3 divides the flux change by alpha(x): with the model's alpha(x) its scale error at the
    circle's edge goes (its drift from R remains, as always for backemf)."""
    errs = {}
    for model in (False, True):
        cfg = _bench(model, kind="backemf")
        result = run_job(cfg, resolve_scan(cfg, "circle:diameter=2mm,frequency=0.15Hz", 3.0), virtual=True)
        errs[model] = result.summary["axes"]["x"]["estimate_error_max_m"]
    assert errs[True] < 0.5 * errs[False], errs


def test_the_feedforward_asks_for_the_current_the_nonlinear_stage_needs(tmp_path):
    """Held at r = 1 mm the feedforward is k(r) r / alpha(r): with alpha 2.5 % down and k 1 % up
    there, 1.01 / 0.975 of the linear model's k0 r / alpha0; without the polynomials, exactly that."""
    from vcmd import recording

    ff = {}
    for model in (False, True):
        cfg = _bench(model)
        path = tmp_path / f"hold-{model}.csv"
        result = run_job(cfg, resolve_scan(cfg, "hold:position=1mm", 2.0), record=str(path), virtual=True)
        assert result.faults == []
        ff[model] = float(recording.read(path).find("ff_A", "x")[-1])
    linear = 3688.0 * 1e-3 / 8.81
    assert ff[False] == pytest.approx(linear, rel=1e-6)
    assert ff[True] == pytest.approx(linear * 1.01 / 0.975, rel=1e-6)


@pytest.mark.parametrize("yaml_line, words", [
    ("{force_constant_coefficients: [1, 2, 3, 4, 5]}", "at most 4"),
    ("{stiffness_coefficients: [0, -2]}", "unphysical"),
    ("{reference_excursion_m: 0}", "> 0"),
])
def test_a_bad_polynomial_is_a_one_line_config_error(yaml_line, words):
    text = SMALL_XY.replace("    sense: {device: plant, channel: x}",
                            f"    nonlinear: {yaml_line}\n    sense: {{device: plant, channel: x}}", 1)
    with pytest.raises(ConfigError, match=words) as err:
        config.loads(text)
    assert "axes.x.nonlinear" in str(err.value)


def test_a_linear_model_leaves_the_polynomial_off():
    cfg = config.loads(SMALL_XY)
    from vcmd.estimators import make_estimator

    est = make_estimator(cfg.axes["x"], 1e-4, 6e-4, 7.6e-5)
    assert est._ws[est._b + L.EST_NL_ON] == 0.0
    assert est._ws[est._b + L.EST_ALPHA_X] == pytest.approx(8.81)
    est = make_estimator(_bench(model=True).axes["x"], 1e-4, 6e-4, 7.6e-5)
    assert est._ws[est._b + L.EST_NL_ON] == 1.0
    assert np.allclose(est._ws[est._b + L.EST_NL_A:est._b + L.EST_NL_A + 4], [-0.005, -0.02, 0, 0])


@pytest.mark.parametrize("track_force", [True, False])
def test_offline_an_observer_with_the_polynomials_runs_causal_and_is_the_loop(track_force, tmp_path):
    """vcmd estimate's smoother has the linear model's matrices: with alpha(x) and k(x) in the
    model the estimate is the causal one, the loop's own xhat to the last digit. Also with no
    adaptive state on (track_force false), where the batch path took the linear filter and
    dropped the polynomials (found in review, stop 26)."""
    from vcmd import recording
    from vcmd.offline import estimate

    cfg = _bench(model=True)
    if not track_force:
        cfg = replace(cfg, axes={name: replace(a, estimator=replace(a.estimator, track_force=False))
                                 for name, a in cfg.axes.items()})
    path = tmp_path / "rec.csv"
    assert run_job(cfg, resolve_scan(cfg, "circle:diameter=2mm,frequency=0.15Hz", 2.0), record=str(path),
                   virtual=True).faults == []
    rec = recording.read(path)
    _, x, _ = estimate(cfg, rec, "x")                    # smooth asked for: causal given
    np.testing.assert_allclose(x, rec.find("xhat", "x"), rtol=0, atol=1e-11)
