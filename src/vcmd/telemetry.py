"""Telemetry: a preallocated ring the loop writes, drained by a writer thread.

The loop must never wait on a disk, so each tick copies one row of floats
into a ring of ``array('d')`` (no allocation, no numpy call per tick) and
moves on. A writer thread drains the ring in chunks: it formats the CSV
recording (when there is one), flushes it after every chunk so a crash loses
at most one chunk, and folds each chunk into running accuracy statistics
with numpy.

Single producer, single consumer: the loop only advances ``head``, the
writer only advances ``tail``; CPython makes each int store atomic, so no
lock is taken per tick. When the ring is full the loop either waits (virtual
time: nothing may be lost, time is free) or counts the row as dropped (real
time: the deadline matters more, and the count is reported).

This thread version serves virtual-time jobs without a recording (the statistics only) and
the tests; recordings and real time use :mod:`vcmd.telemetry_process`, the same code with
the writer in a process of its own.
"""

from __future__ import annotations

import math
import os
import struct
import threading
import time
from array import array
from typing import Sequence

import numpy as np

from .error_stats import ErrorStats, accuracy_percent
from .errors import RecordingError
# the row layout is vcmd.row's; its names are re-exported here for the modules that import them
# from the ring
from .row import (AXIS_COLUMNS, AXIS_WIDTH, D, ENABLED, FF, ITERM, RES, U, I, P, R, V, X, XHAT, axis_base,
                  column, header, row_width)

__all__ = ["AXIS_COLUMNS", "AXIS_WIDTH", "AxisStats", "D", "ENABLED", "FF", "I", "ITERM", "P", "R", "RES",
           "Telemetry", "U", "V", "X", "XHAT", "axis_base", "column", "header", "row_width"]


class AxisStats:
    """Running error statistics of one axis over the ticks it was enabled (vcmd.error_stats)."""

    def __init__(self, n: int = 0, est: ErrorStats | None = None, trk: ErrorStats | None = None,
                 r_min: float = math.inf, r_max: float = -math.inf) -> None:
        self.n = n
        self.est = est or ErrorStats()         # xhat - x, where x is known
        self.trk = trk or ErrorStats()         # r - x, on the same rows
        self.r_min = r_min
        self.r_max = r_max

    def add(self, block: np.ndarray, base: int) -> None:
        enabled = block[:, base + ENABLED] > 0.5
        if not enabled.any():
            return
        rows = block[enabled]
        x = rows[:, base + X]
        r = rows[:, base + R]
        self.r_min = min(self.r_min, float(r.min()))
        self.r_max = max(self.r_max, float(r.max()))
        self.n += len(rows)
        known = np.isfinite(x)
        if known.any():
            self.est.add(rows[known, base + XHAT] - x[known])
            self.trk.add(r[known] - x[known])

    def summary(self) -> dict:
        """Errors against the true (or encoder) position; None where there is none."""
        if not self.est.n:
            return {"estimate_error_rms_m": None, "estimate_error_max_m": None,
                    "tracking_error_rms_m": None, "tracking_error_max_m": None,
                    "accuracy_percent": None, "samples": self.n}
        return {
            "estimate_error_rms_m": self.est.rms,
            "estimate_error_max_m": self.est.max,
            "tracking_error_rms_m": self.trk.rms,
            "tracking_error_max_m": self.trk.max,
            "accuracy_percent": accuracy_percent(self.trk.max, self.r_min, self.r_max),
            "reference_amplitude_m": 0.5 * (self.r_max - self.r_min),
            "samples": self.est.n,
        }

    def as_dict(self) -> dict:
        """Plain numbers, for the recorder process's answer (JSON)."""
        return {"n": self.n, "r_min": self.r_min, "r_max": self.r_max,
                "est": [self.est.n, self.est.sum_sq, self.est.max_abs],
                "trk": [self.trk.n, self.trk.sum_sq, self.trk.max_abs]}

    @classmethod
    def from_dict(cls, d: dict) -> "AxisStats":
        return cls(d["n"], ErrorStats(*d["est"]), ErrorStats(*d["trk"]), d["r_min"], d["r_max"])


class Telemetry:
    """The ring, its writer thread, the optional CSV recording and the statistics."""

    def __init__(self, axes: Sequence[str], capacity_rows: int, *, lossless: bool):
        self.axes = list(axes)
        self.width = row_width(len(self.axes))
        self.capacity = max(1024, int(capacity_rows))
        self.buf = array("d", bytes(8 * self.width * self.capacity))
        self._view = np.frombuffer(self.buf, dtype=np.float64).reshape(self.capacity, self.width)
        self.head = 0          # rows written by the loop (monotonic)
        self.tail = 0          # rows consumed by the writer (monotonic)
        self.lossless = lossless
        self.dropped = 0
        self.stats = {a: AxisStats() for a in self.axes}
        self.rows_recorded = 0
        self.write_error: str | None = None
        self._file = None
        self.path: str | None = None
        self._fmt_row = "%.10g" + ",%.9g" * (self.width - 1) + "\n"
        self._stop = threading.Event()
        self._lock = threading.Lock()      # serialises drains (writer thread vs final flush)
        self._thread: threading.Thread | None = None
        self.row = [0.0] * self.width      # scratch row the loop fills before push()
        #: rows per drain: small in real time, so the writer holds the GIL only briefly
        self.chunk_rows = 4096
        self._pack = struct.Struct(f"{self.width}d").pack_into
        self._row_bytes = 8 * self.width
        self._fsync = False                # set by flush_soon(): the next drain fsyncs the file

    # -- recording -----------------------------------------------------------------------------
    def record_to(self, path: str | None, fd: int | None = None) -> None:
        """Start (or, with None, stop) writing the CSV recording. Safe while running.

        ``fd``: a file descriptor already opened for ``path`` (the daemon's recordings are opened
        by :func:`vcmd.record_path.open_in_dir`, which checks what it opens); it is closed with
        the recording.
        """
        with self._lock:
            if self._file is not None:
                try:
                    self._file.flush()
                    self._file.close()
                except OSError as err:
                    self.write_error = self.write_error or f"recording {self.path}: {err.strerror or err}"
                self._file = None
            self.path = path
            if path:
                try:
                    self._file = open(path if fd is None else fd, "w", encoding="ascii", newline="")
                    self._file.write(",".join(header(self.axes)) + "\n")
                    self._file.flush()
                except OSError as err:
                    if self._file is not None:
                        self._close_quietly()
                    elif fd is not None:
                        os.close(fd)
                    self.path = None
                    raise RecordingError(f"cannot write the recording {path}: {err.strerror or err}") from err

    # -- producer side (the loop) --------------------------------------------------------------
    def reserve(self) -> int:
        """The ring slot for this tick's row, or -1 when the row is lost (a full ring in real
        time; the loss is counted). Lossless, a full ring waits for the writer."""
        head = self.head
        if head - self.tail >= self.capacity:
            if not self.lossless:
                self.dropped += 1
                return -1
            while head - self.tail >= self.capacity:
                time.sleep(0.0005)
        return head % self.capacity

    def room(self) -> int:
        """Rows the loop may write now without waiting (a block of virtual-time ticks)."""
        return self.capacity - (self.head - self.tail)

    def commit(self, rows: int = 1) -> None:
        """Publish ``rows`` rows written into the ring (the kernel writes them in place)."""
        self.head += rows

    def advance(self) -> int:
        """Publish the row just written and return the next tick's slot, or -1 when the ring is
        full now (that tick then asks :meth:`reserve`, which waits or counts the loss): the
        loop's one call to the ring per tick, where reserve and commit would be two."""
        head = self.head + 1
        self.head = head
        if head - self.tail >= self.capacity:
            return -1
        return head % self.capacity

    def push(self) -> None:
        """Copy ``self.row`` into the ring. Never blocks in real time."""
        slot = self.reserve()
        if slot >= 0:
            self._pack(self.buf, slot * self._row_bytes, *self.row)
            self.commit()

    # -- consumer side (the writer thread) -----------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="vcmd-telemetry", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.drain():
                self._stop.wait(0.01)
        self.drain()

    def drain(self, max_rows: int | None = None) -> int:
        """Consume up to ``max_rows`` rows (default ``chunk_rows``); return how many."""
        with self._lock:
            tail, head = self.tail, self.head
            n = min(head - tail, max_rows or self.chunk_rows)
            if n <= 0:
                return 0
            start = tail % self.capacity
            n = min(n, self.capacity - start)            # contiguous part only
            block = self._view[start:start + n].copy()
            self.tail = tail + n
            self._consume(block)
            return n

    def _consume(self, block: np.ndarray) -> None:
        """What the writer does with rows it takes from the ring: the statistics, the recording
        (under the drain's lock)."""
        n = len(block)
        for k, axis in enumerate(self.axes):
            self.stats[axis].add(block, axis_base(k))
        if self._file is not None:
            try:
                self._file.write((self._fmt_row * n) % tuple(block.ravel().tolist()))
                self._file.flush()
                if self._fsync:
                    self._fsync = False
                    os.fsync(self._file.fileno())
                self.rows_recorded += n
            except OSError as err:
                # a full disk must not stop the loop (a lossless ring would wait for ever):
                # the recording stops, the statistics go on, and the summary says so
                self.write_error = (f"recording {self.path} stopped after {self.rows_recorded} rows: "
                                    f"{err.strerror or err}")
                self._close_quietly()

    def _close_quietly(self) -> None:
        try:
            self._file.close()
        except OSError:
            pass
        self._file = None

    def flush_soon(self) -> None:
        """A fault: have the writer's next drain (within 10 ms) fsync the recording.

        The loop never waits on the disk: it only sets a flag. A SIGKILL loses nothing the
        writer has written (the page cache survives the process); the fsync is for power loss.
        """
        self._fsync = True

    def stop(self) -> None:
        """Drain everything, stop the thread, close the recording."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        while self.drain():
            pass
        self.record_to(None)

    def rows_since(self, start: int) -> tuple[int, np.ndarray]:
        """Rows from absolute index ``start`` (or the oldest still in the ring) up to the newest.

        Returns ``(first_index, rows)``. For readers that follow the loop without
        consuming the ring (the daemon's ``watch`` streams); the oldest row is
        skipped, being the one the loop may overwrite next.
        """
        head = self.head
        first = max(start, head - self.capacity + 1, 0)
        if first >= head:
            return head, self._view[:0].copy()
        a, b = first % self.capacity, head % self.capacity
        if a < b:
            return first, self._view[a:b].copy()
        return first, np.concatenate((self._view[a:], self._view[:b]))

    def last_rows(self, count: int) -> np.ndarray:
        """The newest ``count`` rows still in the ring (for status and tests)."""
        head = self.head
        count = min(count, head, self.capacity)
        idx = [(head - count + j) % self.capacity for j in range(count)]
        return self._view[idx].copy()
