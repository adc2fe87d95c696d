"""Are config/serial-emulated.yaml's gains stable at its rate, with the board's sample of delay?

The PID gains come from sim-xy.yaml, tuned at 10 kHz on a plant whose command acts in the same
period it was computed. Through the board a command computed from sample n is latched at edge
n + 1 (docs/serial-protocol.md section 6): one whole period more of delay, at a rate 5x lower.
This checks, in virtual time and deterministically, the same plant with exactly that delay: the
circle tracks within the accuracy asked, and doubling every gain is still stable (>= 6 dB gain
margin). The real-time pty tests then only have to show the link, not the tuning.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import pytest
import yaml

from vcmd.config import loads
from vcmd.hal.sim import SimDriver
from vcmd.job import resolve_scan, run_job

CONFIG = Path(__file__).resolve().parents[1] / "config" / "serial-emulated.yaml"


class BoardDelayedSim(SimDriver):
    """The sim plant with the board's timing: a command acts one period after it is written."""

    def __init__(self, options, channels: Sequence[str], *, dt: float):
        super().__init__(options, channels, dt=dt)
        self._held = [0.0] * len(self.bound)

    def write(self, amps: Sequence[float]) -> None:
        super().write(self._held)           # what was latched at this edge: the previous command
        self._held = list(amps) if self.enabled else [0.0] * len(self.bound)

    def disable(self) -> None:
        super().disable()
        self._held = [0.0] * len(self.bound)


def _delayed_config(gain: float) -> str:
    cfg = yaml.safe_load(CONFIG.read_text())
    plant = cfg["devices"]["emulated-plant"]
    plant["driver"] = f"{__name__}:BoardDelayedSim"
    cfg["devices"] = {"plant": plant}
    for axis in cfg["axes"].values():
        axis["sense"]["device"] = axis["drive"]["device"] = "plant"
        for key in ("kp", "ki", "kd"):
            axis["pid"][key] *= gain
    return yaml.safe_dump(cfg)


@pytest.mark.parametrize("gain", [1.0, 2.0])
def test_gains_hold_with_the_boards_delay(gain):
    cfg = loads(_delayed_config(gain))
    assert cfg.loop.rate_hz == yaml.safe_load(CONFIG.read_text())["loop"]["rate_hz"]
    result = run_job(cfg, resolve_scan(cfg, "circle:diameter=2mm,frequency=0.15Hz", 8.0), virtual=True)
    assert result.faults == []
    for name, axis in result.summary["axes"].items():
        limit = 5e-6 if gain == 1.0 else 50e-6       # at twice the gains: stable, not necessarily tuned
        assert axis["tracking_error_rms_m"] < limit, (gain, name, axis["tracking_error_rms_m"])
