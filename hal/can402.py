"""``can402``: CANopen CiA 402 current amplifiers on one CAN bus, through python-can and canopen.

One device is one bus; each vcmd channel is one drive (a node id). The drive
takes a current target and reports the coil's actual current and its own
output voltage - the two signals the estimator needs - which drives keep in
manufacturer-specific objects, so the objects and their scaling are options
(the defaults fit the emulated drive's EDS, ``emulators/can402_drive.eds``).

Start-up (:meth:`Can402Driver.open`), with canopen's SDO client and NMT master:

1. NMT "reset communication" to each node and wait for its boot-up;
2. check the device type is CiA 402; "disable voltage" in the controlword;
3. by SDO, map the PDOs and set the drive's own protections: the host's
   heartbeat as consumer, the SYNC timeout, the current limit, the mode;
4. read every written value back and refuse the drive if one differs - a
   drive that silently clamps its SYNC timeout is a drive whose watchdog is
   not what we think;
5. NMT start, and wait for a heartbeat saying OPERATIONAL.

Then canopen's receive thread is stopped: in the cycle the control loop
polls the bus itself, so no thread hands frames over and nothing runs
behind the loop's back.

The cycle. ``read()`` sends SYNC and waits (at most ``tpdo_timeout_s``) for
each drive's TPDO - statusword, actual current, output voltage - sampled at
that SYNC; ``write()`` sends each target in a synchronous RPDO (the drive
applies it at the next SYNC) and the host heartbeat when due. Nothing is
sent on a timer: a hung loop stops SYNC and heartbeat, and the drives' own
watchdogs stop the coils. The controlword travels in its own event-driven
RPDO, only when it changes, and acts on receipt, so ``disable()`` takes
effect at once.

The CiA 402 state machine (:mod:`vcmd.hal.can402_states`) is driven one
transition per cycle, each confirmed by the statusword: ``enable()`` only
says what is wanted. A fault reset lands in "switch on disabled" and stays
there until ``enable()``; :meth:`Can402Driver.reset_faults` does only that.

Faults, each raised from ``read()`` with the node and the cause:

=================================  ===============  ==================================
what                               raised as        when
=================================  ===============  ==================================
EMCY 0x3220 (undervoltage)         SupplyLost       the cycle it arrives (that node's axis)
statusword bit 11 (internal limit)  AmplifierLimit   held ``internal_limit_s`` (that node's axis)
EMCY from a drive                  DriverError      the cycle it arrives
drive in FAULT / left "enabled"    DriverError      the cycle the statusword says so
no TPDO for a SYNC                 DaqTimeout       after ``max_missed_tpdo`` + 1 cycles
heartbeat lost (armed once seen)   LinkLost         the cycle it is overdue
NMT state not OPERATIONAL          LinkLost         the cycle the heartbeat says so
bus-off error frame                LinkLost         the cycle it arrives
other error frames, bad PDO size   FrameError       the cycle it arrives
a send that failed (also write())  LinkLost         that cycle or the next read()
=================================  ===============  ==================================

Time: ``simulated`` is False because the class cannot know whether a given
bus has hardware on it. With ``emulate: true`` the driver starts emulated
drives (:mod:`vcmd.hal.emulators.can402_drive`) on the same bus; they advance their
plant one period per SYNC, so on the ``virtual`` bus host and drives run in
lockstep and the config says ``loop.clock: virtual`` (see
``config/can-emulated.yaml``): repeatable and faster than real time, while
the drives' watchdogs still run on the wall clock.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal, Mapping, Sequence

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from vcmd.errors import AmplifierLimit, ConfigError, DaqTimeout, DriverError, FrameError, LinkLost, SupplyLost
from vcmd.schema import bounds

from . import can402_states as sm
from .amplifier import LinearAmplifier
from .base import Driver, SenseSpec
from .can402_states import CAN_ERR_BUSOFF, EMCY_OVERCURRENT, EMCY_UNDERVOLTAGE
from .plant_config import AmplifierOptions, HeatingOptions, PlantParams, SimChannelOptions, check_masses, plant_params

if TYPE_CHECKING:
    from .emulators.can402_drive import DriveRack

_INT = {"int16": ("h", 16, 2 ** 15 - 1), "int32": ("i", 32, 2 ** 31 - 1)}
_STATE_NAMES = {0: "BOOT-UP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}
_NMT_START, _NMT_RESET_COMMUNICATION = 0x01, 0x82
_SYNC_COB = 0x080
_EMCY_TEXT = {0x2310: "overcurrent", EMCY_UNDERVOLTAGE: "DC link undervoltage", 0x5000: "device hardware",
              0x8100: "communication (SYNC timeout)",
              0x8130: "heartbeat consumer (host heartbeat lost)", 0x8210: "PDO length"}


@dataclass(frozen=True)
class CurrentObject:
    """Where the drive keeps a current, and its scale."""

    index: int = bounds(ge=0x1000, le=0xFFFF, default=0x2100)
    subindex: int = bounds(ge=0, le=0xFF, default=0)
    type: Literal["int16", "int32"] = "int16"
    scale_a_per_count: float = bounds(gt=0, le=1.0, default=2.5 / 32768, doc="amperes per object count")


@dataclass(frozen=True)
class VoltageObject:
    """Where the drive keeps its output voltage (manufacturer-specific), and its scale."""

    index: int = bounds(ge=0x1000, le=0xFFFF, default=0x2101)
    subindex: int = bounds(ge=0, le=0xFF, default=0)
    type: Literal["int16", "int32"] = "int16"
    scale_v_per_count: float = bounds(gt=0, le=10.0, default=20.0 / 32768, doc="volts per object count")


def _target_default() -> CurrentObject:
    return CurrentObject(index=0x2102, type="int32", scale_a_per_count=1e-6)


# -- emulate: true: the drives the driver starts on its own bus (options only; see open()) ----
@dataclass(frozen=True)
class ConverterOptions:
    """The drive's converter imperfections (ranges and resolution are in its EDS)."""

    voltage_noise_v: float = bounds(ge=0, le=10, default=0.0006, doc="1-sigma, about 1 LSB")
    current_noise_a: float = bounds(ge=0, le=10, default=0.000076)
    voltage_offset_v: float = bounds(ge=-10, le=10, default=0.0)
    current_offset_a: float = bounds(ge=-10, le=10, default=0.0)


@dataclass(frozen=True)
class DriveFaultOptions:
    """A fault the emulated drive of ``channel`` injects into itself at a given SYNC.

    ``at_s`` counts SYNCs received while OPERATIONAL, i.e. the host's ticks from the first
    ``read()`` (tick ``at_s * rate_hz``), so in virtual time the tick is exact.
    """

    kind: Literal["emcy", "drive_fault", "silent", "bus_off", "error_frame"]
    channel: str
    at_s: float = bounds(ge=0, le=1e6, doc="when, from the host's first read()")
    code: int = bounds(ge=0, le=0xFFFF, default=EMCY_OVERCURRENT, doc="emcy / drive_fault: the error code")


@dataclass(frozen=True)
class EmulationOptions:
    """The true plant behind each emulated drive, in :mod:`vcmd.hal.sim`'s terms.

    Kept here, with the driver's other options, so that ``emulation:`` is checked when the
    config loads while the emulator (:mod:`vcmd.hal.emulators.can402_drive`, which reads
    these) is imported only by :meth:`Can402Driver.open` when ``emulate`` is true.
    """

    stage: Literal["biflex-xy", "dpf"] | None = "biflex-xy"
    seed: int = bounds(ge=0, le=2**63 - 1, default=1, doc="noise seed; drive k uses seed + node id")
    amplifier: AmplifierOptions = field(default_factory=AmplifierOptions)
    converters: ConverterOptions = field(default_factory=ConverterOptions)
    heating: HeatingOptions = field(default_factory=HeatingOptions)
    channels: Mapping[str, SimChannelOptions] = field(default_factory=dict)
    faults: tuple[DriveFaultOptions, ...] = ()

    def plant_params(self, channel: str) -> PlantParams:
        return plant_params(self.stage, self.amplifier, self.heating, self.channels, channel)



#: how long the first cycle after open() waits for the drives' TPDOs
FIRST_TPDO_TIMEOUT_S = 0.05


class Can402Driver(Driver):
    name = "can402"
    simulated = False
    command_delay_ticks = 1            # a synchronous RPDO is latched at the next SYNC, after its sample

    @dataclass(frozen=True)
    class Options:
        interface: str = "socketcan"
        channel: str = "can0"
        bitrate: int = bounds(ge=10_000, le=1_000_000, default=1_000_000, doc="bit/s")
        nodes: Mapping[str, int] = field(default_factory=dict)
        host_node_id: int = bounds(ge=1, le=127, default=127, doc="node id of the host's heartbeat")
        current_actual: CurrentObject = field(default_factory=CurrentObject)
        voltage_actual: VoltageObject = field(default_factory=VoltageObject)
        target_current: CurrentObject = field(default_factory=_target_default)
        current_limit_a: float = bounds(gt=0, le=1e3, default=2.0, doc="written to the drive (0x6073)")
        mode_of_operation: int = bounds(ge=-128, le=127, default=-1, doc="0x6060; -1: cyclic synchronous current")
        sync_timeout_index: int = bounds(ge=0x1000, le=0xFFFF, default=0x2110,
                                         doc="the drive's SYNC watchdog object, UNSIGNED32 in us")
        sync_timeout_s: float = bounds(gt=0, le=60, default=0.01, doc="the drive faults without SYNC this long")
        host_heartbeat_period_s: float = bounds(gt=0, le=10, default=0.01)
        drive_heartbeat_consumer_s: float = bounds(ge=0.001, le=60, default=0.05,
                                                   doc="the drive faults without host heartbeat this long")
        drive_heartbeat_period_s: float = bounds(ge=0.001, le=10, default=0.01, doc="written to 0x1017")
        heartbeat_timeout_s: float = bounds(gt=0, le=60, default=0.05,
                                            doc="the host faults without drive heartbeat this long")
        tpdo_timeout_s: float = bounds(gt=0, le=1, default=0.0006,
                                       doc="longest wait for a TPDO after SYNC; in real time keep it under the period")
        max_missed_tpdo: int = bounds(ge=0, le=100, default=1, doc="cycles a reading may be held")
        internal_limit_s: float = bounds(ge=0, le=1, default=0.002,
                                         doc="statusword bit 11 (internal limit active) this long while "
                                             "enabled is 'amplifier saturated'; shorter is a transient; 0: "
                                             "ignore the bit (a drive that sets it for other limits)")
        enable_timeout_s: float = bounds(gt=0, le=10, default=0.05)
        boot_timeout_s: float = bounds(gt=0, le=60, default=2.0)
        voltage_noise_v: float = bounds(ge=0, le=10, default=0.0006, doc="1-sigma, for the estimator")
        current_noise_a: float = bounds(ge=0, le=10, default=0.000076, doc="1-sigma, for the estimator")
        emulate: bool = False
        emulation: EmulationOptions = field(default_factory=EmulationOptions)

        def validate(self) -> None:
            if not self.nodes:
                raise ConfigError("give at least one channel with its node id, e.g. {x: 5}", path="nodes")
            seen = {}
            for ch, node_id in self.nodes.items():
                if not 1 <= node_id <= 127:
                    raise ConfigError(f"node id must be 1..127 (got {node_id})", path=f"nodes.{ch}")
                if node_id == self.host_node_id:
                    raise ConfigError(f"node id {node_id} is the host's (host_node_id)", path=f"nodes.{ch}")
                if node_id in seen:
                    raise ConfigError(f"node id {node_id} already used by channel {seen[node_id]!r}",
                                      path=f"nodes.{ch}")
                seen[node_id] = ch
            bits = 16 + _INT[self.current_actual.type][1] + _INT[self.voltage_actual.type][1]
            if bits > 64:
                raise ConfigError(f"statusword, current and voltage need {bits} bits; one TPDO holds 64",
                                  path="voltage_actual.type")
            if self.heartbeat_timeout_s <= self.drive_heartbeat_period_s:
                raise ConfigError("must be longer than drive_heartbeat_period_s", path="heartbeat_timeout_s")
            if self.drive_heartbeat_consumer_s <= self.host_heartbeat_period_s:
                raise ConfigError("must be longer than host_heartbeat_period_s", path="drive_heartbeat_consumer_s")
            for k, fault in enumerate(self.emulation.faults):
                if fault.channel not in self.nodes:
                    raise ConfigError(f"no channel {fault.channel!r} (channels: {', '.join(self.nodes)})",
                                      path=f"emulation.faults.{k}.channel")
            if self.emulate:
                for ch in self.nodes:
                    try:
                        check_masses(self.emulation.plant_params(ch))
                    except ConfigError as err:
                        raise ConfigError(f"channel {ch!r}: {err.message}", path="emulation") from None

    @classmethod
    def channels(cls, options: "Can402Driver.Options") -> Sequence[str]:
        return list(options.nodes)

    def __init__(self, options: "Can402Driver.Options", channels: Sequence[str], *, dt: float):
        super().__init__(options, channels, dt=dt)
        o = options
        self._amp = LinearAmplifier(gain_a_per_v=o.target_current.scale_a_per_count, offset_a=0.0,
                                    limit_a=o.current_limit_a)
        self._nodes = [_Node(ch, o.nodes[ch], o) for ch in self.bound]
        self._by_cob: dict[int, tuple[int, _Node]] = {}
        self._bus: can.BusABC | None = None
        self._network: canopen.Network | None = None
        self.rack: DriveRack | None = None
        self.clock = time.monotonic
        self.tick = 0
        self._problems: list[tuple[type, str, str | None]] = []
        self._next_heartbeat = 0.0
        self._sync_msg = can.Message(arbitration_id=_SYNC_COB, data=b"", is_extended_id=False)
        self._hb_msg = can.Message(arbitration_id=0x700 + o.host_node_id, data=b"\x05", is_extended_id=False)
        self._enable_cycles = max(1, int(math.ceil(o.enable_timeout_s / dt)))
        #: cycles of statusword bit 11 in a row that are a saturated amplifier (-1: never)
        self._limit_cycles = max(1, int(math.ceil(o.internal_limit_s / dt))) if o.internal_limit_s > 0 else -1
        # A real drive samples when our SYNC reaches it, so a late tick is a late sample; the
        # emulated drives advance their plant exactly one period per SYNC, whenever it comes.
        self.samples_when_read = not o.emulate
        self.max_held_samples = o.max_missed_tpdo           # a missed TPDO repeats the last reading
        self.counters = {"syncs": 0, "late_tpdo": 0, "error_frames": 0, "send_failures": 0}

    # -- the driver contract ---------------------------------------------------------------------
    def open(self) -> None:
        o = self.options
        self._nodes = [_Node(ch, o.nodes[ch], o) for ch in self.bound]     # nothing kept from a last run
        self._problems = []
        self.tick = 0
        try:
            self._bus = can.Bus(interface=o.interface, channel=o.channel, bitrate=o.bitrate)
        except (can.CanError, OSError, ValueError, ImportError) as err:
            raise LinkLost(f"cannot open CAN bus {o.interface}:{o.channel}: {err}") from err
        try:
            if o.emulate:
                # imported here, not at the top: the driver of real drives loads no emulator
                from .emulators.can402_drive import DriveRack

                self.rack = DriveRack.build({n.channel: n.node_id for n in self._nodes}, o.emulation, self.dt,
                                            interface=o.interface, channel=o.channel, bitrate=o.bitrate)
                self.rack.start()
                for node in self._nodes:
                    node.emulated = self.rack.by_node(node.node_id)
            self._network = canopen.Network(self._bus)
            self._network.NOTIFIER_CYCLE = 0.01       # stop() below waits at most this long
            for node in self._nodes:
                node.remote = canopen.RemoteNode(node.node_id, canopen.ObjectDictionary())
                self._network.add_node(node.remote)
                node.remote.nmt.add_heartbeat_callback(node.on_nmt_state)
                node.remote.emcy.add_callback(node.on_emcy)
            self._network.connect()
            for node in self._nodes:
                self._boot(node)
                self._configure(node)
            for node in self._nodes:
                self._start(node)
        except BaseException:
            self.close()
            raise
        self._network.notifier.stop()
        self._network.notifier = None
        self._by_cob = {}
        for k, node in enumerate(self._nodes):
            node.emcy_pending.clear()                 # start-up chatter is in status(), not a fault
            for cob in (node.tpdo_cob, 0x80 + node.node_id, 0x700 + node.node_id):
                self._by_cob[cob] = (k, node)
        self._next_heartbeat = 0.0

    def read(self) -> list[float]:
        bus = self._bus
        if bus is None:
            raise LinkLost(f"CAN bus {self.options.channel}: not open")
        self.tick += 1
        nodes = self._nodes
        recv = bus.recv
        dispatch = self._dispatch
        # What came in since the last read - the drives' heartbeats, an EMCY, a TPDO past its
        # window - is taken before the SYNC goes out. After a pause in reading (open() to the
        # first tick: over 1.3 s in vcmd serve on a loaded 2-CPU machine; a stalled loop) it has
        # filled the socket's receive buffer (256 frames on udp_multicast with Linux's default
        # 212992 bytes), and the answers to this SYNC were dropped: every TPDO after that answers
        # "an older SYNC" (late), and the drives were reported silent though they answer each one.
        try:
            while (msg := recv(0.0)) is not None:
                dispatch(msg, before_sync=True)
        except can.CanError as err:
            self._problem(LinkLost, f"CAN bus {self.options.channel}: receive failed: {err}")
        for node in nodes:
            node.outstanding += 1
        self._send(self._sync_msg, "SYNC")
        self.counters["syncs"] += 1
        # The first SYNC after start-up may wait longer: the drives' first TPDO comes after their
        # own start-up work (and nothing is enabled yet); a missed one would be a NaN reading.
        wait = self.options.tpdo_timeout_s if self.tick > 1 else max(self.options.tpdo_timeout_s, FIRST_TPDO_TIMEOUT_S)
        deadline = time.perf_counter() + wait
        # a drive already found silent (past max_missed_tpdo) is not waited for again: after the
        # fault the loop keeps its rate for the recording, rather than a timeout per tick
        pending = sum(1 for n in nodes if n.outstanding > 0 and n.missed <= n.max_missed)
        try:
            while True:
                msg = recv(0.0)
                if msg is None:
                    if pending <= 0:
                        break
                    left = deadline - time.perf_counter()
                    if left <= 0.0:
                        break
                    msg = recv(left)
                    if msg is None:
                        break
                pending -= dispatch(msg)
        except can.CanError as err:
            self._problem(LinkLost, f"CAN bus {self.options.channel}: receive failed: {err}")
        now = self.clock()
        out = self.sample
        for k, node in enumerate(nodes):
            node.check(self, now)
            out[3 * k] = node.voltage_v
            out[3 * k + 1] = node.current_a
            if node.emulated is not None:
                out[3 * k + 2] = node.emulated.sampled_position_m
        if self._problems:
            problems, self._problems = self._problems, []
            channels = {channel for _, _, channel in problems}
            # an amplifier's own report says nothing against the readings: they go to the loop with it
            good = all(kind in (SupplyLost, AmplifierLimit) for kind, _, _ in problems)
            raise problems[0][0]("; ".join(text for _, text, _ in problems),
                                 channel=channels.pop() if len(channels) == 1 else None,
                                 sample=out if good else None)
        return out

    def write(self, amps: Sequence[float]) -> None:
        if self._bus is None:
            return
        amp = self._amp
        for k, node in enumerate(self._nodes):
            a = amps[k] if node.want_enabled and node.state == sm.OPERATION_ENABLED else 0.0
            if a != amps[k]:
                try:
                    amps[k] = 0.0    # what the coil gets, for the amplifier model (Driver.write)
                except TypeError:    # (a caller's tuple)
                    pass
            node.set_target(round(amp.volts_for(a)))
            self._send(node.target_msg, f"RPDO (target) to node {node.node_id}")
            cw = sm.host_command(node.state, node.want_enabled, node.controlword, node.reset)
            if cw != node.controlword or (self.tick - node.controlword_tick >= 10 and not node.settled()):
                self._send_controlword(node, cw)
        now = self.clock()
        if now >= self._next_heartbeat:
            self._send(self._hb_msg, "host heartbeat")
            self._next_heartbeat = now + self.options.host_heartbeat_period_s

    def enable(self) -> None:
        """Ask for OPERATION ENABLED; write() walks each drive there, a fault reset first if needed."""
        for node in self._nodes:
            if not node.want_enabled:
                node.want_enabled = True
                node.enable_by = self.tick + self._enable_cycles
                node.was_enabled = False

    def reset_faults(self) -> None:
        """Fault reset for drives in FAULT: they go to SWITCH ON DISABLED and stay there."""
        for node in self._nodes:
            node.reset = True

    def disable(self) -> None:
        """Targets zero and "disable voltage", sent at once. Never raises.

        ``except Exception`` on purpose: the safe state must reach every
        drive even if something is wrong with one of them.
        """
        for node in self._nodes:
            node.want_enabled = False
            node.reset = False
            node.was_enabled = False
            if self._bus is None:
                continue
            try:
                node.set_target(0)
                self._bus.send(node.target_msg)
                self._send_controlword(node, sm.CW_DISABLE_VOLTAGE, quiet=True)
            except Exception as err:                    # noqa: BLE001 - see docstring
                self.counters["send_failures"] += 1
                self._problem(LinkLost, f"node {node.node_id} ({node.channel}): disable not sent: {err}")

    def close(self) -> None:
        self.disable()
        bus = self._bus
        if bus is not None:
            for node in self._nodes:
                try:   # back to power-on communication settings: no watchdog left armed to fault later
                    bus.send(can.Message(arbitration_id=0, data=bytes((_NMT_RESET_COMMUNICATION, node.node_id)),
                                         is_extended_id=False))
                except can.CanError:
                    pass
        if self._network is not None:
            try:
                self._network.disconnect()         # stops canopen's notifier if running, shuts the bus
            except can.CanError:
                pass
        elif bus is not None:
            bus.shutdown()
        self._network = None
        self._bus = None
        if self.rack is not None:
            self.rack.stop()
            self.rack = None
        for node in self._nodes:
            node.emulated = None

    def sense_spec(self, channel: str) -> SenseSpec:
        o = self.options
        lsb_i, lsb_v = o.current_actual.scale_a_per_count, o.voltage_actual.scale_v_per_count
        full_i, full_v = _INT[o.current_actual.type][2], _INT[o.voltage_actual.type][2]
        return SenseSpec(voltage_noise_v=math.hypot(o.voltage_noise_v, lsb_v / math.sqrt(12)),
                         current_noise_a=math.hypot(o.current_noise_a, lsb_i / math.sqrt(12)),
                         voltage_range_v=full_v * lsb_v, current_range_a=full_i * lsb_i)

    def status(self) -> dict:
        return {**self.counters,
                "nodes": {n.channel: {"node_id": n.node_id, "state": n.state, "missed_tpdo": n.missed,
                                      "emcy": [f"0x{c:04X}" for c in n.emcy_log[-5:]],
                                      "current_limit_a": n.current_limit_a, "fault_at_open": n.fault_at_open}
                          for n in self._nodes}}

    # -- the cycle's helpers ---------------------------------------------------------------------
    def _dispatch(self, msg: can.Message, before_sync: bool = False) -> int:
        """Take one frame; return 1 if it completed a drive's TPDO for this SYNC (``before_sync``:
        read before this cycle's SYNC was sent, so a TPDO in it answers an older one)."""
        if msg.is_error_frame:
            self.counters["error_frames"] += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self._problem(LinkLost, f"CAN bus {self.options.channel}: bus-off (error frame)")
            else:
                self._problem(FrameError, f"CAN bus {self.options.channel}: error frame, "
                                          f"class 0x{msg.arbitration_id & 0x1FFFFFFF:X}")
            return 0
        hit = self._by_cob.get(msg.arbitration_id)
        if hit is None:
            return 0
        node = hit[1]
        cob = msg.arbitration_id
        if cob == node.tpdo_cob:
            return node.on_tpdo(self, msg.data, late=before_sync)
        if cob == 0x80 + node.node_id:
            code, register = struct.unpack_from("<HB", bytes(msg.data).ljust(3, b"\0"))
            node.on_emcy_frame(code, register)
            return 0
        node.on_nmt_state(msg.data[0] & 0x7F if msg.data else 0, clock=self.clock())
        return 0

    def _send(self, msg: can.Message, what: str) -> None:
        try:
            self._bus.send(msg)
        except can.CanError as err:
            self.counters["send_failures"] += 1
            self._problem(LinkLost, f"CAN bus {self.options.channel}: send of {what} failed: {err}")

    def _send_controlword(self, node: "_Node", cw: int, quiet: bool = False) -> None:
        struct.pack_into("<H", node.cw_msg.data, 0, cw)
        if quiet:
            self._bus.send(node.cw_msg)
        else:
            self._send(node.cw_msg, f"controlword to node {node.node_id}")
        node.controlword = cw
        node.controlword_tick = self.tick

    def _problem(self, kind: type, text: str, channel: str | None = None) -> None:
        """Raise ``kind`` from this cycle's read(); ``channel``: the one axis's channel it is
        about (an undervoltage is one drive's), None for the whole bus."""
        self._problems.append((kind, text, channel))

    # -- start-up --------------------------------------------------------------------------------
    def _boot(self, node: "_Node") -> None:
        node.booted.clear()
        self._bus.send(can.Message(arbitration_id=0, data=bytes((_NMT_RESET_COMMUNICATION, node.node_id)),
                                   is_extended_id=False))
        if not node.booted.wait(self.options.boot_timeout_s):
            raise LinkLost(f"node {node.node_id} ({node.channel}): no boot-up within "
                           f"{self.options.boot_timeout_s:g} s of NMT reset communication "
                           "(powered? node id? bitrate?)")

    def _configure(self, node: "_Node") -> None:
        o = self.options
        sdo = node.remote.sdo
        nid = node.node_id
        device_type = self._sdo_read(node, 0x1000, 0, "<I", "device type")
        if device_type & 0xFFFF != 402:
            raise DriverError(f"node {nid} ({node.channel}): device type 0x{device_type:08X} "
                              "is not a CiA 402 drive")
        self._sdo_write(node, 0x6040, 0, "<H", sm.CW_DISABLE_VOLTAGE, "controlword")
        word = self._sdo_read(node, 0x6041, 0, "<H", "statusword")
        node.state = sm.state_of(word)
        node.fault_at_open = node.state in (sm.FAULT, sm.FAULT_REACTION)
        node.fault_reported = node.fault_at_open      # an old fault is reset by enable(), not re-reported
        rated_ma = self._sdo_read(node, 0x6075, 0, "<I", "motor rated current")
        if rated_ma <= 0:
            raise DriverError(f"node {nid} ({node.channel}): motor rated current 0x6075 reads 0")
        permille = min(65535, int(round(o.current_limit_a * 1e6 / rated_ma)))
        node.current_limit_a = permille * rated_ma * 1e-6
        ci, vo, tg = o.current_actual, o.voltage_actual, o.target_current
        settings = [   # (index, sub, format, value, what), written in this order, all read back
            (0x1400, 1, "<I", 0x80000000 | node.rpdo_cob, "RPDO1 COB-ID (off while mapping)"),
            (0x1600, 0, "<B", 0, "RPDO1 mapping count"),
            (0x1600, 1, "<I", _map(tg.index, tg.subindex, _INT[tg.type][1]), "RPDO1 mapping 1 (target current)"),
            (0x1600, 0, "<B", 1, "RPDO1 mapping count"),
            (0x1400, 2, "<B", 1, "RPDO1 transmission type (synchronous)"),
            (0x1400, 1, "<I", node.rpdo_cob, "RPDO1 COB-ID"),
            (0x1401, 1, "<I", 0x80000000 | node.cw_cob, "RPDO2 COB-ID (off while mapping)"),
            (0x1601, 0, "<B", 0, "RPDO2 mapping count"),
            (0x1601, 1, "<I", _map(0x6040, 0, 16), "RPDO2 mapping 1 (controlword)"),
            (0x1601, 0, "<B", 1, "RPDO2 mapping count"),
            (0x1401, 2, "<B", 255, "RPDO2 transmission type (event)"),
            (0x1401, 1, "<I", node.cw_cob, "RPDO2 COB-ID"),
            (0x1800, 1, "<I", 0x80000000 | node.tpdo_cob, "TPDO1 COB-ID (off while mapping)"),
            (0x1A00, 0, "<B", 0, "TPDO1 mapping count"),
            (0x1A00, 1, "<I", _map(0x6041, 0, 16), "TPDO1 mapping 1 (statusword)"),
            (0x1A00, 2, "<I", _map(ci.index, ci.subindex, _INT[ci.type][1]), "TPDO1 mapping 2 (current actual)"),
            (0x1A00, 3, "<I", _map(vo.index, vo.subindex, _INT[vo.type][1]), "TPDO1 mapping 3 (output voltage)"),
            (0x1A00, 0, "<B", 3, "TPDO1 mapping count"),
            (0x1800, 2, "<B", 1, "TPDO1 transmission type (every SYNC)"),
            (0x1800, 1, "<I", node.tpdo_cob, "TPDO1 COB-ID"),
            (0x6060, 0, "<b", o.mode_of_operation, "mode of operation"),
            (0x1006, 0, "<I", int(round(self.dt * 1e6)), "communication cycle period [us]"),
            (o.sync_timeout_index, 0, "<I", int(round(o.sync_timeout_s * 1e6)), "SYNC timeout [us]"),
            (0x1016, 1, "<I", (o.host_node_id << 16) | int(round(o.drive_heartbeat_consumer_s * 1e3)),
             "heartbeat consumer (host)"),
            (0x1017, 0, "<H", int(round(o.drive_heartbeat_period_s * 1e3)), "producer heartbeat time [ms]"),
            (0x6073, 0, "<H", permille, "max current [permille of rated]"),
        ]
        for index, sub, fmt, value, what in settings:
            self._sdo_write(node, index, sub, fmt, value, what)
        for index in (0x1402, 0x1403, 0x1801, 0x1802, 0x1803):   # other PDOs off, where they exist
            base = 0x200 if index < 0x1800 else 0x180                   # predefined COB-IDs
            try:
                sdo.download(index, 1, struct.pack("<I", 0x80000000 | (base + 0x100 * (index & 0xFF) + nid)))
            except SdoAbortedError as err:
                if err.code not in (0x06020000, 0x06090011):
                    raise DriverError(f"node {nid} ({node.channel}): cannot switch PDO 0x{index:04X} off: "
                                      f"{err}") from err
            except SdoCommunicationError as err:
                raise LinkLost(f"node {nid} ({node.channel}): SDO to 0x{index:04X}: {err}") from err
        final = {}
        for index, sub, fmt, value, what in settings:
            final[(index, sub)] = (fmt, value, what)
        final[(0x6061, 0)] = ("<b", o.mode_of_operation, "mode of operation display")
        for (index, sub), (fmt, value, what) in final.items():
            got = self._sdo_read(node, index, sub, fmt, what)
            if got != value:
                raise DriverError(f"node {nid} ({node.channel}): refusing drive: 0x{index:04X}:{sub:02X} "
                                  f"({what}) reads back {got}, wrote {value}")

    def _start(self, node: "_Node") -> None:
        node.operational.clear()
        node.remote.nmt.send_command(_NMT_START)
        limit = self.options.heartbeat_timeout_s + self.options.drive_heartbeat_period_s
        if not node.operational.wait(limit):
            raise LinkLost(f"node {node.node_id} ({node.channel}): no heartbeat saying OPERATIONAL "
                           f"within {limit:g} s of NMT start (last state: {_STATE_NAMES.get(node.nmt_state)})")

    def _sdo_read(self, node: "_Node", index: int, sub: int, fmt: str, what: str) -> int:
        try:
            data = node.remote.sdo.upload(index, sub)
        except SdoAbortedError as err:
            raise DriverError(f"node {node.node_id} ({node.channel}): SDO read 0x{index:04X}:{sub:02X} "
                              f"({what}) aborted: {err}") from err
        except SdoCommunicationError as err:
            raise LinkLost(f"node {node.node_id} ({node.channel}): SDO read 0x{index:04X}:{sub:02X} "
                           f"({what}): {err}") from err
        size = struct.calcsize(fmt)
        return int.from_bytes(bytes(data[:size]).ljust(size, b"\0"), "little", signed=fmt[1].islower())

    def _sdo_write(self, node: "_Node", index: int, sub: int, fmt: str, value: int, what: str) -> None:
        try:
            node.remote.sdo.download(index, sub, struct.pack(fmt, value))
        except SdoAbortedError as err:
            raise DriverError(f"node {node.node_id} ({node.channel}): SDO write 0x{index:04X}:{sub:02X} "
                              f"({what}) = {value} aborted: {err}") from err
        except SdoCommunicationError as err:
            raise LinkLost(f"node {node.node_id} ({node.channel}): SDO write 0x{index:04X}:{sub:02X} "
                           f"({what}): {err}") from err


def _map(index: int, subindex: int, bits: int) -> int:
    return (index << 16) | (subindex << 8) | bits


class _Node:
    """What the host knows of one drive, and the frames it sends it (reused every cycle)."""

    def __init__(self, channel: str, node_id: int, o: Can402Driver.Options):
        self.channel, self.node_id = channel, node_id
        self.label = f"node {node_id} ({channel})"
        self.tpdo_cob, self.rpdo_cob, self.cw_cob = 0x180 + node_id, 0x200 + node_id, 0x300 + node_id
        self.tpdo = struct.Struct("<H" + _INT[o.current_actual.type][0] + _INT[o.voltage_actual.type][0])
        self.scale_i, self.scale_v = o.current_actual.scale_a_per_count, o.voltage_actual.scale_v_per_count
        fmt, _, top = _INT[o.target_current.type]
        self.target_fmt, self.target_top = "<" + fmt, top
        self.target_msg = can.Message(arbitration_id=self.rpdo_cob, data=bytearray(struct.calcsize(fmt)),
                                      is_extended_id=False)
        self.cw_msg = can.Message(arbitration_id=self.cw_cob, data=bytearray(2), is_extended_id=False)
        self.max_missed = o.max_missed_tpdo
        self.hb_timeout_s = o.heartbeat_timeout_s
        self.remote: canopen.RemoteNode | None = None
        #: the emulated drive, when there is one: its plant is the validation encoder (as sim's is)
        self.emulated = None
        self.booted = threading.Event()
        self.operational = threading.Event()
        self.nmt_state: int | None = None
        self.last_heartbeat: float | None = None
        self.state = sm.NOT_READY
        self.voltage_v = math.nan
        self.current_a = math.nan
        self.outstanding = 0
        self.missed = 0
        self.late = 0
        self.bad_length = 0
        self.emcy_pending: list[tuple[int, int]] = []
        self.emcy_log: list[int] = []
        self.controlword = sm.CW_DISABLE_VOLTAGE
        self.controlword_tick = 0
        self.want_enabled = False
        self.was_enabled = False
        self.reset = False
        self.enable_by = 0
        self.fault_reported = False
        self.fault_at_open = False
        self.current_limit_a = math.nan
        self.at_limit = False                      # statusword bit 11 in the last TPDO
        self.limit_cycles = 0                      # ... in a row, while enabled

    # -- frames in -------------------------------------------------------------------------------
    def on_nmt_state(self, state: int, clock: float | None = None) -> None:
        """Heartbeat or boot-up (canopen's thread at start-up, the loop's poll afterwards).

        Only a heartbeat arms (and feeds) the loss check; a boot-up is not one.
        """
        self.nmt_state = state
        if state != 0:
            self.last_heartbeat = time.monotonic() if clock is None else clock
        if state == 0:
            self.booted.set()
        elif state == 5:
            self.operational.set()

    def on_emcy(self, entry) -> None:              # canopen's EmcyConsumer, at start-up
        self.emcy_log.append(entry.code)

    def on_emcy_frame(self, code: int, register: int) -> None:
        self.emcy_log.append(code)
        if code & 0xFF00:                          # 0x00xx is "error reset / no error"
            self.emcy_pending.append((code, register))

    def on_tpdo(self, drv: Can402Driver, data: bytearray, late: bool = False) -> int:
        """``late``: taken before this cycle's SYNC went out, so it answers an older one."""
        if len(data) != self.tpdo.size:
            self.bad_length += 1
            return 0
        word, i_code, v_code = self.tpdo.unpack(data)
        if self.outstanding <= 0:
            self.outstanding = 0                   # an extra TPDO: nothing to match, keep the count sane
            return 0
        self.outstanding -= 1
        if self.outstanding or late:
            self.late += 1                         # it answers an older SYNC: late
            drv.counters["late_tpdo"] += 1
            return 0
        self.state = sm.state_of(word)
        self.at_limit = bool(word & sm.SW_INTERNAL_LIMIT)
        self.current_a = i_code * self.scale_i
        self.voltage_v = v_code * self.scale_v
        self.missed = 0
        return 1

    def set_target(self, counts: int) -> None:
        top = self.target_top
        counts = top if counts > top else (-top if counts < -top else counts)
        struct.pack_into(self.target_fmt, self.target_msg.data, 0, counts)

    def settled(self) -> bool:
        if self.want_enabled:
            return self.state == sm.OPERATION_ENABLED
        return self.state in (sm.SWITCH_ON_DISABLED, sm.FAULT) and not self.reset

    # -- the per-cycle verdict -------------------------------------------------------------------
    def check(self, drv: Can402Driver, now: float) -> None:
        label = self.label
        if self.outstanding > 0:
            self.missed += 1
            if self.missed > self.max_missed:
                late = f", {self.late} arrived late" if self.late else ""
                drv._problem(DaqTimeout, f"{label}: no TPDO for {self.missed} SYNCs in a row "
                                         f"(limit {self.max_missed}{late})")
        if self.bad_length:
            drv._problem(FrameError, f"{label}: TPDO of wrong length ({self.bad_length}x; "
                                     f"expected {self.tpdo.size} bytes - PDO mapping changed?)")
            self.bad_length = 0
        emcy_now = bool(self.emcy_pending)
        for code, register in self.emcy_pending:
            what = _EMCY_TEXT.get(code, canopen.emcy.EmcyError(code, register, b"", 0).get_desc().lower())
            if code == EMCY_UNDERVOLTAGE:
                drv._problem(SupplyLost, f"{label}: EMCY 0x{code:04X} ({what}), error register 0x{register:02X}",
                             channel=self.channel)
            else:
                drv._problem(DriverError, f"{label}: EMCY 0x{code:04X} ({what}), error register 0x{register:02X}")
        self.emcy_pending.clear()
        state = self.state
        if self.at_limit and state == sm.OPERATION_ENABLED:
            self.limit_cycles += 1
            if self.limit_cycles == drv._limit_cycles:   # once per episode
                drv._problem(AmplifierLimit, f"{label}: statusword bit 11 (internal limit active) for "
                                             f"{self.limit_cycles} cycles: the drive's current loop is at a "
                                             f"limit (its {self.current_limit_a:g} A, or its supply), not at "
                                             "the command", channel=self.channel)
        else:
            self.limit_cycles = 0
        if state in (sm.FAULT, sm.FAULT_REACTION):
            if not self.fault_reported:
                if not emcy_now:
                    drv._problem(DriverError, f"{label}: drive in {state}")
                self.fault_reported = True
        else:
            self.fault_reported = False            # out of FAULT (reset): a new fault is news again
            self.reset = False
        if self.want_enabled:
            if state == sm.OPERATION_ENABLED:
                self.was_enabled = True
            elif self.was_enabled and state not in (sm.FAULT, sm.FAULT_REACTION):
                drv._problem(DriverError, f"{label}: drive left OPERATION ENABLED by itself (now {state})")
                self.was_enabled = False
            elif not self.was_enabled and drv.tick > self.enable_by:
                drv._problem(DriverError, f"{label}: not enabled within {drv.options.enable_timeout_s:g} s "
                                          f"(still {state})")
                self.enable_by = drv.tick + drv._enable_cycles
        if self.last_heartbeat is not None:
            age = now - self.last_heartbeat
            if age > self.hb_timeout_s:
                drv._problem(LinkLost, f"{label}: heartbeat lost (none for {age * 1e3:.1f} ms, "
                                       f"limit {self.hb_timeout_s * 1e3:g} ms)")
                self.last_heartbeat = None         # re-armed by the next heartbeat
            elif self.nmt_state not in (5, None):
                drv._problem(LinkLost, f"{label}: NMT state {_STATE_NAMES.get(self.nmt_state, self.nmt_state)} "
                                       "(rebooted or stopped)")
                self.nmt_state = None
