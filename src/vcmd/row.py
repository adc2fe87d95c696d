"""The telemetry row layout, defined once: what every column of a tick's row holds.

A row is the tick's time, then one block of :data:`AXIS_COLUMNS` per axis, in the config's
axis order. The controller writes rows in this layout, the ring (:mod:`vcmd.telemetry`,
:mod:`vcmd.telemetry_process`) stores and records them, and the daemon's status and watch
(:mod:`vcmd.commands`, :mod:`vcmd.server`) read them back; each finds a column with
``axis_base(k) + U`` (or :func:`column`), never with an offset of its own, so a column added
here moves in every reader at once. Plain ints only: the compiled kernel uses them too.
"""

from __future__ import annotations

from typing import Sequence

#: per-axis columns, ``{axis}.{name}_{unit}`` in the CSV header
AXIS_COLUMNS = ("v_V", "i_A", "x_m", "xhat_m", "r_m", "u_A", "ff_A", "p_A", "iterm_A", "d_A",
                "R_ohm", "enabled")
#: where each quantity sits inside an axis's block
V, I, X, XHAT, R, U, FF, P, ITERM, D, RES, ENABLED = range(len(AXIS_COLUMNS))
#: columns per axis
AXIS_WIDTH = len(AXIS_COLUMNS)
#: the time column [s], the row's first
T = 0
#: where the first axis's block starts
FIRST_AXIS = 1


def axis_base(k: int) -> int:
    """Where the block of the ``k``-th axis (config order) starts in a row."""
    return FIRST_AXIS + k * AXIS_WIDTH


def column(k: int, c: int) -> int:
    """The row index of quantity ``c`` (``V`` ... ``ENABLED``) of the ``k``-th axis."""
    return FIRST_AXIS + k * AXIS_WIDTH + c


def row_width(n_axes: int) -> int:
    """Floats in a row of ``n_axes`` axes."""
    return FIRST_AXIS + n_axes * AXIS_WIDTH


def header(axes: Sequence[str]) -> list[str]:
    """The CSV header of a recording of ``axes``, column for column."""
    return ["t_s"] + [f"{a}.{c}" for a in axes for c in AXIS_COLUMNS]
