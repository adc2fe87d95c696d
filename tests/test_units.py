"""Lengths in messages: millimetres as people think of the stage, never 'inf mm' (issue 12)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from vcmd.errors import Refused
from vcmd.scan_check import check_current, check_position
from vcmd.units import format_milli, format_milli_range


@pytest.mark.parametrize("value,spec,text", [
    (0.007, ".4g", "7 mm"), (-0.0061, ".4g", "-6.1 mm"), (0.0, ".4f", "0.0000 mm"),
    (0.9999, "g", "999.9 mm"), (1.0, "g", "1 m"), (1e308, ".4g", "1e+308 m"), (-1e308, "g", "-1e+308 m"),
])
def test_format_milli(value, spec, text):
    assert format_milli(value, "m", spec) == text


def test_format_milli_range_one_unit_for_both():
    assert format_milli_range(-0.006, 0.006, "m") == "[-6, 6] mm"
    assert format_milli_range(-0.006, 1e308, "m") == "[-0.006, 1e+308] m"


AXIS = SimpleNamespace(x_low=-0.006, x_high=0.006, i_max=2.0, ff_m=6.3, ff_c=1.0, ff_k=3688.0)


@pytest.mark.parametrize("p,words", [
    (1e308, "move: 1e+308 m is outside axis x's limits [-6, 6] mm (refused, not clamped)"),
    (-1e308, "move: -1e+308 m is outside"),
    (0.007, "move: 7 mm is outside axis x's limits [-6, 6] mm"),
])
def test_a_position_refusal_is_finite_and_sane(p, words):
    with pytest.raises(Refused) as err:
        check_position(AXIS, "x", p, "move")
    assert words in str(err.value) and "inf" not in str(err.value)


def test_a_current_refusal_is_finite_and_sane():
    with pytest.raises(Refused) as err:
        check_current(AXIS, "x", 0.001, 1e300, 1e308, "scan")
    assert "needs more than 1.8e+308 A of feedforward on axis x" in str(err.value) and "inf" not in str(err.value)
    with pytest.raises(Refused, match="needs 3.69 A of feedforward on axis x, above its 2 A limit"):
        check_current(AXIS, "x", 0.001, 0.0, 0.0, "scan")
