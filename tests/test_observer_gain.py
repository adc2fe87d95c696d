"""benchmarks/observer_gain.py: the observer's transfer from a velocity bias to x, by design alone.

The figure it prints is what a larger disturbance force costs a warm or heating coil, so it must
be the transfer the shipped gain K has: checked against the filter itself, run on a constant
velocity bias, and against the trend the benchmark's rows show (flat and steep in the force below
1 Hz, hardly moved at the resonance)."""

from __future__ import annotations

import importlib.util
import math
from dataclasses import replace

import numpy as np
import pytest

from vcmd import config
from vcmd.estimators.kalman import design

from .conftest import ROOT

SCRIPT = ROOT / "benchmarks" / "observer_gain.py"


@pytest.fixture(scope="module")
def observer_gain():
    spec = importlib.util.spec_from_file_location("observer_gain", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module

DT = 1e-4
NOISE = (6e-4, 7.6e-5)


def sim_xy_axis():
    return config.load(ROOT / "config" / "sim-xy.yaml").axes["x"]


def test_transfer_matches_the_filter_run_on_a_sinusoidal_bias(observer_gain):
    """Drive the bias-free observer with z = b sin(w t) dt alone (the stage at rest, no input):
    the x it settles to oscillates with the amplitude the transfer says."""
    axis = sim_xy_axis()
    est = replace(axis.estimator, disturbance_force_n=0.01)
    f_hz = 1.0
    d = design(axis.coil, axis.stage, est, DT, *NOISE)
    f, k, h = d.F[:4, :4], d.K[:4, 0], d.H[0, :4]
    s = np.zeros(4)
    xs = []
    ticks = int(5.0 / DT)
    for n in range(ticks):
        z = 1e-3 * math.sin(2 * math.pi * f_hz * n * DT) * DT      # 1 mm/s of velocity bias
        s = f @ s
        s = s + k * (z - h @ s)
        xs.append(s[0])
    settled = np.asarray(xs[ticks // 2:])
    amplitude = (settled.max() - settled.min()) / 2
    assert amplitude / 1e-3 == pytest.approx(observer_gain.velocity_bias_gain(axis.coil, axis.stage, est, DT, NOISE, f_hz), rel=0.02)


def test_a_larger_force_raises_the_low_frequency_gain_far_more_than_the_resonant_one(observer_gain):
    axis = sim_xy_axis()
    f_res = axis.stage.natural_frequency_rad_s / (2 * math.pi)
    gains = {}
    for force in (0.001, 0.01):
        est = replace(axis.estimator, disturbance_force_n=force)
        gains[force] = [observer_gain.velocity_bias_gain(axis.coil, axis.stage, est, DT, NOISE, f) for f in (0.15, f_res)]
    low = gains[0.01][0] / gains[0.001][0]
    resonant = gains[0.01][1] / gains[0.001][1]
    assert low > 10                   # 15x here: an R error costs 15x more below 1 Hz
    assert resonant < 2               # 1.7x: where the vibration is, little more is taken


def test_the_script_prints_a_row_per_force_and_refuses_a_bad_one_in_one_line(observer_gain, capsys):
    assert observer_gain.main(["--force", "0.001,0.01"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 0.0")]
    assert [r.split("|")[1].strip() for r in rows] == ["0.001 N", "0.01 N"]
    per_mohm = float(rows[1].split("|")[-2])
    assert 0.5 < per_mohm < 2.0       # about 1 um per mOhm at 10 mN, as the replay of stop 28 found
    assert observer_gain.main(["--force", "-1"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--force" in err
