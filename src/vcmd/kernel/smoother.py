"""The offline estimator's loops: a start from an unknown state and the RTS smoother.

Not part of the tick: ``vcmd estimate`` calls these on whole arrays
(:mod:`vcmd.estimators.smoother` says what they compute and why). They are here because
they are sequential recursions over millions of samples, which numba runs in nanoseconds a
sample where numpy would pay microseconds of call overhead for every 4x4 product. They call
nothing outside this file and use no :mod:`.layout` offset; :func:`.compile.warm_up` leaves
them out of its entry points, so ``vcmd run`` never compiles them.

Every function takes the number of observer states from ``F``'s shape. Notation: sample 0 is
the start (its state ``s0`` and covariance ``P0`` given), samples ``1..`` are filtered;
``z[n]`` the measurement, ``w0[n], w1[n]`` the control ``[u(n-1), u(n)]`` that predicts
sample ``n``, ``h`` the measurement row.
"""

from __future__ import annotations

import numpy as np

from . import allocating_kernel, kernel


@allocating_kernel
def riccati_gains(F, h, Q, R, P0, p_steady, k_steady, k_floor, tol, max_n, K_out, S_out, P_out):
    """The Kalman gains from ``P0`` until the filter has converged to the steady state.

    ``K_out[n]`` is the gain of sample ``n`` (n >= 1), ``S_out[n]`` its innovation variance
    ``h P-(n) h' + R``, ``P_out[n]`` the a-posteriori covariance (``P_out[0] = P0``).
    Converged at sample ``M``: every a-posteriori variance within ``tol`` (relative) of
    ``p_steady``, the steady state's, and every gain within ``tol`` of ``k_steady``'s (relative,
    or ``k_floor`` for a gain that is zero). Returns ``M``, the last sample whose gain is
    time-varying (0 when ``P0``'s variances already are the steady state's). The covariance
    update is Joseph's form, as filterpy's.
    """
    n = F.shape[0]
    P = P0.copy()
    Pp = np.empty((n, n))
    FP = np.empty((n, n))
    k = np.empty(n)
    IKH = np.empty((n, n))
    tmp = np.empty((n, n))
    M = 0
    gains_done = True                          # at M = 0 there is no gain yet to compare
    while True:
        done = gains_done
        for a in range(n):
            for b in range(n):
                P_out[M, a, b] = P[a, b]
            if abs(P[a, a] - p_steady[a]) > tol * p_steady[a]:
                done = False
        if done or M >= max_n:
            return M
        M += 1
        for a in range(n):
            for b in range(n):
                acc = 0.0
                for c in range(n):
                    acc += F[a, c] * P[c, b]
                FP[a, b] = acc
        for a in range(n):
            for b in range(n):
                acc = Q[a, b]
                for c in range(n):
                    acc += FP[a, c] * F[b, c]
                Pp[a, b] = acc
        S = R
        for a in range(n):
            acc = 0.0
            for b in range(n):
                acc += Pp[a, b] * h[b]
            k[a] = acc
            S += h[a] * acc
        S_out[M] = S
        gains_done = True
        for a in range(n):
            k[a] /= S
            K_out[M, a] = k[a]
            if abs(k[a] - k_steady[a]) > tol * abs(k_steady[a]) + k_floor[a]:
                gains_done = False
        for a in range(n):
            for b in range(n):
                IKH[a, b] = (1.0 if a == b else 0.0) - k[a] * h[b]
        for a in range(n):
            for b in range(n):
                acc = 0.0
                for c in range(n):
                    acc += IKH[a, c] * Pp[c, b]
                tmp[a, b] = acc
        for a in range(n):
            for b in range(n):
                acc = k[a] * k[b] * R
                for c in range(n):
                    acc += tmp[a, c] * IKH[b, c]
                P[a, b] = acc


@allocating_kernel
def filter_states(F, B, h, Kt, m_tv, K, s, z, w0, w1, out, r_out):
    """The bias-free filter over a run of samples: ``out[j]`` the state after ``z[j]``,
    ``r_out[j]`` its innovation.

    ``s`` is the state before the first sample; the first ``m_tv`` samples take their gain
    from ``Kt[j]``, the rest the steady-state ``K``.
    """
    n = F.shape[0]
    x = s.copy()
    xp = np.empty(n)
    for j in range(len(z)):
        for a in range(n):
            acc = B[a, 0] * w0[j] + B[a, 1] * w1[j]
            for b in range(n):
                acc += F[a, b] * x[b]
            xp[a] = acc
        r = z[j]
        for a in range(n):
            r -= h[a] * xp[a]
        r_out[j] = r
        if j < m_tv:
            for a in range(n):
                x[a] = xp[a] + Kt[j, a] * r
        else:
            for a in range(n):
                x[a] = xp[a] + K[a] * r
        for a in range(n):
            out[j, a] = x[a]


@allocating_kernel
def sensitivity_states(F, h, Kt, c, V, S_out, V_out):
    """Friedland's sensitivity of the bias-free filter to dR, with time-varying gains.

    ``V(n) = (I - K_n h) F V(n-1) - K_n c(n)``; ``S(n) = h F V(n-1) + c(n)``, the innovation's
    coefficient of dR. ``V`` is the sensitivity before the first sample.
    """
    n = F.shape[0]
    v = V.copy()
    U = np.empty(n)
    for j in range(len(c)):
        for a in range(n):
            acc = 0.0
            for b in range(n):
                acc += F[a, b] * v[b]
            U[a] = acc
        S = c[j]
        for a in range(n):
            S += h[a] * U[a]
        for a in range(n):
            v[a] = U[a] - Kt[j, a] * S
            V_out[j, a] = v[a]
        S_out[j] = S


@allocating_kernel
def smoothed_states(F, h, Kt, St, Pt, m_tv, K, S, P, xf, r, lam, out):
    """The backward pass of the Rauch-Tung-Striebel smoother, in Bierman's modified
    Bryson-Frazier form, over a run of samples from its last one down.

    ``xs(j) = xf(j) - P(j) lam(j)``, ``lam(j-1) = F' [(I - K_j h)' lam(j) - h' r(j) / S_j]``:
    the RTS smoother's estimates without its gain ``P F' (P-)^-1``, whose inverse is
    hopeless while the start's covariance is still many decades above the steady state.
    ``lam`` holds lam of the run's last sample (zero at the end of the recording) and is
    left holding lam of the sample before the run. The first ``m_tv`` samples take gain,
    innovation variance and covariance from ``Kt, St, Pt``, the rest the steady ``K, S, P``.
    """
    n = F.shape[0]
    t = np.empty(n)
    for j in range(len(xf) - 1, -1, -1):
        tv = j < m_tv
        for a in range(n):
            acc = xf[j, a]
            for b in range(n):
                acc -= (Pt[j, a, b] if tv else P[a, b]) * lam[b]
            out[j, a] = acc
        ri = r[j] / (St[j] if tv else S)
        kl = 0.0
        for a in range(n):
            kl += (Kt[j, a] if tv else K[a]) * lam[a]
        for a in range(n):
            t[a] = lam[a] - h[a] * kl - h[a] * ri     # (I - k h)' lam - h' r / S
        for a in range(n):
            acc = 0.0
            for b in range(n):
                acc += F[b, a] * t[b]
            lam[a] = acc


@kernel
def smooth_random_walk(dr, p, m, out):
    """RTS for a scalar random walk updated once per block: ``dr[k], p[k]`` the estimate and
    variance after block ``k``, ``m[k]`` the prior variance block ``k`` started from."""
    nb = len(dr)
    if nb == 0:
        return
    out[nb - 1] = dr[nb - 1]
    for k in range(nb - 2, -1, -1):
        g = p[k] / m[k + 1] if m[k + 1] > 0.0 else 0.0
        out[k] = dr[k] + g * (out[k + 1] - dr[k])
