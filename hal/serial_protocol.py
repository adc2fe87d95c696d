"""The serial_adc wire protocol: COBS framing, CRC-16, message layouts. Pure code, no I/O.

Both ends use this module - the driver (:mod:`vcmd.hal.serial_adc`) and the
board emulator (:mod:`vcmd.hal.emulators.serial_board`) - so the two cannot drift
apart; ``docs/serial-protocol.md`` is the same contract in words, for a
firmware author.

A frame on the wire is ``COBS(type u8 | seq u16 | body | crc u16) 0x00``, all
little-endian. The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no
reflection, no final xor), computed over type, seq and body with
``binascii.crc_hqx(data, 0xFFFF)``; its check value for ``b"123456789"`` is
0x29B1.

Every decoding problem raises :class:`~vcmd.errors.FrameError` and nothing
else, whatever the input bytes: the decoder is fuzzed for that.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

from vcmd.errors import FrameError

PROTOCOL_VERSION = 1
DELIMITER = 0x00
#: type + seq + body + crc, before COBS. Keeps every encoded frame under 256 bytes.
MAX_PAYLOAD = 250
#: the longest COBS-encoded frame (without its delimiter) a receiver must accept
MAX_ENCODED = MAX_PAYLOAD + 2
CRC_INIT = 0xFFFF

# -- message types -------------------------------------------------------------------------------
# host -> board
HELLO = 0x01
GET_SCALING = 0x02
CONFIGURE = 0x03
START = 0x04
STOP = 0x05
SET_DAC = 0x06
OUTPUTS = 0x07
# board -> host
REPLY = 0x80
IDENTITY = 0x81
SCALING = 0x82
SAMPLE = 0x90

TYPE_NAMES = {HELLO: "HELLO", GET_SCALING: "GET_SCALING", CONFIGURE: "CONFIGURE", START: "START",
              STOP: "STOP", SET_DAC: "SET_DAC", OUTPUTS: "OUTPUTS", REPLY: "REPLY",
              IDENTITY: "IDENTITY", SCALING: "SCALING", SAMPLE: "SAMPLE"}

# REPLY result codes
OK = 0
BAD_LENGTH = 1
BAD_VALUE = 2
NOT_CONFIGURED = 3
UNSUPPORTED_RATE = 4
NO_HELLO = 5
BUSY = 6
UNKNOWN_TYPE = 7
RESULT_NAMES = {OK: "ok", BAD_LENGTH: "bad length", BAD_VALUE: "bad value",
                NOT_CONFIGURED: "not configured", UNSUPPORTED_RATE: "unsupported sample rate",
                NO_HELLO: "no HELLO with a matching protocol version yet",
                BUSY: "not allowed while streaming", UNKNOWN_TYPE: "unknown message type"}

# SAMPLE status word bits
ST_STREAMING = 1 << 0
ST_OUTPUTS_ENABLED = 1 << 1
ST_COMMAND_TIMEOUT = 1 << 2      # latched: the board zeroed its DACs because the host went quiet
ST_ADC_OVERRANGE = 1 << 3        # a converter in this sample is at the end of its range
ST_RX_ERROR = 1 << 4             # a bad host frame arrived since the previous SAMPLE
ST_SAMPLE_OVERRUN = 1 << 5       # the board missed its own sample deadline since the previous SAMPLE
ST_DAC_CLAMPED = 1 << 6          # a DAC code was outside the DAC's range and was clamped
ST_SUPPLY_LOW = 1 << 7           # the amplifier's supply is under the board's undervoltage limit (a level)

_HEADER = struct.Struct("<BH")
_CRC = struct.Struct("<H")


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value: ``crc16(b"123456789") == 0x29B1``)."""
    return binascii.crc_hqx(data, CRC_INIT)


# -- COBS ----------------------------------------------------------------------------------------
def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: ``data`` without any 0x00, one byte longer per 254."""
    out = bytearray()
    for piece in bytes(data).split(b"\x00"):
        while len(piece) >= 254:
            out.append(255)
            out += piece[:254]
            piece = piece[254:]
        out.append(len(piece) + 1)
        out += piece
    # a trailing 0xFF block already implies "no zero here"; the split always ends with a final piece
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`. FrameError on a 0x00 inside or a code running past the end."""
    out = bytearray()
    n = len(data)
    i = 0
    while i < n:
        code = data[i]
        if code == 0:
            raise FrameError("COBS: zero byte inside a frame")
        end = i + code
        if end > n:
            raise FrameError("COBS: block runs past the end of the frame")
        out += data[i + 1:end]
        i = end
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


# -- frames --------------------------------------------------------------------------------------
def encode_frame(msg_type: int, seq: int, body: bytes = b"") -> bytes:
    """A complete frame, delimiter included, ready to write."""
    payload = _HEADER.pack(msg_type, seq & 0xFFFF) + body
    if len(payload) + 2 > MAX_PAYLOAD:
        raise ValueError(f"frame body of {len(body)} bytes is too long")  # a bug in the caller
    payload += _CRC.pack(crc16(payload))
    return cobs_encode(payload) + b"\x00"


def decode_frame(chunk: bytes) -> tuple[int, int, bytes]:
    """``(type, seq, body)`` of one COBS chunk (the bytes between two delimiters)."""
    if len(chunk) > MAX_ENCODED:
        raise FrameError(f"frame of {len(chunk)} bytes is longer than {MAX_ENCODED}")
    payload = cobs_decode(chunk)
    if len(payload) < _HEADER.size + _CRC.size:
        raise FrameError(f"frame of {len(payload)} bytes is too short")
    (crc,) = _CRC.unpack_from(payload, len(payload) - 2)
    if crc16(payload[:-2]) != crc:
        raise FrameError("CRC mismatch")
    msg_type, seq = _HEADER.unpack_from(payload)
    return msg_type, seq, payload[_HEADER.size:-2]


class Deframer:
    """Splits a byte stream into chunks at 0x00; resynchronises at the next 0x00 after garbage.

    ``feed()`` returns the complete chunks (empty ones between back-to-back
    delimiters are skipped). A run longer than :data:`MAX_ENCODED` without a
    delimiter is discarded up to the next delimiter and counted in
    ``overlong``, so a receiver's memory stays bounded whatever arrives.
    """

    def __init__(self) -> None:
        self._tail = b""
        self._discarding = False
        self.overlong = 0

    def feed(self, data: bytes) -> list[bytes]:
        parts = (self._tail + data).split(b"\x00") if self._tail else bytes(data).split(b"\x00")
        tail = parts.pop()
        if self._discarding and parts:
            parts[0] = b""                      # the rest of an overlong run ends here
            self._discarding = False
        if len(tail) > MAX_ENCODED:
            if not self._discarding:
                self.overlong += 1
            self._discarding = True
            tail = b""
        self._tail = tail
        out = []
        for chunk in parts:
            if not chunk:
                continue
            if len(chunk) > MAX_ENCODED:
                self.overlong += 1
                continue
            out.append(chunk)
        return out

    def reset(self) -> None:
        self._tail = b""
        self._discarding = False


# -- message bodies ------------------------------------------------------------------------------
def _unpack(st: struct.Struct, body: bytes, what: str) -> tuple:
    if len(body) != st.size:
        raise FrameError(f"{what}: body of {len(body)} bytes, expected {st.size}")
    return st.unpack(body)


_U16 = struct.Struct("<H")
_U8 = struct.Struct("<B")


def pack_hello(version: int = PROTOCOL_VERSION) -> bytes:
    return _U16.pack(version)


def parse_hello(body: bytes) -> int:
    return _unpack(_U16, body, "HELLO")[0]


@dataclass(frozen=True)
class Identity:
    """The board's answer to HELLO. Its layout is frozen for every protocol version."""

    protocol_version: int
    firmware_version: int
    n_adc: int
    n_dac: int
    n_encoder: int
    max_sample_rate_hz: int
    model: str
    serial_number: str


_IDENTITY = struct.Struct("<HHBBBxI16s16s")


def pack_identity(ident: Identity) -> bytes:
    return _IDENTITY.pack(ident.protocol_version, ident.firmware_version, ident.n_adc, ident.n_dac,
                          ident.n_encoder, ident.max_sample_rate_hz,
                          ident.model.encode("ascii")[:16], ident.serial_number.encode("ascii")[:16])


def parse_identity(body: bytes) -> Identity:
    pv, fw, na, nd, ne, rate, model, serial = _unpack(_IDENTITY, body, "IDENTITY")
    return Identity(pv, fw, na, nd, ne, rate, _text(model), _text(serial))


def _text(raw: bytes) -> str:
    return raw.split(b"\x00", 1)[0].decode("ascii", errors="replace")


@dataclass(frozen=True)
class AdcScale:
    """Pin volts = offset_v + volts_per_count * count, for counts in [min_count, max_count]."""

    volts_per_count: float
    offset_v: float
    min_count: int
    max_count: int


@dataclass(frozen=True)
class DacScale:
    """Output volts = volts_per_code * code, for codes in [min_code, max_code]."""

    volts_per_code: float
    min_code: int
    max_code: int


_SCALING_HEAD = struct.Struct("<BB")
_ADC_SCALE = struct.Struct("<ffii")
_DAC_SCALE = struct.Struct("<fhh")


def pack_scaling(adc: list[AdcScale], dac: list[DacScale]) -> bytes:
    out = _SCALING_HEAD.pack(len(adc), len(dac))
    out += b"".join(_ADC_SCALE.pack(a.volts_per_count, a.offset_v, a.min_count, a.max_count) for a in adc)
    out += b"".join(_DAC_SCALE.pack(d.volts_per_code, d.min_code, d.max_code) for d in dac)
    return out


def parse_scaling(body: bytes) -> tuple[list[AdcScale], list[DacScale]]:
    if len(body) < _SCALING_HEAD.size:
        raise FrameError("SCALING: body too short")
    na, nd = _SCALING_HEAD.unpack_from(body)
    want = _SCALING_HEAD.size + na * _ADC_SCALE.size + nd * _DAC_SCALE.size
    if len(body) != want:
        raise FrameError(f"SCALING: body of {len(body)} bytes, expected {want} for {na} ADC and {nd} DAC")
    at = _SCALING_HEAD.size
    adc = []
    for _ in range(na):
        adc.append(AdcScale(*_ADC_SCALE.unpack_from(body, at)))
        at += _ADC_SCALE.size
    dac = []
    for _ in range(nd):
        dac.append(DacScale(*_DAC_SCALE.unpack_from(body, at)))
        at += _DAC_SCALE.size
    for k, a in enumerate(adc):
        if not (a.volts_per_count == a.volts_per_count and a.volts_per_count != 0.0) or a.min_count >= a.max_count:
            raise FrameError(f"SCALING: ADC {k} has an unusable scale")
    for k, d in enumerate(dac):
        if not (d.volts_per_code == d.volts_per_code and d.volts_per_code != 0.0) or d.min_code >= d.max_code:
            raise FrameError(f"SCALING: DAC {k} has an unusable scale")
    return adc, dac


@dataclass(frozen=True)
class Configure:
    sample_rate_mhz: int            # millihertz, so integer rates are exact
    command_timeout_us: int
    adc_channels: tuple[int, ...]   # streamed in this order in every SAMPLE
    encoder_channels: tuple[int, ...]


_CONFIGURE_HEAD = struct.Struct("<IIBB")


def pack_configure(cfg: Configure) -> bytes:
    return (_CONFIGURE_HEAD.pack(cfg.sample_rate_mhz, cfg.command_timeout_us, len(cfg.adc_channels),
                                 len(cfg.encoder_channels))
            + bytes(cfg.adc_channels) + bytes(cfg.encoder_channels))


def parse_configure(body: bytes) -> Configure:
    if len(body) < _CONFIGURE_HEAD.size:
        raise FrameError("CONFIGURE: body too short")
    rate, timeout, na, ne = _CONFIGURE_HEAD.unpack_from(body)
    if len(body) != _CONFIGURE_HEAD.size + na + ne:
        raise FrameError(f"CONFIGURE: body of {len(body)} bytes does not match {na} ADC and {ne} encoder channels")
    at = _CONFIGURE_HEAD.size
    return Configure(rate, timeout, tuple(body[at:at + na]), tuple(body[at + na:at + na + ne]))


_DAC_ENTRY = struct.Struct("<Bh")


def pack_set_dac(codes: list[tuple[int, int]]) -> bytes:
    """``[(dac channel, code), ...]``."""
    return _U8.pack(len(codes)) + b"".join(_DAC_ENTRY.pack(ch, code) for ch, code in codes)


def parse_set_dac(body: bytes) -> list[tuple[int, int]]:
    if not body:
        raise FrameError("SET_DAC: empty body")
    n = body[0]
    if len(body) != 1 + n * _DAC_ENTRY.size:
        raise FrameError(f"SET_DAC: body of {len(body)} bytes does not match {n} entries")
    return [_DAC_ENTRY.unpack_from(body, 1 + k * _DAC_ENTRY.size) for k in range(n)]


def pack_outputs(enable: bool) -> bytes:
    return _U8.pack(1 if enable else 0)


def parse_outputs(body: bytes) -> bool:
    value = _unpack(_U8, body, "OUTPUTS")[0]
    if value > 1:
        raise FrameError(f"OUTPUTS: value {value} is neither 0 nor 1")
    return bool(value)


_REPLY = struct.Struct("<HBB")


def pack_reply(acked_seq: int, acked_type: int, result: int) -> bytes:
    return _REPLY.pack(acked_seq & 0xFFFF, acked_type, result)


def parse_reply(body: bytes) -> tuple[int, int, int]:
    """``(acked seq, acked type, result)``."""
    return _unpack(_REPLY, body, "REPLY")


class SampleLayout:
    """The SAMPLE body for a given CONFIGURE: status u16, last host seq u16, i32 ADC, i32 encoders."""

    def __init__(self, n_adc: int, n_encoder: int):
        self.n_adc = n_adc
        self.n_encoder = n_encoder
        self.struct = struct.Struct(f"<HH{n_adc}i{n_encoder}i")

    @property
    def size(self) -> int:
        return self.struct.size

    def pack(self, status: int, last_host_seq: int, adc: list[int], encoders: list[int]) -> bytes:
        return self.struct.pack(status, last_host_seq & 0xFFFF, *adc, *encoders)

    def parse(self, body: bytes) -> tuple:
        """``(status, last_host_seq, adc counts..., encoder counts...)`` as one flat tuple."""
        if len(body) != self.struct.size:
            raise FrameError(f"SAMPLE: body of {len(body)} bytes, expected {self.struct.size}")
        return self.struct.unpack(body)
