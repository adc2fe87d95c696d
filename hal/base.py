"""The driver contract between the control loop and a device.

The loop calls, per tick, exactly one ``read()`` and one ``write()`` on each
device. Both work on flat, preallocated sequences in the order of the
channels the device was bound to, because at 10 kHz a dict per tick costs
more than the estimator.

``disable()`` is the safe state. It must never raise and must be idempotent:
it is called from fault paths, from ``finally`` blocks and from signal
handling, possibly twice.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Sequence

NAN = math.nan


@dataclass(frozen=True)
class SenseSpec:
    """What the estimator needs to know about a channel's converters, for tuning.

    Noise figures are 1-sigma and include quantisation (LSB / sqrt(12)).
    """

    voltage_noise_v: float
    current_noise_a: float
    voltage_range_v: float = math.inf
    current_range_a: float = math.inf


class Driver(ABC):
    """Base class of every device driver.

    Subclasses set ``name``, define a frozen dataclass ``Options`` (the keys
    the device accepts in YAML, validated like every other key) and implement
    the abstract methods.
    """

    name: ClassVar[str] = ""
    #: True for drivers that need no hardware; a config made only of them runs in virtual time.
    simulated: ClassVar[bool] = False
    #: True when ``read()`` samples the converters at the moment it is called, so a late tick's
    #: sample is a late sample (a DAQ polled by the host). False for a device that samples on
    #: its own clock: the simulator, whose plant advances one period per read whatever the
    #: wall clock says, and a board streaming frames (``paces_loop``).
    samples_when_read: bool = True          # a class default; a driver may set it per instance
    #: how many ticks in a row read() may return the same sample again, exactly, when the device
    #: missed one (can402 holds a missed TPDO): the frozen-reading check allows that many
    max_held_samples: int = 0
    #: 1 when a command written after the sample of tick n starts to act only after the sample of
    #: tick n + 1 (a CiA 402 drive in a cyclic synchronous mode latches the target at the next SYNC,
    #: after that SYNC's sample): the current between two samples then answers the command before
    #: the last, and the estimator's amplifier model is fed that one. 0: the command acts until the
    #: next sample (the simulator, a serial board)
    command_delay_ticks: int = 0

    @dataclass(frozen=True)
    class Options:
        pass

    @classmethod
    def channels(cls, options: Any) -> Sequence[str] | None:
        """Channel names this device offers, or None if any name is accepted."""
        return None

    def __init__(self, options: Any, channels: Sequence[str], *, dt: float):
        self.options = options
        self.bound = list(channels)
        self.dt = dt
        #: reused by read(): [v0, i0, x0, v1, i1, x1, ...]; x is NaN without an encoder
        self.sample = [NAN] * (3 * len(self.bound))

    @abstractmethod
    def open(self) -> None:
        """Connect and configure. Outputs stay at zero and disabled."""

    @abstractmethod
    def read(self) -> list[float]:
        """This tick's ``[v, i, x_validation]`` per bound channel, flat.

        Raises :class:`~vcmd.errors.DaqTimeout`, :class:`~vcmd.errors.LinkLost`
        or :class:`~vcmd.errors.FrameError`; for what the amplifier itself reports,
        :class:`~vcmd.errors.SupplyLost` (undervoltage) or
        :class:`~vcmd.errors.AmplifierLimit` (held at its limit), once per episode. An error
        that concerns one channel names it (``channel=``: only that axis latches), and one
        that leaves the reading good carries it (``sample=``: the loop records and checks it
        instead of NaN).
        """

    @abstractmethod
    def write(self, amps: Sequence[float]) -> None:
        """Command current [A] per bound channel, in bound order.

        A driver that sends a channel something else than asked (can402: 0 to a drive not yet
        OPERATION ENABLED) writes what it sent back into ``amps`` where it can: the controller's
        ``amps`` is its command slots, and the estimator's amplifier model is fed from them
        (otherwise the amplifier check would take the enable sequence for a lost supply)."""

    def read_into(self, workspace, at: int) -> None:
        """``read()`` into ``workspace[at:at + 3 * len(bound)]`` (the controller's, a float64
        array). A driver may do it without the intermediate list; the simulator does it in
        one compiled call."""
        workspace[at:at + 3 * len(self.bound)] = self.read()

    def enable(self) -> None:
        """Energise the outputs (amplifier enable chain). Default: nothing to do."""

    @abstractmethod
    def disable(self) -> None:
        """Zero and disable every output. Never raises; idempotent."""

    @abstractmethod
    def close(self) -> None:
        """Release the device. Calls disable() first if needed."""

    def sense_spec(self, channel: str) -> SenseSpec:
        """Converter figures for a channel, used to tune the estimator."""
        return SenseSpec(voltage_noise_v=1e-3, current_noise_a=1e-4)

    def status(self) -> dict:
        """Counters worth showing a person (dropped frames, retries...)."""
        return {}

    def __enter__(self) -> "Driver":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
