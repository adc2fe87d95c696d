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
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

REDISCRETISE = 1e-5


@dataclass(frozen=True)
class PlantParams:
    resistance_ohm: float
    inductance_h: float
    force_constant_n_per_a: float
    stiffness_n_per_m: float
    damping_n_s_per_m: float
    mass_kg: float
    amplifier_bandwidth_hz: float = 2000.0
    supply_v: float = 24.0
    #: heating: R = R0 (1 + tc * T), T' = (P Rth - T) / tau, P = i^2 R
    temperature_coefficient_per_k: float = 0.0039
    thermal_resistance_k_per_w: float = 0.0
    thermal_time_constant_s: float = 60.0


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


class AxisPlant:
    """State ``[x, x', i, z, w]`` of one axis; ``step()`` advances it by one tick."""

    def __init__(self, params: PlantParams, dt: float):
        if params.inductance_h <= 0:
            raise ValueError("the simulated coil needs an inductance > 0")
        self.p = params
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

    def _rediscretise(self) -> None:
        r = self.resistance
        phi, gam = _discretise(*self.matrices(r, False), self.dt)
        self._lin = (_as_floats(phi), _as_floats(gam))
        phi_c, gam_c = _discretise(*self.matrices(r, True), self.dt)
        self._clip = (_as_floats(phi_c), _as_floats(gam_c))
        self._disc_r = r

    # -- stepping ----------------------------------------------------------------------------
    def amplifier_voltage(self) -> float:
        """What the amplifier drives now, clipped at the supply."""
        x, xd, i, z, w = self.s
        v = self.kp * (w - i) + self.ki * z
        vs = self.p.supply_v
        return vs if v > vs else (-vs if v < -vs else v)

    def step(self, i_cmd: float, force_n: float) -> None:
        """Advance one tick with ``i_cmd`` and the external ``force_n`` held: ``s = Phi s + Gamma u``."""
        s = self.s
        x, xd, i, z, w = s
        v = self.kp * (w - i) + self.ki * z
        vs = self.p.supply_v
        if -vs <= v <= vs:
            (p0, p1, p2, p3, p4), (g0, g1, g2, g3, g4) = self._lin
            s[0] = p0[0] * x + p0[1] * xd + p0[2] * i + p0[3] * z + p0[4] * w + g0[0] * i_cmd + g0[1] * force_n
            s[1] = p1[0] * x + p1[1] * xd + p1[2] * i + p1[3] * z + p1[4] * w + g1[0] * i_cmd + g1[1] * force_n
            s[2] = p2[0] * x + p2[1] * xd + p2[2] * i + p2[3] * z + p2[4] * w + g2[0] * i_cmd + g2[1] * force_n
            s[3] = p3[0] * x + p3[1] * xd + p3[2] * i + p3[3] * z + p3[4] * w + g3[0] * i_cmd + g3[1] * force_n
            s[4] = p4[0] * x + p4[1] * xd + p4[2] * i + p4[3] * z + p4[4] * w + g4[0] * i_cmd + g4[1] * force_n
        else:
            # the supply clips: v at the rail is the input, the current-loop integrator holds
            rail = vs if v > 0 else -vs
            phi, gam = self._clip
            for row in range(5):
                pr, gr = phi[row], gam[row]
                s[row] = (pr[0] * x + pr[1] * xd + pr[2] * i + pr[3] * z + pr[4] * w
                          + gr[0] * i_cmd + gr[1] * force_n + gr[2] * rail)
        if self.p.thermal_resistance_k_per_w > 0.0:
            self._heat(0.5 * (i * i + s[2] * s[2]))
        v = self.kp * (s[4] - s[2]) + self.ki * s[3]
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
