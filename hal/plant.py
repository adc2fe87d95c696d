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
        self._lin = (tuple(map(tuple, phi)), tuple(map(tuple, gam)))
        phi_c, gam_c = _discretise(*self.matrices(r, True), self.dt)
        self._clip = (tuple(map(tuple, phi_c)), tuple(map(tuple, gam_c)))
        self._disc_r = r

    # -- stepping ----------------------------------------------------------------------------
    def amplifier_voltage(self) -> float:
        """What the amplifier drives now, clipped at the supply."""
        x, xd, i, z, w = self.s
        v = self.kp * (w - i) + self.ki * z
        vs = self.p.supply_v
        return vs if v > vs else (-vs if v < -vs else v)

    def step(self, i_cmd: float, force_n: float) -> None:
        """Advance one tick with ``i_cmd`` and the external ``force_n`` held."""
        s = self.s
        x, xd, i, z, w = s
        v = self.kp * (w - i) + self.ki * z
        vs = self.p.supply_v
        if -vs <= v <= vs:
            phi, gam = self._lin
            u = (i_cmd, force_n)
        else:
            phi, gam = self._clip
            u = (i_cmd, force_n, vs if v > 0 else -vs)
        u0, u1 = u[0], u[1]
        u2 = u[2] if len(u) == 3 else 0.0
        for row in range(5):
            pr = phi[row]
            gr = gam[row]
            acc = pr[0] * x + pr[1] * xd + pr[2] * i + pr[3] * z + pr[4] * w + gr[0] * u0 + gr[1] * u1
            if u2:
                acc += gr[2] * u2
            s[row] = acc
        if self.p.thermal_resistance_k_per_w > 0.0:
            self._heat(0.5 * (i * i + s[2] * s[2]))
        self.v = self.amplifier_voltage()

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
