"""Reading CSV recordings for the offline tools.

A recording's header names its columns. A column is found by its base name
with an optional axis prefix and an optional SI unit suffix, so all of these
are the voltage of axis ``x``: ``x.v_V``, ``x.v``, ``v_V``, ``v``. Units that
are not SI are refused rather than guessed (``x_mm`` is an error, not a
silent factor of 1000).

A recording cut short by a crash or a SIGKILL ends in a partial line; the
reader drops it and says so, instead of refusing the whole file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import RecordingError

#: base name -> SI unit; the recorder's own columns (vcmd.telemetry.AXIS_COLUMNS) included
SI_UNITS = {"t": "s", "v": "V", "i": "A", "x": "m", "xhat": "m", "r": "m", "u": "A", "ff": "A",
            "p": "A", "iterm": "A", "d": "A", "R": "ohm"}


@dataclass
class Recording:
    path: str
    columns: list[str]
    data: np.ndarray                # rows x columns, float64
    dropped_partial_line: bool = False

    def axes(self) -> list[str]:
        return sorted({c.split(".", 1)[0] for c in self.columns if "." in c})

    def find(self, base: str, axis: str | None, *, required: bool = True) -> np.ndarray | None:
        """The column ``base`` (``t``, ``v``, ``i``, ``x``) for ``axis``, in SI units."""
        unit = SI_UNITS.get(base)
        wanted = []
        for prefix in ([f"{axis}."] if axis else []) + [""]:
            wanted += [f"{prefix}{base}_{unit}", f"{prefix}{base}"] if unit else [f"{prefix}{base}"]
        for name in wanted:
            if name in self.columns:
                return self.data[:, self.columns.index(name)]
        prefixes = ([f"{axis}."] if axis else []) + [""]
        for col in self.columns:
            for prefix in prefixes:
                if col.startswith(prefix + base + "_") and "." not in col[len(prefix):]:
                    raise RecordingError(f"{self.path}: column {col!r} is not in SI units; "
                                         f"vcmd wants {prefix}{base}_{unit} (convert at the edge)")
        if not required:
            return None
        have = ", ".join(self.columns[:12]) + (" ..." if len(self.columns) > 12 else "")
        who = f" for axis {axis!r}" if axis else ""
        raise RecordingError(f"{self.path}: no column {base!r}{who} (looked for {', '.join(wanted)}; "
                             f"the file has {have})")

    def time_axis(self) -> tuple[np.ndarray, float]:
        """The time column and its (uniform) step; refuses gaps and time running backwards."""
        t = self.find("t", None)
        if len(t) < 2:
            raise RecordingError(f"{self.path}: needs at least two rows, has {len(t)}")
        steps = np.diff(t)
        if not np.all(steps > 0):
            bad = int(np.argmax(~(steps > 0)))
            raise RecordingError(f"{self.path}: time does not increase at data row {bad + 2} "
                                 f"(t = {t[bad]:.9g} then {t[bad + 1]:.9g})")
        dt = float(np.median(steps))
        gaps = np.nonzero(np.abs(steps - dt) > 0.01 * dt)[0]
        if len(gaps):
            g = int(gaps[0])
            raise RecordingError(f"{self.path}: gap in time at data row {g + 2}: step {steps[g]:.6g} s "
                                 f"where the file's sample period is {dt:.6g} s ({len(gaps)} such steps)")
        return t, dt

    def select_axis(self, axis: str | None) -> str | None:
        axes = self.axes()
        if axis is None:
            if len(axes) > 1:
                raise RecordingError(f"{self.path} has axes {', '.join(axes)}: choose one with --axis")
            return axes[0] if axes else None
        if axes and axis not in axes:
            raise RecordingError(f"{self.path} has no axis {axis!r}; it has {', '.join(axes)}")
        return axis if axes else None


def read(path: str | Path) -> Recording:
    """Read a recording; RecordingError for anything that cannot be used as it is.

    The numbers are parsed by pandas' C reader (a one-hour 10 kHz recording is
    36 million rows; numpy.loadtxt takes six times longer).
    """
    path = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a directory, not a CSV file") from None
    except OSError as err:
        raise RecordingError(f"{path}: cannot read ({err.strerror})") from err
    if not raw.strip():
        raise RecordingError(f"{path}: the file is empty")
    if b"\0" in raw[:65536]:
        raise RecordingError(f"{path}: not a text CSV file")
    dropped = False
    if not raw.endswith(b"\n"):
        cut = raw.rfind(b"\n")
        raw = raw[:cut + 1] if cut >= 0 else b""
        dropped = True                          # a partial last line, from a crash
    head_end = raw.find(b"\n")
    if head_end < 0:
        raise RecordingError(f"{path}: the file has no complete line")
    try:
        header = raw[:head_end].decode("ascii").strip()
    except UnicodeDecodeError:
        raise RecordingError(f"{path}: the header row is not plain text") from None
    columns = [c.strip() for c in header.split(",")]
    if any(not c for c in columns) or len(set(columns)) != len(columns):
        raise RecordingError(f"{path}: the header row has empty or repeated column names")
    if _is_number(columns[0]):
        raise RecordingError(f"{path}: the first row must be a header naming the columns (t, v, i, ...)")
    if not raw[head_end + 1:].strip():
        raise RecordingError(f"{path}: header only, no data rows")
    data = _parse_numbers(raw, len(columns), path)
    return Recording(path=path, columns=columns, data=data, dropped_partial_line=dropped)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _parse_numbers(raw: bytes, width: int, path: str) -> np.ndarray:
    import io

    import pandas as pd

    try:
        frame = pd.read_csv(io.BytesIO(raw), engine="c", dtype=np.float64, skip_blank_lines=True)
    except (ValueError, pd.errors.ParserError) as err:
        detail = str(err).strip().splitlines()[-1]
        raise RecordingError(f"{path}: a data row is not {width} numbers ({detail})") from None
    data = frame.to_numpy(dtype=np.float64)
    # pandas fills a short row with NaN; a count of separators finds one cheaply
    if raw.count(b",") != (width - 1) * (len(data) + 1):
        for n, line in enumerate(raw.split(b"\n")[1:], start=1):
            if line.strip() and line.count(b",") != width - 1:
                raise RecordingError(f"{path}: data row {n} is not {width} numbers: "
                                     f"{line.decode('ascii', 'replace')[:60]!r}")
    if data.ndim != 2 or data.shape[1] != width:
        raise RecordingError(f"{path}: rows have {data.shape[1]} values, the header names {width}")
    return data


def require_finite(rec: Recording, name: str, values: np.ndarray) -> None:
    bad = np.nonzero(~np.isfinite(values))[0]
    if len(bad):
        raise RecordingError(f"{rec.path}: column {name!r} has a non-number at data row {int(bad[0]) + 1}"
                             f" ({len(bad)} in all)")


def coil_columns(rec: Recording, axis: str, config_axes) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """``(t, dt, v, i)`` of ``axis``, every check an estimate needs made: the axis one of
    ``config_axes``, a uniform time axis, both columns there and every value a number. Light on
    purpose: ``vcmd estimate`` calls it before it loads the estimator, so a wrong file is one
    line at once, not after seconds of start-up."""
    if axis not in config_axes:
        raise RecordingError(f"the config has no axis {axis!r}; axes: {', '.join(config_axes)}")
    col_axis = rec.select_axis(axis)
    t, dt = rec.time_axis()
    v = rec.find("v", col_axis)
    i = rec.find("i", col_axis)
    require_finite(rec, "v", v)
    require_finite(rec, "i", i)
    return t, dt, v, i


def write_columns(path: str | Path, names: list[str], columns: list[np.ndarray]) -> None:
    """Write equal-length columns as a CSV with a header row (fast: one format call per chunk)."""
    data = np.column_stack(columns)
    fmt = ",".join(["%.10g"] + ["%.9g"] * (len(names) - 1)) + "\n"
    with open(path, "w", encoding="ascii", newline="") as f:
        f.write(",".join(names) + "\n")
        chunk = 65536
        for start in range(0, len(data), chunk):
            block = data[start:start + chunk]
            f.write((fmt * len(block)) % tuple(block.ravel().tolist()))


def nan_safe(value: float) -> float | None:
    return value if math.isfinite(value) else None
