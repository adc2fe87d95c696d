"""The amplifier inside a tick: what both estimators know of the current between two samples.

The measurement integrates the coil equation ``v = R i + L i' + alpha x'`` over a tick from
the samples at its ends. ``L i'`` integrates exactly to ``L (i(n) - i(n-1))``, but the
voltage samples carry ``L i'`` of their own instants, and the trapezoid of those two is not
that difference while the current slews inside the tick: with a 2 kHz current loop at a
10 kHz loop rate it reads L 12-16 % low, tick after tick, following the command. To the
estimator that looks like a wrong L, and on a slow scan like a wrong stiffness
(docs/estimator.md, "The amplifier inside a tick").

With :class:`~vcmd.config.AmplifierConfig` given, the kernel runs the current's response to
the commands it sent (:func:`vcmd.kernel.estimator.amplifier_step`), noise-free, and takes
its value of that difference out of each measurement. This module designs the model's step
and runs it over a recording's commands for the offline paths.
"""

from __future__ import annotations

import math

import numpy as np

from ..config import AmplifierConfig
from ..kernel import layout as L
from ..kernel.estimator import amplifier_run, amplifier_step
from ..model import current_loop_matrices, discretise_zoh


def step_coefficients(amp: AmplifierConfig, dt: float) -> np.ndarray:
    """``[c0 .. c5]`` of ``[i, i'](n) = [[c0, c1], [c2, c3]] [i, i'](n-1) + [c4, c5] u(n-1)``:
    ``i'' + 2 z w0 i' + w0^2 i = w0^2 u`` over a step of ``dt`` with ``u`` held (exact)."""
    phi, gamma = discretise_zoh(*current_loop_matrices(2.0 * math.pi * amp.bandwidth_hz, amp.damping_ratio), dt)
    return np.array([phi[0, 0], phi[0, 1], phi[1, 0], phi[1, 1], gamma[0, 0], gamma[1, 0]])


class IntervalSteps:
    """The model's step for the intervals a host-paced loop's late ticks take, by the whole
    microsecond (as the observer's own, KalmanEstimator.set_interval), for one estimator."""

    def __init__(self, amp: AmplifierConfig | None, dt: float, cap: int = 4096):
        self.amp, self.cap = amp, cap
        self.on = amp is not None and amp.bandwidth_hz is not None
        self.nominal = step_coefficients(amp, dt) if self.on else None
        self._nominal_us = int(round(dt * 1e6))
        self._by_us: dict[int, np.ndarray] = {}

    def put_interval(self, ws: np.ndarray, b: int, h: float) -> None:
        """Write the step for ``h`` seconds into the block: the nominal one within half a
        microsecond of dt, as the observer rounds its own (KalmanEstimator.set_interval)."""
        key = int(round(h * 1e6))
        self.put(ws, b, None if key == self._nominal_us or key <= 0 else key)

    def put(self, ws: np.ndarray, b: int, key_us: int | None) -> None:
        """Write the step for ``key_us`` microseconds (None: the nominal dt) into the block."""
        if not self.on:
            return
        if key_us is None:
            coef = self.nominal
        else:
            coef = self._by_us.get(key_us)
            if coef is None:
                if len(self._by_us) >= self.cap:
                    self._by_us.clear()
                coef = self._by_us[key_us] = step_coefficients(self.amp, key_us * 1e-6)
        ws[b + L.EST_AMP_COEF:b + L.EST_AMP_COEF + 6] = coef


def install(ws: np.ndarray, b: int, amp: AmplifierConfig | None, dt: float) -> IntervalSteps:
    """Give an estimator's block the model of ``amp`` (none if ``amp`` has no bandwidth); the
    steps for other intervals come from what it returns (``put``)."""
    steps = IntervalSteps(amp, dt)
    ws[b + L.EST_AMP_ON] = 1.0 if steps.on else 0.0
    ws[b + L.EST_AMP_COEF:b + L.EST_AMP_COEF + 6] = 0.0
    steps.put(ws, b, None)
    return steps


def advance(est, u_prev: float | None) -> None:
    """Before an estimator's update: run its model over the tick with ``u_prev`` held (None: no
    command known, no correction for this sample)."""
    if u_prev is None:
        est._ws[est._b + L.EST_AMP_CORR] = 0.0
    else:
        amplifier_step(est._ws, est._b, float(u_prev))


def run_over(est, u_held: np.ndarray) -> None:
    """Advance an estimator's model over samples it was not updated with by its own update
    (the offline start-up's), with the commands ``u_held`` held before each."""
    if len(u_held) and est._ws[est._b + L.EST_AMP_ON] != 0.0:
        amplifier_run(est._ws, est._b, np.ascontiguousarray(u_held, dtype=float), np.empty(len(u_held)))


def held_commands(u: np.ndarray) -> np.ndarray:
    """A recording's command column as each sample saw it: the loop writes ``u[n]`` after it
    reads sample n, so sample n follows ``u[n - 1]`` (sample 0: nothing known, 0)."""
    return np.concatenate(([0.0], np.asarray(u[:-1], dtype=float)))


def corrections(est, u_held: np.ndarray | None) -> np.ndarray:
    """What :func:`~vcmd.kernel.estimator.amplifier_step` takes out of each sample that follows
    the estimator's last one, given the commands ``u_held`` held before them
    (:func:`held_commands`), from the model's present state in ``est``, which is left as it
    was. Zeros without a model or without commands."""
    if u_held is None or est._ws[est._b + L.EST_AMP_ON] == 0.0:
        return np.zeros(0 if u_held is None else len(u_held))
    out = np.zeros(len(u_held))
    amplifier_run(est._ws[est._b:est._b + L.AXIS_BLOCK].copy(), 0, np.ascontiguousarray(u_held, dtype=float), out)
    return out
