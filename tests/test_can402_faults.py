"""Every fault of the can402 driver, against emulated CiA 402 drives on python-can's virtual bus.

Each test: the axes are enabled and tracking (current in both coils), a
fault is injected, and it must be detected within 3 cycles, latched naming
the node and the cause, and leave every target at zero and every drive
disabled. Faults that live on the wall clock (heartbeats, the drives'
watchdogs) are measured from the moment they became due.
"""

from __future__ import annotations

import time

import can
import pytest

from vcmd.hal import can402_states as sm

from .can402_rig import Rig


def assert_safe(rig: Rig) -> None:
    """Targets zero, coils commanded zero, no drive left enabled, no axis enabled."""
    for ch in ("x", "y"):
        drive = rig.drive(ch)
        assert drive.target_a == 0.0, ch
        assert drive.coil_command_a == 0.0, ch
        assert drive.state != sm.OPERATION_ENABLED, ch
        assert not rig.node(ch).want_enabled
    assert all(not a.enabled and a.u == 0.0 for a in rig.ctl.axes)


def first(rig: Rig):
    return rig.ctl.faults[0]


def wait_for_own_watchdog(drive, limit_s: float = 2.0) -> None:
    """A drive the host cannot reach any more must stop its coil itself (wall clock: real time)."""
    deadline = time.monotonic() + limit_s
    while drive.state != sm.FAULT and time.monotonic() < deadline:
        time.sleep(0.005)
    assert drive.state == sm.FAULT and drive.coil_command_a == 0.0
    assert "SYNC timeout" in drive.faults[0]            # first: the host heartbeat consumer may follow


def test_emcy_is_latched_with_node_and_code():
    with Rig() as rig:
        rig.start()
        assert abs(rig.drive("x").coil_current_a) > 1e-3          # the fault hits a live coil
        rig.drive("x").inject_emcy(0x2310)
        latency = rig.ticks_to_fault()
        assert latency <= 3
        fault = first(rig)
        assert fault.axis == "x" and fault.cause == "driver error"
        assert "node 5 (x)" in fault.detail and "EMCY 0x2310" in fault.detail and "overcurrent" in fault.detail
        rig.run(5)
        assert_safe(rig)
        assert rig.drive("x").state == sm.FAULT
        assert rig.drive("y").state == sm.SWITCH_ON_DISABLED


def test_fault_state_without_emcy():
    with Rig() as rig:
        rig.start()
        rig.drive("y").inject_fault()
        assert rig.ticks_to_fault() <= 3
        fault = first(rig)
        assert "node 6 (y): drive in FAULT" in fault.detail          # every axis of the bus trips; the detail names the node
        rig.run(5)
        assert_safe(rig)


def test_drive_that_stops_answering():
    with Rig() as rig:
        rig.start()
        rig.drive("x").stop_answering()
        latency = rig.ticks_to_fault()
        # within the budget: max_missed_tpdo + 1 SYNCs; one sooner when a TPDO from before the
        # drive went quiet had already come late on a loaded machine (counted as missed too)
        assert 1 <= latency <= rig.drv.options.max_missed_tpdo + 1 <= 3
        fault = first(rig)
        assert fault.cause == "daq timeout" and "node 5 (x): no TPDO for" in fault.detail
        rig.run(3)
        wait_for_own_watchdog(rig.drive("x"))           # deaf to the disable: its watchdog stops it
        assert_safe(rig)


def test_late_tpdo():
    with Rig() as rig:
        rig.start()
        rig.drive("y").delay_tpdo(rig.drv.options.tpdo_timeout_s * 1.5)
        assert rig.ticks_to_fault() <= 3
        fault = first(rig)
        assert fault.cause == "daq timeout" and "node 6 (y)" in fault.detail and "arrived late" in fault.detail
        rig.drive("y").delay_tpdo(0.0)
        rig.run(3)
        assert_safe(rig)


def test_lost_heartbeat_is_caught_the_cycle_it_is_overdue():
    """About real time: the heartbeat is on the wall clock, so ticks run until it is overdue."""
    with Rig() as rig:
        rig.start(50)
        node = rig.node("x")
        rig.drive("x").stop_heartbeat()
        limit = rig.drv.options.heartbeat_timeout_s
        starts, last_seen = [], None
        for _ in range(20000):
            last_seen = node.last_heartbeat or last_seen
            starts.append(time.monotonic())
            rig.ctl.tick()
            if rig.ctl.faults:
                break
        due = last_seen + limit
        # cycles from the one during which it became overdue to the one that latched it
        latency = 1 + sum(1 for t in starts if t > due)
        assert latency <= 3
        fault = first(rig)
        assert fault.cause == "link lost" and "node 5 (x): heartbeat lost" in fault.detail
        rig.run(3)
        assert_safe(rig)


def test_bus_off():
    with Rig() as rig:
        rig.start()
        rig.drive("y").bus_off()
        assert rig.ticks_to_fault() <= 3
        fault = first(rig)
        assert fault.cause == "link lost" and "bus-off" in fault.detail
        rig.run(3)
        wait_for_own_watchdog(rig.drive("y"))           # silent after its bus-off
        assert_safe(rig)


def test_error_frame():
    with Rig() as rig:
        rig.start()
        rig.drive("x").error_frame()
        assert rig.ticks_to_fault() <= 3
        fault = first(rig)
        assert fault.cause == "frame error" and "error frame" in fault.detail
        rig.run(3)
        assert_safe(rig)


def test_failed_send_and_the_drives_own_watchdog(monkeypatch):
    """The host cannot send (its controller is bus-off): caught at once, and the drives stop the coils.

    About real time: the drives' SYNC watchdog runs on the wall clock.
    """
    with Rig() as rig:
        rig.start()

        def refuse(msg, timeout=None):
            raise can.CanOperationError("Transmit buffer full")

        monkeypatch.setattr(rig.drv._bus, "send", refuse)
        assert rig.ticks_to_fault() <= 3
        fault = first(rig)
        assert fault.cause == "link lost" and "send of SYNC failed" in fault.detail
        rig.drv.disable()                               # never raises, even with nothing getting out
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and any(rig.drive(c).state != sm.FAULT for c in ("x", "y")):
            time.sleep(0.005)
        for ch in ("x", "y"):
            assert rig.drive(ch).state == sm.FAULT and rig.drive(ch).coil_command_a == 0.0
            assert "SYNC timeout" in rig.drive(ch).faults[0]
        monkeypatch.undo()


def test_hung_loop_stops_the_coils_and_is_reported():
    """No SYNC, no heartbeat from a stalled loop: the drives fault on their own (about real time)."""
    with Rig() as rig:
        rig.start()
        assert all(abs(rig.drive(c).coil_command_a) > 0 for c in ("x", "y"))
        time.sleep(rig.drv.options.sync_timeout_s * 3)   # the loop "hangs"
        for ch in ("x", "y"):
            assert rig.drive(ch).state == sm.FAULT and rig.drive(ch).coil_command_a == 0.0
        assert rig.ticks_to_fault() == 1
        assert "EMCY 0x8100" in first(rig).detail
        rig.run(3)
        assert_safe(rig)


def test_drive_faults_without_host_heartbeat():
    """SYNC goes on but the host heartbeat stops: the drive's heartbeat consumer trips."""
    with Rig() as rig:
        rig.start(50)
        rig.drv._next_heartbeat = float("inf")          # the host stops feeding the consumer
        deadline = time.monotonic() + 2.0
        while not rig.ctl.faults and time.monotonic() < deadline:
            rig.ctl.tick()
        assert "EMCY 0x8130" in first(rig).detail
        rig.run(3)
        assert_safe(rig)


def test_fault_reset_does_not_re_enable():
    with Rig() as rig:
        rig.start()
        rig.drive("x").inject_emcy()
        rig.ticks_to_fault()
        rig.run(5)
        rig.ctl.clear_faults()
        rig.drv.reset_faults()
        rig.run(20)
        assert not rig.ctl.faults
        for ch in ("x", "y"):
            assert rig.drive(ch).state == sm.SWITCH_ON_DISABLED
            assert rig.drive(ch).coil_command_a == 0.0
        # ... and a drive that gets reset and enable bits in one word still lands in switch on disabled
        drive = rig.drive("y")
        drive.inject_fault()
        with drive.lock:
            drive._controlword(0x008F)
        assert drive.state == sm.SWITCH_ON_DISABLED
        rig.run(2)                                      # the FAULT it went through is reported...
        rig.ctl.clear_faults()
        rig.run(10)
        assert drive.state == sm.SWITCH_ON_DISABLED and drive.coil_command_a == 0.0
        # an explicit enable is what brings them back
        rig.ctl.enable()
        rig.run(6)
        assert all(rig.drive(c).state == sm.OPERATION_ENABLED for c in ("x", "y"))
        assert not rig.ctl.faults


def test_enable_after_fault_resets_through_switch_on_disabled():
    with Rig() as rig:
        rig.start(20)
        rig.drive("x").inject_emcy()
        rig.ticks_to_fault()
        rig.ctl.clear_faults()
        rig.run(10)                                     # good readings again before enabling
        seen = []
        rig.ctl.enable()
        for _ in range(8):
            rig.ctl.tick()
            seen.append(rig.drive("x").state)
        assert seen[-1] == sm.OPERATION_ENABLED
        assert seen.index(sm.SWITCH_ON_DISABLED) < seen.index(sm.OPERATION_ENABLED)
        assert not rig.ctl.faults


@pytest.mark.parametrize("index, sub, value, what", [
    (0x2110, 0, 20000, "SYNC timeout"),
    (0x1016, 1, (127 << 16) | 500, "heartbeat consumer"),
    (0x6073, 0, 1000, "max current"),
    (0x1A00, 2, 0x21010010, "TPDO1 mapping 2"),
])
def test_start_up_refuses_a_drive_whose_read_back_differs(index, sub, value, what):
    """A drive on the bus (started by the test, not the driver) that does not keep a setting."""
    from vcmd.errors import DriverError
    from vcmd.hal.emulators.can402_drive import DriveRack

    rig = Rig(emulate=False)
    o = rig.drv.options
    rack = DriveRack.build(dict(o.nodes), o.emulation, rig.config.dt, interface=o.interface,
                           channel=o.channel)
    rack.start()
    try:
        rack.by_node(6).misreport(index, sub, value)
        with pytest.raises(DriverError) as err:
            rig.drv.open()
        text = str(err.value)
        assert "node 6 (y): refusing drive" in text and f"0x{index:04X}:{sub:02X}" in text and what in text
        assert rig.drv._bus is None                      # open() failed cleanly: nothing left open
    finally:
        rack.stop()


def test_outputs_start_disabled_and_stay_zero_until_enable():
    with Rig() as rig:
        rig.run(30)
        for _ in range(10):
            rig.drv.write([1.0, -1.0])                   # asked for current, but nobody enabled
            rig.drv.read()
        for ch in ("x", "y"):
            assert rig.drive(ch).state == sm.SWITCH_ON_DISABLED
            assert rig.drive(ch).coil_command_a == 0.0


def test_no_boot_up_is_a_clear_error():
    from vcmd.errors import LinkLost

    rig = Rig(emulate=False, boot_timeout_s=0.05)
    with pytest.raises(LinkLost, match=r"node 5 \(x\): no boot-up"):
        rig.drv.open()
