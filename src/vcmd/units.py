"""Quantities with units, converted to SI at the edge.

People type ``2mm``, ``0.15Hz`` or ``250us`` on a command line; inside vcmd
every number is SI. This module is the only place that knows about prefixes,
so a unit typo is caught once, with a message that says what was expected.
"""

from __future__ import annotations

import math
import re

from .errors import SpecError

#: dimension name -> {unit spelling: factor to SI}
UNITS: dict[str, dict[str, float]] = {
    "length": {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "nm": 1e-9, "cm": 1e-2},
    "frequency": {"Hz": 1.0, "hz": 1.0, "kHz": 1e3, "khz": 1e3, "mHz": 1e-3},
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "min": 60.0},
    "angle": {"rad": 1.0, "deg": math.pi / 180.0},
    "velocity": {"m/s": 1.0, "mm/s": 1e-3, "um/s": 1e-6},
    "current": {"A": 1.0, "mA": 1e-3, "uA": 1e-6},
    "voltage": {"V": 1.0, "mV": 1e-3},
    "mass": {"kg": 1.0, "g": 1e-3},
    "number": {"": 1.0},
}

_QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([^\d\s].*?)?\s*$")


def parse_quantity(text: str, dimension: str, *, name: str = "value") -> float:
    """Return ``text`` in SI units of ``dimension``.

    A bare number is taken as already SI (``0.15`` for a frequency is 0.15 Hz), except a
    length, which must name its unit (``2mm``; a bare ``0`` is allowed).
    Raises :class:`SpecError` naming ``name`` for a malformed number, an
    unknown unit, or a unit of the wrong dimension (``2Hz`` for a length).
    """
    match = _QUANTITY.match(text)
    if not match:
        raise SpecError(f"{name}={text!r} is not a number with an optional unit")
    number = float(match.group(1))
    unit = match.group(2) or ""
    table = UNITS[dimension]
    if not unit:
        if dimension == "length" and number != 0.0:
            # a bare 2 meaning 2 m is a trap on a 12 mm stage: lengths always name their unit
            raise SpecError(f"{name}={text}: give a unit, e.g. {match.group(1)}mm")
        value = number                      # a bare number is already SI
    elif unit in table:
        value = number * table[unit]
    else:
        other = [dim for dim, units in UNITS.items() if unit in units]
        expected = ", ".join(u for u in table if u) or "a plain number"
        if other:
            raise SpecError(f"{name}={text!r} is a {other[0]}, expected a {dimension} ({expected})")
        raise SpecError(f"{name}={text!r}: unknown unit {unit!r}, expected {expected}")
    if not math.isfinite(value):
        raise SpecError(f"{name}={text!r} is not finite")
    return value


def format_milli(value: float, unit: str, spec: str = "g") -> str:
    """``value`` [``unit``, SI] for a message: in milli-units (``1.5 mm``, ``3 mm/s``) below 1,
    else in the unit itself with ``%g`` (``1e+308 m``).

    A stage travels millimetres, so a metre or more is a mistake, best shown as the user gave
    it; and ``1e308 m`` in mm overflows to ``inf mm``, which reads as a bug in vcmd."""
    if math.isfinite(value) and abs(value) < 1.0:
        return f"{value * 1e3:{spec}} m{unit}"
    return f"{value:g} {unit}"


def format_milli_range(low: float, high: float, unit: str) -> str:
    """``[low, high]`` with one unit for both, chosen as :func:`format_milli` does."""
    if all(math.isfinite(v) and abs(v) < 1.0 for v in (low, high)):
        return f"[{low * 1e3:g}, {high * 1e3:g}] m{unit}"
    return f"[{low:g}, {high:g}] {unit}"
