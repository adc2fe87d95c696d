"""The gain check's model: the commissioned loop is stable, an absurd one is not, and the linear
model agrees with the controller's own closed loop run on the simulator."""

from __future__ import annotations

import pytest

from vcmd import config
from vcmd.stability import closed_loop_radius, unstable_reason

from .conftest import CONFIG, SMALL_XY

GAINS = (10900.0, 270000.0, 126.0)          # sim-xy's commissioned kp, ki, kd


@pytest.mark.parametrize("rate_hz", [10_000, 2_000, 1_000])
def test_the_commissioned_gains_are_stable(rate_hz):
    axis = config.load(CONFIG / "sim-xy.yaml").axes["x"]
    assert closed_loop_radius(axis, 1.0 / rate_hz, *GAINS) < 1.0
    assert unstable_reason(axis, 1.0 / rate_hz, *GAINS) is None


def test_the_issue_gains_and_ten_times_the_commissioned_at_2_khz_are_not():
    axis = config.load(CONFIG / "sim-xy.yaml").axes["x"]
    reason = unstable_reason(axis, 1e-4, 1e9, 1e12, 1e6)
    assert reason and "unstable at 10000 Hz" in reason and "|z| = " in reason
    assert closed_loop_radius(axis, 1 / 2000, *(10 * g for g in GAINS)) > 1.0


def _hold_current_rms(text: str, scale: float, tmp_path) -> float:
    """The current's spread [A] while sim-xy holds at rest with ``scale`` times its gains."""
    import numpy as np

    from vcmd import recording
    from vcmd.job import resolve_scan, run_job

    kp, ki, kd = (scale * g for g in GAINS)
    cfg = config.loads(text.replace("pid: {kp: 10900.0, ki: 270000.0, kd: 126.0,",
                                    f"pid: {{kp: {kp!r}, ki: {ki!r}, kd: {kd!r},"))
    assert cfg.axes["x"].pid.kp == kp
    path = tmp_path / f"hold-{scale:g}.csv"
    run_job(cfg, resolve_scan(cfg, "hold", 1.0), record=str(path))
    rec = recording.read(path)
    u = rec.find("u", "x")[rec.find("enabled", "x") > 0.5][200:]
    return float(np.std(u))


def test_what_the_model_calls_unstable_the_simulator_cannot_hold(tmp_path):
    """The check is on the model; the simulated stage (its plant, amplifier and estimator, which
    the model leaves out) agrees. At 2 kHz: 4x the gains (the default ceiling) is stable on the
    model and calm on the simulator; 15x is unstable on the model (|z| 1.19), and the simulator
    goes bang-bang at the 2 A clamp, as issue 12 found with absurd gains at 10 kHz."""
    text = SMALL_XY.replace("rate_hz: 10000 ", "rate_hz: 2000 ", 1)
    axis = config.loads(text).axes["x"]
    assert unstable_reason(axis, 1 / 2000, *(4 * g for g in GAINS)) is None
    assert _hold_current_rms(text, 4, tmp_path) < 0.01
    assert unstable_reason(axis, 1 / 2000, *(15 * g for g in GAINS)) is not None
    assert _hold_current_rms(text, 15, tmp_path) > 1.0
