"""The ``sweep`` test: the coil impedance fit of a current chirp (v and i only) and the weighed mass."""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from ..config import CoilConfig, StageConfig
from ..errors import RecordingError
from .fit import (MAX_RELATIVE_SIGMA, noise_sigma, Result, second_order, _covariance,
                 _current_loop_or_none, _expected_residual_v, _loop_derivative, _nrmse, _propagate,
                 _r_squared, _varpro)


def excited_band(i: np.ndarray, dt: float, fraction: float = 0.05) -> tuple[float, float]:
    """The band the current covers continuously: its median-filtered spectrum above ``fraction``
    of its peak (the median ignores the lines of a square-wave burst)."""
    from scipy.ndimage import median_filter

    spec = np.abs(np.fft.rfft((i - np.mean(i)) * signal.windows.tukey(len(i), 0.05)))
    freqs = np.fft.rfftfreq(len(i), dt)
    smooth = median_filter(spec, size=max(5, len(spec) // 2000) | 1, mode="nearest")
    smooth[0] = 0.0
    above = np.flatnonzero(smooth >= fraction * smooth.max())
    return float(freqs[above[0]]), float(freqs[above[-1]])


def _free_velocity(n: int, dt: float, b: float, d: float) -> np.ndarray:
    """Two columns spanning the velocity of ``y'' + d y' + b y = 0`` from any start: a record cut
    out while the stage still rings from what came before (the nonlinear test's levels)."""
    t = np.arange(n) * dt
    disc = 0.25 * d * d - b
    if disc < 0:
        decay = np.exp(-0.5 * d * t)
        w = math.sqrt(-disc)
        return np.column_stack([decay * np.cos(w * t), decay * np.sin(w * t)])
    root = math.sqrt(disc)
    return np.column_stack([np.exp((-0.5 * d + root) * t), np.exp((-0.5 * d - root) * t)])


def sweep(v: np.ndarray, i: np.ndarray, dt: float, coil: CoilConfig, stage: StageConfig, mass_kg: float,
          u: np.ndarray | None = None, *, ringing_start: bool = False, drift: int = 0,
          needs_inductance: bool = True, min_span_over_noise: float = 100.0) -> Result:
    """R, L, alpha, k, c from a current chirp and the coil's v and i only, ``mass_kg`` weighed.

    Fits ``v = R i + L i' + V0 + a y'`` with ``y'' + d y' + b y = i`` sample by sample (in the
    time domain, so the stage's transients and the end of the record need no windowing), where
    ``a = alpha^2 / m``, ``b = k / m``, ``d = c / m``: linear in R, L, V0, a and solved
    exactly for each (b, d). Starting values come from the spectrum of what R and L leave
    unexplained: its real part peaks at omega_n and is half as high a distance d apart.

    ``ringing_start``: the record may begin with the stage moving (its free response is fitted
    too); ``drift``: a voltage that drifts slowly over the record (R warming under a DC current
    is ``dR(t) I``) is fitted too, as a polynomial in time of that degree; ``needs_inductance=False``: L is fitted but not required to be
    determined (a chirp without the electrical burst, below the coil's corner);
    ``min_span_over_noise``: how many times the current noise the current must span. All four
    for the nonlinear test's levels (nonlinear_fit), whose chirps are small on purpose.
    """
    if not mass_kg > 0:
        raise RecordingError("the sweep test needs the weighed moving mass (--mass-kg), > 0")
    result = Result(test="sweep")
    sig_i = noise_sigma(i)
    if np.ptp(i) < min_span_over_noise * max(sig_i, 1e-12):
        raise RecordingError(f"too little excitation for the sweep test: the current spans {np.ptp(i):.3g} A "
                             f"against {sig_i:.2g} A of noise (needs {min_span_over_noise:g}x)")
    f_lo, f_hi = excited_band(i, dt)
    loop = _current_loop_or_none(u, i, dt, result)
    di = _loop_derivative(loop, i, dt)
    ones = np.ones_like(i)

    tau = np.linspace(-1.0, 1.0, len(i))
    extra = [np.polynomial.legendre.Legendre.basis(n)(tau) for n in range(1, drift + 1)]

    def columns(theta):
        b, d = math.exp(theta[0]), math.exp(theta[1])
        y = second_order(i, dt, b, d, velocity=True)
        free = [_free_velocity(len(i), dt, b, d)] if ringing_start else []
        return np.column_stack([i, di, ones, y, *extra, *free])

    # the stage is driven by the measured current, joined linearly: what the loop model cannot
    # know (the back-EMF's push on the current) is in it, and the stage filters the rest
    # starting values: the spectrum of the voltage that R and L leave unexplained
    base = np.column_stack([i, di, ones, *extra])
    c0, *_ = np.linalg.lstsq(base, v, rcond=None)
    rest = v - base @ c0
    freqs = np.fft.rfftfreq(len(i), dt)
    win = signal.windows.tukey(len(i), 0.05)
    fi = np.fft.rfft(i * win)
    zm = np.fft.rfft(rest * win) / np.where(np.abs(fi) > 0, fi, 1.0)
    band = (freqs >= f_lo) & (freqs <= f_hi)
    re = np.convolve(np.real(zm), np.ones(9) / 9, mode="same")
    re_band = np.where(band, re, -np.inf)
    w_peak = 2 * math.pi * float(freqs[int(np.argmax(re_band))])
    half = band & (re >= 0.5 * re_band.max())
    d_width = 2 * math.pi * float(freqs[half].max() - freqs[half].min()) if half.any() else 0.1 * w_peak
    guesses = [(w_peak, max(d_width, 1e-3 * w_peak)),
               (stage.natural_frequency_rad_s, stage.damping_n_s_per_m / stage.mass_kg)]
    guesses += [(w_peak, 2 * z * w_peak) for z in (0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)]
    starts = [np.array([2 * math.log(w), math.log(d)]) for w, d in guesses if w > 0 and d > 0]
    scale = max(float(np.sqrt(np.mean(v ** 2))), 1e-12)
    theta, coef, res, jac = _varpro(columns, v, starts, scale)
    p = np.concatenate([coef, theta])             # R, L, V0, a, (drift, free response), log b, log d
    cov = _covariance(jac, res, len(p))
    m = float(mass_kg)

    def physical(q):
        return np.array([q[0], q[1], math.sqrt(abs(q[3]) * m), math.exp(q[-2]) * m, math.exp(q[-1]) * m])

    values = physical(p)
    sigma = _propagate(physical, p, cov)
    r_ohm, l_h, alpha, k, c = (float(x) for x in values)
    if not (p[3] > 0 and r_ohm > 0):
        raise RecordingError("sweep fit is unphysical (no back-EMF or negative resistance): did the stage "
                             "move, and is this the coil of this axis?")
    wn = math.sqrt(k / m)
    fn = wn / (2 * math.pi)
    if not (f_lo / 1.1 <= fn <= f_hi * 1.1):
        raise RecordingError(f"too little excitation for the sweep test: the sweep covers {f_lo:.3g}-{f_hi:.3g} Hz "
                             f"but the stage resonates at about {fn:.3g} Hz; sweep across it")
    if not 0.5 < r_ohm / coil.resistance_ohm < 2.0:
        # a closed-loop hold or a recording of another coil can fit with tiny uncertainties
        raise RecordingError(f"sweep fit gives R = {r_ohm:.3g} ohm where the config says "
                             f"{coil.resistance_ohm:.3g} ohm: this is not a current chirp through this coil")
    rel = np.abs(sigma / values)
    judged = rel if needs_inductance else np.delete(rel, 1)
    if np.any(judged > MAX_RELATIVE_SIGMA):
        raise RecordingError(f"too little excitation for the sweep test ({f_lo:.3g}-{f_hi:.3g} Hz): the impedance "
                             "does not determine R, L, alpha, k and c (1-sigma "
                             f"{', '.join(f'{100 * r:.2g} %' for r in rel)}); sweep wider across the resonance")
    ratio = float(np.sqrt(np.mean(res ** 2))) / max(_expected_residual_v(v, i, dt, r_ohm, l_h), 1e-12)
    if ratio > 2:
        # a good-looking fit (R^2 near 1) can still be wrong when the model misses something;
        # on the Table 1 stage, the back-EMF's push on the current loop (docs/commissioning.md)
        raise RecordingError(f"the sweep's coil model leaves {ratio:.2g} times the residual the converters' noise "
                             "explains, so its alpha, k, c cannot be trusted (a current loop disturbed by a large "
                             "back-EMF, see docs/commissioning.md); use the step test with an encoder")
    fitted = v - res
    result.coil = {"resistance_ohm": r_ohm, "inductance_h": l_h, "force_constant_n_per_a": alpha}
    result.stage = {"stiffness_n_per_m": k, "damping_n_s_per_m": c, "mass_kg": m}
    result.from_config = ["stage.mass_kg (given with --mass-kg, weighed)"]
    result.uncertainty = {"coil": {"resistance_ohm": float(sigma[0]), "inductance_h": float(sigma[1]),
                                   "force_constant_n_per_a": float(sigma[2])},
                          "stage": {"stiffness_n_per_m": float(sigma[3]), "damping_n_s_per_m": float(sigma[4])}}
    result.quality = {"nrmse": _nrmse(v, fitted), "r_squared": _r_squared(v, fitted),
                      "residual_rms_v": float(np.sqrt(np.mean(res ** 2))), "residual_over_noise": ratio}
    result.details.update({"band_hz": [f_lo, f_hi], "natural_frequency_hz": fn,
                           "damping_ratio": c / (2 * math.sqrt(k * m)),
                           "alpha2_over_m": float(p[3]), "k_over_m": math.exp(p[-2]), "c_over_m": math.exp(p[-1]),
                           "voltage_offset_v": float(p[2]),
                           "impedance": "Z(jw) = R + jwL + jw alpha^2 / (k - m w^2 + jwc)"})
    result.notes.append("the mass is taken as given; alpha, k and c scale with it (alpha as its square root)")
    return result
