"""The ``electrical`` test: R and L from a current square wave (both polarities)."""

from __future__ import annotations

import math

import numpy as np

from ..config import CoilConfig, StageConfig
from ..errors import RecordingError
from .fit import (noise_sigma, Result, second_order, _covariance, _current_loop_or_none,
                 _expected_residual_v, _loop_derivative, _nrmse, _r_squared, _segment_sigma, _varpro)


def electrical(v: np.ndarray, i: np.ndarray, dt: float, coil: CoilConfig, stage: StageConfig,
               u: np.ndarray | None = None) -> Result:
    """R and L from a current square wave with both polarities, the stage at (or near) rest.

    Fits ``v = R i + L i' + V0 + g alpha x'`` at every sample: the plateaus fix R (and V0,
    which takes up both converters' offsets, so both polarities are averaged by
    construction), the transitions fix L. ``alpha x'`` is the back-EMF of the configured stage
    driven by the measured current; its scale ``g`` is fitted when the stage moves enough to
    tell, so a rough stage config does not bias R.
    """
    result = Result(test="electrical")
    sig_i, sig_v = noise_sigma(i), noise_sigma(v)
    high, low = np.percentile(i, 95), np.percentile(i, 5)
    if not (high > 0 > low):
        raise RecordingError("electrical test needs the current in both polarities (a square wave "
                             f"about zero); it spans {low:.4g} .. {high:.4g} A")
    amplitude = 0.5 * (high - low)
    if amplitude < 200 * max(sig_i, 1e-12) or np.ptp(v) < 200 * max(sig_v, 1e-12):
        raise RecordingError(f"too little excitation for the electrical test: current amplitude "
                             f"{amplitude:.3g} A against {sig_i:.2g} A of noise (needs 200x)")
    level = np.where(i > 0.5 * high, 1, np.where(i < 0.5 * low, -1, 0))
    nonzero = level[level != 0]
    transitions = int(np.sum(nonzero[1:] != nonzero[:-1]))
    if transitions < 4:
        raise RecordingError(f"too little excitation for the electrical test: {transitions} polarity "
                             f"changes of the current, needs at least 4 (a square wave)")
    loop = _current_loop_or_none(u, i, dt, result)
    di = _loop_derivative(loop, i, dt)
    alpha = coil.force_constant_n_per_a
    b, d = stage.stiffness_n_per_m / stage.mass_kg, stage.damping_n_s_per_m / stage.mass_kg
    drive = u if loop else i

    def emf_of(theta):
        """alpha x' of the configured alpha and mass with the stage shape ``theta`` (log k/m, log c/m)."""
        return alpha * alpha / stage.mass_kg * second_order(drive, dt, math.exp(theta[0]), math.exp(theta[1]),
                                                            velocity=True, loop=loop)

    theta = np.array([math.log(b), math.log(d)])
    emf = emf_of(theta)
    base = [i, di, np.ones_like(i)]
    names = ["R", "L", "V0"]
    emf_share = float(np.sqrt(np.mean(emf ** 2)) / max(np.sqrt(np.mean(v ** 2)), 1e-12))
    if emf_share > 0.01:
        # the stage moves a lot (an overdamped stage creeping on the plateaus): its back-EMF
        # must not lean on the configured stage, so its shape (k/m, c/m) is fitted too
        names.append("g")
        starts = [theta + np.array([sb, sd]) for sb in (0.0, -0.7, 0.7) for sd in (0.0, -0.7, 0.7)]
        theta, coef, res, jac = _varpro(lambda th: np.column_stack(base + [emf_of(th)]), v, starts,
                                        max(float(np.sqrt(np.mean(v ** 2))), 1e-12))
        emf = emf_of(theta)
        columns = base + [emf]
        a = np.column_stack(columns)
        cov = _covariance(jac, res, len(coef) + 2)
        sigma = np.sqrt(np.diag(cov))[:len(coef)]
        result.details["stage_shape_from_back_emf"] = {"k_over_m": math.exp(theta[0]),
                                                       "c_over_m": math.exp(theta[1])}
    else:
        columns = base + ([emf] if emf_share > 0.002 else [])
        if emf_share > 0.002:
            names.append("g")
        a = np.column_stack(columns)
        coef = np.linalg.lstsq(a, v, rcond=None)[0]
        res = v - a @ coef
        sigma = np.sqrt(np.diag(_covariance(a, res, len(coef))))

    def fit(part: slice) -> np.ndarray:
        return np.linalg.lstsq(a[part], v[part], rcond=None)[0]

    spread = _segment_sigma(fit, len(v))
    if spread is not None:
        sigma = np.maximum(sigma, spread)
    r_ohm, l_h = float(coef[0]), float(coef[1])
    if loop is not None:
        # how much L depends on the loop model: refit with the model's derivative alone
        alt = np.column_stack([i, loop.di] + columns[2:])
        l_alt = float(np.linalg.lstsq(alt, v, rcond=None)[0][1])
        sigma[1] = math.hypot(sigma[1], l_alt - l_h)
        result.details["inductance_loop_model_only_h"] = l_alt
    if not (r_ohm > 0 and l_h >= 0):
        raise RecordingError(f"electrical test fit is unphysical (R = {r_ohm:.4g} ohm, L = {l_h:.4g} H): "
                             "is this a current square wave with the stage at rest?")
    result.coil = {"resistance_ohm": r_ohm, "inductance_h": l_h,
                   "force_constant_n_per_a": coil.force_constant_n_per_a}
    result.from_config = ["coil.force_constant_n_per_a"]
    result.uncertainty = {"coil": {"resistance_ohm": float(sigma[0]), "inductance_h": float(sigma[1])}}
    result.quality = {"nrmse": _nrmse(v, a @ coef), "r_squared": _r_squared(v, a @ coef),
                      "residual_rms_v": float(np.sqrt(np.mean(res ** 2)))}
    result.details.update({"current_amplitude_a": float(amplitude), "polarity_changes": transitions,
                           "voltage_offset_v": float(coef[2]),
                           "back_emf_share_of_voltage": emf_share})
    ratio = result.quality["residual_rms_v"] / max(_expected_residual_v(v, i, dt, r_ohm, l_h), 1e-12)
    result.quality["residual_over_noise"] = ratio
    if ratio > 2:
        result.notes.append(f"the residual is {ratio:.2g} times what the converters' noise explains: something "
                            "the coil model lacks is in this recording; trust the values less than their sigma")
    if "g" in names:
        g = float(coef[names.index("g")])
        result.details["back_emf_scale_vs_config"] = g
        how = ("its shape fitted too" if "stage_shape_from_back_emf" in result.details
               else "with the configured stage's shape")
        result.notes.append(f"the stage moved: its back-EMF ({100 * emf_share:.2g} % of the voltage) was "
                            f"fitted, {how}, scale {g:.3g}")
    return result


# -- step ---------------------------------------------------------------------------------------
