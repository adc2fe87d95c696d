"""The CiA 402 tables shared by the host and the emulated drive, and the driver's option checks."""

from __future__ import annotations

import pytest

from vcmd.config import loads
from vcmd.errors import ConfigError
from vcmd.hal import can402_states as sm

from .can402_rig import config_text

ALL = (sm.SWITCH_ON_DISABLED, sm.READY, sm.SWITCHED_ON, sm.OPERATION_ENABLED, sm.QUICK_STOP, sm.FAULT)


@pytest.mark.parametrize("state", ALL)
def test_statusword_round_trip(state):
    assert sm.state_of(sm.STATUSWORD[state]) == state


@pytest.mark.parametrize("word", [0x0080, 0x0086, 0x0087, 0x008F])
def test_fault_reset_lands_in_switch_on_disabled_whatever_the_other_bits(word):
    assert sm.drive_transition(sm.FAULT, word, 0x0000) == sm.SWITCH_ON_DISABLED
    assert sm.drive_transition(sm.FAULT, word, 0x0080) == sm.FAULT        # no rising edge: no reset


def test_no_shortcut_to_operation_enabled():
    assert sm.drive_transition(sm.SWITCH_ON_DISABLED, sm.CW_ENABLE_OPERATION, 0) == sm.SWITCH_ON_DISABLED
    assert sm.drive_transition(sm.READY, sm.CW_ENABLE_OPERATION, 0) == sm.SWITCHED_ON


def test_host_walks_one_transition_at_a_time_to_enabled_and_back():
    state, last, path = sm.FAULT, 0, []
    for _ in range(6):
        cw = sm.host_command(state, True, last)
        state, last = sm.drive_transition(state, cw, last), cw
        path.append(state)
    assert path[:4] == [sm.SWITCH_ON_DISABLED, sm.READY, sm.SWITCHED_ON, sm.OPERATION_ENABLED]
    assert sm.drive_transition(state, sm.host_command(state, False, last), last) == sm.SWITCH_ON_DISABLED


def test_host_leaves_a_fault_alone_unless_asked():
    assert sm.host_command(sm.FAULT, False, 0) == sm.CW_DISABLE_VOLTAGE
    assert sm.host_command(sm.FAULT, False, 0, reset=True) == sm.CW_FAULT_RESET
    assert sm.host_command(sm.FAULT, False, sm.CW_FAULT_RESET, reset=True) == sm.CW_DISABLE_VOLTAGE


@pytest.mark.parametrize("change, message", [
    ({"nodes": {"x": 5, "y": 5}}, "node id 5 already used"),
    ({"nodes": {"x": 5, "y": 127}}, "is the host's"),
    ({"voltage_actual": {"type": "int32"}, "current_actual": {"type": "int32"}}, "one TPDO holds 64"),
    ({"heartbeat_timeout_s": 0.005}, "longer than drive_heartbeat_period_s"),
    ({"bogus_s": 1.0}, "unknown key"),
    ({"current_actual": {"scale_a": 1.0}}, "unknown key"),
])
def test_options_are_checked(change, message):
    with pytest.raises(ConfigError, match=message):
        loads(config_text(**change))


def test_constructing_the_driver_touches_no_bus():
    from vcmd.controller import build_devices

    cfg = loads(config_text())
    drv = build_devices(cfg)["amps"]
    assert drv._bus is None and drv.rack is None
    drv.disable()                                  # safe and silent before open()
    drv.disable()
    drv.close()
