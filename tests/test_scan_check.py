"""The scan check holds over the whole path: exact bounds where they exist, a grid with a proven
margin elsewhere, and no spec the loop cannot follow. Checked against dense evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from vcmd import config
from vcmd.errors import Refused
from vcmd.scan_check import blend_bounds, check_scan, current_bound, sampled_current_bound
from vcmd.trajectory import AxisTrajectory, bounds_of, parse_scan

from .conftest import CONFIG

SHAPES = ["sine:axis=x,amplitude=2mm,frequency=3Hz,offset=0.5mm,phase=30deg",
          "triangle:axis=x,amplitude=1mm,frequency=2Hz", "square:axis=x,amplitude=0.2mm,frequency=1Hz",
          "step:axis=x,amplitude=1mm", "circle:diameter=2mm,frequency=1Hz",
          "zigzag:amplitude=1mm,fx=0.15Hz,fy=0.75Hz", "raster:width=2mm,height=2mm,lines=10,frequency=0.5Hz",
          "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz"]


@pytest.fixture(scope="module")
def axes():
    from tests.test_run import open_controller

    ctl, _ = open_controller(config.load(CONFIG / "sim-xy.yaml"), open_devices=False)
    return ctl.by_name


def _dense(at, span, n=200_001):
    t = np.linspace(0.0, span, n)
    return np.array([at(float(x)) for x in t])


def _ff(axis, r):
    return np.abs(axis.ff_m * r[:, 2] + axis.ff_c * r[:, 1] + axis.ff_k * r[:, 0])


@pytest.mark.parametrize("spec", SHAPES)
def test_every_shape_s_bounds_hold_and_are_tight(spec, axes):
    scan = parse_scan(spec, ["x", "y"])
    for name, shape in scan.shapes.items():
        b = bounds_of(shape)
        r = _dense(shape, 3 * b.span_s)
        assert b.low - 1e-15 <= r[:, 0].min() and r[:, 0].max() <= b.high + 1e-15
        assert np.abs(r[:, 1]).max() <= b.v_max * (1 + 1e-9) and np.abs(r[:, 2]).max() <= b.a_max * (1 + 1e-9)
        assert r[:, 0].max() - r[:, 0].min() >= 0.999 * (b.high - b.low)          # tight
        peak = _ff(axes[name], r).max()
        assert peak <= current_bound(axes[name], b) * (1 + 1e-9)
        assert peak <= sampled_current_bound(axes[name], shape, b) * (1 + 1e-9)
        if b.sine:
            assert current_bound(axes[name], b) == pytest.approx(peak, rel=1e-6)   # exact for a sinusoid


@pytest.mark.parametrize("spec", ["lissajous:amplitude=1mm,fx=5Hz,fy=4Hz,ramp=50ms",
                                  "triangle:axis=x,amplitude=1mm,frequency=2Hz,ramp=80ms",
                                  "sine:axis=x,amplitude=4mm,frequency=0.1Hz,phase=90deg,ramp=0.3s"])
@pytest.mark.parametrize("p0", [0.0, 1e-3])
def test_the_blend_in_bound_holds(spec, p0, axes):
    scan = parse_scan(spec, ["x", "y"])
    for name, shape in scan.shapes.items():
        b = blend_bounds(bounds_of(shape), p0, scan.ramp_s)
        blend = AxisTrajectory(shape, 0.0, p0, scan.ramp_s)
        r = _dense(blend.at, scan.ramp_s)
        assert b.low - 1e-15 <= r[:, 0].min() and r[:, 0].max() <= b.high + 1e-15
        peak = _ff(axes[name], r).max()
        bound = sampled_current_bound(axes[name], blend.at, b)
        assert peak <= bound <= peak + 0.011 * axes[name].i_max                  # the 1 % margin


@pytest.mark.parametrize("spec,words", [
    # issue 12: the sampled check let these through
    ("sine:axis=x,amplitude=50mm,frequency=999.5Hz,phase=9.828197625208394e-05,duration=1s", "outside"),
    ("sine:axis=x,amplitude=1nm,frequency=999.5Hz", "faster than a 10000 Hz loop can follow"),
    ("sine:axis=x,amplitude=4mm,frequency=0.1Hz,phase=90deg,ramp=5ms", "(blend-in): needs"),
    ("sine:axis=x,amplitude=1mm,frequency=200Hz", "above its 2 A limit"),
    ("square:axis=x,amplitude=1mm,frequency=2Hz", "above its 2 A limit"),
])
def test_what_the_limits_or_the_loop_rate_refuse(spec, words, axes):
    with pytest.raises(Refused) as err:
        check_scan(parse_scan(spec, ["x", "y"]), axes, rate_hz=10_000, starts={"x": 0.0, "y": 0.0})
    assert words in str(err.value) and "\n" not in str(err.value)


def test_a_hard_but_feasible_start_passes(axes):
    # its true blend-in peak is 1.93 A against the 2 A clamp (dense evaluation)
    check_scan(parse_scan("lissajous:amplitude=1mm,fx=5Hz,fy=4Hz,ramp=50ms", ["x", "y"]), axes,
               rate_hz=10_000, starts={"x": 0.0, "y": 0.0})


def test_the_same_spec_is_refused_at_a_rate_too_low_to_follow_it(axes):
    spec = parse_scan("sine:axis=x,amplitude=10um,frequency=30Hz", ["x", "y"])
    check_scan(spec, axes, rate_hz=10_000)
    with pytest.raises(Refused, match="faster than a 500 Hz loop can follow"):
        check_scan(spec, axes, rate_hz=500)
