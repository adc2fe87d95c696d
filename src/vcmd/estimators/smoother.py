"""The offline observer: a start from an unknown state, and a forward-backward smoother.

The live loop starts its observer with the stage at rest at a known position and runs
the steady-state gain from the first tick. A recording that starts with the stage
already moving breaks that guess, and the steady-state gain forgets a wrong start only
as fast as the observer's slowest modes decay: seconds on the lightly damped biflex
stage (poles at tau = 1.4 s and 8.4 s at 10 kHz). Offline, ``vcmd estimate`` does two
things better.

**Start-up from an unknown state.** The filter starts from a covariance that says
what is known a priori (:func:`unknown_start_covariance`): the position anywhere in the
stroke, the velocity anything the stage can reach, the voltage-equivalent offset
anything a converter leaves when the offsets were not measured, dR within the
commissioning tolerance (``p_resistance0``), every other state at its steady-state
covariance. The Kalman gain is then time-varying, from the Riccati recursion on that
covariance, until every variance and gain is within :data:`CONVERGED` of the steady
state (:func:`startup`); from there the steady-state gain runs, on the existing vectorised
path (:mod:`.batch`). The gains depend only on the design and the start, not on the
data, so they are computed once. dR keeps Friedland's two-stage form with time-varying
gains: the sensitivity ``V`` follows the time-varying gain, and the dR filter weights
each innovation by the inverse of its own variance ``h P-(n) h' + R`` (for a constant dR
and one-tick blocks this is exactly the five-state Kalman filter from the same start,
which tests/test_smoother.py holds against filterpy).

**The smoother** (Rauch-Tung-Striebel), because ``vcmd estimate`` has the whole
recording. dR is handled in two stages, the way the forward filter handles it:

1. dR's own fixed-interval smoother: the forward dR filter is a scalar Kalman filter of
   a random walk with one measurement per block (the block's summed innovations), so
   its RTS pass over the blocks (``p_k / M_{k+1}`` as the gain) gives dR at every block
   from the whole recording;
2. the bias-free observer's RTS smoother on the measurements corrected by that dR,
   ``z - c(n) dR_s(n)``.

For a constant dR and one-tick blocks this equals the five-state RTS smoother exactly
(the smoothed state given dR is affine in dR, and the two-stage filter's dR is the
posterior mean of dR), and the test holds it to filterpy's ``rts_smoother``. The
alternative, smoothing the augmented five-state filter, would need its covariance per
sample for the whole recording: dR's measurement coefficient ``c(n)`` changes every
sample, so that filter never reaches a steady state, and an hour at 10 kHz would be 36
million 5x5 covariance updates. The split keeps the observer's steady-state part linear
time-invariant; it also keeps the forward filter's deliberate departures (a window of
innovations counted as one measurement, updates once per block), which the smoothed dR
inherits.

The backward pass is the RTS smoother in Bierman's modified Bryson-Frazier form
(:func:`vcmd.kernel.smoother.smoothed_states`): the same estimates, from the forward
pass's innovations and gains, without inverting the a-priori covariance, which the
textbook RTS gain ``P F' (P-)^-1`` needs and which a start 10^9 above the steady state
makes numerically singular. Its steady-state part is linear time-invariant. It and
the time-varying stretch run as compiled loops (:mod:`vcmd.kernel.smoother`), chunk by chunk: the forward pass keeps one
state per chunk, and the backward pass recomputes each chunk's forward states from it,
so memory stays a few chunks whatever the length (an hour at 10 kHz is 36 M samples;
the forward states alone would be over a gigabyte).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..config import AxisConfig
from ..kernel import smoother as loops
from . import batch
from .kalman import KalmanEstimator

#: the start-up's time-varying gain ends when every variance and every gain is within this
#: fraction of the steady state's: the steady-state filter is stable, so what is left of the
#: start decays at its own rate from there, and the switch costs a 1 % suboptimal gain once
CONVERGED = 1e-2
#: at most this long a time-varying stretch [s] (the gains are kept in memory: about 130 bytes
#: a sample for four states); reached only with offsets far outside UNKNOWN_OFFSET_V's
MAX_STARTUP_S = 120.0
#: the voltage-equivalent converter offset a start from an unknown state allows for when the
#: recording gives no rest window to measure it [V, 1 sigma]: 0.1 % of a 20 V range, the
#: offset error a data sheet quotes for an untrimmed converter, and ten times what the
#: simulator leaves (2 mV and 9.1 ohm x 50 uA)
UNKNOWN_OFFSET_V = 0.02


def unknown_start_covariance(est: KalmanEstimator, axis: AxisConfig, offsets_measured: bool) -> np.ndarray:
    """The covariance of an observer started knowing only what the stage can do.

    * position: anywhere within the soft limits (1 sigma = the larger limit);
    * velocity: what the stage can reach inside them: its kinetic energy is at most the
      work of the largest force over the whole stroke plus the spring's energy at the
      limit, ``m v^2 / 2 <= alpha I_max 2 x_max + k x_max^2 / 2``;
    * ``x_prev`` is ``x - x' dt``, as correlated with them;
    * the offset ``e``: :data:`UNKNOWN_OFFSET_V` over alpha, unless the offsets were measured;
    * every state on top of that (and these) at least its steady-state covariance, so a
      state added to the design later starts where the live loop assumes it is.
    """
    d = est.d
    n = d.F.shape[0]
    P0 = np.array(d.P_post, dtype=float)
    x_max = max(abs(float(q)) for q in axis.limits.position_m)
    force = axis.coil.force_constant_n_per_a * axis.limits.current_a
    k, m = axis.stage.stiffness_n_per_m, axis.stage.mass_kg
    v_max = math.sqrt((4.0 * force * x_max + k * x_max * x_max) / m)
    T = np.zeros((n, 2))
    T[0, 0] = T[2, 0] = 1.0                    # x and x_prev
    T[1, 1] = 1.0                              # x'
    T[2, 1] = -est.dt                          # x_prev = x - x' dt
    P0 += T @ np.diag([x_max * x_max, v_max * v_max]) @ T.T
    if not offsets_measured:
        P0[3, 3] += (UNKNOWN_OFFSET_V / est.alpha) ** 2
    return P0


@dataclass(frozen=True)
class Startup:
    """The time-varying stretch of a start: what samples ``0..M`` of the filter take."""

    M: int                 # the last sample with a time-varying gain (0: steady from the start)
    K: np.ndarray          # (M + 1, n): K[j] the gain of sample j (row 0 unused)
    S: np.ndarray          # (M + 1,): the innovation variance of sample j (row 0 unused)
    P: np.ndarray          # (M + 1, n, n): the a-posteriori covariance of sample j (P[0] = P0)


def startup(est: KalmanEstimator, P0: np.ndarray, samples: int) -> Startup:
    """The gains from ``P0`` for a segment of ``samples`` filtered samples (cached per start)."""
    d = est.d
    n = d.F.shape[0]
    max_n = max(0, min(samples, int(MAX_STARTUP_S / est.dt)))
    cache = est.__dict__.setdefault("_startups", {})
    key = (P0.tobytes(), max_n)
    if key in cache:
        return cache[key]
    F, Q = np.ascontiguousarray(d.F, float), np.ascontiguousarray(d.Q, float)
    h = np.ascontiguousarray(d.H[0], float)
    K = np.zeros((max_n + 1, n))
    S = np.ones(max_n + 1)
    P = np.zeros((max_n + 1, n, n))
    k_ss = np.ascontiguousarray(d.K[:, 0], float)
    # a zero steady-state gain: "converged" within a part in 10^12 of that state's own scale
    k_floor = 1e-12 * np.sqrt(np.diag(d.P_post) / d.innovation_var)
    M = int(loops.riccati_gains(F, h, Q, float(d.R[0, 0]), np.ascontiguousarray(P0, float),
                                np.ascontiguousarray(np.diag(d.P_post), float), k_ss, k_floor, CONVERGED,
                                max_n, K, S, P))
    out = cache[key] = Startup(M, K[:M + 1].copy(), S[:M + 1].copy(), P[:M + 1].copy())
    return out


def forward_start(est: KalmanEstimator, v: np.ndarray, i: np.ndarray, st: Startup,
                  blocks: list | None = None, corr: np.ndarray | None = None,
                  force: np.ndarray | None = None) -> np.ndarray:
    """Positions of samples ``1..M`` of ``v, i`` (offsets not removed; sample 0 is the one
    ``est`` was reset from), with the start-up's time-varying gains; ``est`` is left at sample
    ``M``, as the live filter would be, for :func:`batch.run` to continue from. ``corr[k]``
    is sample k's amplifier correction (none: no model), ``force[k]`` the known external force
    over its step (none: zero)."""
    M = st.M
    if M == 0:
        return np.empty(0)
    d = est.d
    n = d.F.shape[0]
    F, B = np.ascontiguousarray(d.F, float), np.ascontiguousarray(d.B, float)
    h = np.ascontiguousarray(d.H[0], float)
    c, z, w = batch.measurements(est, v[1:M + 1] - est.v_offset, i[1:M + 1] - est.i_offset,
                                 corr=None if corr is None else corr[1:M + 1],
                                 force=None if force is None else force[1:M + 1])
    s0 = np.array(est.s, dtype=float)
    Kt = st.K[1:]
    s = np.empty((M, n))
    r = np.empty(M)                                                  # bias-free innovations
    loops.filter_states(F, B, h, Kt, M, d.K[:, 0].copy(), s0, z, w[:, 0].copy(), w[:, 1].copy(), s, r)
    x = s[:, 0].copy()
    velocity = s[-1, 1]
    if est.track:
        V = np.empty((M, n))
        S = np.empty(M)
        loops.sensitivity_states(F, h, Kt, c, np.array(est.V, dtype=float), S, V)
        # the dR filter counts each innovation at its own variance: the estimator's fixed
        # sigma (the steady state's, times the averaging window) scaled by h P-(n) h' + R
        weight = np.sqrt(d.innovation_var / st.S[1:])
        dr_path = batch._resistance_filter(est, S * weight, r * weight, blocks, 1)
        x += V[:, 0] * dr_path
        velocity += V[-1, 1] * est.dr
        est.V = V[-1].tolist()
    est.s = s[-1].tolist()
    est.innovation = float(r[-1])
    vv, ii = v[M] - est.v_offset, i[M] - est.i_offset
    est.v_prev, est.i_prev = float(vv), float(ii)
    est.position = float(x[-1])
    est.velocity = float(velocity)
    return x


def smooth(est: KalmanEstimator, v: np.ndarray, i: np.ndarray, s0: np.ndarray, st: Startup,
           blocks: list, *, progress: Callable[[int], None] | None = None,
           corr: np.ndarray | None = None, force: np.ndarray | None = None) -> np.ndarray:
    """Smoothed positions of all samples ``0..N-1`` of ``v, i`` (offsets not yet removed).

    ``s0`` is the state the forward filter started from at sample 0, with the start ``st``
    (its gains and the smoother's); ``blocks`` the
    forward dR filter's updates (:func:`batch.run`), sample indices counted from sample 0.
    ``est`` supplies the design and the offsets only; its state is not used or changed.
    ``progress(k)`` is told of every ``k`` samples done; ``corr[k]`` is sample k's amplifier
    correction (none: no model); ``force[k]`` the external force over its step, known from
    the force steps a causal pass found and measured (none: zero): given them the observer is
    linear again, and this is its smoother (docs/estimator.md, "Offline").
    """
    d = est.d
    n = d.F.shape[0]
    N = len(v)
    F, B = np.ascontiguousarray(d.F, float), np.ascontiguousarray(d.B, float)
    h = np.ascontiguousarray(d.H[0], float)
    K = d.K[:, 0].copy()
    vc = v - est.v_offset
    ic = i - est.i_offset
    dr_at = _smoothed_resistance(blocks) if est.track else None

    def corrected(a: int, b: int):
        """z - c dR_s and the controls of samples a..b-1 (a >= 1)."""
        c, z, w = batch.measurements(est, vc[a:b], ic[a:b], vc[a - 1], ic[a - 1],
                                     corr=None if corr is None else corr[a:b],
                                     force=None if force is None else force[a:b])
        if dr_at is not None:
            z = z - c * dr_at(np.arange(a, b))
        return z, np.ascontiguousarray(w[:, 0]), np.ascontiguousarray(w[:, 1])

    def tv_rows(table, a, b):
        """The time-varying rows of samples a..b-1 (those up to M) and how many there are."""
        m_tv = max(0, min(b, st.M + 1) - a)
        return np.ascontiguousarray(table[a:a + m_tv] if m_tv else table[:1]), m_tv

    P, S = np.ascontiguousarray(d.P_post, float), float(d.innovation_var)
    chunk = batch.CHUNK
    starts = list(range(1, N, chunk))

    def forward(a: int, b: int, s_before: np.ndarray):
        z, w0, w1 = corrected(a, b)
        Kt, m_tv = tv_rows(st.K, a, b)
        xf, r = np.empty((b - a, n)), np.empty(b - a)
        loops.filter_states(F, B, h, Kt, m_tv, K, s_before, z, w0, w1, xf, r)
        return xf, r

    # forward: keep the state before each chunk
    checkpoints = []
    s = s0.astype(float).copy()
    for a in starts:
        checkpoints.append(s)
        xf, _ = forward(a, min(N, a + chunk), s)
        s = xf[-1].copy()
    # backward, chunk by chunk from the end, recomputing each chunk's forward states
    x = np.empty(N)
    lam = np.zeros(n)                              # the recording's last sample: smoothed = filtered
    for a, s_before in zip(reversed(starts), reversed(checkpoints)):
        b = min(N, a + chunk)
        xf, r = forward(a, b, s_before)
        Kt, m_tv = tv_rows(st.K, a, b)
        xs = np.empty((b - a, n))
        loops.smoothed_states(F, h, Kt, tv_rows(st.S, a, b)[0], tv_rows(st.P, a, b)[0], m_tv, K, S, P,
                              xf, r, lam, xs)
        x[a:b] = xs[:, 0]
        if progress is not None:
            progress(b - a)
    x[0] = s0[0] - float(st.P[0][0] @ lam)         # sample 0, the start itself: s0 - P0 lam(0)
    return x


def _smoothed_resistance(blocks: list) -> Callable[[np.ndarray], np.ndarray]:
    """dR at any sample from the whole recording: the forward dR filter's blocks smoothed
    backwards. Block ``k`` covers the samples after block ``k - 1``'s update up to and with
    its own; samples after the last update take the last block's value (no later data)."""
    if not blocks:
        return lambda idx: np.zeros(len(idx))
    arr = np.asarray(blocks, dtype=float)
    ends = arr[:, 0].astype(np.int64)
    out = np.empty(len(arr))
    loops.smooth_random_walk(arr[:, 1].copy(), arr[:, 2].copy(), arr[:, 3].copy(), out)
    last = len(out) - 1

    def at(idx: np.ndarray) -> np.ndarray:
        return out[np.minimum(np.searchsorted(ends, idx, side="left"), last)]

    return at


#: printed on a terminal while a first run compiles the loops
COMPILING_MESSAGE = "compiling the offline smoother, first run only"


def warm_up(announce: Callable[[str], None] | None = None) -> bool:
    """Compile (first run) or load the smoother's loops before the work starts, so a progress
    bar does not sit at zero for the seconds a first compile takes; ``announce`` is told
    :data:`COMPILING_MESSAGE` first when something must be compiled. Returns whether it did."""
    from ..kernel.compile import _is_cached, jit_enabled

    n = 2
    F, P, K = np.eye(n), np.eye(n), np.zeros((2, n))
    h, w, one = np.ones(n), np.zeros(1), np.ones(1)
    calls = [
        (loops.riccati_gains, (F, h, P, 1.0, P, np.ones(n), np.ones(n), np.zeros(n), 0.0, 1, K.copy(),
                               np.ones(2), np.zeros((2, n, n)))),
        (loops.filter_states, (F, np.zeros((n, 2)), h, K, 0, h, h, w, w, w, np.zeros((1, n)), w.copy())),
        (loops.sensitivity_states, (F, h, K, w, h, w.copy(), np.zeros((1, n)))),
        (loops.smoothed_states, (F, h, K, one, np.zeros((1, n, n)), 0, h, 1.0, P, np.zeros((1, n)), w, h.copy(),
                                 np.zeros((1, n)))),
        (loops.smooth_random_walk, (one, one, one, one.copy())),
    ]
    compiling = jit_enabled() and not all(_is_cached(fn) for fn, _ in calls)
    if compiling and announce is not None:
        announce(COMPILING_MESSAGE)
    for fn, args in calls:
        fn(*args)
    return compiling
