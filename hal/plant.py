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

The step itself is compiled (:func:`vcmd.kernel.plant.plant_step`); this module designs
the matrices it uses.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from vcmd.kernel import layout as L
from vcmd.kernel.plant import plant_step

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
    """State ``[x, x', i, z, w]`` of one axis; ``step()`` advances it by one tick.

    The numbers live in a plant block of a float64 array (:mod:`vcmd.kernel.layout`, ``PL_*``):
    its own, or the simulator's workspace after :meth:`bind`, where the compiled simulator
    (:mod:`vcmd.kernel.plant`) steps it. ``s`` is a view onto the state.
    """

    def __init__(self, params: PlantParams, dt: float):
        if params.inductance_h <= 0:
            raise ValueError("the simulated coil needs an inductance > 0")
        self.dt = dt
        self._pw = np.zeros(L.PLANT_BLOCK)
        self._at = 0
        self.wc = 2.0 * math.pi * params.amplifier_bandwidth_hz
        self._pw[L.PL_DT] = dt
        self._pw[L.PL_REDISC_TOL] = REDISCRETISE
        self.p = params                         # the setter stores what step() needs of them
        self._pw[L.PL_KP] = self.kp = params.inductance_h * self.wc
        self._pw[L.PL_KI] = self.ki = params.resistance_ohm * self.wc
        self._pw[L.PL_RES] = params.resistance_ohm
        self._pw[L.PL_DISC_R] = math.nan
        self._rediscretise()

    def bind(self, workspace: np.ndarray, at: int) -> None:
        """Move the plant's numbers into ``workspace[at:at + PLANT_BLOCK]`` and live there."""
        workspace[at:at + L.PLANT_BLOCK] = self._pw[self._at:self._at + L.PLANT_BLOCK]
        self._pw, self._at = workspace, at

    @property
    def s(self) -> np.ndarray:
        """The state ``[x, x', i, z, w]``, a view (``s[0] = x`` writes the plant)."""
        return self._pw[self._at + L.PL_X:self._at + L.PL_W + 1]

    @s.setter
    def s(self, value) -> None:
        self.s[:] = value

    def _get(self, k: int) -> float:
        return float(self._pw[self._at + k])

    def _set(self, k: int, value: float) -> None:
        self._pw[self._at + k] = value

    v = property(lambda self: self._get(L.PL_V), lambda self, x: self._set(L.PL_V, x),
                 doc="the coil voltage, clipped at the supply")
    resistance = property(lambda self: self._get(L.PL_RES), lambda self, x: self._set(L.PL_RES, x))
    temperature_rise_k = property(lambda self: self._get(L.PL_TEMP), lambda self, x: self._set(L.PL_TEMP, x))

    # -- model -------------------------------------------------------------------------------
    def matrices(self, resistance: float, clipped: bool) -> tuple[np.ndarray, np.ndarray]:
        """Continuous-time ``A, B`` for inputs ``[i_cmd, f]`` (+ ``v`` when clipped)."""
        p = self.p
        m, k, c, a, L_ = p.mass_kg, p.stiffness_n_per_m, p.damping_n_s_per_m, p.force_constant_n_per_a, p.inductance_h
        A = np.zeros((5, 5))
        B = np.zeros((5, 3 if clipped else 2))
        A[0, 1] = 1.0
        A[1, 0], A[1, 1], A[1, 2] = -k / m, -c / m, a / m
        B[1, 1] = 1.0 / m
        A[2, 1], A[2, 2] = -a / L_, -resistance / L_
        if clipped:
            B[2, 2] = 1.0 / L_                     # v at the rail is an input; z frozen
        else:
            A[2, 2] -= self.kp / L_                # v = Kp (w - i) + Ki z
            A[2, 3] = self.ki / L_
            A[2, 4] = self.kp / L_
            A[3, 2], A[3, 4] = -1.0, 1.0           # z' = w - i
        A[4, 4] = -self.wc                         # w' = wc (i_cmd - w)
        B[4, 0] = self.wc
        return A, B

    @property
    def p(self) -> PlantParams:
        return self._p

    @p.setter
    def p(self, params: PlantParams) -> None:
        """Replace the parameters (a fault may collapse the supply) and what step() reads of them."""
        self._p = params
        pw, at = self._pw, self._at
        pw[at + L.PL_SUPPLY] = params.supply_v
        heats = params.thermal_resistance_k_per_w > 0.0
        pw[at + L.PL_HEATS] = 1.0 if heats else 0.0
        pw[at + L.PL_R_COLD] = params.resistance_ohm
        pw[at + L.PL_R_TH] = params.thermal_resistance_k_per_w
        pw[at + L.PL_TAU_TH] = params.thermal_time_constant_s if heats else 1.0
        pw[at + L.PL_TEMPCO] = params.temperature_coefficient_per_k

    def _rediscretise(self) -> None:
        r = self.resistance
        phi, gam = _discretise(*self.matrices(r, False), self.dt)
        at = self._at
        self._pw[at + L.PL_COEF:at + L.PL_COEF + 30] = _linear_coefficients(_as_floats(phi), _as_floats(gam))
        phi_c, gam_c = _discretise(*self.matrices(r, True), self.dt)
        self._pw[at + L.PL_CLIP:at + L.PL_CLIP + 25] = phi_c.ravel()
        self._pw[at + L.PL_CLIP + 25:at + L.PL_CLIP + 40] = gam_c.ravel()
        self._pw[at + L.PL_DISC_R] = r
        self._pw[at + L.PL_REDISC] = 0.0

    def rediscretise_if_needed(self) -> None:
        """The compiled step flags a resistance that has moved; the matrices are made here."""
        if self._pw[self._at + L.PL_REDISC] != 0.0:
            self._rediscretise()

    # -- stepping ----------------------------------------------------------------------------
    def step(self, i_cmd: float, force_n: float) -> None:
        """Advance one tick with ``i_cmd`` and the external ``force_n`` held: ``s = Phi s + Gamma u``."""
        plant_step(self._pw, self._at, float(i_cmd), float(force_n))
        self.rediscretise_if_needed()

    @property
    def position_m(self) -> float:
        return self._get(L.PL_X)

    @property
    def current_a(self) -> float:
        return self._get(L.PL_I)
