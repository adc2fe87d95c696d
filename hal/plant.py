"""One axis of the electro-mechanical plant, with its linear current amplifier.

The physics (paper eqs. 1-2)::

    m x'' + c x' + k x = alpha i + f          stage on its flexure
    L i'  = v - R i - alpha x'                 the coil

The amplifier is what a bench linear current amplifier does: the DAC command
``i_cmd`` passes a first-order reconstruction filter (state ``w``), a PI
current loop sets the coil voltage ``v = Kp (w - i) + Ki z`` with
``z' = w - i``, and ``v`` clips at the supply. ``Kp = L wc`` and ``Ki = R wc``
place the current loop at the configured bandwidth. The filter matters to
the estimators: without it the PI output would jump at every DAC update and
no sampled estimate of the voltage integral could be exact.

Between ticks the inputs are held (the DAC is a zero-order hold), so the
linear part is integrated exactly with the matrix exponential. When the
supply clips, the step uses the open-loop matrices with ``v`` at the rail and
the current-loop integrator frozen (anti-windup, as real amplifiers do).
Coil heating changes R; the matrices are recomputed when R has moved by more
than ``REDISCRETISE`` of its cold value.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from .plant_config import PlantParams   # the parameters as a config gives them

REDISCRETISE = 1e-5


def _discretise(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: ``s+ = Phi s + Gamma u``."""
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a * dt
    block[:n, n:] = b * dt
    e = expm(block)
    return e[:n, :n], e[:n, n:]


def _as_floats(matrix: np.ndarray) -> tuple[tuple[float, ...], ...]:
    """Rows of plain floats: arithmetic on numpy scalars costs five times more per operation."""
    return tuple(tuple(float(v) for v in row) for row in matrix)


def _linear_coefficients(phi, gam) -> tuple[float, ...]:
    """Phi and Gamma of the unclipped step as one flat tuple, in the order step() unpacks it.

    Rows 0-3 in full (five state entries, then i_cmd and force); of row 4 only Phi44 and
    Gamma40. The DAC filter ``w' = wc (i_cmd - w)`` depends on nothing else, so the rest of
    that row is exactly zero in the matrix exponential too; leaving out a product with an
    exact zero does not change a sum, so the step is the full product, bit for bit.
    """
    if any(v != 0.0 for v in phi[4][:4]) or gam[4][1] != 0.0:
        raise ValueError("the DAC-filter row of the plant's transition matrix is not decoupled")
    out: list[float] = []
    for row in range(4):
        out.extend(phi[row])
        out.extend(gam[row])
    return tuple(out) + (phi[4][4], gam[4][0])


class AxisPlant:
    """State ``[x, x', i, z, w]`` of one axis; ``step()`` advances it by one tick."""

    def __init__(self, params: PlantParams, dt: float):
        if params.inductance_h <= 0:
            raise ValueError("the simulated coil needs an inductance > 0")
        self.p = params                         # the property below caches what step() needs
        self.dt = dt
        self.wc = 2.0 * math.pi * params.amplifier_bandwidth_hz
        self.kp = params.inductance_h * self.wc
        self.ki = params.resistance_ohm * self.wc
        self.resistance = params.resistance_ohm
        self.temperature_rise_k = 0.0
        self.s = [0.0, 0.0, 0.0, 0.0, 0.0]
        self.v = 0.0
        self._disc_r = math.nan
        self._rediscretise()

    # -- model -------------------------------------------------------------------------------
    def matrices(self, resistance: float, clipped: bool) -> tuple[np.ndarray, np.ndarray]:
        """Continuous-time ``A, B`` for inputs ``[i_cmd, f]`` (+ ``v`` when clipped)."""
        p = self.p
        m, k, c, a, L = p.mass_kg, p.stiffness_n_per_m, p.damping_n_s_per_m, p.force_constant_n_per_a, p.inductance_h
        A = np.zeros((5, 5))
        B = np.zeros((5, 3 if clipped else 2))
        A[0, 1] = 1.0
        A[1, 0], A[1, 1], A[1, 2] = -k / m, -c / m, a / m
        B[1, 1] = 1.0 / m
        A[2, 1], A[2, 2] = -a / L, -resistance / L
        if clipped:
            B[2, 2] = 1.0 / L                      # v at the rail is an input; z frozen
        else:
            A[2, 2] -= self.kp / L                 # v = Kp (w - i) + Ki z
            A[2, 3] = self.ki / L
            A[2, 4] = self.kp / L
            A[3, 2], A[3, 4] = -1.0, 1.0           # z' = w - i
        A[4, 4] = -self.wc                         # w' = wc (i_cmd - w)
        B[4, 0] = self.wc
        return A, B

    @property
    def p(self) -> PlantParams:
        return self._p

    @p.setter
    def p(self, params: PlantParams) -> None:
        """Replace the parameters (a fault may collapse the supply) and what step() caches of them."""
        self._p = params
        self._supply = params.supply_v
        self._heats = params.thermal_resistance_k_per_w > 0.0

    def _rediscretise(self) -> None:
        r = self.resistance
        phi, gam = _discretise(*self.matrices(r, False), self.dt)
        self._coef = _linear_coefficients(_as_floats(phi), _as_floats(gam))
        phi_c, gam_c = _discretise(*self.matrices(r, True), self.dt)
        self._clip = (_as_floats(phi_c), _as_floats(gam_c))
        self._disc_r = r

    # -- stepping ----------------------------------------------------------------------------
    def step(self, i_cmd: float, force_n: float) -> None:
        """Advance one tick with ``i_cmd`` and the external ``force_n`` held: ``s = Phi s + Gamma u``."""
        s = self.s
        x, xd, i, z, w = s
        kp, ki = self.kp, self.ki
        v = kp * (w - i) + ki * z
        vs = self._supply
        if -vs <= v <= vs:
            # the 5x5 product unrolled into locals (the per-tick cost of the simulator). Row 4 is
            # the DAC filter alone, w(n) = Phi44 w + Gamma40 i_cmd: the other five entries of that
            # row are exact zeros (checked in _linear_coefficients), so they are left out
            (p00, p01, p02, p03, p04, g00, g01,
             p10, p11, p12, p13, p14, g10, g11,
             p20, p21, p22, p23, p24, g20, g21,
             p30, p31, p32, p33, p34, g30, g31,
             p44, g40) = self._coef
            s[0] = p00 * x + p01 * xd + p02 * i + p03 * z + p04 * w + g00 * i_cmd + g01 * force_n
            s[1] = p10 * x + p11 * xd + p12 * i + p13 * z + p14 * w + g10 * i_cmd + g11 * force_n
            s[2] = i_new = p20 * x + p21 * xd + p22 * i + p23 * z + p24 * w + g20 * i_cmd + g21 * force_n
            s[3] = z = p30 * x + p31 * xd + p32 * i + p33 * z + p34 * w + g30 * i_cmd + g31 * force_n
            s[4] = w = p44 * w + g40 * i_cmd
        else:
            # the supply clips: v at the rail is the input, the current-loop integrator holds
            rail = vs if v > 0 else -vs
            phi, gam = self._clip
            for row in range(5):
                pr, gr = phi[row], gam[row]
                s[row] = (pr[0] * x + pr[1] * xd + pr[2] * i + pr[3] * z + pr[4] * w
                          + gr[0] * i_cmd + gr[1] * force_n + gr[2] * rail)
            i_new, z, w = s[2], s[3], s[4]
        if self._heats:
            self._heat(0.5 * (i * i + i_new * i_new))
        v = kp * (w - i_new) + ki * z
        self.v = vs if v > vs else (-vs if v < -vs else v)

    def _heat(self, i_sq: float) -> None:
        p = self.p
        power = i_sq * self.resistance
        self.temperature_rise_k += (power * p.thermal_resistance_k_per_w - self.temperature_rise_k) \
            * (self.dt / p.thermal_time_constant_s)
        self.resistance = p.resistance_ohm * (1.0 + p.temperature_coefficient_per_k * self.temperature_rise_k)
        if abs(self.resistance - self._disc_r) > REDISCRETISE * p.resistance_ohm:
            self._rediscretise()

    @property
    def position_m(self) -> float:
        return self.s[0]

    @property
    def current_a(self) -> float:
        return self.s[2]
