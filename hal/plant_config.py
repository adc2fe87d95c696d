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
from typing import Mapping

from vcmd.config import CoilConfig, StageConfig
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


@dataclass(frozen=True)
class AmplifierOptions:
    bandwidth_hz: float = bounds(gt=0, le=1e6, default=2000.0, doc="current-loop bandwidth")
    supply_v: float = bounds(gt=0, le=1000, default=24.0, doc="output clips at +-supply")


@dataclass(frozen=True)
class HeatingOptions:
    thermal_resistance_k_per_w: float = bounds(ge=0, le=1e4, default=0.0, doc="0 = no heating")
    thermal_time_constant_s: float = bounds(gt=0, le=1e6, default=60.0)
    temperature_coefficient_per_k: float = bounds(ge=0, le=0.1, default=0.0039, doc="copper: 0.39 %/K")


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


@dataclass(frozen=True)
class SimChannelOptions:
    """The *true* plant of one channel: overrides of the preset, or all of it without one."""

    coil: CoilOverride = field(default_factory=CoilOverride)
    stage: StageOverride = field(default_factory=StageOverride)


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


def plant_params(stage: str | None, amplifier: AmplifierOptions, heating: HeatingOptions,
                 channels: Mapping[str, SimChannelOptions], channel: str) -> PlantParams:
    """The true plant of ``channel``: the ``stage`` preset's, with ``channels``' overrides."""
    coil, stage_cfg = PRESETS.get(stage, {}).get(channel, (None, None)) if stage else (None, None)
    over = channels.get(channel, SimChannelOptions())
    values = {**_apply(coil, over.coil), **_apply(stage_cfg, over.stage)}
    return PlantParams(**values,
                       amplifier_bandwidth_hz=amplifier.bandwidth_hz,
                       supply_v=amplifier.supply_v,
                       temperature_coefficient_per_k=heating.temperature_coefficient_per_k,
                       thermal_resistance_k_per_w=heating.thermal_resistance_k_per_w,
                       thermal_time_constant_s=heating.thermal_time_constant_s)
