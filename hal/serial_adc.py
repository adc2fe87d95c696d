"""``serial_adc``: an ADC/DAC board streaming over a serial link (USB CDC, UART, a pty).

The board samples the coil voltage and current of each axis (and optionally
a validation encoder) at the loop rate and sends one SAMPLE frame per sample
period; the host answers each with a SET_DAC frame whose codes drive the
linear current amplifiers' command inputs. The protocol is in
``docs/serial-protocol.md`` and :mod:`vcmd.hal.serial_protocol`.

Why the design is the way it is:

* **The board's sample clock is the loop's clock.** ``read()`` blocks until
  the next frame (``paces_loop``); the job does not also sleep to host
  deadlines, because two free-running clocks drift apart by tens of ppm and
  the frames would then pile up as stale samples or arrive ever later. How
  long a frame waited before the loop took it is measured
  (:meth:`frame_lateness_s`) and is what the job counts as an overrun.
* **Lost frames keep the time base.** A gap of up to ``max_sequence_gap``
  frames is filled by linear interpolation between the frames either side,
  so tick n is still board sample n and the estimator's integration is not
  shifted; every lost frame is counted. A longer gap is a fault.
* **Silence, garbage and gaps are faults, never retried.** No byte for
  ``frame_deadline_periods`` sample periods raises :class:`DaqTimeout`,
  ``max_bad_frames`` bad frames in a row raise :class:`FrameError`, a closed
  port raises :class:`LinkLost`. The failure latches inside the driver:
  every later ``read()`` raises again, and reconnecting is by hand (a new
  ``open()``), never automatic.
* **The board has its own watchdog.** CONFIGURE sets a command timeout;
  a board that hears nothing valid from the host for that long zeroes its
  DACs and disables its outputs by itself, which covers a host that hangs or
  is killed. Every ``write()`` feeds it, and ``write()`` runs once per tick
  from the control loop only.

pyserial is imported inside :meth:`open`, so configs using this driver can be
checked on a machine without it.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from vcmd.errors import ConfigError, DaqTimeout, DriverError, FrameError, LinkLost, SupplyLost
from vcmd.schema import bounds

from . import serial_protocol as sp
from .amplifier import LinearAmplifier
from .base import NAN, Driver, SenseSpec

_INF = math.inf
#: everything pyserial raises (SerialException, SerialTimeoutException, PortNotOpenError) is an OSError
_PORT_ERRORS = (OSError,)
#: a handshake request with no valid answer after this long is sent again
RESEND_S = 0.1

#: where ``python -m vcmd.hal.emulators.serial_board`` puts its pty by default (its ``DEFAULT_LINK``)
EMULATOR_LINK = "/tmp/vcmd-board0"


def emulator_hint(url: str) -> str:
    """A hint for a port that is not there and looks like the emulator's pty, not a real board's.

    Without the emulator running, ``vcmd run config/serial-emulated.yaml`` can only say that
    the port does not exist; the fix (start the emulator) is one line away, so say it. A real
    board lives under /dev (ttyUSB*, ttyACM*, serial/by-id); a pty link is anywhere else, or a
    /dev/pts slave.
    """
    if "://" in url or os.path.lexists(url):
        return ""
    if url != EMULATOR_LINK and url.startswith("/dev/") and not url.startswith("/dev/pts/"):
        return ""
    link = "" if url == EMULATOR_LINK else f" --link {url}"
    return (f"; is the board emulator running? start it with "
            f"`python -m vcmd.hal.serial_board{link} --cpu 1 &`")   # the short, old name: it forwards


@dataclass(frozen=True)
class SerialChannelOptions:
    """Where one vcmd channel sits on the board, and how its pins scale to coil units."""

    voltage_adc: int = bounds(ge=0, le=255, doc="board ADC channel reading the coil voltage")
    current_adc: int = bounds(ge=0, le=255, doc="board ADC channel reading the coil current")
    dac: int = bounds(ge=0, le=255, doc="board DAC channel driving the amplifier's command input")
    encoder: int | None = bounds(ge=0, le=255, default=None, doc="board encoder counter for validation")
    encoder_m_per_count: float = bounds(gt=0, le=1.0, default=1e-9, doc="encoder resolution")
    voltage_scale_v_per_v: float = bounds(gt=0, le=1e4, default=1.0,
                                          doc="coil volts per ADC-pin volt (attenuator ratio)")
    current_scale_a_per_v: float = bounds(gt=0, le=1e4, default=1.0,
                                          doc="coil amperes per ADC-pin volt (current-sense transimpedance^-1)")
    voltage_range_v: float = bounds(gt=0, le=1e4, default=_INF,
                                    doc="coil-voltage full scale; a reading at the end of range trips")
    current_range_a: float = bounds(gt=0, le=1e3, default=_INF, doc="coil-current full scale")
    voltage_noise_v: float = bounds(ge=0, le=10, default=1e-3, doc="1-sigma incl. quantisation, as measured")
    current_noise_a: float = bounds(ge=0, le=10, default=1e-4, doc="1-sigma incl. quantisation, as measured")
    amplifier: LinearAmplifier = field(default_factory=LinearAmplifier)


class SerialAdcDriver(Driver):
    name = "serial_adc"
    simulated = False
    #: read() blocks until the board's next frame: the board's clock paces the loop
    paces_loop = True
    #: ... and samples on it: a frame read late was still taken on time
    samples_when_read = False

    @dataclass(frozen=True)
    class Options:
        url: str = bounds(doc="pyserial URL: /dev/ttyACM0, /dev/serial/by-id/..., spy://..., loop://")
        baudrate: int = bounds(ge=50, le=100_000_000, default=2_000_000,
                               doc="ignored by USB CDC and ptys, used by real UARTs")
        connect_timeout_s: float = bounds(gt=0, le=60, default=1.0, doc="wait for each handshake reply")
        write_timeout_s: float = bounds(gt=0, le=10, default=0.02, doc="a write blocked this long is a lost link")
        command_timeout_s: float = bounds(ge=0.001, le=60, default=0.02,
                                          doc="the board zeroes its DACs if the host is quiet this long")
        frame_deadline_periods: float = bounds(ge=1.5, le=1e6, default=2.0,
                                               doc="no byte for this many sample periods is a DAQ timeout")
        max_bad_frames: int = bounds(ge=1, le=1_000_000, default=8, doc="K consecutive bad frames is a fault")
        max_sequence_gap: int = bounds(ge=0, le=1000, default=4,
                                       doc="lost frames in a row filled by interpolation; more is a fault")
        channels: Mapping[str, SerialChannelOptions] = field(default_factory=dict)

        def validate(self) -> None:
            if not self.channels:
                raise ConfigError("give 'channels': for each vcmd channel its voltage_adc, current_adc and dac")
            adcs: dict[int, str] = {}
            dacs: dict[int, str] = {}
            encs: dict[int, str] = {}
            for name, ch in self.channels.items():
                for key, index, used in (("voltage_adc", ch.voltage_adc, adcs), ("current_adc", ch.current_adc, adcs),
                                         ("dac", ch.dac, dacs), ("encoder", ch.encoder, encs)):
                    if index is None:
                        continue
                    if index in used:
                        raise ConfigError(f"board channel {index} is already used by {used[index]}",
                                          path=f"channels.{name}.{key}")
                    used[index] = f"channels.{name}.{key}"

    @classmethod
    def channels(cls, options: "SerialAdcDriver.Options") -> Sequence[str]:
        return list(options.channels)

    def __init__(self, options: "SerialAdcDriver.Options", channels: Sequence[str], *, dt: float):
        super().__init__(options, channels, dt=dt)
        self._ch = [options.channels[c] for c in self.bound]
        self._ser = None
        self._seq = 0
        self._deframer = sp.Deframer()
        self._failed: DriverError | None = None
        self._enabled = False
        self._streaming = False
        self.identity: sp.Identity | None = None
        # filled at open() from the board's SCALING and the channel map
        self._layout: sp.SampleLayout | None = None
        self._conv: list[tuple] = []
        self._dac: list[tuple[int, float, int, int, LinearAmplifier]] = []
        self._pending: deque = deque()          # (flat sample, arrival estimate [s], report or None)
        self._leftover: list[bytes] = []        # chunks read with the last handshake reply
        self._last: list[float] | None = None   # the previous sample, for interpolation
        self._last_seq: int | None = None
        self._ref = (0.0, 0)                    # (arrival time, sample index) of a frame seen arrive
        self._drained_at = 0.0                  # when the port was last seen empty
        self._max_silence_s = 0.0               # longest time without a byte, to choose the deadline by
        self._returned_at = 0.0                 # when read() last returned
        self._busy_sum = self._busy_max = 0.0
        self._busy_n = 0
        self._index = 0                         # unwrapped index of the latest sample
        self._last_byte_t = 0.0
        self._first_read = True
        self._consecutive_bad = 0
        self._outputs_acked = False
        self._replies: dict[int, tuple[int, int]] = {}
        self.counters = {"frames_good": 0, "frames_bad": 0, "frames_lost": 0, "frames_interpolated": 0,
                         "frames_unexpected": 0, "late_reads": 0,
                         "board_rx_errors": 0, "board_overruns": 0, "dac_clamped": 0, "supply_low": 0,
                         "writes": 0, "writes_superseded": 0,
                         "host_ticks_over_period": 0}
        self.fault_time_s: float | None = None  # CLOCK_MONOTONIC when the link failure was found
        self.fault_latency_periods: float | None = None

    # -- connect ---------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the port, handshake, read identity and scaling, configure. Outputs stay off.

        Streaming starts at the first read(), so no stale frames queue while the job gets ready.
        Calling open() again after a failure is the (manual) reconnection.
        """
        try:
            import serial
        except ModuleNotFoundError as err:
            raise DriverError("the serial_adc driver needs pyserial; install it with: "
                              "pip install 'vcmd[serial]'") from err
        opt = self.options
        self._close_port()
        self._reset_stream()
        try:
            self._ser = serial.serial_for_url(opt.url, baudrate=opt.baudrate, exclusive=True,
                                              timeout=self.dt / 4, write_timeout=opt.write_timeout_s)
        except (OSError, ValueError) as err:
            hint = emulator_hint(opt.url)
            # pyserial's text for a missing port names it three times; with the hint, say it once
            raise LinkLost(f"cannot open {opt.url}: " + (f"no such file{hint}" if hint else str(err))) from err
        try:
            self._ser.write_timeout = opt.connect_timeout_s     # a busy machine may be slow to start
            self._handshake()
            self._ser.write_timeout = opt.write_timeout_s       # the loop's bound from here on
        except BaseException:
            self._close_port()
            raise

    def _reset_stream(self) -> None:
        self._failed = None
        self.fault_time_s = self.fault_latency_periods = None
        self._enabled = self._outputs_acked = False
        self._deframer.reset()
        self._leftover: list[bytes] = []
        self._pending.clear()
        self._last = self._last_seq = None
        self._index = 0
        self._consecutive_bad = 0
        self._supply_low = False                 # the board's SUPPLY_LOW as last seen

    def _handshake(self) -> None:
        opt = self.options
        self._request(sp.STOP, b"", reply=sp.REPLY, quiet=True)     # a board left streaming stops
        self._ser.reset_input_buffer()
        self._deframer.reset()
        body = self._request(sp.HELLO, sp.pack_hello(), reply=sp.IDENTITY)
        ident = sp.parse_identity(body)
        self.identity = ident
        if ident.protocol_version != sp.PROTOCOL_VERSION:
            raise DriverError(f"board {ident.model!r} at {opt.url} speaks serial protocol version "
                              f"{ident.protocol_version}, this vcmd speaks version {sp.PROTOCOL_VERSION}; "
                              "update the firmware or vcmd")
        rate = 1.0 / self.dt
        if rate > ident.max_sample_rate_hz:
            raise DriverError(f"board {ident.model!r} samples at most {ident.max_sample_rate_hz} Hz, "
                              f"the loop asks {rate:g} Hz")
        adc, dac = sp.parse_scaling(self._request(sp.GET_SCALING, b"", reply=sp.SCALING))
        self._map_channels(ident, adc, dac)
        cfg = sp.Configure(sample_rate_mhz=int(round(rate * 1000)),
                           command_timeout_us=int(round(opt.command_timeout_s * 1e6)),
                           adc_channels=tuple(a for c in self._ch for a in (c.voltage_adc, c.current_adc)),
                           encoder_channels=tuple(c.encoder for c in self._ch if c.encoder is not None))
        self._layout = sp.SampleLayout(len(cfg.adc_channels), len(cfg.encoder_channels))
        self._command(sp.CONFIGURE, sp.pack_configure(cfg))
        self._command(sp.OUTPUTS, sp.pack_outputs(False))
        self._send(sp.SET_DAC, sp.pack_set_dac([(d[0], 0) for d in self._dac]))
        self._first_read = True      # START is sent by the first read(): no backlog of stale frames

    def _start(self) -> None:
        try:
            self._command(sp.START, b"")
        except DriverError as err:
            self._fail(type(err), str(err))
            raise self._failed from err
        self._streaming = True
        now = time.monotonic()
        self._last_byte_t = self._drained_at = now
        self._max_silence_s = 0.0
        self._ref = (now, 0)

    def _map_channels(self, ident: sp.Identity, adc: list[sp.AdcScale], dac: list[sp.DacScale]) -> None:
        """Check the channel map against the board and precompute count -> SI conversions."""
        where = f"board {ident.model!r} at {self.options.url}"
        self._conv = []
        self._dac = []
        enc_slot = 2 * len(self._ch)
        for name, c in zip(self.bound, self._ch):
            for key, index, have in (("voltage_adc", c.voltage_adc, len(adc)), ("current_adc", c.current_adc, len(adc)),
                                     ("dac", c.dac, len(dac)), ("encoder", c.encoder, ident.n_encoder)):
                if index is not None and index >= have:
                    raise DriverError(f"channel {name}: {key} {index} does not exist on {where} "
                                      f"(it has {have})")
            va, ia = adc[c.voltage_adc], adc[c.current_adc]
            # a saturated converter reads as the configured range (or as infinity without one),
            # so the supervisor trips on it instead of trusting a clipped value
            v_sat = c.voltage_range_v
            i_sat = c.current_range_a
            enc = None
            if c.encoder is not None:
                enc = enc_slot
                enc_slot += 1
            self._conv.append((c.voltage_scale_v_per_v * va.volts_per_count, c.voltage_scale_v_per_v * va.offset_v,
                               va.min_count, va.max_count, v_sat,
                               c.current_scale_a_per_v * ia.volts_per_count, c.current_scale_a_per_v * ia.offset_v,
                               ia.min_count, ia.max_count, i_sat, enc, c.encoder_m_per_count))
            d = dac[c.dac]
            self._dac.append((c.dac, d.volts_per_code, d.min_code, d.max_code, c.amplifier))

    def _send(self, msg_type: int, body: bytes) -> int:
        seq = self._seq
        self._seq = (seq + 1) & 0xFFFF
        self._ser.write(sp.encode_frame(msg_type, seq, body))
        return seq

    def _request(self, msg_type: int, body: bytes, *, reply: int, quiet: bool = False) -> bytes:
        """Send and wait for the answer of type ``reply`` (other frames are skipped).

        A request without a valid answer within :data:`RESEND_S` is sent again (every request is
        idempotent), so one corrupted reply does not fail a connect; the whole wait is bounded by
        ``connect_timeout_s``.
        """
        opt = self.options
        now = time.monotonic()
        deadline = now + (min(0.2, opt.connect_timeout_s) if quiet else opt.connect_timeout_s)
        sent: set[int] = set()
        resend_at = now
        while now < deadline:
            if now >= resend_at:
                try:
                    sent.add(self._send(msg_type, body))
                except _PORT_ERRORS as err:
                    raise LinkLost(f"cannot write to {opt.url}: {err}") from err
                resend_at = now + RESEND_S
            try:
                data = self._ser.read(self._ser.in_waiting or 1)
            except _PORT_ERRORS as err:
                raise LinkLost(f"{opt.url}: {err}") from err
            chunks = self._deframer.feed(data)
            for k, chunk in enumerate(chunks):
                try:
                    mtype, rseq, rbody = sp.decode_frame(chunk)
                    if mtype != reply:
                        continue
                    if mtype == sp.REPLY:
                        acked, atype, result = sp.parse_reply(rbody)
                        if acked not in sent:
                            continue
                        if result != sp.OK and not quiet:
                            raise DriverError(f"board at {opt.url} refused {sp.TYPE_NAMES.get(msg_type, msg_type)}: "
                                              f"{sp.RESULT_NAMES.get(result, f'error {result}')}")
                except FrameError:
                    continue
                self._leftover = chunks[k + 1:]      # frames that came right after (the first SAMPLEs)
                return rbody
            now = time.monotonic()
        if quiet:
            return b""
        raise DaqTimeout(f"no {sp.TYPE_NAMES[reply]} from {opt.url} within {opt.connect_timeout_s:g} s "
                         f"after {sp.TYPE_NAMES.get(msg_type, msg_type)}; is the board (or "
                         "python -m vcmd.hal.emulators.serial_board) running on that port?")

    def _command(self, msg_type: int, body: bytes) -> None:
        self._request(msg_type, body, reply=sp.REPLY)

    # -- streaming -------------------------------------------------------------------------------
    def frame_lateness_s(self) -> float:
        """How long the frame the next read() returns has been waiting [s]; 0 if none has arrived.

        Called by the job's clock just before each tick (non-blocking).
        """
        if self._failed is not None or self._ser is None or not self._streaming:
            return 0.0
        self._poll(block=False)
        if not self._pending:
            return 0.0
        late = time.monotonic() - self._pending[0][1]
        if late > self.dt:
            self.counters["late_reads"] += 1
        return late if late > 0.0 else 0.0

    @property
    def pacing(self) -> bool:
        """False once the link failed: then nothing arrives to pace the loop."""
        return self._failed is None and self._ser is not None

    def read(self) -> list[float]:
        if self._failed is not None:
            raise self._failed
        if self._ser is None:
            raise LinkLost("serial_adc: read() before open()")
        entered = time.monotonic()
        if self._first_read:
            self._first_read = False
            self._start()
        else:
            # the host's own time per tick (control, write, telemetry), to tell its overruns
            # apart from frames the link delivered late in a burst
            busy = entered - self._returned_at
            self._busy_sum += busy
            self._busy_n += 1
            if busy > self._busy_max:
                self._busy_max = busy
            if busy > self.dt:
                self.counters["host_ticks_over_period"] += 1
        while not self._pending:
            self._poll(block=True)
            if self._failed is not None:
                raise self._failed
        values, _arrival, report = self._pending.popleft()
        out = self.sample
        out[:] = values
        self._returned_at = time.monotonic()
        if report is not None:                  # the board's news of this sample: the tick it came
            raise report                        # (with the sample, which is good)
        return out

    def _poll(self, *, block: bool) -> None:
        """Take what the port has (waiting for at least a byte if ``block``) and decode it."""
        ser = self._ser
        deadline_s = self.options.frame_deadline_periods * self.dt
        if self._leftover:
            chunks, self._leftover = self._leftover, []
            self._handle(chunks, time.monotonic(), fresh=True)
        waited = False
        while True:
            try:
                t = time.monotonic()
                n = ser.in_waiting
                if not n:
                    self._drained_at = t
                if not n and not block:
                    return
                waited = waited or not n
                data = ser.read(n or 1)
            except _PORT_ERRORS as err:
                self._fail(LinkLost, f"{self.options.url}: {err}")
                return
            now = time.monotonic()
            if data:
                silence = now - self._last_byte_t
                if silence > self._max_silence_s:
                    self._max_silence_s = silence
                self._last_byte_t = now
                self._feed(data, now, fresh=waited)
                if self._failed is not None or self._pending or not block:
                    return
            elif now - self._last_byte_t > deadline_s:
                # Silence is declared only if nothing is waiting now: if this thread itself was
                # not running (GIL, scheduler), bytes may have come after the read timed out.
                try:
                    if ser.in_waiting:
                        continue
                except _PORT_ERRORS as err:
                    self._fail(LinkLost, f"{self.options.url}: {err}")
                    return
                self._fail(DaqTimeout, f"no data from {self.options.url} for "
                           f"{(now - self._last_byte_t) / self.dt:.2f} sample periods "
                           f"(limit {self.options.frame_deadline_periods:g})")
                return

    def _feed(self, data: bytes, now: float, *, fresh: bool) -> None:
        overlong = self._deframer.overlong
        chunks = self._deframer.feed(data)
        if self._deframer.overlong != overlong:
            self._bad(self._deframer.overlong - overlong)
        self._handle(chunks, now, fresh=fresh)

    def _handle(self, chunks: list[bytes], now: float, *, fresh: bool) -> None:
        """Decode and dispatch chunks; ``fresh``: they arrived while we waited, i.e. at ``now``."""
        for k, chunk in enumerate(chunks):
            if self._failed is not None:
                return
            try:
                mtype, seq, body = sp.decode_frame(chunk)
                if mtype == sp.SAMPLE:
                    fields = self._layout.parse(body)
                elif mtype == sp.REPLY:
                    fields = sp.parse_reply(body)
                else:
                    fields = None
            except FrameError:
                self._bad(1)
                continue
            self._consecutive_bad = 0
            if mtype == sp.SAMPLE:
                self._on_sample(seq, fields, now, fresh)
            elif mtype == sp.REPLY:
                acked, atype, result = fields
                if atype == sp.OUTPUTS and result == sp.OK:
                    self._outputs_acked = True
                if result != sp.OK:
                    self._fail(DriverError, f"board at {self.options.url} refused "
                               f"{sp.TYPE_NAMES.get(atype, atype)}: {sp.RESULT_NAMES.get(result, result)}")
            else:
                self.counters["frames_unexpected"] += 1

    def _bad(self, n: int) -> None:
        self.counters["frames_bad"] += n
        self._consecutive_bad += n
        if self._consecutive_bad >= self.options.max_bad_frames:
            self._fail(FrameError, f"{self._consecutive_bad} bad frames in a row from {self.options.url} "
                       f"(limit {self.options.max_bad_frames}): CRC or framing errors")

    def _on_sample(self, seq: int, f: tuple, now: float, seen_arrive: bool) -> None:
        c = self.counters
        if self._last_seq is None:
            gap = 0
        else:
            gap = (seq - self._last_seq - 1) & 0xFFFF
            if gap >= 0x8000:
                c["frames_unexpected"] += 1          # old or repeated frame: ignore it
                return
        if gap > self.options.max_sequence_gap:
            self._fail(FrameError, f"{gap} frames lost in a row from {self.options.url} "
                       f"(limit {self.options.max_sequence_gap})")
            return
        status = f[0]
        if status & sp.ST_COMMAND_TIMEOUT:
            self._fail(LinkLost, f"board at {self.options.url} tripped its command timeout "
                       f"({self.options.command_timeout_s * 1e3:g} ms without a host frame) and zeroed its DACs")
            return
        if self._enabled and self._outputs_acked and not status & sp.ST_OUTPUTS_ENABLED:
            self._fail(LinkLost, f"board at {self.options.url} disabled its outputs on its own "
                       f"(status 0x{status:04x})")
            return
        if status & sp.ST_RX_ERROR:
            c["board_rx_errors"] += 1
        if status & sp.ST_SAMPLE_OVERRUN:
            c["board_overruns"] += 1
        if status & sp.ST_DAC_CLAMPED:
            c["dac_clamped"] += 1
        values = self._convert(f)
        self._last_seq = seq
        index = self._index + gap + 1
        self._index = index
        # When did it arrive? If we were waiting for it: now. If it was already waiting: after the
        # port was last seen empty and before now; within that, where the board's clock puts it.
        if seen_arrive:
            self._ref = (now, index)
            arrival = now
        else:
            t_ref, i_ref = self._ref
            arrival = t_ref + (index - i_ref) * self.dt
            lo = self._drained_at
            arrival = now if arrival > now else (lo if arrival < lo else arrival)
        if gap:
            c["frames_lost"] += gap
            c["frames_interpolated"] += gap
            prev = self._last if self._last is not None else values
            for g in range(1, gap + 1):
                w = g / (gap + 1)
                self._pending.append(([p + w * (v - p) for p, v in zip(prev, values)], arrival, None))
        c["frames_good"] += 1
        self._last = values
        self._pending.append((values, arrival, self._supply_report(status, values)))

    def _supply_report(self, status: int, values: list[float]) -> SupplyLost | None:
        """The board's supply flag, as news: a SupplyLost for the sample where it rises (the
        level stays set while the supply is low; one drop is one fault, not one per tick)."""
        low = bool(status & sp.ST_SUPPLY_LOW)
        rose, self._supply_low = low and not self._supply_low, low
        if not rose:
            return None
        self.counters["supply_low"] += 1
        return SupplyLost(f"board at {self.options.url} reports its amplifier supply under its "
                          "undervoltage limit (SAMPLE status SUPPLY_LOW)", sample=values)

    def _convert(self, f: tuple) -> list[float]:
        out = []
        for k, (vs, vo, vmin, vmax, vsat, is_, io, imin, imax, isat, enc, mpc) in enumerate(self._conv):
            vc = f[2 + 2 * k]
            ic = f[3 + 2 * k]
            v = (vsat if vc >= vmax else -vsat) if (vc >= vmax or vc <= vmin) else vo + vs * vc
            i = (isat if ic >= imax else -isat) if (ic >= imax or ic <= imin) else io + is_ * ic
            x = f[2 + enc] * mpc if enc is not None else NAN
            out += (v, i, x)
        return out

    def _fail(self, kind: type, message: str) -> None:
        if self._failed is None:
            now = time.monotonic()
            self._failed = kind(message)
            self.fault_time_s = now
            self.fault_latency_periods = (now - self._last_byte_t) / self.dt
            self._streaming = False

    # -- outputs ---------------------------------------------------------------------------------
    def write(self, amps: Sequence[float]) -> None:
        """Send one SET_DAC (this also feeds the board's command timeout).

        Skipped while newer samples are already queued (catching up after the link delivered a
        burst): the board latches only the newest code at its next sample edge, so a command
        computed from a stale sample would be overwritten before it acted.
        """
        if self._ser is None or self._failed is not None:
            return
        if self._pending:
            self.counters["writes_superseded"] += 1
            return
        entries = []
        for a, (dac, vpc, cmin, cmax, amp) in zip(amps, self._dac):
            if self._enabled:
                code = int(round(amp.volts_for(a) / vpc))
                code = cmax if code > cmax else (cmin if code < cmin else code)
            else:
                code = 0
            entries.append((dac, code))
        try:
            self._send(sp.SET_DAC, sp.pack_set_dac(entries))
        except _PORT_ERRORS as err:
            self._fail(LinkLost, f"cannot write to {self.options.url}: {err}")
            return
        self.counters["writes"] += 1

    def enable(self) -> None:
        if self._ser is None or self._failed is not None:
            return
        self._outputs_acked = False
        try:
            self._send(sp.OUTPUTS, sp.pack_outputs(True))
        except _PORT_ERRORS as err:
            self._fail(LinkLost, f"cannot write to {self.options.url}: {err}")
            return
        self._enabled = True

    def disable(self) -> None:
        """DACs to zero, outputs off. Never raises: a dead link is already safe (board watchdog)."""
        self._enabled = False
        self._outputs_acked = False
        ser = self._ser
        if ser is None:
            return
        try:
            self._send(sp.SET_DAC, sp.pack_set_dac([(d[0], 0) for d in self._dac]))
            self._send(sp.OUTPUTS, sp.pack_outputs(False))
        except _PORT_ERRORS:
            pass  # the safe-state path must not raise; a dead link is made safe by the board's watchdog

    def close(self) -> None:
        self.disable()
        ser = self._ser
        if ser is not None and self._failed is None:
            try:
                self._send(sp.STOP, b"")
            except _PORT_ERRORS:
                pass  # closing a dying port must not raise either
        self._close_port()

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        self._streaming = False
        if ser is not None:
            try:
                ser.close()
            except _PORT_ERRORS:
                pass

    # -- reporting -------------------------------------------------------------------------------
    def sense_spec(self, channel: str) -> SenseSpec:
        c = self.options.channels[channel]
        return SenseSpec(voltage_noise_v=c.voltage_noise_v, current_noise_a=c.current_noise_a,
                         voltage_range_v=c.voltage_range_v, current_range_a=c.current_range_a)

    def status(self) -> dict:
        out = dict(self.counters)
        if self.identity is not None:
            out["board"] = {"model": self.identity.model, "serial_number": self.identity.serial_number,
                            "firmware_version": self.identity.firmware_version,
                            "protocol_version": self.identity.protocol_version}
        out["max_silence_periods"] = self._max_silence_s / self.dt
        out["host_tick_mean_s"] = self._busy_sum / self._busy_n if self._busy_n else None
        out["host_tick_max_s"] = self._busy_max
        out["fault"] = str(self._failed) if self._failed is not None else None
        out["fault_time_monotonic_s"] = self.fault_time_s
        out["fault_latency_periods"] = self.fault_latency_periods
        return out
