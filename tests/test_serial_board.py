"""serial_adc against its board emulator over a real pty: no mock of pyserial anywhere.

Each test starts ``python -m vcmd.hal.emulators.serial_board`` on a link of its own,
runs ``vcmd run`` as a separate process (as a user would, and so that it can
be SIGKILLed), and reads the emulator's JSON-line events to see what reached
the board's DACs and when. Times are CLOCK_MONOTONIC, shared by both processes.

These run in real time, so their bounds are wide and honest: what is asserted
is what the design promises (trip latency in sample periods, the board's own
watchdog), not how fast this machine happens to be today.
"""

from __future__ import annotations

import signal
import subprocess
import time

import numpy as np
import pytest
import yaml

pytest.importorskip("serial")

from vcmd import recording  # noqa: E402

from .conftest import assert_outputs_zero_from  # noqa: E402
from .serial_rig import CONFIG, ROOT, RUN, board_factory, make_config, report, run_host  # noqa: E402

#: the host and the board emulator keep the board's sample period over a real pty;
#: under pytest -n this module runs alone (tests/conftest.py)
pytestmark = pytest.mark.realtime

#: The stall test checks the promise "a stall trips within 3 sample periods" with the deadline at
#: 2 periods. It runs at a rate whose deadline (10 ms) is above the machine's own silences:
#: on the 2-CPU dev VM the emulator's frames, pinned to a CPU of their own at SCHED_FIFO, still
#: pause for up to 4.4 ms (hypervisor steal; a bare 2 kHz loop is 2.7 ms late at worst), so at
#: 2 kHz a 3-period (1.5 ms) deadline trips on the machine before the injected stall, every time.
STALL_RATE_HZ = 200.0
STALL_DEADLINE_PERIODS = 2.0


@pytest.fixture
def board(tmp_path):
    start = board_factory(tmp_path)
    yield start
    for emu in start.started:
        emu.stop()


def assert_link_fault_recorded(s: dict, rec_path, sample: int, budget: int, cause: str) -> None:
    """What issue 7 asks of a driver fault, on top of the board's side: latched on every axis
    the link serves, ``budget`` ticks at most after the tick of ``sample``, and the recording
    complete, with ``u_A`` and ``enabled`` exactly zero from the fault tick on."""
    first = s["faults"][0]
    assert first["cause"] == cause, first
    assert {f["axis"] for f in s["faults"] if f["tick"] == first["tick"]} == {"x", "y"}
    assert 0 <= first["tick"] - sample <= budget, (first, sample)
    rec = recording.read(rec_path)
    assert np.any(rec.find("u", "x")[:first["tick"]] != 0.0)            # it was driving before
    assert_outputs_zero_from(first["tick"], rec, s)


#: a run this late, or its link this long silent, met a host stall (a healthy run here: at most
#: 1.7 ms late and 4 periods silent with the drops)
HOST_STALL_MS = 10.0
HOST_STALL_PERIODS = 20


def skip_if_the_machine_lost_the_rate(rc: int, s: dict | None) -> None:
    """The corruption and drop runs need config/serial-emulated.yaml's 2 kHz: the accuracy they
    ask is the one its gains were tuned for at that rate (tests/test_serial_margin.py). A machine
    that does not hold 2 kHz over a pty trips "loop overrun" (200 frames in a row over a period
    late), as it must - under two CPU hogs, 1 run in 24: the link silent for 274 periods (137 ms),
    then 200 late frames while the loop caught up. Then there is nothing here to check, and the
    test says so with the figures rather than failing: any other fault still fails it."""
    if rc != 3 or s is None or not s["faults"] or any(f["cause"] != "loop overrun" for f in s["faults"]):
        return
    dev = s["devices"]["board"]
    pytest.skip(f"this machine did not hold {s['rate_hz']:g} Hz over the pty: {s['faults'][0]['detail']}; the "
                f"link was silent for {dev['max_silence_periods']:.0f} periods at worst; {s['overruns']} overruns, "
                f"worst lateness {s['max_lateness_s'] * 1e3:.1f} ms")


# -- the tests -----------------------------------------------------------------------------------
def test_emulated_config_is_what_the_emulator_assumes_by_default():
    from vcmd.config import load
    from vcmd.hal.emulators import serial_board

    cfg = load(CONFIG)
    board = cfg.devices["board"].options
    assert board.url == serial_board.DEFAULT_LINK
    assert cfg.devices["emulated-plant"].options == serial_board.DEFAULT_PLANT
    for name, wire in serial_board.DEFAULT_WIRING.items():
        c = board.channels[name]
        assert (c.voltage_adc, c.current_adc, c.dac, c.encoder, c.encoder_m_per_count, c.amplifier) == \
            (wire.voltage_adc, wire.current_adc, wire.dac, wire.encoder, wire.encoder_m_per_count, wire.amplifier)


def test_without_the_emulator_the_error_says_how_to_start_it(tmp_path):
    link = tmp_path / "board0"                      # nothing there: no emulator was started
    code, summary, err = run_host(make_config(tmp_path, link), "hold", 0.1)
    assert code == 1 and summary is None
    assert err.splitlines() == [f"vcmd: error: cannot open {link}: no such file; is the board emulator "
                                f"running? start it with `python -m vcmd.hal.serial_board --link {link} "
                                f"--cpu 1 &`"]


def test_the_emulator_hint_is_for_pty_paths_only(tmp_path, monkeypatch):
    from vcmd.hal import serial_adc
    from vcmd.hal.emulators import serial_board

    assert serial_board.DEFAULT_LINK == serial_adc.EMULATOR_LINK
    monkeypatch.setattr(serial_adc, "EMULATOR_LINK", str(tmp_path / "vcmd-board0"))
    # the emulator's own default path: the command as the README gives it, with no --link
    assert serial_adc.emulator_hint(str(tmp_path / "vcmd-board0")).endswith(
        "start it with `python -m vcmd.hal.serial_board --cpu 1 &`")
    assert "--link /dev/pts/9999 " in serial_adc.emulator_hint("/dev/pts/9999")
    assert serial_adc.emulator_hint("/dev/ttyUSB-vcmd-test") == ""      # a real board, unplugged
    assert serial_adc.emulator_hint("socket://localhost:7777") == ""    # not a path
    (tmp_path / "there").touch()
    assert serial_adc.emulator_hint(str(tmp_path / "there")) == ""      # it exists: another problem


def test_byte_corruption_is_survived_counted_and_accurate(board, tmp_path):
    emu = board("--corrupt-rate", "1e-3", "--seed", "7")
    rc, s, err = run_host(make_config(tmp_path, emu.link), "circle:diameter=2mm,frequency=0.15Hz", 4.0)
    skip_if_the_machine_lost_the_rate(rc, s)
    assert rc == 0 and s is not None, (err, s and s["faults"])
    assert s["faults"] == []
    dev = s["devices"]["board"]
    report("corruption 1e-3/byte", rate_hz=s["rate_hz"], ticks=s["ticks"], frames_good=dev["frames_good"],
           frames_bad=dev["frames_bad"], frames_lost=dev["frames_lost"],
           track_rms_um={k: round(a["tracking_error_rms_m"] * 1e6, 3) for k, a in s["axes"].items()},
           overruns=s["overruns"])
    # 35-byte frames at 1e-3 per byte: about 3.5 % of frames hit; all must be seen and counted
    sent = dev["frames_good"] + dev["frames_lost"]
    assert 0.01 * sent < dev["frames_bad"] < 0.08 * sent
    assert dev["frames_lost"] > 0 and dev["frames_interpolated"] == dev["frames_lost"]
    for name, a in s["axes"].items():
        assert a["tracking_error_rms_m"] <= 5e-6, name
        assert a["estimate_error_rms_m"] <= 5e-6, name


def test_dropped_bytes_are_survived_and_counted(board, tmp_path):
    emu = board("--drop-rate", "1e-3", "--seed", "3")
    rc, s, err = run_host(make_config(tmp_path, emu.link), "circle:diameter=2mm,frequency=0.15Hz", 1.5)
    skip_if_the_machine_lost_the_rate(rc, s)
    assert rc == 0 and s is not None, (err, s and s["faults"])
    dev = s["devices"]["board"]
    stall = dict(silence_periods=round(dev["max_silence_periods"], 1), worst_late_ms=round(s["max_lateness_s"] * 1e3, 2),
                 overruns=s["overruns"])
    report("drops 1e-3/byte", frames_bad=dev["frames_bad"], frames_lost=dev["frames_lost"], **stall)
    assert s["faults"] == [] and dev["frames_bad"] > 0          # the drops were survived and counted
    if stall["worst_late_ms"] > HOST_STALL_MS or stall["silence_periods"] > HOST_STALL_PERIODS:
        # a host stall of tens of ms (seen once in a CI run: 7.2 um) is the machine's, not the
        # link's: the accuracy below is the one a loop that kept its rate owes
        pytest.skip(f"the host stalled the loop ({stall}); drops survived, accuracy not judged")
    for a in s["axes"].values():
        assert a["tracking_error_rms_m"] <= 5e-6, stall          # typical 0.35-0.40 um


def test_stall_trips_within_3_sample_periods_and_the_dacs_go_to_zero(board, tmp_path):
    rate = STALL_RATE_HZ
    for attempt in range(1, 4):
        emu = board("--stall-after", "1.5")   # well after the host enables (settle: 1.5 resonance periods)
        # the 10 kHz PID gains are not for 200 Hz: feedforward alone moves the stage (the trip is the point)
        config = make_config(tmp_path, emu.link, rate_hz=rate, frame_deadline_periods=STALL_DEADLINE_PERIODS,
                             axes={"pid": {"kp": 0.0, "ki": 0.0, "kd": 0.0},
                                   "limits": {"following_error_m": 0.005}})
        rec_path = tmp_path / f"stall{attempt}.csv"
        rc, s, err = run_host(config, "circle:diameter=2mm,frequency=0.15Hz", 5.0, record=rec_path)
        assert rc == 3, err                                 # ran, then a fault latched
        stalls = emu.find("stall")
        tripped_at = s["devices"]["board"]["fault_time_monotonic_s"]
        if stalls and tripped_at is not None and tripped_at > stalls[0]["t"]:
            break
        # the link itself went silent for 2 periods before the stall was injected (a loaded machine):
        # that trip was right, but it is not the one under test; try again
        print(f"attempt {attempt}: tripped before the injected stall ({s['faults'][:1]})")
        emu.stop()
    else:
        pytest.fail("the pty link stalled on its own before the injected stall, three times")
    stall = stalls[0]
    zero = emu.wait_for("dacs_zero", timeout=1, where=lambda e: e["t"] >= stall["t"])
    causes = {f["cause"] for f in s["faults"]}
    assert "daq timeout" in causes, s["faults"]
    latency = zero["since_stall_periods"]
    report("stall", rate_hz=rate, attempts=attempt, trip_to_dacs_zero_periods=round(latency, 2),
           host_detect_periods=round(s["devices"]["board"]["fault_latency_periods"], 2))
    assert any(zero["codes_before"].values())               # the DACs were driving, then went to zero
    assert zero["reason"] == "host OUTPUTS(0)"
    assert latency < 3.0
    # a tick waits for its sample: the one waiting for the sample that never came latches
    assert_link_fault_recorded(s, rec_path, stall["samples_sent"], 0, "daq timeout")


def _wait_quietly(emu, event: str, timeout: float = 1.0) -> bool:
    try:
        emu.wait_for(event, timeout=timeout)
        return True
    except AssertionError:
        return False


def test_disconnect_trips_within_3_sample_periods_and_the_board_zeroes_its_dacs(board, tmp_path):
    for attempt in range(1, 4):
        emu = board("--disconnect-after", "1.5")   # well after the host enables
        config = make_config(tmp_path, emu.link)
        rate = yaml.safe_load(config.read_text())["loop"]["rate_hz"]
        rec_path = tmp_path / f"disconnect{attempt}.csv"
        rc, s, err = run_host(config, "circle:diameter=2mm,frequency=0.15Hz", 5.0, record=rec_path)
        assert rc == 3, err
        gone = emu.find("disconnect") or (_wait_quietly(emu, "disconnect") and emu.find("disconnect"))
        # the trip under test is the one at or after the last sample the board sent
        if gone and s["faults"][0]["tick"] >= gone[0]["samples_sent"] - 1:
            break
        # the host faulted before the pty was closed (a loaded machine): not the trip under test
        print(f"attempt {attempt}: tripped before the disconnect ({s['faults'][:1]})")
        emu.stop()
    else:
        pytest.fail("the host faulted before the disconnect, three times")
    gone = emu.wait_for("disconnect", timeout=1)
    zero = emu.wait_for("dacs_zero", timeout=1, where=lambda e: e["reason"] == "disconnect")
    assert any(zero["codes_before"].values())
    assert {f["cause"] for f in s["faults"]} >= {"link lost"}
    host_trip = s["devices"]["board"]["fault_time_monotonic_s"]
    latency = (host_trip - gone["t"]) * rate
    report("disconnect", rate_hz=rate, host_trip_after_close_periods=round(latency, 2))
    assert 0 <= latency < 3.0
    # the write of the last sample's tick fails, or the next read does
    assert_link_fault_recorded(s, rec_path, gone["samples_sent"] - 1, 1, "link lost")


def test_wrong_protocol_version_is_refused_at_connect(board, tmp_path):
    emu = board("--protocol-version", "2")
    t0 = time.monotonic()
    rc, s, err = run_host(make_config(tmp_path, emu.link), "hold", 1.0)
    assert rc == 1
    assert "speaks serial protocol version 2, this vcmd speaks version 1" in err
    assert time.monotonic() - t0 < 10
    assert emu.find("hello")[0]["accepted"] is False
    assert not emu.find("streaming") and not emu.find("outputs")   # nothing was started or enabled


def test_board_command_timeout_zeroes_the_dacs_when_the_host_is_sigkilled(board, tmp_path):
    emu = board()
    config = make_config(tmp_path, emu.link, command_timeout_s=0.3)
    host = subprocess.Popen(RUN + [str(config), "--scan", "circle:diameter=2mm,frequency=0.15Hz",
                                   "--duration", "30", "--json"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        emu.wait_for("outputs", timeout=20, where=lambda e: e["enabled"])
        time.sleep(0.7)                                       # well into the circle: currents flowing
        assert host.poll() is None, host.stderr.read()
        host.send_signal(signal.SIGKILL)                      # no finally, no disable(): only the board is left
        killed = time.monotonic()
        host.wait(timeout=5)
        trip = emu.wait_for("command_timeout", timeout=3)
    finally:
        if host.poll() is None:
            host.kill()
            host.wait()
    zero = emu.wait_for("dacs_zero", timeout=1, where=lambda e: e["reason"] == "command timeout")
    limit = yaml.safe_load(config.read_text())["devices"]["board"]["command_timeout_s"]
    report("SIGKILL", command_timeout_s=limit, quiet_s=round(trip["quiet_s"], 4),
           kill_to_zero_s=round(zero["t"] - killed, 4), codes_before=zero["codes_before"])
    assert any(zero["codes_before"].values())
    assert limit <= trip["quiet_s"] < limit + 0.5
    assert zero["t"] - killed < limit + 0.5
