"""The linear current amplifier between a driver's output and the coil.

A bench linear current amplifier (the paper's LCAM) turns a command voltage
into coil current through its transconductance ``gain_a_per_v`` with a small
``offset_a``, and has its own current limit. Drivers that command it through
a DAC (``serial_adc``) or a drive that takes a current target in its own
units (``can402``) both convert with this one object, at the edge, so the
core only ever speaks amperes.
"""

from __future__ import annotations

from dataclasses import dataclass

from vcmd.schema import bounds


@dataclass(frozen=True)
class LinearAmplifier:
    gain_a_per_v: float = bounds(gt=0, le=1e3, default=0.5, doc="transconductance: amperes per command volt")
    offset_a: float = bounds(ge=-10, le=10, default=0.0, doc="current at zero command volts")
    limit_a: float = bounds(gt=0, le=1e3, default=2.0, doc="the amplifier's own current limit")

    def volts_for(self, amps: float) -> float:
        """DAC volts that make ``amps`` of coil current (clamped at the amplifier's limit)."""
        lim = self.limit_a
        amps = lim if amps > lim else (-lim if amps < -lim else amps)
        return (amps - self.offset_a) / self.gain_a_per_v

    def amps_for(self, volts: float) -> float:
        """Coil current the amplifier makes from ``volts`` of command."""
        amps = self.offset_a + self.gain_a_per_v * volts
        lim = self.limit_a
        return lim if amps > lim else (-lim if amps < -lim else amps)
