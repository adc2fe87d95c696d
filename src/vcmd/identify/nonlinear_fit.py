"""The ``nonlinear`` test: alpha(x) and k(x) from chirps at several DC deflections, v and i only.

A voice coil's force constant falls off as the coil leaves the gap, and a flexure stiffens as
it bends (a loudspeaker's Bl(x) and Kms(x), which Klippel's large-signal identification
measures the same way, from the terminals). At a DC current ``I`` the stage rests at ``x(I)``;
a small chirp there sees the impedance of the stage *linearised at x*:

    alpha_x = alpha(x)                  (the force per ampere and the back-EMF per m/s)
    k_x     = k'(x) - alpha'(x) I       (the spring's slope, less the force constant's change
                                         the DC current feels as the stage moves)

where ``k'(x) = d/dx [k(x) x]``. The sweep fit (:mod:`.sweep_fit`) gives both at each level up
to the moving mass, which cancels: only their ratios to the level at rest are used. The
levels' positions are not measured (no encoder) but integrated: ``dx/dI = alpha_x / k_x``, from
rest, with the config's alpha0 and k0 (what the estimator's scale is anyway). Then
``alpha(x)/alpha0 - 1`` and ``k'(x)/k0 - 1`` are fitted as polynomials in ``s = x / x_ref``
without a constant term; ``k'`` of ``k0 (1 + c1 s + c2 s^2 ...) x`` is
``k0 (1 + 2 c1 s + 3 c2 s^2 ...)``, so the spring's coefficients are the fit's over n + 1.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import cumulative_trapezoid

from ..config import MAX_COEFFICIENTS, CoilConfig, NonlinearConfig, StageConfig
from ..errors import ConfigError, RecordingError
from .fit import Result
from .sweep_fit import sweep

#: a level must be held this long to be fitted [s]
MIN_LEVEL_S = 4.0
#: the DC current's median over blocks this long finds the levels [s]
BLOCK_S = 0.1
#: the median of the blocks' medians over this many blocks is the level
LEVEL_WINDOW_BLOCKS = 15
#: a level's voltage may drift as a cubic in time: the coil warms under the DC (dR(t) I), on a
#: coil at 8 K/W by 2 % over the outermost level; a straight line left the fit unphysical there
DRIFT_DEGREE = 3
#: each level is fitted on means over this many samples (_decimated)
DECIMATE = 4
#: a level's fit leaves this many blocks out at each end, where the median still smears a ramp
MARGIN_BLOCKS = 5


def find_levels(i: np.ndarray, dt: float) -> list[tuple[int, int, float]]:
    """The spans where the current's DC holds still: ``(first, stop, dc)`` sample ranges.

    A symmetric chirp leaves the median where the DC is; on a ramp the median moves. A span is
    a run of blocks whose level is within 1 % of the current's range of its neighbours'."""
    from scipy.ndimage import median_filter

    per = max(1, int(round(BLOCK_S / dt)))
    n_blocks = len(i) // per
    if n_blocks < 3:
        return []
    med = np.median(i[:n_blocks * per].reshape(n_blocks, per), axis=1)
    # over 1.5 s, three periods of the slowest chirp's start (fn / 2 on the biflex stage, 1.9 Hz)
    level = median_filter(med, size=LEVEL_WINDOW_BLOCKS, mode="nearest")
    span = max(float(np.ptp(level)), 1e-12)
    still = np.zeros(n_blocks, dtype=bool)
    still[1:-1] = (np.abs(level[2:] - level[:-2]) < 0.01 * span)
    out = []
    start = None
    for k in range(n_blocks + 1):
        if k < n_blocks and still[k]:
            start = k if start is None else start
            continue
        if start is not None and (k - start) * per * dt >= MIN_LEVEL_S:
            first, stop = (start + MARGIN_BLOCKS) * per, (k - MARGIN_BLOCKS) * per   # off the ramps
            out.append((first, stop, float(np.median(level[start:k]))))
        start = None
    return out


def nonlinear(v: np.ndarray, i: np.ndarray, dt: float, coil: CoilConfig, stage: StageConfig,
              model: NonlinearConfig | None = None, degree: int = 2, progress=None) -> Result:
    """alpha(x) and k(x) as ``axes.<name>.nonlinear`` polynomials of ``degree`` (1..4).

    The levels' fits leave the current loop out (it took half the time): below 8 Hz ``L i'`` is
    a fiftieth of ``R i``, and what the sampled derivative misses of it is the same at every
    level, so it cancels in the ratios."""
    if not 1 <= degree <= MAX_COEFFICIENTS:
        raise RecordingError(f"the polynomials' degree must be 1 to {MAX_COEFFICIENTS}, got {degree}")
    model = model or NonlinearConfig()
    x_ref = model.reference_excursion_m
    levels = find_levels(i, dt)
    if len(levels) < degree + 2:
        raise RecordingError(f"too little excitation for the nonlinear test: {len(levels)} DC levels held "
                             f"{MIN_LEVEL_S:g} s or more, a degree-{degree} fit needs {degree + 2} "
                             "(vcmd run --identify nonlinear drives 7)")
    result = Result(test="nonlinear")
    rows = []
    for n, (first, stop, dc) in enumerate(levels):
        seg = slice(first, stop)
        vs, is_, dts = _decimated(v[seg], i[seg] - dc, dt)
        try:
            r = sweep(vs, is_, dts, coil, stage, stage.mass_kg, None,
                      ringing_start=True, drift=DRIFT_DEGREE, needs_inductance=False,
                      min_span_over_noise=30.0)
        except RecordingError as err:
            raise RecordingError(f"the nonlinear test's level at {dc:+.4g} A: {err}") from None
        rows.append((dc, r.coil["force_constant_n_per_a"], r.uncertainty["coil"]["force_constant_n_per_a"],
                     r.stage["stiffness_n_per_m"], r.uncertainty["stage"]["stiffness_n_per_m"],
                     r.coil["resistance_ohm"], first * dt))
        if progress is not None:
            progress(n + 1, len(levels))
    dc, alpha, s_alpha, k_x, s_k, res_ohm, t0 = (np.array(c) for c in zip(*rows))
    order = np.argsort(dc)
    dc, alpha, s_alpha, k_x, s_k, res_ohm, t0 = (c[order] for c in (dc, alpha, s_alpha, k_x, s_k, res_ohm, t0))
    if not (dc.min() < 0 < dc.max()):
        raise RecordingError("too little excitation for the nonlinear test: the DC levels must lie on both "
                             f"sides of rest (they span {dc.min():+.3g} .. {dc.max():+.3g} A)")
    # the ratios to the stage at rest, read off smooth fits in I (no level need sit exactly at 0)
    deg_i = min(len(dc) - 1, 4)
    pa = np.polynomial.Polynomial.fit(dc, alpha, deg_i, w=1 / s_alpha)
    pk = np.polynomial.Polynomial.fit(dc, k_x, deg_i, w=1 / s_k)
    a_rel, k_rel = alpha / pa(0.0), k_x / pk(0.0)
    sa_rel, sk_rel = s_alpha / pa(0.0), s_k / pk(0.0)
    # the levels' positions: dx/dI = alpha_x / k_x from rest, with the config's scale
    alpha0, k0 = coil.force_constant_n_per_a, stage.stiffness_n_per_m
    grid = np.linspace(dc.min(), dc.max(), 4001)
    slope = alpha0 * (pa(grid) / pa(0.0)) / (k0 * (pk(grid) / pk(0.0)))
    x_grid = cumulative_trapezoid(slope, grid, initial=0.0)
    x_grid -= np.interp(0.0, grid, x_grid)
    x = np.interp(dc, grid, x_grid)
    s = x / x_ref
    powers = np.column_stack([s ** (n + 1) for n in range(degree)])
    ca, cov_a = _weighted_fit(powers, a_rel - 1.0, sa_rel)
    # the spring's slope: k_x plus what the DC current feels of alpha's change, alpha'(x) I
    d_alpha = alpha0 * sum((n + 1) * ca[n] * s ** n for n in range(degree)) / x_ref
    slope_rel = k_rel + d_alpha * dc / k0
    ck_slope, cov_k = _weighted_fit(powers, slope_rel - 1.0, sk_rel)
    scale = np.arange(2, degree + 2, dtype=float)
    ck = ck_slope / scale
    fitted = NonlinearConfig(reference_excursion_m=x_ref, force_constant_coefficients=tuple(float(c) for c in ca),
                             stiffness_coefficients=tuple(float(c) for c in ck))
    try:
        fitted.validate()
    except ConfigError as err:
        raise RecordingError(f"the nonlinear fit is unphysical ({err}): are the levels on this axis's coil?") from None
    result.nonlinear = {"reference_excursion_m": x_ref,
                        "force_constant_coefficients": [float(c) for c in ca],
                        "stiffness_coefficients": [float(c) for c in ck]}
    result.uncertainty = {"nonlinear": {
        "force_constant_coefficients": [float(math.sqrt(cov_a[n, n])) for n in range(degree)],
        "stiffness_coefficients": [float(math.sqrt(cov_k[n, n])) / scale[n] for n in range(degree)]}}
    model_a = 1.0 + powers @ ca
    model_k = 1.0 + powers @ ck_slope
    result.quality = {"alpha_residual_rms": float(np.sqrt(np.mean((a_rel - model_a) ** 2))),
                      "stiffness_residual_rms": float(np.sqrt(np.mean((slope_rel - model_k) ** 2)))}
    result.details = {
        "range_m": [float(x.min()), float(x.max())],
        "levels": [{"current_a": float(dc[n]), "position_m": float(x[n]), "alpha_over_alpha0": float(a_rel[n]),
                    "stiffness_slope_over_k0": float(slope_rel[n]), "resistance_ohm": float(res_ohm[n]),
                    "at_s": float(t0[n])} for n in range(len(dc))],
        "model": "alpha(x) = alpha0 (1 + c1 s + ...), spring k0 (1 + c1 s + ...) x, s = x / reference_excursion_m"}
    result.notes.append(f"measured over {1e3 * x.min():+.3g} .. {1e3 * x.max():+.3g} mm; outside it the "
                        "polynomials are extrapolated (the estimator clamps them at the position limits)")
    result.notes.append("the positions of the levels are integrated from the config's alpha0/k0: commission "
                        "those first (sweep or step)")
    return result


def _decimated(v: np.ndarray, i: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, float]:
    """v and i averaged over blocks of DECIMATE samples: a level's chirp stays under 2 omega_n
    (8 Hz on the biflex stage), far below even the averaged rate, and the coil's relations are
    linear, so they hold for the means as for the samples; the fit is that many times faster."""
    n = len(v) // DECIMATE * DECIMATE
    return (v[:n].reshape(-1, DECIMATE).mean(axis=1), i[:n].reshape(-1, DECIMATE).mean(axis=1), dt * DECIMATE)


def _weighted_fit(a: np.ndarray, y: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares ``a c = y`` weighed by 1/sigma, with the coefficients' covariance (scaled by
    the residual when the points scatter more than their sigmas say)."""
    w = 1.0 / np.maximum(sigma, 1e-12)
    aw = a * w[:, None]
    c, *_ = np.linalg.lstsq(aw, y * w, rcond=None)
    cov = np.linalg.pinv(aw.T @ aw)
    dof = max(1, len(y) - a.shape[1])
    chi2 = float(np.sum(((a @ c - y) * w) ** 2)) / dof
    return c, cov * max(1.0, chi2)
