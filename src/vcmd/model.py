"""The flexure-stage model in the forms the estimators and tools need.

Continuous time, states ``[x, x']``, input the coil force ``u = alpha i``::

    A = [[0, 1], [-k/m, -c/m]],   B = [[0], [1/m]]

Sampled with a *first-order hold* of the input: the measured current is
taken as a straight line between samples, so the prediction of x(n) uses
i(n) as well as i(n-1). A zero-order hold would lag the current by half a
sample, which costs about 17 um at 10 Hz and 5.5 mm (docs/estimator.md, "Prediction").

Also here: the paper's section 4 identification formulas, corrected.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from .config import StageConfig


def stage_matrices(stage: StageConfig) -> tuple[np.ndarray, np.ndarray]:
    k, c, m = stage.stiffness_n_per_m, stage.damping_n_s_per_m, stage.mass_kg
    a = np.array([[0.0, 1.0], [-k / m, -c / m]])
    b = np.array([[0.0], [1.0 / m]])
    return a, b


def current_loop_matrices(w0_rad_s: float, damping: float) -> tuple[np.ndarray, np.ndarray]:
    """A current amplifier's response to its command, ``i'' + 2 z w0 i' + w0^2 i = w0^2 u``:
    ``A, B`` of the state ``[i, i']``. What ``vcmd identify`` fits (a PI loop behind a
    reconstruction filter) and what the estimators run (vcmd.estimators.amplifier)."""
    a = np.array([[0.0, 1.0], [-w0_rad_s * w0_rad_s, -2.0 * damping * w0_rad_s]])
    b = np.array([[0.0], [w0_rad_s * w0_rad_s]])
    return a, b


def discretise_zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: ``s(n) = Phi s(n-1) + Gamma u(n-1)`` with ``u``
    held over the step (a DAC command), from ``expm([[A dt, B dt], [0, 0]])``."""
    n = a.shape[0]
    block = np.zeros((n + b.shape[1], n + b.shape[1]))
    block[:n, :n], block[:n, n:] = a * dt, b * dt
    e = expm(block)
    return e[:n, :n], e[:n, n:]


def discretise_foh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact first-order-hold discretisation (Franklin, Powell & Workman, sec. 6.3.2).

    Returns ``Phi, Gamma0, Gamma1`` with::

        s(n) = Phi s(n-1) + Gamma0 u(n-1) + Gamma1 (u(n) - u(n-1))

    from ``expm([[A dt, B dt, 0], [0, 0, I], [0, 0, 0]])``.
    """
    n, m = b.shape
    block = np.zeros((n + 2 * m, n + 2 * m))
    block[:n, :n] = a * dt
    block[:n, n:n + m] = b * dt
    block[n:n + m, n + m:] = np.eye(m)
    e = expm(block)
    return e[:n, :n], e[:n, n:n + m], e[:n, n + m:]


def discretise_noise(a: np.ndarray, g: np.ndarray, q: float, dt: float) -> np.ndarray:
    """Van Loan's method: the covariance a white input of intensity ``q`` adds over ``dt``."""
    n = a.shape[0]
    block = np.zeros((2 * n, 2 * n))
    block[:n, :n] = -a * dt
    block[:n, n:] = g @ g.T * q * dt
    block[n:, n:] = a.T * dt
    e = expm(block)
    phi = e[n:, n:].T
    return phi @ e[:n, n:]


# -- the paper's section 4, with its slips corrected (see docs/commissioning.md) --------------

def log_decrement(first_peak: float, later_peak: float, periods: int) -> float:
    """delta = (1/n) ln(X0 / Xn), paper eq. 5."""
    return math.log(first_peak / later_peak) / periods


def damping_ratio_from_log_decrement(delta: float) -> float:
    """zeta = delta / sqrt(4 pi^2 + delta^2). The paper's eq. 6 drops the square on delta."""
    return delta / math.sqrt(4.0 * math.pi ** 2 + delta ** 2)


def natural_frequency_from_damped(omega_d_rad_s: float, zeta: float) -> float:
    """omega_n = omega_d / sqrt(1 - zeta^2), both in rad/s (the paper mixes Hz and rad/s)."""
    return omega_d_rad_s / math.sqrt(1.0 - zeta ** 2)
