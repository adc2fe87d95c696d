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

The nonlinear path
------------------
A real bench is not that linear plant. A channel with any of these on (``sim`` options,
:mod:`vcmd.hal.sim`; each off by default) runs the nonlinear path instead, from its first tick:

* ``alpha(x) = alpha0 (1 + c1 s + c2 s^2 + ...)`` and ``k(x) = k0 (1 + ...)``, ``s = x / x_ref``,
  as a loudspeaker's Bl(x) and Kms(x); the spring force is ``k(x) x``, the coil force
  ``alpha(x) i`` and the back-EMF ``alpha(x) x'``, with the same ``alpha`` (energy consistent);
* the magnet's temperature coefficient: ``alpha`` scaled by ``1 + tc Tm``, where the magnet's
  rise ``Tm`` is its own thermal node, ``Tm' = (coupling T - Tm) / tau_m``, following the coil's
  rise ``T`` (it is heated through the coil's former and gap, minutes behind, and reaches a
  fraction of the coil's rise);
* eddy currents: a branch ``L2 || R2`` in series with R and L, its current ``i2`` through L2
  (``L2 i2' = R2 (i - i2)``, drop ``R2 (i - i2)``); the amplifier's output, the terminal voltage
  the converter reads, includes its drop (the coil heating stays ``i^2 R``: R2's losses heat
  nothing);
* a parasitic mode: the coil body (mass ``m2``, taken out of the stage's mass, so the total and
  the low-frequency plant stay the configured ones) on a stiff spring ``k2`` with damping ``c2``
  to the stage. The coil force acts on the body, and ``alpha`` and the back-EMF see the body's
  position and velocity; the flexure, the external force and the encoder see the stage's;
* a payload: mass added to the stage at a given tick.

Its state is ``[x, x', i, z, w, i2, x2, x2']``, integrated by
:func:`vcmd.kernel.plant_rk4.rk4_step` with ``PL_NSUB`` fixed RK4 substeps per tick, with the
same amplifier (the supply's clip decided at the tick's start, as here) and the same held
inputs. :data:`RK4_STEP_RADIUS` sets their number: ``|lambda| h <= 0.2`` for the fastest
eigenvalue of the plant linearised at rest (the current loop's, ~16 500 /s with an eddy
branch: 9 substeps at 10 kHz). Against solve_ivp with every imperfection on, over 0.2 s of a
0.3 A command (``benchmarks/bench_sim_plant.py --accuracy``), the current is within 2.5e-8 A,
3 000 times below the converter's noise (7.6e-5 A), and the position within 1e-15 m; the
error goes as h^4 (0.1: 1.4e-9 A; 0.4: 3.1e-7 A). The worst case is a step of the command:
about 1e-5 of it in the current in that tick (2e-5 A for 2 A at once), decaying within tens
of ticks. Coil heating needs no rediscretising on this path: R is read every tick.

The ``sim`` driver's disturbances (steps, ramps, noise) are forces, inputs held over a tick
like every other force, so the exact linear step takes them as they are: they do not switch a
channel to this path.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from vcmd.kernel import layout as L
from vcmd.kernel.plant import plant_step

from .plant_config import PlantParams   # the parameters as a config gives them

REDISCRETISE = 1e-5
#: the nonlinear path's RK4 substep: |lambda| h at most this for the fastest mode (see above)
RK4_STEP_RADIUS = 0.2
#: and never more substeps than this per tick (an eddy branch of microseconds)
RK4_MAX_SUBSTEPS = 400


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
        if params.nonlinear:
            self._set_nonlinear(params)

    def _set_nonlinear(self, p: PlantParams) -> None:
        """Turn the nonlinear path on and give it its constants (``PL_*`` of kernel/plant_rk4.py)."""
        from vcmd.config import padded_coefficients

        from .plant_config import MAX_COEFFICIENTS, MAX_PAYLOAD, check_masses

        check_masses(p)
        pw = self._pw
        pw[L.PL_NONLIN] = 1.0
        m2 = p.parasitic_mass_kg
        m1 = p.mass_kg - m2
        pw[L.PL_MASS] = m1
        pw[L.PL_M2] = m2
        if m2 > 0.0:
            mu = m1 * m2 / (m1 + m2)
            k2 = (2.0 * math.pi * p.parasitic_frequency_hz) ** 2 * mu
            pw[L.PL_K2] = k2
            pw[L.PL_C2] = 2.0 * p.parasitic_damping_ratio * math.sqrt(k2 * mu)
        pw[L.PL_K0] = p.stiffness_n_per_m
        pw[L.PL_C] = p.damping_n_s_per_m
        pw[L.PL_ALPHA0] = p.force_constant_n_per_a
        pw[L.PL_L] = p.inductance_h
        if p.eddy_inductance_h > 0.0:
            pw[L.PL_R2] = p.eddy_resistance_ohm
            pw[L.PL_R2_L2] = p.eddy_resistance_ohm / p.eddy_inductance_h
        pw[L.PL_WC] = self.wc
        pw[L.PL_XREF_INV] = 1.0 / p.reference_excursion_m
        for at, coef in ((L.PL_A_POLY, p.force_constant_coefficients), (L.PL_K_POLY, p.stiffness_coefficients)):
            if len(coef) > MAX_COEFFICIENTS:
                raise ValueError(f"at most {MAX_COEFFICIENTS} polynomial coefficients")
            pw[at:at + MAX_COEFFICIENTS] = padded_coefficients(coef)
        pw[L.PL_MAG_TC] = p.magnet_temperature_coefficient_per_k
        pw[L.PL_MAG_TAU] = p.magnet_time_constant_s
        pw[L.PL_MAG_COUPLING] = p.magnet_coupling
        if len(p.payload) > min(MAX_PAYLOAD, L.PL_PAYLOAD_ROOM):
            raise ValueError(f"at most {MAX_PAYLOAD} payload changes per channel")
        pw[L.PL_PAYLOAD_N] = len(p.payload)
        for j, (at_s, mass) in enumerate(p.payload):
            pw[L.PL_PAYLOAD + 2 * j] = round(at_s / self.dt)
            pw[L.PL_PAYLOAD + 2 * j + 1] = mass
        fastest = float(np.max(np.abs(np.linalg.eigvals(self.nonlinear_matrix()))))
        pw[L.PL_NSUB] = min(RK4_MAX_SUBSTEPS, max(1, math.ceil(fastest * self.dt / RK4_STEP_RADIUS)))

    def nonlinear_matrix(self) -> np.ndarray:
        """The nonlinear path's ``A`` (unclipped, linearised at rest, the mass at the start), for
        the substep count: state ``[x, x', i, z, w, i2, x2, x2']``."""
        p, get = self.p, self._get
        m1, m2, k2, c2 = get(L.PL_MASS), get(L.PL_M2), get(L.PL_K2), get(L.PL_C2)
        a0, L_, r2 = p.force_constant_n_per_a, p.inductance_h, get(L.PL_R2)
        A = np.zeros((8, 8))
        A[0, 1] = 1.0
        A[1, 0], A[1, 1] = -p.stiffness_n_per_m / m1, -p.damping_n_s_per_m / m1
        coil_v = 7 if m2 > 0.0 else 1              # the velocity the back-EMF sees
        A[2, coil_v] = -a0 / L_
        A[2, 2] = -(p.resistance_ohm + r2 + self.kp) / L_
        A[2, 3], A[2, 4], A[2, 5] = self.ki / L_, self.kp / L_, r2 / L_
        A[3, 2], A[3, 4] = -1.0, 1.0
        A[4, 4] = -self.wc
        A[5, 2], A[5, 5] = get(L.PL_R2_L2), -get(L.PL_R2_L2)
        if m2 > 0.0:
            A[1, 6], A[1, 7] = k2 / m1, c2 / m1
            A[1, 0] -= k2 / m1
            A[1, 1] -= c2 / m1
            A[6, 7] = 1.0
            A[7, 0], A[7, 1], A[7, 6], A[7, 7] = k2 / m2, c2 / m2, -k2 / m2, -c2 / m2
            A[7, 2] = a0 / m2
        else:
            A[1, 2] = a0 / m1
        return A

    @property
    def nonlinear(self) -> bool:
        """Whether this plant steps on the nonlinear path."""
        return self._pw[self._at + L.PL_NONLIN] != 0.0

    @property
    def substeps(self) -> int:
        return int(self._pw[self._at + L.PL_NSUB])

    @property
    def extended_state(self) -> np.ndarray:
        """``[x, x', i, z, w, i2, x2, x2']`` (a copy; the last three are the nonlinear path's)."""
        at = self._at
        return np.concatenate((self.s, self._pw[[at + L.PL_I2, at + L.PL_X2, at + L.PL_XD2]]))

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
    magnet_temperature_rise_k = property(lambda self: self._get(L.PL_MAG_TEMP),
                                         lambda self, x: self._set(L.PL_MAG_TEMP, x))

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
