"""Trajectories start smoothly from where the stage is, and their derivatives are right."""

from __future__ import annotations


import numpy as np
import pytest

from vcmd.errors import SpecError
from vcmd.trajectory import parse_scan

AXES = ["x", "y"]
ISSUE_SPECS = ["circle:diameter=2mm,frequency=0.15Hz", "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz",
               "zigzag:amplitude=1mm,fx=0.15Hz,fy=0.75Hz", "sine:axis=x,amplitude=2.5mm,frequency=1Hz"]
OTHER_SPECS = ["hold", "hold:position=0.3mm", "step:amplitude=1mm", "triangle:amplitude=1mm,frequency=2Hz",
               "square:amplitude=1mm,frequency=2Hz", "raster:width=2mm,height=1mm,lines=5,frequency=1Hz",
               "circle:diameter=1mm,frequency=1Hz,direction=cw,axes=y/x,ramp=0.3s"]


def sampled(spec, start=(1e-4, -2e-4), dt=1e-4):
    scan = parse_scan(spec, AXES)
    trajs = scan.start(2.0, dict(zip(AXES, start)))
    t = 2.0 + np.arange(0, scan.duration_s, dt)
    return scan, {a: np.array([tr.at(tt) for tt in t]) for a, tr in trajs.items()}


@pytest.mark.parametrize("spec", ISSUE_SPECS + OTHER_SPECS)
def test_starts_at_rest_where_the_stage_is(spec):
    _, data = sampled(spec)
    for axis, p0 in zip(AXES, (1e-4, -2e-4)):
        p, v, a = data[axis][0]
        assert p == pytest.approx(p0, abs=1e-15)
        assert v == 0.0 and a == 0.0


@pytest.mark.parametrize("spec", ISSUE_SPECS + ["raster:width=2mm,height=1mm,lines=5,frequency=1Hz"])
def test_velocity_and_acceleration_are_the_derivatives(spec):
    dt = 1e-4
    _, data = sampled(spec, dt=dt)
    for arr in data.values():
        p, v, a = arr.T
        assert np.max(np.abs(np.gradient(p, dt)[1:-1] - v[1:-1])) < 1e-3 * max(np.max(np.abs(v)), 1e-9) + 1e-9
        if "raster" not in spec and "zigzag" not in spec:      # corners: piecewise-constant acceleration
            assert np.max(np.abs(np.gradient(v, dt)[1:-1] - a[1:-1])) < 1e-3 * max(np.max(np.abs(a)), 1e-9) + 1e-9


def test_circle_has_the_asked_diameter_and_frequency():
    scan, data = sampled("circle:diameter=2mm,frequency=0.15Hz", start=(0.0, 0.0))
    x, y = data["x"][:, 0], data["y"][:, 0]
    after = int(scan.ramp_s / 1e-4) + 10
    radius = np.hypot(x[after:], y[after:])
    assert np.allclose(radius, 1e-3, rtol=1e-9)


def test_units_are_converted():
    scan = parse_scan("sine:axis=y,amplitude=2500um,frequency=0.001kHz,phase=90deg", AXES)
    p, v, a = scan.shapes["y"](0.0)
    assert p == pytest.approx(2.5e-3)           # sin(90 deg) * 2.5 mm
    assert v == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize("spec,words", [
    ("", "empty"),
    ("circle", "missing parameter 'diameter'"),
    ("sine:amplitude=1mm,frequency=-1Hz", "must be > 0"),
    ("sine:amplitude=1mm,frequency=1Hz,frequency=2Hz", "given twice"),
    ("sine:amplitude,frequency=1Hz", "not key=value"),
    ("circle:diameter=2mm,frequency=1Hz,axes=x/x", "two different axes"),
    ("sine:amplitude=1parsec,frequency=1Hz", "unknown unit"),
    ("lissajous:fx=1Hz,fy=2Hz", "give amplitude"),
])
def test_bad_specs(spec, words):
    with pytest.raises(SpecError) as err:
        parse_scan(spec, AXES)
    assert words in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("spec", ["circle:diameter=2,frequency=1Hz", "sine:amplitude=0.001,frequency=1Hz",
                                  "raster:width=2mm,height=1e-3,frequency=1Hz"])
def test_a_length_without_a_unit_is_refused(spec):
    """A bare 2 would be 2 m on a 12 mm stage: lengths name their unit; other bare numbers are SI."""
    with pytest.raises(SpecError, match="give a unit, e.g. "):
        parse_scan(spec, AXES)


def test_a_bare_zero_length_and_bare_si_for_other_quantities_are_taken():
    scan = parse_scan("sine:axis=x,amplitude=1mm,frequency=2,offset=0,duration=3", AXES)
    assert scan.duration_s == 3.0 and scan.shapes["x"](0.0)[0] == 0.0
    assert scan.shapes["x"](0.125)[0] == pytest.approx(1e-3)        # 2 Hz: a quarter period


def test_two_axis_pattern_on_one_axis_config():
    with pytest.raises(SpecError, match="needs two axes"):
        parse_scan("circle:diameter=2mm,frequency=1Hz", ["x"])


@pytest.mark.parametrize("spec", ["triangle:amplitude=1mm,frequency=2Hz", "zigzag:amplitude=1mm,fx=1Hz,fy=2Hz"])
def test_rounded_corners_still_reach_the_amplitude(spec):
    _, data = sampled(spec, start=(0.0, 0.0))
    peak = max(np.max(np.abs(arr[:, 0])) for arr in data.values())
    assert peak == pytest.approx(1e-3, rel=1e-3)


def test_default_step_starts_after_its_blend_in():
    scan = parse_scan("step:amplitude=1mm,at=0.3s", AXES)
    assert scan.ramp_s <= 0.3
    tr = scan.start(0.0, {"x": 0.0, "y": 0.0})["x"]
    assert tr.at(0.3 + 0.1 + 1e-9)[0] == pytest.approx(1e-3, rel=1e-6)    # full height after the rise
