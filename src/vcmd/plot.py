"""Paper-style figures from a recording (``vcmd plot``; needs the ``plot`` extra).

The figures are the paper's figures 4-7 and 16-24, drawn from any recording:

* per axis, over time: the position estimate, the reference and the true (or
  encoder) position in mm, and below it the estimate error ``xhat - x`` and
  the tracking error ``r - x`` in µm, because at the mm scale of the top panel
  µm errors are invisible and the errors are what a user wants to judge;
* for a two-axis recording, the XY path (reference, true, estimate) with an
  equal aspect ratio, and beside it the error vectors in µm, a "target" that
  shows at a glance whether the error is noise, a scale error or a lag.

Only the enabled part of a run is shown by default (the settle time before
it is the converters' offset calibration, not the scan). A fault shows as the
enabled flag dropping to 0 while the recording goes on; it is marked, and the
disabled aftermath stays visible in grey.

Statistics are computed on every row (enabled rows within the window, as the
live statistics of :mod:`vcmd.telemetry` are), while drawing uses a min/max
envelope per pixel column, so a recording of millions of rows draws in about
a second and still shows every spike.

A foreign recording, such as the ``t_s,x_m`` output of ``vcmd estimate`` or a
bench file with ``t,v,i,x``, gets the panels its columns allow.

matplotlib is imported inside the functions that draw, never at import time,
so ``import vcmd.plot`` is free and vcmd works without the extra. Figures are
built on :class:`matplotlib.figure.Figure` directly (no pyplot): no global
state, no GUI backend, no display needed.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .error_stats import accuracy_percent, rms_max
from .errors import RecordingError, VcmdError
from .recording import Recording

#: output formats by file extension (what matplotlib's Agg, PDF and SVG backends write)
FORMATS = {".png": "png", ".pdf": "pdf", ".svg": "svg"}

#: drawing budget: XY points kept by stride (the path is smooth; statistics use every row)
XY_POINTS = 40_000
#: error-vector points kept by stride in the "target" panel
CLOUD_POINTS = 20_000

#: the XY column: the path above the error vectors, in these proportions of the height
XY_HEIGHTS = (1.2, 1.0)
#: ... in a figure as wide as two time columns of 6.2 in and this [in]: the time columns take
#: what the XY column does not need
XY_WIDTH_IN = 7.0
#: height [in] of a figure that is not the XY panels' (suptitle, legend, their titles, x labels)
XY_OVERHEAD_IN = 2.3
#: width [in] of the XY panels' y tick labels, y label and padding
XY_LABELS_IN = 0.8
#: the path's aspect is taken within these bounds
XY_ASPECT_RANGE = (0.75, 1.6)

# one colour per quantity, the same in every panel
C_REF, C_TRUE, C_EST = "0.15", "tab:blue", "tab:orange"
C_EST_ERR, C_TRK_ERR, C_FOLLOW, C_FAULT = "tab:orange", "tab:purple", "tab:green", "tab:red"

UM, MM = 1e6, 1e3


class PlotUnavailable(VcmdError):
    """matplotlib (the ``plot`` extra) is not installed."""


def require_matplotlib():
    """Import matplotlib's Figure class, or say in one line how to get it."""
    try:
        from matplotlib.figure import Figure
    except ImportError as err:
        raise PlotUnavailable("vcmd plot needs matplotlib: install vcmd[plot] "
                              "(pip install 'vcmd[plot]')") from err
    return Figure


def output_format(path: str | os.PathLike) -> str:
    """The format for ``path`` from its extension; refuses anything but png, pdf, svg."""
    ext = Path(path).suffix.lower()
    if ext not in FORMATS:
        raise VcmdError(f"{path}: unsupported figure format {ext or '(no extension)'!r}; "
                        f"use {', '.join(FORMATS)}")
    return FORMATS[ext]


def check_output(path: str | os.PathLike) -> str:
    """Fail before the (slow) reading and drawing if ``path`` cannot be written; return its format."""
    fmt = output_format(path)
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise VcmdError(f"cannot write the figure {path}: it is a directory")
    if not parent.is_dir():
        raise VcmdError(f"cannot write the figure {path}: no directory {str(parent)!r}")
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise VcmdError(f"cannot write the figure {path}: permission denied")
    return fmt


def check_dpi(dpi: float) -> None:
    if not (isinstance(dpi, (int, float)) and 10 <= dpi <= 1200):
        raise VcmdError(f"--dpi must be between 10 and 1200, got {dpi}")


# -- the data ------------------------------------------------------------------------------------

@dataclass
class AxisData:
    """One axis's columns (None where the recording has no such column)."""

    name: str | None                 # None: a foreign recording without axis prefixes
    x: np.ndarray | None = None      # true or encoder position [m]
    xhat: np.ndarray | None = None   # estimate [m]
    r: np.ndarray | None = None      # reference [m]
    v: np.ndarray | None = None      # coil voltage [V]
    i: np.ndarray | None = None      # coil current [A]
    enabled: np.ndarray | None = None
    columns: list[str] = field(default_factory=list)    # the recording's names for them
    present: frozenset = frozenset()     # which of x, xhat, r, v, i hold at least one number

    @property
    def label(self) -> str:
        return self.name or "position"

    def has(self, name: str) -> bool:
        return name in self.present


@dataclass
class Stats:
    """Errors over the enabled rows of the window, in metres (None where not computable)."""

    samples: int = 0
    estimate_rms_m: float | None = None
    estimate_max_m: float | None = None
    tracking_rms_m: float | None = None
    tracking_max_m: float | None = None
    following_rms_m: float | None = None     # r - xhat: all there is without an encoder
    following_max_m: float | None = None
    accuracy_percent: float | None = None    # as vcmd run reports it: 1 - max|r - x| / amplitude


@dataclass
class Faults:
    """Where the enabled flag dropped while the recording went on."""

    times_s: list[float] = field(default_factory=list)
    rows: list[int] = field(default_factory=list)


def axis_data(rec: Recording, axis: str | None) -> AxisData:
    def col(base: str) -> np.ndarray | None:
        c = rec.find(base, axis, required=False)
        # a column of a row-major table is a strided view: copy it once, every pass is faster
        return None if c is None else np.ascontiguousarray(c)

    data = AxisData(name=axis, x=col("x"), xhat=col("xhat"), r=col("r"), v=col("v"), i=col("i"),
                    enabled=col("enabled"))
    data.columns = [c for c in rec.columns if axis is None or c.startswith(f"{axis}.")]
    data.present = frozenset(n for n in ("x", "xhat", "r", "v", "i")
                             if getattr(data, n) is not None and bool(np.isfinite(getattr(data, n)).any()))
    if not data.present:
        who = f"axis {axis!r}" if axis else "it"
        raise RecordingError(f"{rec.path}: nothing to plot for {who}: no position (x, xhat, r), "
                             f"voltage (v) or current (i) column with numbers")
    return data


def _rms_max(err: np.ndarray) -> tuple[float | None, float | None]:
    """vcmd.error_stats's figures over the finite errors (a recording's x may have gaps)."""
    return rms_max(err[np.isfinite(err)])


def statistics(a: AxisData, rows: slice | np.ndarray = slice(None)) -> Stats:
    """Error statistics of one axis over ``rows``, on the enabled rows only (every row, no decimation)."""
    if a.enabled is not None:
        on = a.enabled[rows] > 0.5
    else:
        ref = next(c for c in (a.x, a.xhat, a.r, a.v, a.i) if c is not None)
        on = np.ones(len(ref[rows]), dtype=bool)
    s = Stats(samples=int(on.sum()))
    if not s.samples:
        return s
    every = bool(on.all())     # the usual case: skip the copy a boolean index makes

    def pick(c: np.ndarray | None) -> np.ndarray | None:
        return None if c is None else (c[rows] if every else c[rows][on])

    x, xhat, r = pick(a.x), pick(a.xhat), pick(a.r)
    if x is not None and xhat is not None:
        s.estimate_rms_m, s.estimate_max_m = _rms_max(xhat - x)
    if x is not None and r is not None:
        s.tracking_rms_m, s.tracking_max_m = _rms_max(r - x)
        finite_r = r[np.isfinite(r)]
        if len(finite_r):
            s.accuracy_percent = accuracy_percent(s.tracking_max_m, float(finite_r.min()), float(finite_r.max()))
    if r is not None and xhat is not None:
        s.following_rms_m, s.following_max_m = _rms_max(r - xhat)
    return s


def faults(enabled: np.ndarray | None, t: np.ndarray) -> Faults:
    """Rows where ``enabled`` (the 0/1 column, or booleans) drops to 0 while the recording goes on.

    That is a trip: a normal end stops recording while still enabled.
    """
    out = Faults()
    if enabled is None:
        return out
    on = enabled > 0.5
    for k in np.nonzero(on[:-1] & ~on[1:])[0] + 1:
        out.rows.append(int(k))
        out.times_s.append(float(t[k]))
    return out


def window(t: np.ndarray, enabled: np.ndarray | None, t_from: float | None, t_to: float | None,
           path: str) -> slice:
    """The rows to show: ``[t_from, t_to]`` if given, else the enabled part (and a fault's aftermath)."""
    if t_from is not None and t_to is not None and not t_from < t_to:
        raise VcmdError(f"--from {t_from:g} s must be before --to {t_to:g} s")
    lo, hi = 0, len(t)
    if enabled is not None and (t_from is None or t_to is None):
        on = np.nonzero(enabled > 0.5)[0]
        if len(on):
            lo = int(on[0])
            # after a fault the run goes on disabled for a moment: show how the stage came to rest
            hi = len(t) if faults(enabled, t).rows else int(on[-1]) + 1
    if t_from is not None:
        lo = int(np.searchsorted(t, t_from, side="left"))
    if t_to is not None:
        hi = int(np.searchsorted(t, t_to, side="right"))
    if hi - lo < 2:
        raise VcmdError(f"{path}: fewer than two rows between {t_from if t_from is not None else t[0]:g} s "
                        f"and {t_to if t_to is not None else t[-1]:g} s (the recording spans "
                        f"{t[0]:g} to {t[-1]:g} s)")
    return slice(lo, hi)


# -- decimation for drawing ----------------------------------------------------------------------

def envelope(t: np.ndarray, y: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of ``y`` per time bin, interleaved: what a ``bins``-pixel-wide line would show.

    Unlike a stride, this keeps every spike and the true width of a noise band,
    at O(n) cost and 2 * bins points to draw. NaNs (rows without a value) are
    ignored within a bin; a bin of NaNs stays a gap in the line.
    """
    n = len(y)
    if n <= 2 * bins:
        return t, y
    starts = np.linspace(0, n, bins + 1).astype(np.intp)[:-1]
    ends = np.append(starts[1:], n) - 1
    lo = np.fmin.reduceat(y, starts)
    hi = np.fmax.reduceat(y, starts)
    # draw each bin's extremes in the order the signal runs (falling: max first), else a
    # steep slope turns into a back-and-forth scribble that looks thicker than it is
    falling = y[starts] > y[ends]
    first, second = np.where(falling, hi, lo), np.where(falling, lo, hi)
    tt = np.empty(2 * bins)
    yy = np.empty(2 * bins)
    tt[0::2], tt[1::2] = t[starts], t[ends]
    yy[0::2], yy[1::2] = first, second
    return tt, yy


def stride(n: int, budget: int) -> slice:
    """Every k-th row so that at most about ``budget`` remain (for XY, where time order is no axis)."""
    return slice(None, None, max(1, -(-n // budget)))


# -- the figure ----------------------------------------------------------------------------------

def _um(value: float | None) -> str:
    """Metres as µm with three significant digits, kept (1.00, not 1: the zeros are measured)."""
    if value is None:
        return "-"
    v = value * UM
    return f"{v:.0f}" if abs(v) >= 1000 else f"{v:#.3g}".rstrip(".")


def _title(a: AxisData, s: Stats) -> str:
    """Two lines: the axis, then its numbers (rms / max over the enabled rows of the window)."""
    name = f"axis {a.name}" if a.name else f"columns {', '.join(a.columns)}"
    parts = []
    if s.estimate_rms_m is not None:
        parts.append(f"estimate error {_um(s.estimate_rms_m)} / {_um(s.estimate_max_m)} µm")
    if s.tracking_rms_m is not None:
        parts.append(f"tracking {_um(s.tracking_rms_m)} / {_um(s.tracking_max_m)} µm")
    elif s.following_rms_m is not None:
        parts.append(f"following {_um(s.following_rms_m)} / {_um(s.following_max_m)} µm")
    if not parts:
        return name
    line = " · ".join(parts) + " (rms / max)"
    if s.accuracy_percent is not None:
        # below 0 the error exceeds the amplitude: a percentage would only mislead
        name += (f"     accuracy {s.accuracy_percent:.2f} %" if s.accuracy_percent >= 0 else
                 "     accuracy: none (error larger than the amplitude)")
    return f"{name}\n{line}"


def _panels(a: AxisData) -> list[str]:
    """Which time panels this axis gets, from the columns it has."""
    panels = []
    if a.has("x") or a.has("xhat") or a.has("r"):
        panels.append("position")
    if a.has("x") and a.has("xhat"):
        panels.append("estimate_error")
    if a.has("x") and a.has("r"):
        panels.append("tracking_error")
    elif a.has("r") and a.has("xhat"):
        panels.append("following_error")
    if len(panels) < 2:
        # no error to show (a foreign recording): the electrical signals are what there is
        panels += [p for p, c in (("voltage", "v"), ("current", "i")) if a.has(c)]
    return panels


def _stats_box(ax, rms: float | None, peak: float | None) -> None:
    if rms is None:
        return
    ax.text(0.005, 0.96, f"rms {_um(rms)} µm   max {_um(peak)} µm", transform=ax.transAxes,
            va="top", ha="left", fontsize=8,
            bbox=dict(boxstyle="round,pad=0.25", fc="white", ec="0.7", alpha=0.85))


def disabled_spans(on: np.ndarray, t: np.ndarray) -> list[tuple[float, float]]:
    """The time spans where ``on`` is False, as (start, end) pairs: the grey in the time panels."""
    if on.all():
        return []
    edges = np.flatnonzero(np.diff(on.astype(np.int8))) + 1
    bounds = np.concatenate(([0], edges, [len(on)]))
    return [(float(t[b0]), float(t[min(b1, len(t) - 1)])) for b0, b1 in zip(bounds[:-1], bounds[1:])
            if not on[b0]]


def _mark(ax, fl: Faults, spans: list[tuple[float, float]], *, label: bool) -> None:
    for t0, t1 in spans:
        ax.axvspan(t0, t1, color="0.5", alpha=0.12, lw=0, zorder=0)
    for tf in fl.times_s:
        ax.axvline(tf, color=C_FAULT, lw=1.2, zorder=5)
        if label:
            ax.annotate(f" fault: disabled at {tf:.4f} s", (tf, 1.0), xycoords=("data", "axes fraction"),
                        va="top", ha="left", fontsize=8, color=C_FAULT, zorder=6)


def _time_column(fig, spec, col: int, a: AxisData, t: np.ndarray, rows: slice, s: Stats,
                 fl: Faults, bins: int) -> list:
    """Draw one axis's panels into column ``col`` of ``spec``; return the matplotlib Axes."""
    panels = _panels(a)
    ratios = [2.2 if p == "position" else 1.0 for p in panels]
    sub = spec[0, col].subgridspec(len(panels), 1, height_ratios=ratios, hspace=0.08)
    tw = t[rows]
    on = (a.enabled[rows] > 0.5) if a.enabled is not None else np.ones(len(tw), dtype=bool)

    def cut(col_: np.ndarray | None, enabled_only: bool = False) -> np.ndarray | None:
        if col_ is None:
            return None
        c = col_[rows]
        return np.where(on, c, np.nan) if enabled_only else c

    x, xhat, r = cut(a.x), cut(a.xhat), cut(a.r, enabled_only=True)
    spans = disabled_spans(on, tw)
    axes = []
    for k, panel in enumerate(panels):
        ax = fig.add_subplot(sub[k, 0], sharex=axes[0] if axes else None)
        ax.set_label(f"{a.label}.{panel}")
        ax.grid(True, lw=0.4, alpha=0.5)
        if panel == "position":
            if r is not None and a.has("r"):
                ax.plot(*envelope(tw, r * MM, bins), color=C_REF, lw=1.0, ls=(0, (5, 3)),
                        label="reference r", zorder=3)
            if x is not None and a.has("x"):
                lab = "true / encoder x" if a.name else "position x"
                ax.plot(*envelope(tw, x * MM, bins), color=C_TRUE, lw=1.3, label=lab, zorder=2)
            if xhat is not None and a.has("xhat"):
                ax.plot(*envelope(tw, xhat * MM, bins), color=C_EST, lw=1.0, ls=(0, (2, 1.5)),
                        label="estimate x̂", zorder=4)
            ax.set_ylabel("position [mm]")
            ax.set_title(_title(a, s), fontsize=9.5, loc="left")
        elif panel == "estimate_error":
            ax.plot(*envelope(tw, (xhat - x) * UM, bins), color=C_EST_ERR, lw=0.8)
            ax.set_ylabel("x̂ − x [µm]\nestimate error")
            _stats_box(ax, s.estimate_rms_m, s.estimate_max_m)
        elif panel == "tracking_error":
            ax.plot(*envelope(tw, (r - x) * UM, bins), color=C_TRK_ERR, lw=0.8)
            ax.set_ylabel("r − x [µm]\ntracking error")
            _stats_box(ax, s.tracking_rms_m, s.tracking_max_m)
        elif panel == "following_error":
            ax.plot(*envelope(tw, (r - xhat) * UM, bins), color=C_FOLLOW, lw=0.8)
            ax.set_ylabel("r − x̂ [µm]\nfollowing error")
            ax.text(0.995, 0.96, "no true position recorded", transform=ax.transAxes, va="top",
                    ha="right", fontsize=8, color="0.4")
            _stats_box(ax, s.following_rms_m, s.following_max_m)
        elif panel == "voltage":
            ax.plot(*envelope(tw, a.v[rows], bins), color="tab:brown", lw=0.8)
            ax.set_ylabel("coil voltage v [V]")
        elif panel == "current":
            ax.plot(*envelope(tw, a.i[rows], bins), color="tab:cyan", lw=0.8)
            ax.set_ylabel("coil current i [A]")
        if panel.endswith("error"):
            ax.axhline(0.0, color="0.3", lw=0.6, zorder=1)
            ax.set_ymargin(0.3)      # headroom, so the rms/max box never hides a peak
        _mark(ax, fl, spans, label=(k == 0))
        if k < len(panels) - 1:
            ax.tick_params(labelbottom=False)
        axes.append(ax)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_xlim(float(tw[0]), float(tw[-1]))
    return axes


def _xy_column(fig, spec, col: int, ax_a: AxisData, ax_b: AxisData, rows: slice,
               fl: Faults, stats: list[Stats], limits: tuple[tuple, tuple] | None = None) -> list:
    """The XY path (top) and the error vectors in µm (bottom)."""
    sub = spec[0, col].subgridspec(2, 1, height_ratios=XY_HEIGHTS, hspace=0.1)
    names = (ax_a.name or "x", ax_b.name or "y")
    on = np.ones(rows.stop - rows.start, dtype=bool)
    for a in (ax_a, ax_b):
        if a.enabled is not None:
            on &= a.enabled[rows] > 0.5
    pick = stride(rows.stop - rows.start, XY_POINTS)

    def pair(attr: str, enabled_only: bool = False):
        ca, cb = getattr(ax_a, attr), getattr(ax_b, attr)
        if not (ax_a.has(attr) and ax_b.has(attr)):
            return None
        pa, pb = ca[rows], cb[rows]
        if enabled_only:
            pa, pb = np.where(on, pa, np.nan), np.where(on, pb, np.nan)
        return pa, pb

    path = fig.add_subplot(sub[0, 0])
    path.set_label("xy.path")
    ref, true, est = pair("r", enabled_only=True), pair("x"), pair("xhat")
    if not on.all():
        # the disabled rows (after a fault, or outside the enabled part with --from/--to):
        # the stage moved on its own, which is no part of the scan
        off = pair("x") or pair("xhat")
        if off is not None:
            path.plot(np.where(on, np.nan, off[0])[pick] * MM, np.where(on, np.nan, off[1])[pick] * MM,
                      color="0.6", lw=0.8, zorder=1, label="disabled")
        true = None if true is None else (np.where(on, true[0], np.nan), np.where(on, true[1], np.nan))
        est = None if est is None else (np.where(on, est[0], np.nan), np.where(on, est[1], np.nan))
    if ref is not None:
        path.plot(ref[0][pick] * MM, ref[1][pick] * MM, color=C_REF, lw=1.0, ls=(0, (5, 3)),
                  label="reference", zorder=3)
    if true is not None:
        path.plot(true[0][pick] * MM, true[1][pick] * MM, color=C_TRUE, lw=1.3, label="true / encoder",
                  zorder=2)
    if est is not None:
        path.plot(est[0][pick] * MM, est[1][pick] * MM, color=C_EST, lw=1.0, ls=(0, (2, 1.5)),
                  label="estimate", zorder=4)
    where = pair("x") or pair("xhat")
    for k in fl.rows:
        if where is not None and rows.start <= k < rows.stop:
            j = k - rows.start
            path.plot(where[0][j] * MM, where[1][j] * MM, marker="X", ms=9, color=C_FAULT,
                      ls="none", zorder=6, label="fault")
    if limits is None:
        path.set_aspect("equal", adjustable="datalim")
    else:
        path.set_xlim(*limits[0])
        path.set_ylim(*limits[1])
        path.set_aspect("equal", adjustable="box")
    path.set_xlabel(f"{names[0]} [mm]")
    path.set_ylabel(f"{names[1]} [mm]")
    path.grid(True, lw=0.4, alpha=0.5)
    acc = [s.accuracy_percent for s in stats if s.accuracy_percent is not None]
    # short lines: the panel is only as wide as the path, and a title runs over its right edge
    path.set_title(f"XY path: {names[1]} against {names[0]}"
                   + (f"\naccuracy {min(acc):.2f} % (worse axis)" if len(acc) == 2 and min(acc) >= 0
                      else ""),
                   fontsize=9.5, loc="left")

    cloud = fig.add_subplot(sub[1, 0])
    cloud.set_label("xy.error")
    cloud.set_aspect("equal", adjustable="datalim")
    cloud.grid(True, lw=0.4, alpha=0.5)
    cloud.axhline(0.0, color="0.3", lw=0.6)
    cloud.axvline(0.0, color="0.3", lw=0.6)
    on_rows = np.nonzero(on)[0]
    on_rows = on_rows[stride(len(on_rows), CLOUD_POINTS)]
    drawn = []
    # a loop that closes on the estimate makes r = x̂, and so the two errors the same points: the
    # estimate's are drawn wide and pale, the tracking's narrow and dark on top of them, so that
    # both show where they coincide (a purple trace in an orange band) and where they part
    if true is not None and est is not None:
        cloud.plot((est[0] - true[0])[on_rows] * UM, (est[1] - true[1])[on_rows] * UM, ".", ms=4.5,
                   color=C_EST_ERR, alpha=0.4, rasterized=True, label="estimate x̂ − x", zorder=2)
        drawn.append("estimate")
    if true is not None and ref is not None:
        cloud.plot((ref[0] - true[0])[on_rows] * UM, (ref[1] - true[1])[on_rows] * UM, ".", ms=1.0,
                   color=C_TRK_ERR, alpha=0.7, rasterized=True, label="tracking r − x", zorder=3)
        drawn.append("tracking")
    if true is None and ref is not None and est is not None:
        cloud.plot((ref[0] - est[0])[on_rows] * UM, (ref[1] - est[1])[on_rows] * UM, ".", ms=1.5,
                   color=C_FOLLOW, alpha=0.35, rasterized=True, label="following r − x̂")
        drawn.append("following")
    cloud.set_xlabel(f"{names[0]} error [µm]")
    cloud.set_ylabel(f"{names[1]} error [µm]")
    cloud.set_title("error vectors\nenabled rows", fontsize=9.5, loc="left")
    if drawn:
        # beside the title, not over the points: a loop's error reaches every corner of the panel
        leg = cloud.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False,
                           borderaxespad=0.2, handletextpad=0.2)
        for handle in leg.legend_handles:
            handle.set_alpha(1.0)
            handle.set_markersize(8)
    return [path, cloud]


def _xy_limits(ax_a: AxisData, ax_b: AxisData, rows: slice) -> tuple[tuple, tuple] | None:
    """The XY path's limits [mm]: every position drawn plus 5 % margins, widened where needed so
    that the aspect (x range over y range) stays within ``XY_ASPECT_RANGE``; None if there is no
    extent (a stage that never moved from an exact zero).

    The limits are set, and the panel's box takes their shape (``adjustable='box'``): with
    ``'datalim'`` matplotlib widens the limits to the box instead, and under the constrained
    layout it does so once per layout pass, in x and then in y, so a circle ended up in the
    middle three quarters of its panel either way.
    """
    drawn = [n for n in ("r", "x", "xhat") if ax_a.has(n) and ax_b.has(n)]     # what _xy_column draws
    bounds = []
    for a in (ax_a, ax_b):
        lo = hi = math.nan
        for name in drawn:
            c = getattr(a, name)[rows]
            c = c[np.isfinite(c)]
            if len(c):
                lo, hi = float(np.fmin(lo, c.min())), float(np.fmax(hi, c.max()))
        bounds.append((lo * MM, hi * MM))
    (x0, x1), (y0, y1) = bounds
    xr, yr = x1 - x0, y1 - y0
    if not (math.isfinite(xr) and math.isfinite(yr) and (xr > 0 or yr > 0)):
        return None
    lo_aspect, hi_aspect = XY_ASPECT_RANGE
    xr, yr = max(xr, yr * lo_aspect), max(yr, xr / hi_aspect)     # a line still gets a panel
    xc, yc = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return ((xc - 0.55 * xr, xc + 0.55 * xr), (yc - 0.55 * yr, yc + 0.55 * yr))


def _xy_width(limits: tuple[tuple, tuple] | None, height_in: float) -> float:
    """The XY column's width [in] for a figure ``height_in`` tall: the path panel's height times
    the path's aspect, plus its tick labels and axis label.

    In a column wider than that, an equal-aspect panel leaves the rest of the width empty (half
    of it, for a circle, in a column as wide as the time columns); the time columns use it.
    """
    aspect = 1.0 if limits is None else (limits[0][1] - limits[0][0]) / (limits[1][1] - limits[1][0])
    panels_in = height_in - XY_OVERHEAD_IN              # what the two XY panels share of the height
    return panels_in * XY_HEIGHTS[0] / sum(XY_HEIGHTS) * aspect + XY_LABELS_IN


def _legend(fig, data: list[AxisData], fl: Faults, any_disabled: bool) -> None:
    """One legend for the figure: the colours mean the same in every panel."""
    from matplotlib.lines import Line2D

    handles = []
    if any(a.has("r") for a in data):
        handles.append(Line2D([], [], color=C_REF, lw=1.0, ls=(0, (5, 3)), label="reference r"))
    if any(a.has("x") for a in data):
        handles.append(Line2D([], [], color=C_TRUE, lw=1.3,
                              label="true / encoder x" if data[0].name else "position x"))
    if any(a.has("xhat") for a in data):
        handles.append(Line2D([], [], color=C_EST, lw=1.0, ls=(0, (2, 1.5)), label="estimate x̂"))
    if fl.times_s:
        handles.append(Line2D([], [], color=C_FAULT, lw=1.2, marker="X", ms=7,
                              label="fault: outputs disabled"))
    if any_disabled:
        from matplotlib.patches import Patch

        handles.append(Patch(color="0.5", alpha=0.25, label="disabled (stage free)"))
    if len(handles) > 1 or fl.times_s:
        fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=9,
                   frameon=False)


def _sample_period(t: np.ndarray) -> float:
    steps = np.diff(t[: min(len(t), 10_001)])
    return float(np.median(steps)) if len(steps) else math.nan


def figure(rec: Recording, *, axis: str | None = None, xy: bool | None = None,
           t_from: float | None = None, t_to: float | None = None, dpi: float = 100):
    """The figure for ``rec`` as a :class:`matplotlib.figure.Figure` (not yet saved).

    ``axis`` picks one axis (default: all). ``xy`` adds the XY path; by
    default it is drawn when exactly two axes are plotted. ``t_from``/``t_to``
    [s] choose the window; by default it is the enabled part of the run.
    The statistics behind the titles are left on the figure as ``fig.stats``
    (axis name -> :class:`Stats`), for scripts that want the numbers too.
    """
    Figure = require_matplotlib()
    check_dpi(dpi)
    t = rec.find("t", None)
    if len(t) < 2:
        raise RecordingError(f"{rec.path}: needs at least two rows to plot, has {len(t)}")
    if not np.all(np.diff(t) > 0):
        rec.time_axis()     # raises, naming the row where time stops increasing
    names = rec.axes()
    if axis is not None:
        rec.select_axis(axis)        # raises for an unknown axis, naming the ones there are
        names = [axis] if names else [None]
    elif not names:
        names = [None]
    data = [axis_data(rec, n) for n in names]
    if xy is None:
        xy = len(data) == 2 and any(data[0].has(c) and data[1].has(c) for c in ("x", "xhat", "r"))
    elif xy and len(data) != 2:
        if axis is not None:
            raise VcmdError(f"--xy needs two axes, and --axis {axis} picks one: leave out --axis")
        have = f"has axes {', '.join(names)}" if names != [None] else "has one (no axis-prefixed columns)"
        raise VcmdError(f"--xy needs exactly two axes; {rec.path} {have}")
    if xy and not any(data[0].has(c) and data[1].has(c) for c in ("x", "xhat", "r")):
        raise VcmdError(f"{rec.path}: no position columns on both axes for an XY path")

    enabled = None          # any plotted axis enabled (they are enabled and tripped together)
    for a in data:
        if a.enabled is not None:
            e = a.enabled > 0.5
            enabled = e if enabled is None else (enabled | e)
    rows = window(t, enabled, t_from, t_to, rec.path)
    fl = faults(enabled, t)
    stats = [statistics(a, rows) for a in data]

    ncols = len(data) + (1 if xy else 0)
    col_w = 6.2 if len(data) > 1 or xy else 10.0
    height = 7.5 if not xy else 8.0
    width = col_w * len(data) + (XY_WIDTH_IN if xy else 0.0)
    widths = [col_w] * len(data)
    if xy:
        # the XY column as wide as its equal-aspect path needs, and the time columns get the rest
        limits = _xy_limits(data[0], data[1], rows)
        xy_w = _xy_width(limits, height)
        col_w = (width - xy_w) / len(data)
        widths = [col_w] * len(data) + [xy_w]
    fig = Figure(figsize=(width, height), dpi=dpi, layout="constrained")
    spec = fig.add_gridspec(1, ncols, width_ratios=widths)
    bins = max(200, int(col_w * dpi * 0.9))
    for k, a in enumerate(data):
        _time_column(fig, spec, k, a, t, rows, stats[k], fl, bins)
    if xy:
        _xy_column(fig, spec, len(data), data[0], data[1], rows, fl, stats, limits)
    _legend(fig, data, fl, any_disabled=enabled is not None and not enabled[rows].all())

    dt = _sample_period(t)
    rate = f", {1.0 / dt:,.0f} Hz" if dt > 0 and math.isfinite(dt) else ""
    n = rows.stop - rows.start
    places = max(0, min(6, math.ceil(-math.log10(dt)))) if dt > 0 and math.isfinite(dt) else 4
    head = (f"{Path(rec.path).name}: {t[rows.start]:.{places}f} to {t[rows.stop - 1]:.{places}f} s, "
            f"{n:,} rows{rate}")
    if enabled is not None and t_from is None and t_to is None:
        head += " (enabled part)" if enabled.any() else " (never enabled)"
    if fl.times_s:
        head += f" · FAULT: disabled at {', '.join(f'{x:.4f}' for x in fl.times_s)} s"
    fig.suptitle(head, fontsize=11, color=C_FAULT if fl.times_s else "black")
    fig.stats = dict(zip([a.label for a in data], stats))     # for callers and tests
    # what the figure shows in a few words, for the line ``vcmd plot`` prints: the window and the
    # panels are chosen for the user, who should not have to open the file to learn which
    what = (f"axis {names[0]}" if len(data) == 1 and names[0] else
            f"columns {', '.join(data[0].columns)}" if len(data) == 1 else
            f"axes {', '.join(names)}")
    fig.shows = (what + (" and the XY path" if xy else "") +
                 f", {n} rows from {t[rows.start]:.{places}f} to {t[rows.stop - 1]:.{places}f} s")
    return fig


def save(fig, path: str | os.PathLike) -> None:
    """Write ``fig`` to ``path`` by way of a temporary file, so a failed write leaves no half figure."""
    fmt = check_output(path)
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            fig.savefig(f, format=fmt, dpi=fig.dpi)
        os.replace(tmp, p)
    except OSError as err:
        raise VcmdError(f"cannot write the figure {path}: {err.strerror or err}") from err
    finally:
        if tmp.exists():
            tmp.unlink()
