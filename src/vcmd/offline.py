"""The estimator run on a recording, exactly as the live loop runs it.

The live loop averages the converters' offsets while an axis is disabled and
restarts the estimator from them at enable. When a recording carries the
``enabled`` column (every ``vcmd`` recording does), the offline run does the
same at the same row, so ``vcmd estimate`` on a ``vcmd run`` recording gives
back the recorded ``xhat`` to the last bit. A foreign recording without that
column is estimated from its first row with no offset correction.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from vcmd.hal.base import SenseSpec

from .config import Config
from .controller import REST_SPREAD_FACTOR, rest_window_ticks
from .errors import RecordingError
from .estimators import batch, make_estimator
from .recording import Recording, require_finite


def sense_spec_for(config: Config, axis: str) -> SenseSpec:
    """The converter figures of an axis's sense device, without opening it."""
    cfg = config.axes[axis]
    dev = config.devices[cfg.sense.device]
    driver = dev.driver_class(dev.options, [cfg.sense.channel], dt=config.dt)
    return driver.sense_spec(cfg.sense.channel)


def estimate(config: Config, rec: Recording, axis: str, *,
             progress: Callable[[float, float], None] | None = None) -> tuple[np.ndarray, np.ndarray, object]:
    """Return ``(t, xhat, estimator)`` for ``axis`` of ``rec``."""
    if axis not in config.axes:
        raise RecordingError(f"the config has no axis {axis!r}; axes: {', '.join(config.axes)}")
    col_axis = rec.select_axis(axis)
    t, dt = rec.time_axis()
    v = rec.find("v", col_axis)
    i = rec.find("i", col_axis)
    require_finite(rec, "v", v)
    require_finite(rec, "i", i)
    enabled = rec.find("enabled", col_axis, required=False)
    spec = sense_spec_for(config, axis)
    est = make_estimator(config.axes[axis], dt, spec.voltage_noise_v, spec.current_noise_a)
    zero_at = -1
    offsets = (0.0, 0.0)
    if enabled is not None and config.axes[axis].estimator.zero_offsets:
        on = np.nonzero(enabled > 0.5)[0]
        window = rest_window_ticks(config.axes[axis], config.loop.settle_s, dt)
        if len(on) and on[0] >= window:
            # the live loop's last complete window of disabled readings before enable
            end = (int(on[0]) // window) * window
            wv, wi = v[end - window:end], i[end - window:end]
            if float(np.std(wv)) <= REST_SPREAD_FACTOR * max(spec.voltage_noise_v, 1e-4):
                zero_at = int(on[0])
                offsets = (float(np.sum(wv)) / window, float(np.sum(wi)) / window)
    out = np.empty(len(t))
    est.reset(float(v[0]), float(i[0]))
    out[0] = est.position
    segments = [(1, zero_at if zero_at > 0 else len(t))]
    if zero_at > 0:
        segments.append((zero_at, len(t)))
    done = 1
    # overflow is looked for once, in the result, below: numpy's warnings would only add lines
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for start, stop in segments:
            if start == zero_at:
                # the live loop zeroes offsets and restarts the estimator at the enable tick
                est.set_offsets(*offsets)
                est.reset(float(v[start - 1]), float(i[start - 1]), x0=0.0)
            for a in range(start, stop, batch.CHUNK):
                b = min(stop, a + batch.CHUNK)
                out[a:b] = batch.run(est, v[a:b], i[a:b])
                done += b - a
                if progress is not None:
                    progress(done, len(t))
    require_finite_estimate(rec, axis, out, v, i)
    return t, out, est


def require_finite_estimate(rec: Recording, axis: str, x: np.ndarray, v: np.ndarray, i: np.ndarray) -> None:
    """Refuse an estimate that is not a number everywhere. Finite readings can still overflow
    the model (a column of +-1e308 is finite); written out, ``nan`` and ``-inf`` rows look like
    a result, and a plot or a fit downstream takes them for one."""
    bad = np.nonzero(~np.isfinite(x))[0]
    if len(bad):
        raise RecordingError(f"{rec.path}: the estimate of axis {axis} is not a finite number from data row "
                             f"{int(bad[0]) + 1} on ({len(bad)} rows; |v| up to {float(np.max(np.abs(v))):.3g} V, "
                             f"|i| up to {float(np.max(np.abs(i))):.3g} A: not what a coil reads); nothing written")
