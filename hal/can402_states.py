"""The CiA 402 drive state machine, for both ends of the bus.

The host (:mod:`vcmd.hal.can402`) reads the state from the statusword and
picks the one controlword that moves the drive one transition toward what
it wants; the emulated drive (:mod:`vcmd.hal.emulators.can402_drive`) applies a
controlword to its state. Both use the tables of CiA 402 (figure "state
machine", transitions 0-16), here and nowhere else, so the two ends cannot
disagree about what a bit means.

Why one transition per cycle and no shortcuts: a drive that is asked for
"enable operation" while it is in "switch on disabled" must refuse, and a
fault reset must land in "switch on disabled" whatever the other bits of
the controlword say - otherwise a reset would re-energise the coil, which
the safety model (docs/architecture.md) forbids.
"""

from __future__ import annotations

# -- what both ends put on the wire besides the state machine ------------------------------------
# SocketCAN error classes, carried in the arbitration id of an error frame
CAN_ERR_PROT = 0x08
CAN_ERR_BUSOFF = 0x40

# EMCY codes (CiA 301 / 402)
EMCY_RESET = 0x0000
EMCY_OVERCURRENT = 0x2310
EMCY_UNDERVOLTAGE = 0x3220        # DC link undervoltage: the supply is lost
EMCY_COMMUNICATION = 0x8100
EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210

NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP = "QUICK STOP ACTIVE"
FAULT_REACTION = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

#: statusword (0x6041) mask and value per state, as CiA 402 defines them
_SW = (
    (0x4F, 0x00, NOT_READY),
    (0x4F, 0x40, SWITCH_ON_DISABLED),
    (0x6F, 0x21, READY),
    (0x6F, 0x23, SWITCHED_ON),
    (0x6F, 0x27, OPERATION_ENABLED),
    (0x6F, 0x07, QUICK_STOP),
    (0x4F, 0x0F, FAULT_REACTION),
    (0x4F, 0x08, FAULT),
)

#: what a drive reports in each state (bit 4 "voltage enabled" when the bridge is live, bit 9 "remote")
STATUSWORD = {
    NOT_READY: 0x0200,
    SWITCH_ON_DISABLED: 0x0240,
    READY: 0x0221,
    SWITCHED_ON: 0x0233,
    OPERATION_ENABLED: 0x0237,
    QUICK_STOP: 0x0217,
    FAULT_REACTION: 0x020F,
    FAULT: 0x0208,
}

#: statusword bit 11, "internal limit active": the drive holds its current at its own limit
SW_INTERNAL_LIMIT = 1 << 11

# controlword (0x6040) commands
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080


def state_of(statusword: int) -> str:
    """The state a statusword reports (unknown patterns read as NOT READY)."""
    for mask, value, name in _SW:
        if statusword & mask == value:
            return name
    return NOT_READY


def host_command(state: str, want_enabled: bool, last_controlword: int, reset: bool = False) -> int:
    """The controlword that moves a drive in ``state`` one step toward what the host wants.

    Disabled means "switch on disabled" (the bridge off), reached by
    "disable voltage" from any powered state. A drive in FAULT is left alone
    unless the host wants it enabled or asks for a ``reset``, and then it
    gets a fault reset: bit 7 on a rising edge, so the word before it must
    have had bit 7 clear.
    """
    if state in (FAULT, FAULT_REACTION):
        if not (want_enabled or reset):
            return CW_DISABLE_VOLTAGE
        return CW_FAULT_RESET if not last_controlword & CW_FAULT_RESET else CW_DISABLE_VOLTAGE
    if not want_enabled:
        return CW_DISABLE_VOLTAGE
    if state in (SWITCH_ON_DISABLED, NOT_READY):
        return CW_SHUTDOWN
    if state == READY:
        return CW_SWITCH_ON
    if state in (SWITCHED_ON, OPERATION_ENABLED):
        return CW_ENABLE_OPERATION
    return CW_DISABLE_VOLTAGE                 # quick stop active: back through switch on disabled


def drive_transition(state: str, controlword: int, previous_controlword: int) -> str:
    """The state a drive in ``state`` goes to when it receives ``controlword`` (CiA 402).

    Only single transitions are taken; a word that names no transition from
    this state leaves it unchanged. Fault reset (transition 15) goes to
    SWITCH ON DISABLED and nowhere else, whatever bits 0-3 say.
    """
    if state in (FAULT, FAULT_REACTION):
        rising = controlword & 0x80 and not previous_controlword & 0x80
        return SWITCH_ON_DISABLED if rising and state == FAULT else state
    if controlword & 0x80:
        return state                          # fault reset outside FAULT: no effect
    enable_voltage = controlword & 0x02
    quick_stop_off = controlword & 0x04       # bit 2 is "quick stop" active low
    if not enable_voltage:
        return SWITCH_ON_DISABLED if state != NOT_READY else state          # 7, 9, 10, 12
    if not quick_stop_off:
        if state == OPERATION_ENABLED:
            return QUICK_STOP                                                # 11
        if state in (READY, SWITCHED_ON):
            return SWITCH_ON_DISABLED                                        # 7, 10
        return state
    low = controlword & 0x0F
    if low & 0x01 == 0:                       # shutdown: x110
        if state in (SWITCH_ON_DISABLED, SWITCHED_ON, OPERATION_ENABLED):
            return READY                                                     # 2, 6, 8
        return state
    if low == CW_SWITCH_ON:
        if state == READY:
            return SWITCHED_ON                                               # 3
        if state == OPERATION_ENABLED:
            return SWITCHED_ON                                               # 5
        return state
    if low == CW_ENABLE_OPERATION:
        if state in (SWITCHED_ON, QUICK_STOP):
            return OPERATION_ENABLED                                         # 4, 16
        if state == READY:
            return SWITCHED_ON                                               # 3 (one step at a time)
        return state
    return state
