"""The serial_adc codec: CRC variant, COBS, frames, message layouts, and a fuzzed decoder.

These are pure-function tests (no port, no time); the pty tests are in
test_serial_board.py.
"""

from __future__ import annotations

import binascii
import os
import subprocess
import sys
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vcmd.errors import DaqTimeout, DriverError, FrameError
from vcmd.hal import serial_protocol as sp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_crc_is_ccitt_false_with_the_documented_check_value():
    assert sp.crc16(b"123456789") == 0x29B1                    # CRC-16/CCITT-FALSE check value
    assert binascii.crc_hqx(b"123456789", 0) == 0x31C3          # XMODEM would differ: not ours


def test_documented_frame_vector():
    # docs/serial-protocol.md gives this exact frame: OUTPUTS(1) with host seq 5
    frame = sp.encode_frame(sp.OUTPUTS, 5, sp.pack_outputs(True))
    assert frame.hex(" ") == "03 07 05 04 01 3c 2e 00"
    assert sp.decode_frame(frame[:-1]) == (sp.OUTPUTS, 5, b"\x01")


@pytest.mark.parametrize("data", [b"", b"\x00", b"\x00\x00", b"a\x00b", bytes(range(1, 255)),
                                  bytes(range(1, 256)), b"\x11" * 254 + b"\x00a", bytes(300)])
def test_cobs_round_trip_and_no_zero_inside(data):
    enc = sp.cobs_encode(data)
    assert 0 not in enc
    assert sp.cobs_decode(enc) == data


@given(st.binary(max_size=600))
def test_cobs_round_trip_any(data):
    assert sp.cobs_decode(sp.cobs_encode(data)) == data


def test_frame_checks():
    frame = sp.encode_frame(sp.SAMPLE, 0xBEEF, b"payload")[:-1]
    assert sp.decode_frame(frame) == (sp.SAMPLE, 0xBEEF, b"payload")
    bad = bytearray(frame)
    bad[3] ^= 0x40
    with pytest.raises(FrameError, match="CRC"):
        sp.decode_frame(bytes(bad))
    with pytest.raises(FrameError, match="short"):
        sp.decode_frame(sp.cobs_encode(b"\x90\x00"))
    with pytest.raises(FrameError):
        sp.decode_frame(b"\x05ab")                       # block runs past the end
    with pytest.raises(FrameError, match="longer"):
        sp.decode_frame(b"\x01" * (sp.MAX_ENCODED + 1))


def test_deframer_resynchronises_at_the_next_delimiter():
    good = sp.encode_frame(sp.SAMPLE, 1, b"abc")
    d = sp.Deframer()
    # garbage, a frame split over two feeds, an empty chunk, and an overlong run
    chunks = d.feed(b"\x13\x37" + b"\x00" + good[:4])
    chunks += d.feed(good[4:] + b"\x00" + b"\x01" * 400)
    chunks += d.feed(b"\x01" * 400 + b"\x00" + good)
    assert [c for c in chunks if c == good[:-1]] == [good[:-1], good[:-1]]
    assert d.overlong == 1


def test_message_layouts_round_trip():
    ident = sp.Identity(1, 7, 8, 4, 4, 50000, "vcmd-emu", "EMU-1")
    assert sp.parse_identity(sp.pack_identity(ident)) == ident
    adc = [sp.AdcScale(20 / 32768, 0.0, -32768, 32767)] * 8
    dac = [sp.DacScale(10 / 32768, -32768, 32767)] * 4
    assert sp.parse_scaling(sp.pack_scaling(adc, dac)) == (adc, dac)
    cfg = sp.Configure(2_000_000, 20_000, (0, 1, 2, 3), (0, 1))
    assert sp.parse_configure(sp.pack_configure(cfg)) == cfg
    assert sp.parse_set_dac(sp.pack_set_dac([(0, -5), (1, 32767)])) == [(0, -5), (1, 32767)]
    layout = sp.SampleLayout(4, 2)
    body = layout.pack(0x0003, 9, [1, -2, 3, -4], [100, -100])
    assert layout.parse(body) == (3, 9, 1, -2, 3, -4, 100, -100)
    assert len(sp.encode_frame(sp.SAMPLE, 0, body)) <= 40   # 2 axes + 2 encoders: 35 bytes on the wire


# -- the fuzzed decoder ------------------------------------------------------------------------
def _decode_everything(data: bytes) -> None:
    """What a receiver does with arbitrary bytes: only FrameError may escape, per frame."""
    d = sp.Deframer()
    layout = sp.SampleLayout(4, 2)
    parsers = {sp.SAMPLE: layout.parse, sp.REPLY: sp.parse_reply, sp.IDENTITY: sp.parse_identity,
               sp.SCALING: sp.parse_scaling, sp.HELLO: sp.parse_hello, sp.CONFIGURE: sp.parse_configure,
               sp.SET_DAC: sp.parse_set_dac, sp.OUTPUTS: sp.parse_outputs}
    for chunk in d.feed(data):
        try:
            mtype, seq, body = sp.decode_frame(chunk)
            if mtype in parsers:
                parsers[mtype](body)
        except FrameError:
            pass
        for parse in parsers.values():        # also every parser on every raw chunk
            try:
                parse(chunk)
            except FrameError:
                pass


VALID = [sp.encode_frame(sp.SAMPLE, 3, sp.SampleLayout(4, 2).pack(3, 1, [1, 2, 3, 4], [5, 6])),
         sp.encode_frame(sp.REPLY, 9, sp.pack_reply(4, sp.START, sp.OK)),
         sp.encode_frame(sp.IDENTITY, 0, sp.pack_identity(sp.Identity(1, 1, 8, 4, 4, 1000, "m", "s"))),
         sp.encode_frame(sp.SCALING, 1, sp.pack_scaling([sp.AdcScale(1e-3, 0, -10, 10)], [sp.DacScale(1e-3, -5, 5)])),
         sp.encode_frame(sp.CONFIGURE, 2, sp.pack_configure(sp.Configure(1000, 5000, (0, 1), (0,)))),
         sp.encode_frame(sp.SET_DAC, 3, sp.pack_set_dac([(0, 1), (1, -1)]))]


@settings(max_examples=400, deadline=200, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000))
def test_fuzz_random_bytes(data):
    _decode_everything(data)


@st.composite
def mutated_stream(draw, pool=tuple(VALID)):
    frames = draw(st.lists(st.sampled_from(pool), min_size=1, max_size=6))
    buf = bytearray(b"".join(frames))
    for _ in range(draw(st.integers(0, 8))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "zero", "truncate"]))
        at = draw(st.integers(0, max(0, len(buf) - 1)))
        if op == "flip" and buf:
            buf[at] ^= draw(st.integers(1, 255))
        elif op == "insert":
            buf[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete" and buf:
            del buf[at]
        elif op == "zero" and buf:
            buf[at] = 0
        elif op == "truncate":
            del buf[at:]
    return bytes(buf)


@settings(max_examples=400, deadline=200, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_stream())
def test_fuzz_mutated_frames(data):
    _decode_everything(data)
    # a mutated frame that still passes its CRC must decode to a frame that re-encodes to itself
    for chunk in sp.Deframer().feed(data):
        try:
            mtype, seq, body = sp.decode_frame(chunk)
        except FrameError:
            continue
        assert sp.decode_frame(sp.encode_frame(mtype, seq, body)[:-1]) == (mtype, seq, body)


# -- the driver without a board ----------------------------------------------------------------
def _driver(url: str, **over):
    from vcmd.hal.serial_adc import SerialAdcDriver, SerialChannelOptions

    opts = SerialAdcDriver.Options(url=url, channels={"x": SerialChannelOptions(0, 1, 0)}, **over)
    return SerialAdcDriver(opts, ["x"], dt=1 / 2000)


def test_constructor_touches_no_hardware_and_disable_never_raises():
    drv = _driver("/dev/does-not-exist")
    drv.disable()
    drv.disable()
    drv.close()
    with pytest.raises(DriverError, match="cannot open /dev/does-not-exist"):
        drv.open()
    drv.disable()


def test_loop_url_without_a_board_times_out_with_a_clear_message():
    # loop:// echoes our own frames back: no IDENTITY ever comes
    drv = _driver("loop://", connect_timeout_s=0.2)
    t0 = time.monotonic()
    with pytest.raises(DaqTimeout, match="no IDENTITY from loop:// within 0.2 s"):
        drv.open()
    assert time.monotonic() - t0 < 2.0
    drv.disable()


def test_check_works_without_pyserial_and_open_says_what_to_install():
    code = ("import sys; sys.modules['serial'] = None\n"
            "from vcmd.cli.main import main\n"
            "assert main(['check', 'config/serial-emulated.yaml']) == 0\n"
            "from vcmd.config import load\n"
            "from vcmd.controller import build_devices\n"
            "dev = build_devices(load('config/serial-emulated.yaml'))['board']\n"
            "try:\n"
            "    dev.open()\n"
            "except Exception as err:\n"
            "    print('ERR', type(err).__name__, err)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "ERR DriverError the serial_adc driver needs pyserial; install it with: pip install 'vcmd[serial]'" \
        in out.stdout


# -- the driver's stream rules, fed bytes directly (no port, no time) ---------------------------
def _streaming_driver(**over):
    """A driver set up as after a handshake with the emulator's scaling, without a port."""
    from vcmd.hal.serial_adc import SerialAdcDriver, SerialChannelOptions

    opts = SerialAdcDriver.Options(url="test://", channels={
        "x": SerialChannelOptions(0, 1, 0, encoder=0, voltage_range_v=25.0, current_range_a=2.5)}, **over)
    drv = SerialAdcDriver(opts, ["x"], dt=1 / 2000)
    ident = sp.Identity(1, 1, 8, 4, 4, 50000, "t", "t")
    drv._map_channels(ident, [sp.AdcScale(25 / 32768, 0.0, -32768, 32767)] * 8,
                      [sp.DacScale(10 / 32768, -32768, 32767)] * 4)
    drv._layout = sp.SampleLayout(2, 1)
    drv._streaming = True
    return drv


def _sample(seq: int, v_count: int, status: int = sp.ST_STREAMING) -> bytes:
    return sp.encode_frame(sp.SAMPLE, seq, sp.SampleLayout(2, 1).pack(status, 0, [v_count, 100], [1000]))


def test_driver_scales_counts_to_si_and_saturation_trips():
    drv = _streaming_driver()
    drv._feed(_sample(0, 3277) + _sample(1, 32767), 1.0, fresh=True)
    (v0, i0, x0), _, _ = drv._pending.popleft()
    assert v0 == pytest.approx(3277 * 25 / 32768) and i0 == pytest.approx(100 * 25 / 32768)
    assert x0 == pytest.approx(1000 * 1e-9)
    (v1, _, _), _, _ = drv._pending.popleft()
    assert v1 == 25.0                                  # saturated: reads as the range, so it trips


def test_driver_interpolates_a_short_gap_and_counts_it():
    drv = _streaming_driver(max_sequence_gap=4)
    drv._feed(_sample(10, 0) + _sample(13, 300), 1.0, fresh=True)   # 11 and 12 lost
    volts = [values[0] for values, _, _ in drv._pending]
    lsb = 25 / 32768
    assert volts == pytest.approx([0.0, 100 * lsb, 200 * lsb, 300 * lsb])
    assert drv.counters["frames_lost"] == drv.counters["frames_interpolated"] == 2
    assert drv._failed is None


def test_driver_faults_on_a_long_gap_on_k_bad_frames_and_on_the_boards_watchdog():
    drv = _streaming_driver(max_sequence_gap=4)
    drv._feed(_sample(0, 0) + _sample(6, 0), 1.0, fresh=True)
    assert isinstance(drv._failed, FrameError) and "5 frames lost in a row" in str(drv._failed)

    drv = _streaming_driver(max_bad_frames=3)
    bad = bytearray(_sample(0, 0))
    bad[5] ^= 0xFF
    drv._feed(bytes(bad) * 2 + _sample(1, 0) + bytes(bad) * 2, 1.0, fresh=True)
    assert drv._failed is None                         # a good frame in between resets the count
    drv._feed(bytes(bad), 1.0, fresh=True)
    assert isinstance(drv._failed, FrameError) and "3 bad frames in a row" in str(drv._failed)
    with pytest.raises(FrameError):
        drv.read()                                     # latched: every later read raises
    drv.write([0.5])                                   # and nothing is sent on a failed link

    drv = _streaming_driver()
    drv._feed(_sample(0, 0, sp.ST_STREAMING | sp.ST_COMMAND_TIMEOUT), 1.0, fresh=True)
    assert "tripped its command timeout" in str(drv._failed)


def _driver_pool():
    layout = sp.SampleLayout(2, 1)
    return tuple(sp.encode_frame(sp.SAMPLE, seq, layout.pack(sp.ST_STREAMING, 0, [seq * 7, -seq], [seq]))
                 for seq in range(6)) + tuple(VALID)


@settings(max_examples=300, deadline=200, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_stream(pool=_driver_pool()))
def test_fuzz_the_drivers_stream_handling(data):
    drv = _streaming_driver()
    for k in range(0, len(data), 17):                  # arbitrary read boundaries
        drv._feed(data[k:k + 17], 1.0, fresh=True)     # never raises: failures latch
    assert drv._failed is None or isinstance(drv._failed, DriverError)
    for values, _, _ in drv._pending:
        assert len(values) == 3
