"""The drivers' own faults, through their emulators, as a user sees them: ``vcmd run --json --record``.

Each case must end with the fault latched on the axes of the device (a link serves every axis
on it), within its documented number of ticks of the injection, the amplifier command exactly
zero in the recording from the fault tick on, and the recording complete up to and past the
fault. docs/faults.md's driver table is these cases.

The CAN cases run on python-can's ``virtual`` bus in virtual time, in lockstep with the
emulated drives, so their ticks are exact. The serial cases run in real time over a real pty
against the board emulator; the emulator says which of its samples was the first faulty one,
and the host's tick n is the board's sample n.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from vcmd import recording

from .conftest import CONFIG, assert_outputs_zero_from, run_cli

#: the serial cases run in real time against the board emulator;
#: under pytest -n this module runs alone (tests/conftest.py)
pytestmark = pytest.mark.realtime

CAN_CONFIG = (CONFIG / "can-emulated.yaml").read_text(encoding="utf-8")
CAN_RATE_HZ = 1000.0
AT_S = 0.6                     # after the settle (0.39 s), the axes enabled and moving
SCAN = "circle:diameter=2mm,frequency=1Hz"

#: kind, cause latched first, words of its detail, the documented budget [ticks after injection]
CAN_CASES = [
    ("emcy", "driver error", "node 6 (y): EMCY 0x2310 (overcurrent)", 0),
    ("emcy, code: 0x3220", "supply lost", "node 6 (y): EMCY 0x3220 (DC link undervoltage)", 0),
    ("drive_fault", "driver error", "node 6 (y): drive in FAULT", 0),
    ("silent", "daq timeout", "node 6 (y): no TPDO for 2 SYNCs", 1),
    ("bus_off", "link lost", "bus-off", 0),
    ("error_frame", "frame error", "error frame", 0),
]


@pytest.mark.parametrize("kind,cause,words,budget", CAN_CASES, ids=[c[0].replace(", code: ", "-") for c in CAN_CASES])
def test_can_drive_fault_latches_in_budget_with_outputs_zero(kind, cause, words, budget, write_config, tmp_path):
    pytest.importorskip("can")
    kind, _, code = kind.partition(", ")
    code = f", {code}" if code else ""
    fault = f"      faults: [{{kind: {kind}, channel: y, at_s: {AT_S}{code}}}]\n"
    text = CAN_CONFIG.replace("      seed: 1\n", "      seed: 1\n" + fault, 1)
    assert text != CAN_CONFIG
    rec_path = tmp_path / "rec.csv"
    proc = run_cli("run", str(write_config(text)), "--scan", SCAN, "--duration", "1", "--json",
                   "--record", str(rec_path))
    assert proc.returncode == 3, proc.stderr
    summary = json.loads(proc.stdout)
    first = summary["faults"][0]
    assert first["cause"] == cause and words in first["detail"], first
    # a link serves every axis on it; an undervoltage is one drive's, and names its axis alone
    blamed = {"y"} if cause == "supply lost" else {"x", "y"}
    assert {f["axis"] for f in summary["faults"] if f["tick"] == first["tick"]} == blamed
    injected = int(round(AT_S * CAN_RATE_HZ))
    ticks = first["tick"] - injected
    print(f"\n[can {kind}] detected {ticks} ticks after injection: {first['detail'][:80]}")
    assert 0 <= ticks <= budget
    rec = recording.read(rec_path)
    assert np.any(rec.find("u", "y")[:first["tick"]] != 0.0)      # the coil was driven before
    assert_outputs_zero_from(first["tick"], rec, summary)


def test_a_drive_held_at_its_own_limit_is_an_amplifier_saturated_on_its_axis(write_config):
    """A drive whose supply (2 V) is under what the scan needs (about 4 V of R i): its output
    sits at the rail, its current cannot follow, and it sets statusword bit 11 ("internal limit
    active"). Held for internal_limit_s (2 ms, two cycles at 1 kHz) that is "amplifier
    saturated" on that drive's axis alone, nothing else latched (the readings stay good). The
    config's axes model no amplifier, so the host's own amplifier check is off: the bit is what
    names it. With the 24 V supply the same scan is clean."""
    pytest.importorskip("can")
    low = CAN_CONFIG.replace("amplifier: {bandwidth_hz: 2000.0, supply_v: 24.0}",
                             "amplifier: {bandwidth_hz: 2000.0, supply_v: 2.0}", 1)
    assert low != CAN_CONFIG
    proc = run_cli("run", str(write_config(low)), "--scan", SCAN, "--duration", "1", "--json")
    assert proc.returncode == 3, proc.stderr
    faults = json.loads(proc.stdout)["faults"]
    first = faults[0]
    assert first["cause"] == "amplifier saturated", first
    assert "statusword bit 11 (internal limit active) for 2 cycles" in first["detail"], first
    assert {f["axis"] for f in faults if f["tick"] == first["tick"]} == {first["axis"]}
    assert len({(f["axis"], f["cause"]) for f in faults}) == len(faults)
    proc = run_cli("run", str(write_config(CAN_CONFIG)), "--scan", SCAN, "--duration", "1", "--json")
    assert proc.returncode == 0 and json.loads(proc.stdout)["faults"] == [], proc.stdout[-500:]


def test_a_fault_for_a_channel_the_bus_does_not_have_is_a_config_error(write_config):
    text = CAN_CONFIG.replace("      seed: 1\n", "      seed: 1\n      faults: [{kind: emcy, channel: z, at_s: 1}]\n", 1)
    proc = run_cli("check", str(write_config(text)))
    assert proc.returncode == 1
    assert "emulation.faults.0.channel: no channel 'z' (channels: x, y)" in proc.stderr
    assert "Traceback" not in proc.stderr


# -- serial_adc, over a real pty ----------------------------------------------------------------
@pytest.fixture
def board(tmp_path):
    pytest.importorskip("serial")
    from .serial_rig import board_factory

    start = board_factory(tmp_path)
    yield start
    for emu in start.started:
        emu.stop()


#: emulator option, its event, the sample the budget counts from (from the event), cause, budget
#: [ticks], rate, board keys. A tick waits for its frame, so a fault found while waiting is in the
#: tick of the frame that did not come: bad frames and silence cost time, not ticks.
#: The stall and the disconnect are in tests/test_serial_board.py, which asserts the same of
#: their recordings (assert_link_fault_recorded) on top of the board's own side.
SERIAL_CASES = [
    # every frame fails its CRC from then on: the 8th bad frame in a row (max_bad_frames) is a fault
    ("--garble-after", "garble", lambda e: e["first_garbled_sample"], "frame error", 0, None, {}),
    # the board's supply monitor: SUPPLY_LOW rises in one sample, "supply lost" in that tick
    ("--supply-low-after", "supply_low", lambda e: e["first_low_sample"], "supply lost", 0, None, {}),
]


@pytest.mark.parametrize("option,event,sample_of,cause,budget,rate_hz,options", SERIAL_CASES,
                         ids=[c[1] for c in SERIAL_CASES])
def test_serial_board_fault_latches_in_budget_with_outputs_zero(option, event, sample_of, cause, budget, rate_hz,
                                                                options, board, tmp_path):
    from .serial_rig import make_config, run_host

    pid_off = {"pid": {"kp": 0.0, "ki": 0.0, "kd": 0.0}, "limits": {"following_error_m": 0.005}}
    for attempt in range(1, 4):
        emu = board(option, "1.5")                    # well after the host enables
        config = make_config(tmp_path, emu.link, rate_hz=rate_hz, axes=pid_off if rate_hz else None, **options)
        rec_path = tmp_path / f"rec{attempt}.csv"
        rc, summary, err = run_host(config, "circle:diameter=2mm,frequency=0.15Hz", 5.0, record=rec_path)
        assert rc == 3 and summary is not None, err
        injected = emu.find(event)
        if injected and summary["faults"][0]["tick"] >= sample_of(injected[0]):
            break
        # a loaded machine silenced the pty on its own first: a right trip, but not this one
        print(f"attempt {attempt}: tripped before the injection ({summary['faults'][:1]})")
        emu.stop()
    else:
        pytest.fail("the link faulted on its own before the injection, three times")
    first = summary["faults"][0]
    assert first["cause"] == cause, first
    assert {f["axis"] for f in summary["faults"] if f["tick"] == first["tick"]} == {"x", "y"}
    ticks = first["tick"] - sample_of(injected[0])
    periods = summary["devices"]["board"]["fault_latency_periods"]     # a link's failure only
    after = f", {periods:.2f} sample periods after it" if periods is not None else ""
    print(f"\n[serial {event}] detected {ticks} ticks{after}: {first['cause']}")
    assert 0 <= ticks <= budget
    rec = recording.read(rec_path)
    assert np.any(rec.find("u", "x")[:first["tick"]] != 0.0)
    assert_outputs_zero_from(first["tick"], rec, summary)
    emu.wait_for("dacs_zero", timeout=2)                  # and the board's DACs went to zero
