"""Emulated CiA 402 voice-coil current amplifiers, on the same python-can bus as the host.

Each :class:`EmulatedDrive` is a canopen ``LocalNode`` serving the object
dictionary of ``can402_drive.eds`` (its datasheet) over SDO, with the
``sim`` plant (:class:`~vcmd.hal.plant.AxisPlant`: stage, coil and the
drive's own current loop) behind it and 16-bit converters with noise and
offsets like :mod:`vcmd.hal.sim`. canopen gives us the SDO server and the
NMT slave; what a drive does on top - its PDO engine, the CiA 402 state
machine, its watchdogs and heartbeat - is here, because canopen's
``LocalNode`` does not transmit PDOs on SYNC, and its heartbeat thread can
outlive the bus it sends on.

Time. The plant advances exactly one control period per SYNC, so on the
``virtual`` bus drive and host run in lockstep: ``vcmd run`` can go as fast
as the machine allows and is repeatable. Watchdogs are the exception: a
drive must notice a host that stopped, and a host that stopped sends no
SYNC, so the SYNC timeout, the heartbeat consumer and the heartbeat
producer run on the wall clock, in the rack's service thread (the drive's
own firmware timer - not the host's, which sends nothing on timers).

Cycle, as a drive in a cyclic synchronous mode does it, at each SYNC:

1. advance the plant one period with the current target that was active;
2. sample current and voltage (the TPDO of this SYNC);
3. latch the synchronous RPDO received since the last SYNC (the new target).

So a target computed from the samples of SYNC n drives the coil from
SYNC n+1: one period of transport delay, which the loop has on a real bus
too. The controlword travels in an event-driven RPDO and acts on receipt,
so "disable voltage" takes the bridge off at once, not at the next SYNC.

Fault injection (methods of :class:`EmulatedDrive`), and how far the
``virtual`` bus lets each be real:

* :meth:`~EmulatedDrive.inject_emcy`: FAULT state plus an EMCY frame;
* :meth:`~EmulatedDrive.inject_fault`: FAULT state only (a drive that sends no EMCY);
* :meth:`~EmulatedDrive.stop_answering`: no PDO, SDO or heartbeat any more;
  its own SYNC watchdog still stops the coil;
* :meth:`~EmulatedDrive.stop_heartbeat`: PDOs go on, heartbeats stop;
* :meth:`~EmulatedDrive.delay_tpdo`: every TPDO leaves late by a wall-clock delay;
* :meth:`~EmulatedDrive.bus_off`: the virtual bus has no error counters,
  so a bus-off is simulated as what a SocketCAN host receives: an error
  frame with ``CAN_ERR_BUSOFF``, after which this drive is silent;
* :meth:`~EmulatedDrive.error_frame`: one protocol-violation error frame;
* :meth:`~EmulatedDrive.misreport`: an object reads back other than written.

A failed send on the host's side cannot be produced from here; tests make
the host bus's ``send`` raise ``can.CanOperationError``, which is what
SocketCAN raises when the host controller is bus-off.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from pathlib import Path
from typing import Callable, Mapping, Sequence

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError

from .. import can402_states as sm
# the drives' options are the host driver's (its emulation: section) and the wire's constants
# are can402_states', which both ends share: the emulator depends on the driver, never the
# other way round (docs/architecture.md)
from ..can402 import ConverterOptions, DriveFaultOptions, EmulationOptions  # noqa: F401
from ..can402_states import (CAN_ERR_BUSOFF, CAN_ERR_PROT, EMCY_COMMUNICATION, EMCY_HEARTBEAT,  # noqa: F401
                            EMCY_OVERCURRENT, EMCY_PDO_LENGTH, EMCY_RESET)
from ..plant import AxisPlant, PlantParams
from .emulator_process import add_scheduling_arguments, event_emitter, run_like_firmware

EDS_PATH = Path(__file__).with_name("can402_drive.eds")
#: the drive's converters (see the EDS): 16-bit codes over +-full scale
CURRENT_FULL_SCALE_A = 2.5
VOLTAGE_FULL_SCALE_V = 20.0
CODES = 32768
#: the manufacturer mode 'cyclic synchronous current' (0x6060)
MODE_CYCLIC_CURRENT = -1

_NMT_CODE = {name: code for code, name in canopen.nmt.NMT_STATES.items()}
_STRUCT = {canopen.objectdictionary.UNSIGNED8: "B", canopen.objectdictionary.UNSIGNED16: "H",
           canopen.objectdictionary.UNSIGNED32: "I", canopen.objectdictionary.INTEGER8: "b",
           canopen.objectdictionary.INTEGER16: "h", canopen.objectdictionary.INTEGER32: "i"}


class EmulatedDrive:
    """One CiA 402 current amplifier with its axis behind it. Thread-safe: one lock."""

    def __init__(self, node_id: int, params: PlantParams, dt: float, converters: ConverterOptions,
                 seed: int, clock: Callable[[], float] = time.monotonic):
        self.node_id = node_id
        self.dt = dt
        self.clock = clock
        self.node = canopen.LocalNode(node_id, canopen.import_od(str(EDS_PATH), node_id))
        self.plant = AxisPlant(params, dt)
        self.conv = converters
        self.rng = np.random.default_rng(seed)
        self.lock = threading.RLock()
        self.network: canopen.Network | None = None
        self.state = sm.SWITCH_ON_DISABLED
        self.controlword = 0
        self.target_a = 0.0
        self.error_code = 0
        self.error_register = 0
        self.current_code = 0
        self.voltage_code = 0
        #: the true position at the latest SYNC: the emulator's validation encoder (not on the bus)
        self.sampled_position_m = math.nan
        self.synced = False
        self.syncs = 0
        self.last_sync: float | None = None
        self.last_host_heartbeat: float | None = None
        self.silent = False
        self.tpdo_delay_s = 0.0
        self.delayed: list[tuple[float, int, bytes]] = []
        self.faults: list[str] = []
        self.at_limit = False        # the current target is past 0x6073: statusword bit 11
        self._misreport: dict[tuple[int, int], int] = {}
        self._rpdo: dict[int, tuple[struct.Struct, list[tuple[int, int]], bool]] = {}
        self._sync_rx: list[tuple[int, bytes]] = []
        self._tpdo: list[tuple[int, struct.Struct, list[tuple[int, int]]]] = []
        self._host_hb_cob: int | None = None
        #: (SYNC number, fault) still to inject, soonest last (see DriveFaultOptions)
        self.scheduled: list[tuple[int, DriveFaultOptions]] = []
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        # The heartbeat producer is the drive's own timer (service(), joined on stop), not
        # canopen's send_periodic thread, which outlives a closed bus: canopen's NMT slave only
        # tells us the period it was given.
        self.heartbeat_period_s = 0.0
        self.heartbeat_on = True
        self._next_heartbeat = 0.0
        self.node.nmt.start_heartbeat = self._heartbeat_period
        self.node.nmt.stop_heartbeat = lambda: self._heartbeat_period(0)

    # -- wiring ------------------------------------------------------------------------------
    def attach(self, network: canopen.Network) -> None:
        self.network = network
        network[self.node_id] = self.node          # canopen: SDO server and NMT slave
        network.subscribe(0x000, self._on_nmt)
        network.subscribe(0x080, self._on_sync)

    def boot(self) -> None:
        """Power-on: boot-up message, then pre-operational with the configured heartbeat."""
        with self.lock:
            self._reset_communication()

    # -- object dictionary -------------------------------------------------------------------
    def _on_read(self, index: int, subindex: int, od) -> int | None:
        forced = self._misreport.get((index, subindex))
        if forced is not None:
            return forced
        if index == 0x6041:
            return sm.STATUSWORD[self.state] | (sm.SW_INTERNAL_LIMIT if self.at_limit else 0)
        if index == 0x2100:
            return self.current_code
        if index == 0x2101:
            return self.voltage_code
        if index == 0x6061:
            return self._stored(0x6060, 0)
        if index == 0x603F:
            return self.error_code
        if index == 0x1001:
            return self.error_register
        if index == 0x6040:
            return self.controlword
        return None

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        value = od.decode_raw(data)
        if index == 0x6060 and value not in (0, MODE_CYCLIC_CURRENT):
            raise SdoAbortedError(0x06090030)      # value range exceeded
        if index == 0x6040:
            self._controlword(value)
        elif index == 0x1016 and subindex == 1:
            host = (value >> 16) & 0x7F
            self._watch_host(host if value & 0xFFFF else None)

    def _stored(self, index: int, subindex: int) -> int:
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[subindex]
        try:
            return obj.decode_raw(self.node.data_store[index][subindex])
        except KeyError:
            return obj.default if obj.default is not None else 0

    def misreport(self, index: int, subindex: int, value: int) -> None:
        """From now on ``index:subindex`` reads back ``value`` whatever was written."""
        self._misreport[(index, subindex)] = value

    # -- NMT ---------------------------------------------------------------------------------
    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        command, node = data[0], data[1]
        if node not in (0, self.node_id):
            return
        with self.lock:
            if self.silent:
                return
            if command in (0x81, 0x82):            # reset node / reset communication
                self._reset_communication()
            elif command == 0x01:                  # start: PDOs as mapped now
                self._configure_pdos()
            elif command in (0x02, 0x80):          # stop / pre-operational: no PDOs, bridge off
                self._tpdo, self._rpdo = [], {}
                self._set_state(sm.SWITCH_ON_DISABLED if self.state not in (sm.FAULT,) else self.state)

    def _reset_communication(self) -> None:
        for index in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
            del self.node.data_store[index]
        self._tpdo, self._rpdo, self._sync_rx = [], {}, []
        self.synced = False
        self.last_sync = None
        self._watch_host(None)
        self.node.nmt.stop_heartbeat()
        self.node.nmt.state = "INITIALISING"       # canopen sends the boot-up message
        self.node.nmt.state = "PRE-OPERATIONAL"    # ... and starts the heartbeat of 0x1017

    def _watch_host(self, host: int | None) -> None:
        cob = None if host is None else 0x700 + host
        if self._host_hb_cob is not None and self.network is not None:
            self.network.unsubscribe(self._host_hb_cob, self._on_host_heartbeat)
        self._host_hb_cob = cob
        self.last_host_heartbeat = None
        if cob is not None and self.network is not None:
            self.network.subscribe(cob, self._on_host_heartbeat)

    def _heartbeat_period(self, period_ms: int) -> None:
        self.heartbeat_period_s = period_ms * 1e-3
        self._next_heartbeat = 0.0

    def _on_host_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        self.last_host_heartbeat = self.clock()

    # -- PDO engine --------------------------------------------------------------------------
    def _mapping(self, map_index: int) -> tuple[struct.Struct, list[tuple[int, int]]]:
        fmt, objs = "<", []
        for sub in range(1, self._stored(map_index, 0) + 1):
            entry = self._stored(map_index, sub)
            index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            obj = self.node.object_dictionary[index]
            if not isinstance(obj, canopen.objectdictionary.ODVariable):
                obj = obj[subindex]
            fmt += _STRUCT[obj.data_type]
            objs.append((index, subindex))
            if len(obj) != bits:
                raise SdoAbortedError(0x06040043)  # general parameter incompatibility
        return struct.Struct(fmt), objs

    def _configure_pdos(self) -> None:
        for cob, _ in list(self._rpdo.items()):
            self.network.unsubscribe(cob, self._on_rpdo)
        self._rpdo, self._tpdo = {}, []
        for k in range(2):
            cob = self._stored(0x1400 + k, 1)
            if cob & 0x80000000:
                continue
            layout, objs = self._mapping(0x1600 + k)
            synchronous = self._stored(0x1400 + k, 2) <= 240
            self._rpdo[cob & 0x7FF] = (layout, objs, synchronous)
            self.network.subscribe(cob & 0x7FF, self._on_rpdo)
        cob = self._stored(0x1800, 1)
        if not cob & 0x80000000:
            layout, objs = self._mapping(0x1A00)
            self._tpdo.append((cob & 0x7FF, layout, objs))

    def _on_rpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self.lock:
            if self.silent or can_id not in self._rpdo:
                return
            layout, objs, synchronous = self._rpdo[can_id]
            if len(data) != layout.size:
                self._emcy(EMCY_PDO_LENGTH, 0x11)
                return
            if synchronous:
                self._sync_rx.append((can_id, bytes(data)))
            else:
                self._apply(objs, layout.unpack(data))

    def _apply(self, objs: Sequence[tuple[int, int]], values: Sequence[int]) -> None:
        for (index, subindex), value in zip(objs, values):
            if index == 0x6040:
                self._controlword(value)
            elif index == 0x2102:
                self.target_a = value * 1e-6
            else:
                obj = self.node.object_dictionary[index]
                if not isinstance(obj, canopen.objectdictionary.ODVariable):
                    obj = obj[subindex]
                self.node.data_store.setdefault(index, {})[subindex] = obj.encode_raw(value)

    def _value(self, index: int, subindex: int) -> int:
        got = self._on_read(index, subindex, None)
        return got if got is not None else self._stored(index, subindex)

    # -- the cycle ---------------------------------------------------------------------------
    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self.lock:
            if self.silent or self.node.nmt.state != "OPERATIONAL":
                return
            self.last_sync = self.clock()
            self.syncs += 1
            while self.scheduled and self.scheduled[-1][0] <= self.syncs:
                self._inject(self.scheduled.pop()[1])
                if self.silent:
                    return
            plant = self.plant
            if self.synced:
                plant.step(self._coil_command(), 0.0)
                # statusword bit 11: the target past 0x6073, or the output at the supply (the
                # current loop cannot follow), as a drive's current and voltage limiters say
                self.at_limit = self.at_limit or abs(plant.v) >= plant.p.supply_v
            self.synced = True
            conv = self.conv
            v = plant.v + conv.voltage_offset_v + conv.voltage_noise_v * self.rng.standard_normal()
            i = plant.s[2] + conv.current_offset_a + conv.current_noise_a * self.rng.standard_normal()
            self.sampled_position_m = plant.s[0]
            self.voltage_code = _code(v, VOLTAGE_FULL_SCALE_V)
            self.current_code = _code(i, CURRENT_FULL_SCALE_A)
            frames = [(cob, layout.pack(*(self._value(ix, sub) for ix, sub in objs)))
                      for cob, layout, objs in self._tpdo]
            for cob, payload in self._sync_rx:
                layout, objs, _ = self._rpdo[cob]
                self._apply(objs, layout.unpack(payload))
            self._sync_rx.clear()
            if self.tpdo_delay_s > 0.0:
                due = self.last_sync + self.tpdo_delay_s
                self.delayed.extend((due, cob, payload) for cob, payload in frames)
                return
        for cob, payload in frames:
            self.network.send_message(cob, payload)

    def _coil_command(self) -> float:
        if self.state != sm.OPERATION_ENABLED:
            self.at_limit = False
            return 0.0
        limit = self._stored(0x6073, 0) * self._stored(0x6075, 0) * 1e-6     # permille of mA -> A
        t = self.target_a
        self.at_limit = abs(t) > limit + 1e-6          # (and the output's rail: _on_sync)
        return limit if t > limit else (-limit if t < -limit else t)

    def _controlword(self, word: int) -> None:
        new = sm.drive_transition(self.state, word, self.controlword)
        if self.state == sm.FAULT and new != sm.FAULT:
            self.error_code, self.error_register = 0, 0
            self._emcy(EMCY_RESET, 0)
        self.controlword = word
        self._set_state(new)

    def _set_state(self, state: str) -> None:
        self.state = state
        if state != sm.OPERATION_ENABLED:
            self.target_a = 0.0

    # -- watchdogs and faults (the drive's own timer; called by the rack's service thread) -----
    def service(self, now: float) -> None:
        with self.lock:
            if self.node.nmt.state == "OPERATIONAL" or self.silent:
                timeout_s = self._stored(0x2110, 0) * 1e-6
                if timeout_s > 0 and self.last_sync is not None and now - self.last_sync > timeout_s:
                    self.last_sync = None              # re-armed by the next SYNC
                    self._fault(EMCY_COMMUNICATION, 0x11, f"SYNC timeout ({timeout_s * 1e3:g} ms)")
            consumer = self._stored(0x1016, 1)
            limit_s = (consumer & 0xFFFF) * 1e-3
            if limit_s > 0 and self.last_host_heartbeat is not None and now - self.last_host_heartbeat > limit_s:
                self.last_host_heartbeat = None        # re-armed by the next heartbeat
                self._fault(EMCY_HEARTBEAT, 0x11, f"host heartbeat lost ({limit_s * 1e3:g} ms)")
            due = [d for d in self.delayed if d[0] <= now]
            if due:
                self.delayed = [d for d in self.delayed if d[0] > now]
            if self.heartbeat_period_s > 0 and self.heartbeat_on and now >= self._next_heartbeat:
                self._next_heartbeat = now + self.heartbeat_period_s
                due.append((now, 0x700 + self.node_id, bytes((_NMT_CODE[self.node.nmt.state],))))
        for _, cob, payload in due:
            if not self.silent:
                self.network.send_message(cob, payload)

    def _fault(self, code: int, register: int, why: str, emcy: bool = True) -> None:
        self.faults.append(why)
        self.error_code, self.error_register = code, register | 0x01
        self._set_state(sm.FAULT)
        if emcy:
            self._emcy(code, self.error_register)

    def _emcy(self, code: int, register: int) -> None:
        if not self.silent and self.network is not None:
            try:
                self.node.emcy.send(code, register)
            except can.CanError:
                pass                                   # a drive that cannot send keeps its fault

    # -- fault injection ---------------------------------------------------------------------
    def schedule(self, faults: Sequence[DriveFaultOptions]) -> None:
        """Inject each fault at the SYNC of its ``at_s`` (the first SYNC is number 1, tick 0)."""
        self.scheduled = sorted(((int(round(f.at_s / self.dt)) + 1, f) for f in faults),
                                key=lambda item: -item[0])

    def _inject(self, fault: DriveFaultOptions) -> None:
        if fault.kind == "emcy":
            self.inject_emcy(fault.code)
        elif fault.kind == "drive_fault":
            self.inject_fault(fault.code)
        elif fault.kind == "silent":
            self.stop_answering()
        elif fault.kind == "bus_off":
            self.bus_off()
        else:
            self.error_frame()

    def inject_emcy(self, code: int = EMCY_OVERCURRENT, register: int = 0x02) -> None:
        """A fault the drive reports: FAULT state and an EMCY frame (default: overcurrent)."""
        with self.lock:
            self._fault(code, register, f"injected EMCY 0x{code:04X}")

    def inject_fault(self, code: int = 0x5000) -> None:
        """FAULT state without an EMCY, seen only in the statusword."""
        with self.lock:
            self._fault(code, 0x01, f"injected fault 0x{code:04X}", emcy=False)

    def stop_answering(self) -> None:
        """The drive goes deaf and dumb on the bus; its watchdog still works."""
        with self.lock:
            self.silent = True
            self.heartbeat_on = False
            if self.network is not None:
                self.network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)

    def stop_heartbeat(self) -> None:
        with self.lock:
            self.heartbeat_on = False

    def delay_tpdo(self, seconds: float) -> None:
        """Send every TPDO ``seconds`` late (wall clock), as an overloaded drive would."""
        with self.lock:
            self.tpdo_delay_s = seconds

    def error_frame(self, error_class: int = CAN_ERR_PROT) -> None:
        self.network.bus.send(can.Message(arbitration_id=error_class, is_error_frame=True,
                                          is_extended_id=False, data=bytes(8)))

    def bus_off(self) -> None:
        """Simulated bus-off: the error frame a SocketCAN host gets, then silence."""
        self.error_frame(CAN_ERR_BUSOFF)
        self.stop_answering()

    @property
    def coil_current_a(self) -> float:
        return self.plant.s[2]

    @property
    def coil_command_a(self) -> float:
        with self.lock:
            return self._coil_command()


def _code(value: float, full_scale: float) -> int:
    code = round(value * CODES / full_scale)
    return CODES - 1 if code > CODES - 1 else (-CODES if code < -CODES else code)


class DriveRack:
    """The emulated drives of one bus: their own bus connection, notifier and firmware timer."""

    SERVICE_PERIOD_S = 0.0005

    def __init__(self, drives: Sequence[EmulatedDrive], *, interface: str, channel: str,
                 bitrate: int | None = None):
        self.drives = list(drives)
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self.network: canopen.Network | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def build(cls, nodes: Mapping[str, int], emulation: EmulationOptions, dt: float, *,
              interface: str, channel: str, bitrate: int | None = None) -> "DriveRack":
        drives = []
        for ch, node_id in nodes.items():
            drive = EmulatedDrive(node_id, emulation.plant_params(ch), dt, emulation.converters,
                                  emulation.seed + node_id)
            drive.schedule([f for f in emulation.faults if f.channel == ch])
            drives.append(drive)
        return cls(drives, interface=interface, channel=channel, bitrate=bitrate)

    def by_node(self, node_id: int) -> EmulatedDrive:
        return next(d for d in self.drives if d.node_id == node_id)

    def start(self) -> None:
        kwargs = {"bitrate": self.bitrate} if self.bitrate and self.interface != "virtual" else {}
        bus = can.Bus(interface=self.interface, channel=self.channel, **kwargs)
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.02           # stop() waits at most this long for the thread
        for drive in self.drives:
            drive.attach(self.network)
        self.network.connect()
        self._stop.clear()
        self._thread = threading.Thread(target=self._service, name="can402-drives", daemon=True)
        self._thread.start()
        for drive in self.drives:
            drive.boot()

    def _service(self) -> None:
        while not self._stop.wait(self.SERVICE_PERIOD_S):
            now = time.monotonic()
            for drive in self.drives:
                try:
                    drive.service(now)
                except can.CanError:
                    pass                               # the bus is going away; the next start is clean

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if self.network is not None:
            self.network.disconnect()
            self.network = None


# -- the drives as a process of their own (python -m vcmd.hal.emulators.can402_drive) -----------
def watch(rack: DriveRack, emit, stop: threading.Event, period_s: float = 0.0005) -> None:
    """Report what reaches each coil: enabled, and the moment its command goes back to zero (and why).

    The coil command is what the drive's bridge is told (zero unless OPERATION ENABLED), so
    a test can see a drive stop its coil by itself when the host is gone.
    """
    driving = {d.node_id: False for d in rack.drives}
    faults_before = {d.node_id: 0 for d in rack.drives}     # the drive's faults when its coil was driven
    last_sync = {d.node_id: None for d in rack.drives}      # kept here: a SYNC timeout clears the drive's
    while not stop.wait(period_s):
        for d in rack.drives:
            with d.lock:
                command, state, faults = d.coil_command_a, d.state, list(d.faults)
                if d.last_sync is not None:
                    last_sync[d.node_id] = d.last_sync
            if command != 0.0 and not driving[d.node_id]:
                driving[d.node_id] = True
                faults_before[d.node_id] = len(faults)
                emit("coil_driven", node_id=d.node_id, state=state)
            elif command == 0.0 and driving[d.node_id]:
                driving[d.node_id] = False
                new = faults[faults_before[d.node_id]:]
                synced = last_sync[d.node_id]
                emit("coil_zero", node_id=d.node_id, state=state,
                     reason="; ".join(new) if new else "target zero or disabled by the host",
                     since_last_sync_s=None if synced is None else time.monotonic() - synced)


def _parser():
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m vcmd.hal.emulators.can402_drive",
        description="Emulated CiA 402 current amplifiers (canopen LocalNodes with the sim plant) on a CAN bus "
                    "other processes can reach, e.g. python-can's udp_multicast: the drives of a vcmd "
                    "config's can402 device, outliving the host. Events are JSON lines on stdout.")
    p.add_argument("--config", required=True, metavar="CONFIG", help="a vcmd config with a can402 device")
    p.add_argument("--device", metavar="NAME", help="which can402 device (default: the only one)")
    add_scheduling_arguments(p, "a drive")
    return p


def main(argv: list[str] | None = None) -> int:
    import signal
    import sys

    from vcmd.config import load
    from vcmd.errors import VcmdError

    args = _parser().parse_args(argv)
    try:
        cfg = load(args.config)
    except (VcmdError, OSError) as err:
        raise SystemExit(f"can402_drive: {err}") from None
    devices = {name: d for name, d in cfg.devices.items() if d.driver == "can402"}
    if args.device:
        devices = {n: d for n, d in devices.items() if n == args.device}
    if len(devices) != 1:
        raise SystemExit(f"can402_drive: {args.config} needs exactly one can402 device "
                         f"{'named ' + args.device if args.device else '(or give --device)'}")
    (name, dev), = devices.items()
    o = dev.options
    if o.interface == "virtual":
        raise SystemExit("can402_drive: a virtual bus lives inside one process; give the device an "
                         "inter-process interface (udp_multicast, socketcan)")
    if o.emulate:
        raise SystemExit(f"can402_drive: {args.config} has emulate: true, so vcmd would start drives of its "
                         "own with the same node ids on the bus; set emulate: false to use these")
    rack = DriveRack.build(dict(o.nodes), o.emulation, cfg.dt, interface=o.interface, channel=o.channel,
                           bitrate=o.bitrate)
    emit = event_emitter(sys.stdout)
    stopping = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    signal.signal(signal.SIGINT, lambda *_: stopping.set())
    run_like_firmware("can402_drive", args, emit)      # before the rack's threads, which inherit it
    try:
        rack.start()
    except (can.CanError, OSError, ValueError, ImportError) as err:
        raise SystemExit(f"can402_drive: cannot open CAN bus {o.interface}:{o.channel}: {err}") from None
    emit("ready", device=name, interface=o.interface, channel=o.channel, nodes=dict(o.nodes),
         sync_timeout_s=o.sync_timeout_s, heartbeat_consumer_s=o.drive_heartbeat_consumer_s)
    try:
        watch(rack, emit, stopping)
    finally:
        rack.stop()
        emit("exit", syncs={d.node_id: d.syncs for d in rack.drives}, faults={d.node_id: d.faults for d in rack.drives})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
