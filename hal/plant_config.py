"""The true plant as a config describes it: presets, per-channel overrides, amplifier and heating.

The ``sim`` driver's options and the emulated CAN drives' ``emulation:`` options both
describe a true plant with these types, and :func:`plant_params` turns one description
into the :class:`PlantParams` of one channel (the physics itself is
:class:`vcmd.hal.plant.AxisPlant`). This module imports nothing numerical, so a driver
whose config can describe an emulated plant (``can402`` with ``emulate: true``) loads
without scipy or the simulator (docs/architecture.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Mapping

from vcmd.config import MAX_COEFFICIENTS, CoilConfig, NonlinearConfig, StageConfig  # noqa: F401 (MAX_COEFFICIENTS: hal.plant reads it here)
from vcmd.errors import ConfigError
from vcmd.schema import bounds

_DPF_COIL = CoilConfig(resistance_ohm=9.1, inductance_h=0.0042, force_constant_n_per_a=8.81)
#: Paper Table 1: k = 0.63 N/mm, c = 0.0345 N s/mm, m = 11.7 g.
_DPF_STAGE = StageConfig(stiffness_n_per_m=630.0, damping_n_s_per_m=34.5, mass_kg=0.0117)
#: Paper section 4: m = 6.335 kg, K = 3.688 N/mm, zeta = 0.0128 -> c = 2 zeta sqrt(k m).
_BIFLEX_STAGE = StageConfig(stiffness_n_per_m=3688.0, damping_n_s_per_m=3.91, mass_kg=6.335)

PRESETS: dict[str, dict[str, tuple[CoilConfig, StageConfig]]] = {
    "biflex-xy": {"x": (_DPF_COIL, _BIFLEX_STAGE), "y": (_DPF_COIL, _BIFLEX_STAGE)},
    "dpf": {"x": (_DPF_COIL, _DPF_STAGE)},
}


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
    # -- the bench's imperfections (vcmd.hal.plant, "The nonlinear path"); all off by default --
    #: alpha(x) = alpha0 (1 + sum c_n (x / x_ref)^n), k(x) likewise; x_ref = reference_excursion_m
    force_constant_coefficients: tuple[float, ...] = ()
    stiffness_coefficients: tuple[float, ...] = ()
    reference_excursion_m: float = 0.001
    #: the magnet: alpha scaled by (1 + tc Tm), Tm' = (coupling T - Tm) / tau, T the coil's rise
    magnet_temperature_coefficient_per_k: float = 0.0
    magnet_time_constant_s: float = 600.0
    magnet_coupling: float = 0.5
    #: eddy currents: L2 parallel R2, in series with R and L (0 = none)
    eddy_inductance_h: float = 0.0
    eddy_resistance_ohm: float = 0.0
    #: the coil body's mass on a stiff spring to the stage (0 = one rigid body)
    parasitic_mass_kg: float = 0.0
    parasitic_frequency_hz: float = 400.0
    parasitic_damping_ratio: float = 0.02
    #: (at_s, mass_kg) pairs: mass added to the stage from at_s on
    payload: tuple[tuple[float, float], ...] = ()

    @property
    def nonlinear(self) -> bool:
        """Whether any imperfection that changes the plant's equations is on: the channel then
        runs the RK4 path (vcmd.hal.plant), else the exact linear step."""
        return bool(any(self.force_constant_coefficients) or any(self.stiffness_coefficients)
                    or self.magnet_temperature_coefficient_per_k != 0.0 or self.eddy_inductance_h > 0.0
                    or self.parasitic_mass_kg > 0.0 or self.payload)


@dataclass(frozen=True)
class AmplifierOptions:
    bandwidth_hz: float = bounds(gt=0, le=1e6, default=2000.0, doc="current-loop bandwidth")
    supply_v: float = bounds(gt=0, le=1000, default=24.0, doc="output clips at +-supply")
    undervoltage_fraction: float = bounds(
        ge=0, lt=1, default=0.8,
        doc="the amplifier reports undervoltage (as a drive's DC-link monitor does) once its supply "
            "falls under this fraction of supply_v; 0 = it reports nothing, and only vcmd's amplifier "
            "check sees a collapse")


@dataclass(frozen=True)
class HeatingOptions:
    thermal_resistance_k_per_w: float = bounds(ge=0, le=1e4, default=0.0, doc="0 = no heating")
    thermal_time_constant_s: float = bounds(gt=0, le=1e6, default=60.0)
    temperature_coefficient_per_k: float = bounds(ge=0, le=0.1, default=0.0039, doc="copper: 0.39 %/K")
    magnet_temperature_coefficient_per_k: float = bounds(
        ge=-0.01, le=0, default=0.0,
        doc="the magnet's: alpha = alpha(x) (1 + tc Tm); NdFeB about -0.001 (-0.1 %/K); 0 = off; needs heating")
    magnet_time_constant_s: float = bounds(gt=0, le=1e6, default=600.0,
                                           doc="the magnet's own thermal node, slower than the coil's")
    magnet_coupling: float = bounds(ge=0, le=1, default=0.5,
                                    doc="the magnet's steady temperature rise as a fraction of the coil's")

    def validate(self) -> None:
        if self.magnet_temperature_coefficient_per_k != 0.0 and self.thermal_resistance_k_per_w == 0.0:
            raise ConfigError("the magnet warms with the coil: give thermal_resistance_k_per_w > 0",
                              path="magnet_temperature_coefficient_per_k")


@dataclass(frozen=True)
class CoilOverride:
    resistance_ohm: float | None = bounds(gt=0, le=1e4, default=None)
    inductance_h: float | None = bounds(gt=0, le=10, default=None)
    force_constant_n_per_a: float | None = bounds(gt=0, le=1e4, default=None)


@dataclass(frozen=True)
class StageOverride:
    stiffness_n_per_m: float | None = bounds(gt=0, le=1e9, default=None)
    damping_n_s_per_m: float | None = bounds(ge=0, le=1e7, default=None)
    mass_kg: float | None = bounds(gt=0, le=1e4, default=None)


#: at most this many coefficients per polynomial (x^1 .. x^4), payload changes and
#: disturbances per channel (the plant block's room: vcmd.kernel.layout PL_*)
MAX_PAYLOAD = 4
MAX_DISTURBANCES = 8


#: the same polynomials as the axes' model (vcmd.config.NonlinearConfig), here for the true plant
NonlinearOptions = NonlinearConfig


@dataclass(frozen=True)
class EddyOptions:
    """Eddy currents in the magnet and former: a branch L2 parallel R2 in series with R and L."""

    inductance_h: float = bounds(ge=0, le=10, default=0.0, doc="L2; 0 = no eddy branch")
    resistance_ohm: float = bounds(gt=0, le=1e4, default=10.0, doc="R2")


@dataclass(frozen=True)
class ParasiticOptions:
    """A structural mode: the coil body (the force's and the back-EMF's mass) on a stiff spring
    to the stage (the flexure's mass, the one the encoder sees)."""

    mass_kg: float = bounds(ge=0, le=1e4, default=0.0,
                            doc="the coil body's share of the stage mass (the total stays stage.mass_kg); 0 = none")
    frequency_hz: float = bounds(gt=0, le=1e5, default=400.0,
                                 doc="the two masses against each other: k2 = (2 pi f)^2 m1 m2 / (m1 + m2)")
    damping_ratio: float = bounds(ge=0, le=10, default=0.02)


@dataclass(frozen=True)
class SimChannelOptions:
    """The *true* plant of one channel: overrides of the preset, or all of it without one, and
    the bench's imperfections (each off by default)."""

    coil: CoilOverride = field(default_factory=CoilOverride)
    stage: StageOverride = field(default_factory=StageOverride)
    nonlinear: NonlinearOptions = field(default_factory=NonlinearOptions)
    eddy: EddyOptions = field(default_factory=EddyOptions)
    parasitic: ParasiticOptions = field(default_factory=ParasiticOptions)


@dataclass(frozen=True)
class PayloadOptions:
    """A payload mounted (or, negative, removed) at ``at_s``: the stage's mass changes."""

    channel: str
    at_s: float = bounds(ge=0, le=1e6, default=0.0, doc="when, from the first read()")
    mass_kg: float = bounds(ge=-1e4, le=1e4, default=0.0, doc="added to the stage; the mass must stay > 0")


@dataclass(frozen=True)
class DisturbanceOptions:
    """An external force on one channel: a step, a ramp (a trapezoid) or band-limited noise."""

    kind: Literal["step", "ramp", "noise"]
    channel: str
    at_s: float = bounds(ge=0, le=1e6, default=0.0, doc="when it starts, from the first read()")
    duration_s: float | None = bounds(gt=0, le=1e6, default=None,
                                      doc="default: to the end; a ramp starts falling then")
    force_n: float = bounds(ge=-1e4, le=1e4, default=0.0, doc="step, ramp: the force held")
    rise_s: float = bounds(gt=0, le=1e6, default=0.1, doc="ramp: from 0 to force_n (and back) in rise_s")
    force_rms_n: float = bounds(ge=0, le=1e3, default=0.0, doc="noise: its rms")
    bandwidth_hz: float = bounds(gt=0, le=1e5, default=50.0, doc="noise: white noise through a two-pole low-pass")


def _apply(base, override):
    if base is None:
        values = {k: v for k, v in vars(override).items()}
        missing = [k for k, v in values.items() if v is None]
        if missing:
            raise ConfigError(f"missing {', '.join(missing)} (no 'stage' preset to take them from)")
        return values
    out = {k: v for k, v in vars(base).items()}
    out.update({k: v for k, v in vars(override).items() if v is not None})
    return out


def check_masses(params: PlantParams) -> None:
    """The stage keeps a positive mass: the coil body's share taken out, every payload added."""
    mass = params.mass_kg - params.parasitic_mass_kg
    if mass <= 0.0:
        raise ConfigError(f"parasitic.mass_kg {params.parasitic_mass_kg:g} leaves the stage no mass "
                          f"(stage mass {params.mass_kg:g} kg)")
    for at_s, added in sorted(params.payload):
        mass += added
        if mass <= 0.0:
            raise ConfigError(f"the payload at {at_s:g} s leaves the stage {mass:g} kg")


def plant_params(stage: str | None, amplifier: AmplifierOptions, heating: HeatingOptions,
                 channels: Mapping[str, SimChannelOptions], channel: str,
                 payload: tuple[PayloadOptions, ...] = ()) -> PlantParams:
    """The true plant of ``channel``: the ``stage`` preset's, with ``channels``' overrides."""
    coil, stage_cfg = PRESETS.get(stage, {}).get(channel, (None, None)) if stage else (None, None)
    over = channels.get(channel, SimChannelOptions())
    values = {**_apply(coil, over.coil), **_apply(stage_cfg, over.stage)}
    nl, eddy, para = over.nonlinear, over.eddy, over.parasitic
    return PlantParams(**values,
                       amplifier_bandwidth_hz=amplifier.bandwidth_hz,
                       supply_v=amplifier.supply_v,
                       temperature_coefficient_per_k=heating.temperature_coefficient_per_k,
                       thermal_resistance_k_per_w=heating.thermal_resistance_k_per_w,
                       thermal_time_constant_s=heating.thermal_time_constant_s,
                       force_constant_coefficients=nl.force_constant_coefficients,
                       stiffness_coefficients=nl.stiffness_coefficients,
                       reference_excursion_m=nl.reference_excursion_m,
                       magnet_temperature_coefficient_per_k=heating.magnet_temperature_coefficient_per_k,
                       magnet_time_constant_s=heating.magnet_time_constant_s,
                       magnet_coupling=heating.magnet_coupling,
                       eddy_inductance_h=eddy.inductance_h,
                       eddy_resistance_ohm=eddy.resistance_ohm,
                       parasitic_mass_kg=para.mass_kg,
                       parasitic_frequency_hz=para.frequency_hz,
                       parasitic_damping_ratio=para.damping_ratio,
                       payload=tuple((p.at_s, p.mass_kg) for p in payload if p.channel == channel))
