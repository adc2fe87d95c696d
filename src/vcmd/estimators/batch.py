"""The estimators over whole arrays, for recordings: the same numbers, vectorised.

The live loop folds in one sample per tick. Offline, a one-hour 10 kHz
recording is 36 million samples; the per-sample Python path would take
minutes. Everything linear in the Kalman observer is a linear
time-invariant filter of the samples:

* the bias-free filter ``s(n) = A s(n-1) + d(n)`` with ``A = (I - K H) F`` and
  ``d(n) = (I - K H) B w(n) + K z(n)``;
* the sensitivity ``V(n) = A V(n-1) - K c(n)``.

``A`` is diagonalised once (``A = W diag(lam) W^-1``), so each becomes four
independent first-order recursions that ``scipy.signal.lfilter`` runs in C.
Only the scalar resistance filter stays a Python loop, one iteration per
block of ``resistance_update_s`` (its per-block sums are cumulative sums). ``backemf`` is a cumulative sum.

Each function starts from the estimator's present state and leaves the
estimator in the state the sequential path would have reached, so live and
offline agree (tests/test_estimators.py holds them together).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from ..kernel.estimator import kalman_run
from .backemf import BackEmfEstimator
from .kalman import KalmanEstimator

CHUNK = 1 << 20


def run(est, v: np.ndarray, i: np.ndarray, blocks: list | None = None, offset: int = 0,
        u_held: np.ndarray | None = None, corr: np.ndarray | None = None, *,
        steps: list | None = None, force: np.ndarray | None = None) -> np.ndarray:
    """Positions for samples ``v, i`` (offsets not yet removed), continuing from ``est``'s state.

    ``blocks``, if given, gets one ``(sample, dR, P_dR, M)`` per update of the resistance filter
    (the sample's index plus ``offset``, the estimate and variance after it, the prior variance
    ``M`` it started from): what the smoother (:mod:`.smoother`) runs backwards over.

    For an estimator that models the amplifier, ``u_held`` are the commands held before each
    sample (:func:`.amplifier.held_commands`) and ``corr`` their corrections
    (:func:`.amplifier.corrections`, from the state the estimator was reset to): the linear
    paths take ``corr``, the adaptive one runs the model itself on ``u_held``.

    An observer with the force-step detector (``track_force``) runs it, and appends each step
    it folds in to ``steps`` as ``(sample, dF)``, the step's onset counted as ``blocks`` counts.
    Given ``force`` (the external force over each sample's step [N], from those steps) it runs
    the linear path instead, with that force as a known input: what the smoother runs over.
    """
    if not est.started:
        raise ValueError("reset() the estimator with the sample before the first one")
    if est.models_amplifier and (u_held is None or corr is None):
        raise ValueError("an estimator that models the amplifier needs the commands (u_held, corr)")
    out = np.empty(len(v))
    if corr is None:
        corr = u_held = np.zeros(len(v))
    for start in range(0, len(v), CHUNK):
        sl = slice(start, start + CHUNK)
        if isinstance(est, KalmanEstimator) and force is None and (est.track_stiffness or est.track_force
                                                                   or est.nonlinear):
            # the adaptive states, and alpha(x), k(x), are not linear in the samples: the live
            # update, compiled, in a loop
            n = len(out[sl])
            log = np.zeros((n // max(1, est.step_ticks) + 2, 2))    # a fold takes step_ticks at least
            folded = kalman_run(est._ws, est._b, np.ascontiguousarray(v[sl], dtype=float),
                                np.ascontiguousarray(i[sl], dtype=float),
                                np.ascontiguousarray(u_held[sl], dtype=float), out[sl], offset + start, log)
            if steps is not None:
                steps.extend((int(a), float(df)) for a, df in log[:folded])
        elif isinstance(est, KalmanEstimator):
            out[sl] = _kalman_chunk(est, v[sl] - est.v_offset, i[sl] - est.i_offset, blocks, offset + start,
                                    corr[sl], None if force is None else force[sl])
        elif isinstance(est, BackEmfEstimator):
            out[sl] = _backemf_chunk(est, v[sl] - est.v_offset, i[sl] - est.i_offset, corr[sl])
        else:
            raise TypeError(f"no batch form for {type(est).__name__}")
    return out


def _backemf_chunk(est: BackEmfEstimator, v: np.ndarray, i: np.ndarray, corr: np.ndarray) -> np.ndarray:
    vp = np.concatenate(([est.v_prev], v[:-1]))
    ip = np.concatenate(([est.i_prev], i[:-1]))
    dpsi = 0.5 * est.dt * (v + vp - est.resistance_ohm * (i + ip)) - est.inductance * (i - ip) - corr
    x = est.position + np.cumsum(dpsi / est.alpha)
    est.position = float(x[-1])
    est.velocity = float(dpsi[-1] / est.alpha / est.dt)
    est.v_prev, est.i_prev = float(v[-1]), float(i[-1])
    return x


def _modal(est: KalmanEstimator):
    cache = getattr(est, "_batch_modal", None)
    if cache is None:
        d = est.d
        A = (np.eye(len(d.F)) - d.K @ d.H) @ d.F
        lam, W = np.linalg.eig(A)
        cache = est._batch_modal = (A, lam, W, np.linalg.inv(W))
    return cache


def _lti(lam: np.ndarray, W: np.ndarray, Winv: np.ndarray, s0: np.ndarray, d: np.ndarray) -> np.ndarray:
    """States of ``s(n) = A s(n-1) + d(n)`` from ``s(-1) = s0``; rows are samples."""
    # einsum, not @: numpy's matmul of a real (N, 4) by a complex (4, 4) is several times slower
    q0 = Winv @ s0
    out = np.zeros(d.shape)
    for j, l in enumerate(lam):                         # q_j(n) = l q_j(n-1) + (W^-1 d(n))_j
        q_in = np.einsum("nk,k->n", d, Winv[j])
        q, _ = lfilter([1.0], [1.0, -l], q_in, zi=[l * q0[j]])
        out += np.einsum("n,k->nk", q, W[:, j]).real    # s = W q
    return out


def measurements(est: KalmanEstimator, v: np.ndarray, i: np.ndarray, v_prev: float | None = None,
                 i_prev: float | None = None, corr: np.ndarray | None = None, force: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(c, z, w)`` of samples ``v, i`` (offsets removed): dR's coefficient, the measurement
    and the control vector ``[u(n-1), u(n)]`` of each. The sample before them is ``v_prev,
    i_prev``, by default the one ``est`` last took; ``corr``, each sample's amplifier
    correction [V s] (none: zeros); ``force``, a known external force held over each sample's
    step [N] (none: zeros), which moves the stage as ``u`` does held over it: ``B [f, f] = G0 f``."""
    dt, alpha, L, r0 = est.dt, est.alpha, est.inductance, est.r0
    vp = np.concatenate(([est.v_prev if v_prev is None else v_prev], v[:-1]))
    ip = np.concatenate(([est.i_prev if i_prev is None else i_prev], i[:-1]))
    c = 0.5 * dt * (i + ip) / alpha
    z = (0.5 * dt * (v + vp) - L * (i - ip) - (0.0 if corr is None else corr)) / alpha - r0 * c
    w = np.column_stack((alpha * ip, alpha * i))       # control vector [u(n-1), u(n)]
    if force is not None:
        w += force[:, None]
    return c, z, w


def _kalman_chunk(est: KalmanEstimator, v: np.ndarray, i: np.ndarray, blocks: list | None = None,
                  offset: int = 0, corr: np.ndarray | None = None, force: np.ndarray | None = None) -> np.ndarray:
    d = est.d
    A, lam, W, Winv = _modal(est)
    c, z, w = measurements(est, v, i, corr=corr, force=force)
    IKH = np.eye(len(d.F)) - d.K @ d.H
    drive = np.einsum("nu,ku->nk", w, IKH @ d.B) + z[:, None] * d.K[:, 0]
    s_prev0 = np.array(est.s)
    s = _lti(lam, W, Winv, s_prev0, drive)
    s_before = np.vstack((s_prev0, s[:-1]))            # s(n-1)
    HF = (d.H @ d.F)[0]
    HB = (d.H @ d.B)[0]
    r = z - np.einsum("nk,k->n", s_before, HF) - np.einsum("nu,u->n", w, HB)   # bias-free innovations
    x = s[:, 0].copy()
    if est.track:
        V_prev0 = np.array(est.V)
        V = _lti(lam, W, Winv, V_prev0, -c[:, None] * d.K[:, 0])
        V_before = np.vstack((V_prev0, V[:-1]))
        S = np.einsum("nk,k->n", V_before, HF) + c
        dr_before = est.dr
        dr_path = _resistance_filter(est, S, r, blocks, offset)
        x += V[:, 0] * dr_path
        # the innovation with dR's effect removed, dR as it stood before the last tick's update
        est.innovation = float(r[-1] - S[-1] * (dr_path[-2] if len(r) > 1 else dr_before))
        est.V = V[-1].tolist()
    est.s = s[-1].tolist()
    if not est.track:
        est.innovation = float(r[-1])
    est.v_prev, est.i_prev = float(v[-1]), float(i[-1])
    est.position = float(x[-1])
    est.velocity = est.s[1] + (est.V[1] * est.dr if est.track else 0.0)   # as update() leaves it
    return x


def _resistance_filter(est: KalmanEstimator, S: np.ndarray, r: np.ndarray, blocks: list | None = None,
                       offset: int = 0) -> np.ndarray:
    """dR at every sample: the estimator's block updates, with the block sums vectorised.
    ``blocks``: see :func:`run`."""
    block = est._block
    n = len(S)
    ss, sr = S * S, S * r
    first = block - est._acc_n - 1                     # index of the first block's last tick
    ends = np.arange(first, n, block)
    cs_ss = np.concatenate(([0.0], np.cumsum(ss)))
    cs_sr = np.concatenate(([0.0], np.cumsum(sr)))
    out = np.empty(n)
    start = 0
    for e in ends.tolist():
        # the block ending at tick e: carried-over sums plus ticks start..e
        est._acc_ss += cs_ss[e + 1] - cs_ss[start]
        est._acc_sr += cs_sr[e + 1] - cs_sr[start]
        est._acc_n += e + 1 - start
        out[start:e] = est.dr                          # held over the block ...
        prior = est.p_dr + est.d.q_resistance * est._acc_n
        est._update_resistance()
        out[e] = est.dr                                # ... updated at its last tick
        if blocks is not None:
            blocks.append((offset + e, est.dr, est.p_dr, prior))
        start = e + 1
    if start < n:
        out[start:] = est.dr
        est._acc_ss += cs_ss[n] - cs_ss[start]
        est._acc_sr += cs_sr[n] - cs_sr[start]
        est._acc_n += n - start
    return out
