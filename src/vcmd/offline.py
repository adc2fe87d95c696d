"""The estimator run on a recording: smoothed by default, or as the live loop runs it.

The live loop averages the converters' offsets while an axis is disabled and
restarts the estimator from them at enable. When a recording carries the
``enabled`` column (every ``vcmd`` recording does), the offline run does the
same at the same row. A foreign recording without that column, or one that
starts with the axis enabled (cut from a longer run, so the stage may be
moving), is estimated from its first row with no offset correction.

Two answers (docs/estimator.md, "Offline"):

* **causal** (``vcmd estimate --causal``): what a live loop would have seen, sample
  by sample. On a ``vcmd run`` recording that starts disabled it is the live loop's
  own start (at rest, steady-state gain), so it gives back the recorded ``xhat`` to
  the last bit; on a recording that does not show how the loop started it starts
  from an unknown state with a time-varying gain (:mod:`vcmd.estimators.smoother`).
* **smoothed** (the default): the forward pass above (from an unknown state at the
  first row, whatever the recording), then a Rauch-Tung-Striebel pass backwards over
  each stretch the live loop ran without a restart, so every sample is estimated from
  the whole recording, and the start converges as well as the rest.

``backemf`` is an integrator with no model to smooth or to start from: it runs causal. An
observer with adaptive states (:func:`_linear`) is not linear in the samples, as the smoother
assumes; its causal pass starts from an unknown state as the linear one does (the start-up's
time-varying gain over the adaptive states' priors), then runs its own update. With the
force-step detector (``track_force``) that pass finds the steps, with a tracked stiffness
(``track_stiffness``) the stiffness error it ends with, and the linear observer is smoothed
with the steps and that error's force ``-dk x`` as known inputs (:func:`spring_force`). A model
with alpha(x), k(x) runs causal.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from vcmd.hal.base import SenseSpec

from .config import Config
from .controller import REST_SPREAD_FACTOR, rest_window_ticks
from .errors import RecordingError
from .estimators import KalmanEstimator, batch, make_estimator
from .estimators import amplifier as amplifier_model
from .estimators import smoother as smoothing
from .recording import Recording, coil_columns


def sense_spec_for(config: Config, axis: str) -> SenseSpec:
    """The converter figures of an axis's sense device, without opening it."""
    cfg = config.axes[axis]
    dev = config.devices[cfg.sense.device]
    driver = dev.driver_class(dev.options, [cfg.sense.channel], dt=config.dt)
    return driver.sense_spec(cfg.sense.channel)


#: how a stretch of the recording starts the estimator (see :func:`estimate`)
STARTS = ("auto", "rest", "unknown")


def estimate(config: Config, rec: Recording, axis: str, *, smooth: bool = True, start: str = "auto",
             progress: Callable[[float, float], None] | None = None) -> tuple[np.ndarray, np.ndarray, object]:
    """Return ``(t, xhat, estimator)`` for ``axis`` of ``rec``.

    ``smooth``: the smoothed estimate (False: the causal one). ``start``: how the first row
    starts the ``kalman`` observer: ``"rest"`` as the live loop does (the stage at rest, x
    from the static deflection, the steady-state gain), ``"unknown"`` from
    :func:`~vcmd.estimators.smoother.unknown_start_covariance` with the time-varying gain,
    ``"auto"`` rest only for a causal run of a recording that starts disabled (the live
    loop's own start), unknown otherwise. The restart at enable is always the live loop's
    (offsets measured, the stage at rest at zero). The estimator returned is left where the
    causal pass ended.
    """
    if start not in STARTS:
        raise ValueError(f"start must be one of {STARTS}, not {start!r}")
    t, dt, v, i = coil_columns(rec, axis, config.axes)
    col_axis = rec.select_axis(axis)
    enabled = rec.find("enabled", col_axis, required=False)
    u = rec.find("u", col_axis, required=False)        # the commands, for the amplifier model
    spec = sense_spec_for(config, axis)
    axis_cfg = config.axes[axis]
    est = make_estimator(axis_cfg, dt, spec.voltage_noise_v, spec.current_noise_a)
    if u is None:
        est.models_amplifier = False                   # (no commands: the trapezoid alone)
    observer = isinstance(est, KalmanEstimator)
    kalman = observer and _linear(est)                 # the smoother's assumption
    zero_at = -1
    offsets = (0.0, 0.0)
    if enabled is not None and axis_cfg.estimator.zero_offsets:
        on = np.nonzero(enabled > 0.5)[0]
        window = rest_window_ticks(axis_cfg, config.loop.settle_s, dt)
        if len(on) and on[0] >= window:
            # the live loop's last complete window of disabled readings before enable
            end = (int(on[0]) // window) * window
            wv, wi = v[end - window:end], i[end - window:end]
            if float(np.std(wv)) <= REST_SPREAD_FACTOR * max(spec.voltage_noise_v, 1e-4):
                zero_at = int(on[0])
                offsets = (float(np.sum(wv)) / window, float(np.sum(wi)) / window)
    # the adaptive states are smoothed with what their causal pass found as known inputs: the
    # force steps, and the force a tracked stiffness error puts on the stage (below); a model
    # with alpha(x), k(x) runs causal (the smoother's matrices are linear)
    smooth = smooth and observer and not est.nonlinear
    starts_disabled = enabled is not None and len(enabled) and enabled[0] <= 0.5
    unknown_first = observer and (start == "unknown" or (start == "auto" and (smooth or not starts_disabled)))
    n = len(t)
    out = np.empty(n)
    # stretches the live loop runs without a restart: (the row it resets from, the end, from an
    # unknown state); the restart at enable resets from the row before it, as the loop does
    segments = [(0, zero_at if zero_at > 0 else n, unknown_first)]
    if zero_at > 0:
        segments.append((zero_at - 1, n, False))
    total = n * ((3 if not kalman else 2) if smooth else 1)
    done = [1]

    def advance(k: int) -> None:
        done[0] += k
        if progress is not None:
            progress(min(done[0], total), total)

    def restart(reset: int) -> None:
        if reset > 0:
            # the live loop zeroes offsets and restarts the estimator at the enable tick
            est.set_offsets(*offsets)
            est.reset(float(v[reset]), float(i[reset]), x0=0.0)
        else:
            est.reset(float(v[0]), float(i[0]))
            out[0] = est.position

    def causal(reset: int, stop: int, unknown: bool, linear: bool, u_held, corr, blocks, *,
               steps: list | None = None, force: np.ndarray | None = None):
        """The forward pass over one stretch, from its restart; returns the start-up it used."""
        first = reset + 1
        st = None
        if observer and (unknown or smooth):
            P0 = (smoothing.unknown_start_covariance(est, axis_cfg, offsets_measured=reset > 0) if unknown
                  else np.array(est.d.P_post, dtype=float))
            st = smoothing.startup(est, P0, stop - reset - 1)
            if unknown and st.M:
                x = smoothing.forward_start(est, v[reset:stop], i[reset:stop], st, blocks, corr, force)
                if not linear and u_held is not None:
                    # the adaptive path runs the amplifier model itself from here: bring it
                    # to the sample the start-up ended at
                    amplifier_model.run_over(est, u_held[1:st.M + 1])
                out[first:first + st.M] = x
                first += st.M
                advance(st.M)
        for a in range(first, stop, batch.CHUNK):
            b = min(stop, a + batch.CHUNK)
            seg = slice(a - reset, b - reset)
            out[a:b] = batch.run(est, v[a:b], i[a:b], blocks=blocks, offset=a - reset,
                                 u_held=None if u_held is None else u_held[seg],
                                 corr=None if corr is None else corr[seg], steps=steps,
                                 force=None if force is None else force[seg])
            advance(b - a)
        return st

    # overflow is looked for once, in the result, below: numpy's warnings would only add lines
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for reset, stop, unknown in segments:
            restart(reset)
            if stop - reset < 2:
                continue
            # the commands each sample followed, and what the amplifier model makes of them
            u_held = corr = None
            if est.models_amplifier:
                u_held = amplifier_model.held_commands(u[reset:stop])
                corr = np.concatenate(([0.0], amplifier_model.corrections(est, u_held[1:])))   # (not the reset's)
            force = None
            if smooth and not kalman:
                # the force-step detector is not linear in the samples, but the force it finds
                # is a known input once found: a causal pass finds and measures the steps, and
                # the linear observer is smoothed with them (docs/estimator.md, "Offline")
                steps: list = []
                causal(reset, stop, unknown, False, u_held, corr, None, steps=steps)
                force = known_force(stop - reset, steps)
                if est.track_stiffness:
                    force += spring_force(float(est.dk), out[reset:stop])
                restart(reset)
            s0 = np.array(est.s, dtype=float) if kalman or force is not None else None
            blocks = [] if smooth else None
            st = causal(reset, stop, unknown, kalman or force is not None, u_held, corr, blocks, force=force)
            if smooth:
                xs = smoothing.smooth(est, v[reset:stop], i[reset:stop], s0, st, blocks, progress=advance,
                                      corr=corr, force=force)
                out[reset + 1:stop] = xs[1:]
                if reset == 0:
                    out[0] = xs[0]
    if progress is not None:
        progress(total, total)
    require_finite_estimate(rec, axis, out, v, i)
    return t, out, est


def known_force(n: int, steps: list) -> np.ndarray:
    """The external force over each of ``n`` samples' steps [N], from force steps ``(onset, dF)``
    (:func:`vcmd.estimators.batch.run`): each holds from its onset on."""
    force = np.zeros(n)
    for onset, df in steps:
        force[max(0, onset):] += df
    return force


def spring_force(dk: float, x: np.ndarray) -> np.ndarray:
    """The force a stiffness error ``dk`` [N/m] puts on the stage over each sample's step [N],
    ``-dk x(n-1)``, from the positions ``x`` of a causal pass (``x[0]`` the row it started from).
    The smoother takes dk as the causal pass ended with it, as known from the first row: the
    stiffness is a constant of the bench over a recording, and that value is the one learned from
    all of it (where the scan never opened the excitation gate, the prior: 0)."""
    force = np.zeros(len(x))
    force[1:] = -dk * x[:-1]
    return force


def _linear(est) -> bool:
    """Whether the observer is linear in the samples, as the smoother assumes: adaptive states
    (a tracked stiffness, the force-step detector) and alpha(x), k(x) make it nonlinear. Their
    causal pass starts from an unknown state where the linear one would (its adaptive states hold
    their priors over the start-up); what the adaptive states found (the force steps, the
    stiffness error) then makes it linear again as known inputs (:func:`estimate`); a model with
    alpha(x), k(x) stays causal."""
    return not (est.track_stiffness or est.track_force or est.nonlinear)


def require_finite_estimate(rec: Recording, axis: str, x: np.ndarray, v: np.ndarray, i: np.ndarray) -> None:
    """Refuse an estimate that is not a number everywhere. Finite readings can still overflow
    the model (a column of +-1e308 is finite); written out, ``nan`` and ``-inf`` rows look like
    a result, and a plot or a fit downstream takes them for one."""
    bad = np.nonzero(~np.isfinite(x))[0]
    if len(bad):
        raise RecordingError(f"{rec.path}: the estimate of axis {axis} is not a finite number from data row "
                             f"{int(bad[0]) + 1} on ({len(bad)} rows; |v| up to {float(np.max(np.abs(v))):.3g} V, "
                             f"|i| up to {float(np.max(np.abs(i))):.3g} A: not what a coil reads); nothing written")
