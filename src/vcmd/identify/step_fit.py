"""The ``step`` test: a current step with a validation encoder gives zeta, omega_n, k, m and c."""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from .. import model
from ..config import CoilConfig, StageConfig
from ..errors import RecordingError
from .fit import (MAX_RELATIVE_SIGMA, noise_sigma, Result, second_order, _covariance, _nrmse,
                 _propagate, _r_squared, _varpro)


def _find_step(i: np.ndarray, sig_i: float) -> tuple[int, float, float]:
    """Index of the largest current step, the current before it and the step size."""
    n = len(i)
    base = float(np.median(i[: max(5, n // 50)]))
    dev = i - base
    peak = float(dev[np.argmax(np.abs(dev))])
    if abs(peak) < 50 * max(sig_i, 1e-12):
        raise RecordingError(f"no current step found: the current moves {abs(peak):.3g} A from its start, "
                             f"against {sig_i:.2g} A of noise (needs 50x)")
    at = int(np.argmax(np.abs(dev) > 0.5 * abs(peak)))
    base = float(np.median(i[:max(1, at - 2)])) if at > 2 else base
    after = i[at:]
    size = float(np.median(after[len(after) // 2:])) - base
    return at, base, size


def _peaks(y: np.ndarray) -> np.ndarray:
    """Indices of the local maxima of ``y`` that stand clear of the noise."""
    sig = noise_sigma(y)
    idx, _ = signal.find_peaks(y, prominence=max(10 * sig, 1e-3 * np.ptp(y)))
    return idx


def log_decrement_estimate(t: np.ndarray, x: np.ndarray, x_final: float) -> dict | None:
    """The paper's section 4 on a step response: peaks -> delta -> zeta, omega_n (corrected formulas)."""
    y = x - x_final
    if y[np.argmax(np.abs(y))] < 0:
        y = -y
    peaks = _peaks(y)
    peaks = peaks[y[peaks] > 0]
    if len(peaks) < 2:
        return None
    n = len(peaks) - 1
    delta = model.log_decrement(float(y[peaks[0]]), float(y[peaks[-1]]), n)
    zeta = model.damping_ratio_from_log_decrement(delta)
    omega_d = 2 * math.pi * n / float(t[peaks[-1]] - t[peaks[0]])
    return {"peaks": int(len(peaks)), "log_decrement": delta, "damping_ratio": zeta,
            "damped_frequency_rad_s": omega_d,
            "natural_frequency_rad_s": model.natural_frequency_from_damped(omega_d, zeta)}


def step(x: np.ndarray, i: np.ndarray, dt: float, coil: CoilConfig, stage: StageConfig) -> Result:
    """k, c, m from a current step and the encoder position ``x`` [m].

    The response is fitted as ``x = x0 + K wn^2 / (s^2 + 2 zeta wn s + wn^2) (i - i0)`` driven by
    the *measured* current, so the amplifier's rise and any ripple are in the model. Then
    ``k = alpha / K`` (alpha from the config), ``m = k / wn^2``, ``c = 2 zeta sqrt(k m)``.
    """
    result = Result(test="step")
    t = np.arange(len(x)) * dt
    sig_i, sig_x = noise_sigma(i), noise_sigma(x)
    at, i0, di_step = _find_step(i, sig_i)
    x0_guess = float(np.median(x[:max(1, at)]))
    tail = x[at + (len(x) - at) // 2:]
    dx_guess = float(np.mean(tail)) - x0_guess
    if abs(dx_guess) < 50 * max(sig_x, 1e-12) or dx_guess == 0.0:
        raise RecordingError(f"too little excitation for the step test: the encoder moved {abs(dx_guess):.3g} m "
                             f"against {sig_x:.2g} m of noise (needs 50x)")
    # the stage is driven by the measured current, joined linearly: it includes the back-EMF's
    # push on the current loop, which matters on a fast stage (Table 1: c/m = 2950 rad/s), and
    # the stage itself filters what the sampling misses
    loop = None
    drive = i - i0
    alpha = coil.force_constant_n_per_a
    ld = log_decrement_estimate(t[at:], x[at:], x0_guess + dx_guess)
    starts = [(stage.natural_frequency_rad_s, stage.damping_ratio)]
    if ld:
        starts.insert(0, (ld["natural_frequency_rad_s"], ld["damping_ratio"]))

    def columns_for(drv):
        def columns(theta):
            wn, zeta = math.exp(theta[0]), math.exp(theta[1])
            y = second_order(drv, dt, wn * wn, 2 * zeta * wn, loop=loop)
            return np.column_stack([wn * wn * y, np.ones_like(y)])
        return columns

    if not ld:
        wn, zeta = starts[0]
        starts = [(wn * s, zeta * z) for s in (1.0, 0.5, 2.0) for z in (1.0, 0.3, 3.0)]
    thetas = [np.array([math.log(wn), math.log(max(zeta, 1e-4))]) for wn, zeta in starts]
    scale = max(abs(dx_guess), 1e-12)
    theta, coef, res, jac = _varpro(columns_for(drive), x, thetas, scale)
    p = np.concatenate([coef, theta])             # K, x0, log wn, log zeta
    cov = _covariance(jac, res, len(p))
    gain, wn, zeta = float(p[0]), math.exp(p[2]), math.exp(p[3])

    def physical(q):
        k = alpha / q[0]
        w, z = math.exp(q[2]), math.exp(q[3])
        m = k / (w * w)
        return np.array([k, 2 * z * math.sqrt(k * m), m, w, z])

    values = physical(p)
    sigma = _propagate(physical, p, cov)
    # the Jacobian cannot see a disturbance that rings at the stage's own resonance (ground
    # vibration): the first half of the response, fitted alone, shows how much that moves things
    half = at + (len(x) - at) // 2
    theta_h, coef_h, _, _ = _varpro(columns_for(drive[:half]), x[:half], [theta], scale)
    shift = np.abs(physical(np.concatenate([coef_h, theta_h])) - values)
    sigma = np.hypot(sigma, shift)
    k, c, m = (float(v) for v in values[:3])
    if not (k > 0 and m > 0):
        raise RecordingError("step test fit is unphysical (negative stiffness or mass): is x the encoder "
                             "of this axis, in metres, with the step in this recording?")
    covered = (len(x) - at) * dt
    needed = (4 * math.pi / (wn * math.sqrt(1 - zeta ** 2)) if zeta < 1
              else 3.0 / (wn * (zeta - math.sqrt(zeta * zeta - 1))))
    if covered < needed:
        raise RecordingError(f"too little excitation for the step test: {covered:.3g} s recorded after the step, "
                             f"needs {needed:.3g} s (two periods, or three time constants when overdamped)")
    rel = sigma[:3] / values[:3]
    if np.any(rel > MAX_RELATIVE_SIGMA):
        raise RecordingError("too little excitation for the step test: the response does not determine "
                             f"k, c and m (1-sigma {', '.join(f'{100 * r:.2g} %' for r in rel)})")
    fitted = x - res
    result.stage = {"stiffness_n_per_m": k, "damping_n_s_per_m": c, "mass_kg": m}
    result.uncertainty = {"stage": {"stiffness_n_per_m": float(sigma[0]), "damping_n_s_per_m": float(sigma[1]),
                                    "mass_kg": float(sigma[2])}}
    result.quality = {"nrmse": _nrmse(x, fitted), "r_squared": _r_squared(x, fitted),
                      "residual_rms_m": float(np.sqrt(np.mean(res ** 2)))}
    num = gain * wn * wn
    result.details.update({
        "step_current_a": di_step, "step_at_s": float(at * dt),
        "static_deflection_m": gain * di_step,
        "natural_frequency_rad_s": wn, "natural_frequency_hz": wn / (2 * math.pi), "damping_ratio": zeta,
        "natural_frequency_sigma_rad_s": float(sigma[3]), "damping_ratio_sigma": float(sigma[4]),
        # paper eq. 7: G(s) = K wn^2 / (s^2 + 2 zeta wn s + wn^2), current [A] -> position [m]
        "transfer_function": {"K_m_per_a": gain, "numerator": [num],
                              "denominator": [1.0, 2 * zeta * wn, wn * wn],
                              "text": f"G(s) = {num:.6g} / (s^2 + {2 * zeta * wn:.6g} s + {wn * wn:.6g}) m/A"},
    })
    if ld:
        result.details["log_decrement"] = ld
        result.notes.append(f"log decrement over {ld['peaks']} peaks: zeta = {ld['damping_ratio']:.4g}, "
                            f"omega_n = {ld['natural_frequency_rad_s']:.4g} rad/s; the values above are "
                            "the least-squares fit of the whole response")
    else:
        result.details["log_decrement"] = None
        result.notes.append("log decrement not applicable: the response does not oscillate "
                            f"(zeta = {zeta:.3g}{', overdamped' if zeta >= 1 else ''}); the values are from "
                            "the least-squares fit of the step response")
    return result


# -- sweep --------------------------------------------------------------------------------------
