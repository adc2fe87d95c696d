"""Compiling the kernel before the loop needs it, once per machine, and saying so once.

numba compiles each kernel function at its first call and, with ``cache=True``, keeps the
machine code on disk: next to the source when that is writable, else in ``NUMBA_CACHE_DIR``
or the user's cache (the systemd unit sets ``NUMBA_CACHE_DIR`` to its ``CacheDirectory``,
the one place ``ProtectSystem=strict`` leaves writable). A first call in the middle of a
real-time tick would cost seconds, so :func:`warm_up` calls every entry point once, on
small arrays of the types the loop uses, before any device opens: ``vcmd run`` does it first
(and prints one line while a first run compiles), ``vcmd serve`` before it sends READY=1.

Loading from the cache still costs about a second per process (numba builds its typing
context); :func:`warm_up` reports both figures.

numba checks a cached function against its own source file only: a change to a function it
calls in another module, or to :mod:`.layout`'s offsets, would leave stale machine code in
use. So the cache carries a fingerprint of every kernel source (and numba's version), and a
cache made from other sources is flushed before anything loads from it.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..row import row_width
from . import block, estimator, layout, pid, plant, plant_rk4, smoother, tick, trajectory

#: printed on a terminal while a first run compiles
COMPILING_MESSAGE = "compiling the control kernel, first run only"


@dataclass(frozen=True)
class WarmUp:
    seconds: float
    compiled: bool        # False: every entry point came from the cache (or JIT is disabled)


def _entry_points() -> list[tuple[Callable, tuple]]:
    """Every function Python calls, with arguments of the types it calls them with."""
    n = 2
    ws = np.zeros(layout.WS_HEADER + n * layout.AXIS_BLOCK + 4 * n)
    ws[layout.WS_NAXES] = n
    ws[layout.WS_CMD_AT] = layout.WS_HEADER + n * layout.AXIS_BLOCK + 3 * n
    ws[layout.WS_CMD_N] = n
    for k in range(n):
        b = layout.axis_base(k)
        ws[b + layout.AX_SENSE_AT] = layout.WS_HEADER + n * layout.AXIS_BLOCK + 3 * k
        ws[b + layout.AX_DRIVE_AT] = ws[layout.WS_CMD_AT] + k
        ws[b + layout.EST_ALPHA] = ws[b + layout.EST_STIFFNESS] = ws[b + layout.EST_STEP + 8] = 1.0
        ws[b + layout.PID_DT] = 1.0
    ring = np.zeros((4, row_width(n)))
    sw = np.zeros(layout.sim_size(n))
    sw[layout.SIM_N] = n
    sw[layout.SIM_PAIR_X] = sw[layout.SIM_PAIR_Y] = -1
    noise = np.zeros(3 * layout.NOISE_BLOCK)
    b = layout.axis_base(0)
    return [
        (tick.control_tick, (ws, ring, 0, 0.0)),
        (tick.trip_all, (ws,)),
        (block.run_block, (sw.copy(), noise, ws.copy(), ring, 0, 4, 0, 2, 1e-4, int(ws[b + layout.AX_SENSE_AT]),
                           int(ws[layout.WS_CMD_AT]))),
        (plant.sim_read, (sw.copy(), noise)),
        (plant.sim_read_into, (sw.copy(), noise, ws.copy(), int(ws[b + layout.AX_SENSE_AT]))),
        (plant.sim_step, (sw.copy(), noise)),
        (plant.sim_sample, (sw.copy(), noise)),
        (plant.noise_room, (sw, noise)),
        (plant.plant_step, (np.zeros(layout.PLANT_BLOCK), 0, 0.0, 0.0)),
        (estimator.kalman_update, (ws.copy(), b, 0.0, 0.0)),
        (estimator.kalman_reset, (ws.copy(), b, 0.0, 0.0, 0.0, False)),
        (estimator.kalman_update_resistance, (ws.copy(), b)),
        (estimator.clear_motion_check, (ws.copy(), b)),          # (an excitation's end, from Python)
        (estimator.kalman_run, (ws.copy(), b, np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), 0, np.zeros((1, 2)))),
        (estimator.amplifier_run, (ws.copy(), b, np.zeros(2), np.zeros(2))),
        (estimator.amplifier_reset, (ws.copy(), b, 0.0)),
        (estimator.amplifier_step, (ws.copy(), b, 0.0)),      # (the estimators' Python update calls it)
        (estimator.backemf_update, (ws.copy(), b, 0.0, 0.0)),
        (estimator.backemf_reset, (ws.copy(), b, 0.0, 0.0, 0.0, False)),
        (pid.pid_update, (ws.copy(), b, 0.0, 0.0, -1.0, 1.0, 0.0)),
        (pid.pid_reset, (ws.copy(), b, 0.0)),
        (trajectory.reference_at, (ws.copy(), b, 0.0)),
    ]


def _dispatchers() -> list:
    """Every compiled function of the kernel, entry points and the functions they call (and the
    offline smoother's loops, which ``vcmd estimate`` compiles at its first use, not here: a cache
    made from other sources is flushed for them too)."""
    from numba.core.registry import CPUDispatcher

    out = []
    for mod in (block, estimator, pid, plant, plant_rk4, smoother, tick, trajectory):
        out += [v for v in vars(mod).values() if isinstance(v, CPUDispatcher) and v.__module__ == mod.__name__]
    return out


def fingerprint() -> str:
    """What the machine code is made from: the kernel's sources, the row layout, numba."""
    import numba

    here = Path(__file__).resolve().parent
    h = hashlib.sha256(numba.__version__.encode())
    for path in sorted(here.glob("*.py")) + [here.parent / "row.py"]:
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:20]


def _marker(fns) -> Path | None:
    try:
        return Path(fns[0]._cache._cache_path) / "vcmd-kernel.fingerprint"
    except (AttributeError, IndexError):
        return None


def _flush_if_stale(fns) -> None:
    """Drop every cached function when the cache was made from other kernel sources."""
    marker = _marker(fns)
    if marker is None:
        return
    try:
        if marker.read_text().strip() == fingerprint():
            return
    except OSError:
        pass
    for fn in fns:
        try:
            fn._cache.flush()
        except (AttributeError, OSError):
            pass


def _mark(fns) -> None:
    marker = _marker(fns)
    if marker is not None:
        try:
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.write_text(fingerprint() + "\n")
        except OSError:                        # a read-only cache: numba does not write it either
            pass


def _is_cached(fn) -> bool:
    """Whether numba's on-disk cache holds a current build of ``fn`` (its index matches the
    source). Reads numba's cache index; any surprise there counts as "not cached"."""
    try:
        return bool(fn._cache._cache_file._load_index())
    except Exception:                          # a numba without these internals: say so once
        return False


def jit_enabled() -> bool:
    """False under ``NUMBA_DISABLE_JIT=1``: the kernel runs as plain Python."""
    from numba import config
    return not config.DISABLE_JIT


def needs_compiling(entries=None) -> bool:
    if not jit_enabled():
        return False
    return not all(_is_cached(fn) for fn, _ in (entries or _entry_points()))


_done: WarmUp | None = None


def direct(fn, *args):
    """``fn``'s compiled entry point for arguments of exactly these types: the same machine code,
    called without the dispatcher resolving the types on every call (half a microsecond of the
    tick's Python cost). For a caller whose arguments never change type (the controller's own
    arrays); ``fn`` itself when the JIT is off or that signature is not compiled."""
    if not jit_enabled():
        return fn
    warm_up()
    try:
        sig = tuple(fn.typeof_pyval(a) for a in args)
        if sig not in fn.overloads:
            fn(*args)                          # compiled (or loaded) for these types now
        return fn.overloads[sig].entry_point
    except (AttributeError, KeyError, TypeError):
        return fn


def warm_up(announce: Callable[[str], None] | None = None) -> WarmUp:
    """Compile, or load from the cache, every kernel entry point (once per process: later calls
    return the first's figures). ``announce`` is called with :data:`COMPILING_MESSAGE` first
    when something must be compiled."""
    global _done
    if _done is not None:
        return _done
    t0 = time.perf_counter()
    if not jit_enabled():
        return WarmUp(0.0, False)
    fns = _dispatchers()
    _flush_if_stale(fns)
    entries = _entry_points()
    compiling = needs_compiling(entries)
    if compiling and announce is not None:
        announce(COMPILING_MESSAGE)
    for fn, args in entries:
        fn(*args)
    if compiling:
        _mark(fns)
    _done = WarmUp(time.perf_counter() - t0, compiling)
    return _done
