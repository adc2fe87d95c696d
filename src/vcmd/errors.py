"""The one exception tree of vcmd.

Every error vcmd raises on purpose is a :class:`VcmdError`, so a caller (the
CLI, the daemon, a user's script) can catch exactly our errors and let real
bugs propagate with their traceback::

    VcmdError
     +-- ConfigError        bad configuration: names the file, the key path and the line
     |    +-- SpecError     bad trajectory or test spec on the command line
     +-- RecordingError     a CSV recording that cannot be used (columns, time, NaN)
     +-- DriverError        the hardware (or its emulator) failed
     |    +-- DaqTimeout    no sample arrived in time
     |    +-- LinkLost      the link to the device is gone
     |    +-- FrameError    a frame arrived but was malformed
     |    +-- SupplyLost    the device reports its amplifier's supply under its undervoltage limit
     |    +-- AmplifierLimit  the device reports its current loop held at its own limit
     +-- SafetyTrip         a protection tripped: carries the axis and the reason
 +-- Refused            a setpoint or scan the limits do not allow (refused before it is driven)

Two live beside the code that raises them and still derive from ``VcmdError``:
``vcmd.protocol.RequestError`` (a malformed control-socket request, answered
with an error reply) and ``vcmd.plot.PlotUnavailable`` (matplotlib missing).

Errors from other libraries are wrapped with ``raise ... from err`` so that
the original cause stays attached.
"""

from __future__ import annotations


class VcmdError(Exception):
    """Base of every error vcmd raises on purpose."""


class ConfigError(VcmdError):
    """A configuration value is missing, unknown, of the wrong type or out of bounds.

    ``str()`` gives one line that names where the problem is, so the CLI can
    print it as it is: ``config/x.yaml:12: axes.x.coil.resistance_ohm: must be > 0``.
    """

    def __init__(self, message: str, *, path: str = "", file: str | None = None,
                 line: int | None = None):
        self.message = message
        self.path = path
        self.file = file
        self.line = line
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = ""
        if self.file:
            where = self.file + (f":{self.line}" if self.line else "") + ": "
        elif self.line:
            where = f"line {self.line}: "
        key = f"{self.path}: " if self.path else ""
        return f"{where}{key}{self.message}"


class SpecError(ConfigError):
    """A trajectory or test spec such as ``circle:diameter=2mm`` is malformed."""


class RecordingError(VcmdError):
    """A CSV recording cannot be used as it is (missing columns, bad time axis, NaN...)."""


class DriverError(VcmdError):
    """The device behind a driver failed or misbehaved.

    ``channel``: the one channel the device blames, when it names one (a drive's EMCY comes
    from one node); None when the whole device is at fault (a link, a board).
    ``sample``: this tick's reading, flat as ``read()`` returns it, when the device's report
    leaves it good (an undervoltage says nothing against the converters): the loop records it
    and checks it as any other, rather than a tick of NaN on every axis of the device.
    """

    def __init__(self, *args, channel: str | None = None, sample=None):
        super().__init__(*args)
        self.channel = channel
        self.sample = sample


class DaqTimeout(DriverError):
    """A sample did not arrive before its deadline."""


class LinkLost(DriverError):
    """The link to the device is gone (port closed, bus off, node silent)."""


class FrameError(DriverError):
    """A frame arrived but failed its checks (CRC, length, sequence)."""


class SupplyLost(DriverError):
    """The device says its amplifier's supply fell under its own undervoltage limit: a drive's
    EMCY 0x3220, a board's supply flag, the simulator's monitor. It is reported once per drop,
    the tick the device sees it, before any position error has grown from it."""


class AmplifierLimit(DriverError):
    """The device says its current loop has been held at its own limit (CiA 402 statusword bit
    11, "internal limit active", for longer than a transient): the current is not the one
    commanded, so neither is the force."""


class SafetyTrip(VcmdError):
    """A protection tripped. The axis and the reason travel with it."""

    def __init__(self, axis: str, cause: str, detail: str = ""):
        self.axis = axis
        self.cause = cause
        self.detail = detail
        super().__init__(f"axis {axis}: {cause}" + (f" ({detail})" if detail else ""))


class Refused(VcmdError):
    """A setpoint, move or scan breaks an axis's limits: refused before any current flows.

    Never clamped: the path a user asked for is driven whole or not at all.
    """
