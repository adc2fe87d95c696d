"""A test run on a recording: its columns found, the enabled span cut out, then the fit."""

from __future__ import annotations


import numpy as np

from ..config import AxisConfig
from ..errors import RecordingError
from .electrical_fit import electrical
from .excitation import TESTS
from .step_fit import step
from .sweep_fit import sweep
from .nonlinear_fit import nonlinear
from .fit import check_not_clipped, Result


def from_recording(rec, axis: str | None, test: str, axis_cfg: AxisConfig, mass_kg: float | None = None,
                   degree: int = 2, progress=None) -> Result:
    """Run ``test`` on a :class:`vcmd.recording.Recording` for ``axis`` (columns found by base name)."""
    from ..recording import require_finite

    if test not in TESTS:
        raise RecordingError(f"unknown test {test!r}; tests: {', '.join(TESTS)}")
    col_axis = rec.select_axis(axis)
    _, dt = rec.time_axis()
    names = {"electrical": ("v", "i"), "step": ("i", "x"), "sweep": ("v", "i"), "nonlinear": ("v", "i")}[test]
    cols = {}
    for name in names:
        cols[name] = rec.find(name, col_axis)
        require_finite(rec, name, cols[name])
    u = rec.find("u", col_axis, required=False)
    enabled = rec.find("enabled", col_axis, required=False)
    if enabled is not None and np.any(enabled > 0.5):
        on = enabled > 0.5
        first = int(np.argmax(on))
        last = len(on) - int(np.argmax(on[::-1]))
        if not np.all(on[first:last]):
            last = first + int(np.argmax(~on[first:]))
        keep = slice(first, last)
    else:
        keep = slice(None)
    cols = {k: v[keep] for k, v in cols.items()}
    if u is not None:
        u = u[keep]
        if not np.all(np.isfinite(u)):
            u = None
    n = len(next(iter(cols.values())))
    if n < 100:
        raise RecordingError(f"{rec.path}: only {n} usable rows for the {test} test (needs 100)")
    for name in ("v", "i"):               # converters clip; an encoder at rest legitimately repeats
        if name in cols:
            check_not_clipped(name, cols[name], f"{rec.path}: ")
    coil, stage = axis_cfg.coil, axis_cfg.stage
    if test == "electrical":
        return electrical(cols["v"], cols["i"], dt, coil, stage, u)
    if test == "step":
        return step(cols["x"], cols["i"], dt, coil, stage)
    if test == "nonlinear":
        return nonlinear(cols["v"], cols["i"], dt, coil, stage, axis_cfg.nonlinear, degree, progress)
    if mass_kg is None:
        raise RecordingError("the sweep test needs the weighed moving mass: give --mass-kg")
    return sweep(cols["v"], cols["i"], dt, coil, stage, mass_kg, u)
