"""The serial_adc board's firmware, emulated on a pty with the ``sim`` plant behind its converters.

Run it as::

    python -m vcmd.hal.emulators.serial_board [--link /tmp/vcmd-board0] [--config config/serial-emulated.yaml]

It opens a pty pair, makes ``--link`` a symlink to the slave side (so the
driver opens it as it would ``/dev/ttyACM0``) and then behaves as the
firmware described in ``docs/serial-protocol.md``: handshake, identity and
scaling, configuration, a sample clock of its own (absolute
``time.monotonic`` deadlines), one SAMPLE frame per period, DAC codes latched
at the sample edge, OUTPUTS(0) applied on receipt, and the command timeout
that zeroes the DACs when the host goes quiet.

Behind the ADC and DAC sits :class:`~vcmd.hal.sim.SimDriver` - the same
plant, converter noise and quantisation as ``vcmd run`` on ``sim`` - with the
bench's linear current amplifier turning DAC volts into coil current.

Faults to inject (for tests and for trying the driver's protections):
``--corrupt-rate`` and ``--drop-rate`` (per byte sent), ``--garble-after`` (every
SAMPLE frame fails its CRC from then on), ``--supply-low-after`` (the amplifier's
supply collapses to 0.5 V: SUPPLY_LOW set from then on), ``--stall-after``
(stop sending samples but keep obeying commands), ``--disconnect-after``
(close the pty), ``--protocol-version`` (answer HELLO with another
version), ``--noise-v`` / ``--noise-i`` (extra converter noise).

What happens is reported on stdout as JSON lines (``{"event": ...}``, times
on CLOCK_MONOTONIC, which other processes on the machine share), so a test or
a person can see the DACs go to zero and when.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import random
import select
import signal
import sys
import time
import tty
from dataclasses import dataclass, field, replace
from typing import Callable

from vcmd.errors import VcmdError

from .. import serial_protocol as sp
from ..amplifier import LinearAmplifier
from ..serial_adc import EMULATOR_LINK
from ..sim import AdcOptions, AmplifierOptions, SimDriver, VibrationOptions
from .emulator_process import add_scheduling_arguments, event_emitter, run_like_firmware

DEFAULT_LINK = EMULATOR_LINK          # what serial_adc names in its hint when it is missing
MODEL = "vcmd-emu"
FIRMWARE_VERSION = 1
N_ADC, N_DAC, N_ENCODER = 8, 4, 4
MAX_RATE_HZ = 50_000
DAC_BITS = 16
DAC_RANGE_V = 10.0
IDLE_RATE_HZ = 1000.0          # the sample clock before the host configures one

#: the plant behind the board when no --config names one: sim-xy.yaml's plant
DEFAULT_PLANT = SimDriver.Options(
    stage="biflex-xy", seed=1, amplifier=AmplifierOptions(bandwidth_hz=2000.0, supply_v=24.0),
    adc=AdcOptions(bits=16, voltage_range_v=25.0, current_range_a=2.5, voltage_noise_v=0.0006,
                   current_noise_a=0.000076, voltage_offset_v=0.002, current_offset_a=0.00005),
    vibration=VibrationOptions(force_rms_n=0.0005, bandwidth_hz=20.0))


@dataclass(frozen=True)
class Wire:
    """How one plant channel is wired to the board (the mirror of the driver's channel map)."""

    voltage_adc: int
    current_adc: int
    dac: int
    encoder: int | None = None
    encoder_m_per_count: float = 1e-9
    voltage_scale_v_per_v: float = 1.0
    current_scale_a_per_v: float = 1.0
    amplifier: LinearAmplifier = field(default_factory=LinearAmplifier)


DEFAULT_WIRING = {"x": Wire(voltage_adc=0, current_adc=1, dac=0, encoder=0),
                  "y": Wire(voltage_adc=2, current_adc=3, dac=1, encoder=1)}


@dataclass
class Faults:
    corrupt_rate: float = 0.0       # per byte sent to the host
    drop_rate: float = 0.0          # per byte sent to the host
    stall_after_s: float | None = None       # after START
    disconnect_after_s: float | None = None  # after START
    garble_after_s: float | None = None      # after START: every SAMPLE frame fails its CRC
    supply_low_after_s: float | None = None  # after START: every channel's supply falls to 0.5 V
    protocol_version: int = sp.PROTOCOL_VERSION
    noise_v: float = 0.0
    noise_i: float = 0.0
    seed: int = 1


class Board:
    """The firmware's logic, without I/O: ``receive()`` host bytes, ``tick()`` once per sample period."""

    def __init__(self, plant: SimDriver.Options, wiring: dict[str, Wire], faults: Faults,
                 emit: Callable[..., None]):
        self.plant_options = replace(plant, adc=replace(
            plant.adc, voltage_noise_v=math.hypot(plant.adc.voltage_noise_v, faults.noise_v),
            current_noise_a=math.hypot(plant.adc.current_noise_a, faults.noise_i)))
        self.wiring = wiring
        self.faults = faults
        self.emit = emit
        self.deframer = sp.Deframer()
        self.seq = 0
        self.hello_ok = False
        self.configured: sp.Configure | None = None
        self.layout: sp.SampleLayout | None = None
        self.streaming = False
        self.outputs = False
        self.timeout_latched = False
        self.command_timeout_s = 0.0
        self.last_host_rx = time.monotonic()
        self.last_host_seq = 0
        self.rx_error = False
        self.overrun = False
        self.clamped = False
        self.pending = {w.dac: 0 for w in wiring.values()}     # codes received, latched at the next edge
        self.applied = dict(self.pending)                        # codes on the DAC pins
        self.started_at: float | None = None
        self.last_sample_t: float | None = None
        self.stalled_at: float | None = None
        self.garbled_at: float | None = None
        self.supply_dropped = self.supply_reported = False
        self.counts = {"samples_sent": 0, "host_frames": 0, "host_bad_frames": 0, "overruns": 0, "max_late_s": 0.0}
        self.adc_scales, self.v_conv, self.i_conv = self._scales()
        self.dac_scale = sp.DacScale(DAC_RANGE_V / 2 ** (DAC_BITS - 1), -2 ** (DAC_BITS - 1), 2 ** (DAC_BITS - 1) - 1)
        self._build_plant(IDLE_RATE_HZ)

    # -- converters ------------------------------------------------------------------------------
    def _scales(self):
        """ADC scaling as the firmware reports it: the sim's own LSB at the pins, so counts are exact."""
        adc = self.plant_options.adc
        bits = adc.bits if 0 < adc.bits <= 24 else 24
        half = 2 ** (bits - 1)
        scales = [sp.AdcScale(10.0 / half, 0.0, -half, half - 1) for _ in range(N_ADC)]
        v_conv, i_conv = {}, {}
        for name, w in self.wiring.items():
            vpc_v = adc.voltage_range_v / half / w.voltage_scale_v_per_v
            vpc_i = adc.current_range_a / half / w.current_scale_a_per_v
            scales[w.voltage_adc] = sp.AdcScale(vpc_v, 0.0, -half, half - 1)
            scales[w.current_adc] = sp.AdcScale(vpc_i, 0.0, -half, half - 1)
            v_conv[name] = 1.0 / (vpc_v * w.voltage_scale_v_per_v)   # coil volts -> counts
            i_conv[name] = 1.0 / (vpc_i * w.current_scale_a_per_v)
        return scales, v_conv, i_conv

    def _build_plant(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.sim = SimDriver(self.plant_options, list(self.wiring), dt=self.period)
        self.sim.open()
        self.sim.enable()           # the board, not the sim, decides what reaches the coil
        self.sim.reports_undervoltage = False   # the board says it, in its status word
        self.names = list(self.wiring)
        # per configured ADC channel: (kind, plant slot) to read it from the sim's sample
        self.sources = {}
        for k, name in enumerate(self.names):
            w = self.wiring[name]
            self.sources[w.voltage_adc] = (3 * k, self.v_conv[name])
            self.sources[w.current_adc] = (3 * k + 1, self.i_conv[name])
        self.enc_sources = {w.encoder: (3 * k + 2, 1.0 / w.encoder_m_per_count)
                            for k, (name, w) in enumerate(self.wiring.items()) if w.encoder is not None}

    # -- host -> board ---------------------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> list[bytes]:
        """Handle host bytes; return the frames to send back."""
        out = []
        before = self.deframer.overlong
        chunks = self.deframer.feed(data)
        if self.deframer.overlong != before:
            self.rx_error = True
            self.counts["host_bad_frames"] += self.deframer.overlong - before
        for chunk in chunks:
            try:
                mtype, seq, body = sp.decode_frame(chunk)
            except sp.FrameError:
                self.rx_error = True
                self.counts["host_bad_frames"] += 1
                continue
            self.counts["host_frames"] += 1
            self.last_host_rx = now
            self.last_host_seq = seq
            reply = self._handle(mtype, seq, body, now)
            if reply is not None:
                out.append(reply)
        return out

    def _reply(self, seq: int, mtype: int, result: int) -> bytes:
        return self._frame(sp.REPLY, sp.pack_reply(seq, mtype, result))

    def _frame(self, mtype: int, body: bytes) -> bytes:
        seq = self.seq
        self.seq = (seq + 1) & 0xFFFF
        return sp.encode_frame(mtype, seq, body)

    def _handle(self, mtype: int, seq: int, body: bytes, now: float) -> bytes | None:
        try:
            if mtype == sp.HELLO:
                host = sp.parse_hello(body)
                mine = self.faults.protocol_version
                self.hello_ok = host == mine
                self.emit("hello", host_version=host, board_version=mine, accepted=self.hello_ok)
                return self._frame(sp.IDENTITY, sp.pack_identity(sp.Identity(
                    mine, FIRMWARE_VERSION, N_ADC, N_DAC, N_ENCODER, MAX_RATE_HZ, MODEL, f"EMU-{os.getpid()}")))
            if mtype == sp.STOP:
                if self.streaming:
                    self.streaming = False
                    self.emit("streaming", on=False)
                return self._reply(seq, mtype, sp.OK)
            if not self.hello_ok:
                return self._reply(seq, mtype, sp.NO_HELLO)
            if mtype == sp.GET_SCALING:
                return self._frame(sp.SCALING, sp.pack_scaling(self.adc_scales, [self.dac_scale] * N_DAC))
            if mtype == sp.CONFIGURE:
                return self._reply(seq, mtype, self._configure(sp.parse_configure(body)))
            if mtype == sp.START:
                if self.configured is None:
                    return self._reply(seq, mtype, sp.NOT_CONFIGURED)
                self.streaming = True
                self.sample_seq = 0
                self.started_at = now
                self.stalled_at = None
                self.emit("streaming", on=True, rate_hz=self.rate_hz)
                return self._reply(seq, mtype, sp.OK)
            if mtype == sp.SET_DAC:
                entries = sp.parse_set_dac(body)
                if any(ch >= N_DAC for ch, _ in entries):
                    self.rx_error = True
                    return None
                for ch, code in entries:
                    lo, hi = self.dac_scale.min_code, self.dac_scale.max_code
                    if not lo <= code <= hi:
                        self.clamped = True
                        code = max(lo, min(hi, code))
                    self.pending[ch] = code
                return None                      # no reply: SAMPLE echoes the last host seq
            if mtype == sp.OUTPUTS:
                enable = sp.parse_outputs(body)
                if enable:
                    self.timeout_latched = False
                    if not self.outputs:
                        self.outputs = True
                        self.emit("outputs", enabled=True)
                else:
                    self.outputs_off(now, "host OUTPUTS(0)")
                return self._reply(seq, mtype, sp.OK)
            return self._reply(seq, mtype, sp.UNKNOWN_TYPE)
        except sp.FrameError:
            return self._reply(seq, mtype, sp.BAD_LENGTH)

    def _configure(self, cfg: sp.Configure) -> int:
        if self.streaming:
            return sp.BUSY
        rate = cfg.sample_rate_mhz / 1000.0
        if not 1.0 <= rate <= MAX_RATE_HZ:
            return sp.UNSUPPORTED_RATE
        if any(a >= N_ADC for a in cfg.adc_channels) or any(e >= N_ENCODER for e in cfg.encoder_channels) \
                or cfg.command_timeout_us < 1000:
            return sp.BAD_VALUE
        if rate != self.rate_hz:
            self._build_plant(rate)
        self.configured = cfg
        self.layout = sp.SampleLayout(len(cfg.adc_channels), len(cfg.encoder_channels))
        self.command_timeout_s = cfg.command_timeout_us * 1e-6
        self.emit("configured", rate_hz=rate, command_timeout_s=self.command_timeout_s,
                  adc=list(cfg.adc_channels), encoders=list(cfg.encoder_channels))
        return sp.OK

    def outputs_off(self, now: float, reason: str) -> None:
        """The safe state, applied at once (not at the next sample edge)."""
        was = self.outputs or any(self.applied.values())
        before = dict(self.applied)
        self.outputs = False
        for ch in self.pending:
            self.pending[ch] = 0
            self.applied[ch] = 0
        self._apply()
        if was:
            info = {}
            if self.last_sample_t is not None:
                info["since_last_sample_periods"] = (now - self.last_sample_t) / self.period
            if self.stalled_at is not None:
                info["since_stall_periods"] = (now - self.stalled_at) / self.period
            self.emit("dacs_zero", reason=reason, codes_before=before, period_s=self.period, **info)

    def _apply(self) -> None:
        """DAC codes -> volts -> the bench amplifier -> coil current commands of the plant."""
        amps = []
        for name in self.names:
            w = self.wiring[name]
            if self.outputs:
                volts = self.applied[w.dac] * self.dac_scale.volts_per_code
                amps.append(w.amplifier.amps_for(volts))
            else:
                amps.append(0.0)
        self.sim.write(amps)

    # -- the sample clock ------------------------------------------------------------------------
    def tick(self, now: float) -> bytes | None:
        """One sample period: latch the DACs, sample, watchdog; the SAMPLE frame or None."""
        if self.configured is not None and self.command_timeout_s and not self.timeout_latched \
                and now - self.last_host_rx > self.command_timeout_s:
            if self.outputs or any(self.applied.values()) or any(self.pending.values()):
                self.timeout_latched = True
                quiet = now - self.last_host_rx
                self.outputs_off(now, "command timeout")
                self.emit("command_timeout", quiet_s=quiet, limit_s=self.command_timeout_s)
        if self.faults.supply_low_after_s is not None and not self.supply_dropped and self.streaming \
                and now - self.started_at >= self.faults.supply_low_after_s:
            self.supply_dropped = True
            for name in self.names:
                self.sim.inject("supply_collapse", name, at_s=self.sim.ticks * self.period, supply_v=0.5)
        values = self.sim.read()           # the plant ran the last period with the codes applied then
        if self.outputs:
            for ch, code in self.pending.items():
                self.applied[ch] = code
        self._apply()                      # ... and runs the next one with these
        if not self.streaming:
            return None
        if self.stalled_at is None and self.faults.stall_after_s is not None \
                and now - self.started_at >= self.faults.stall_after_s:
            self.stalled_at = self.last_sample_t if self.last_sample_t is not None else now
            self.emit("stall", last_sample_t=self.stalled_at, period_s=self.period,
                      samples_sent=self.counts["samples_sent"])
        if self.stalled_at is not None:
            return None
        cfg = self.configured
        status = sp.ST_STREAMING
        if self.outputs:
            status |= sp.ST_OUTPUTS_ENABLED
        if self.timeout_latched:
            status |= sp.ST_COMMAND_TIMEOUT
        if self.rx_error:
            status |= sp.ST_RX_ERROR
        if self.overrun:
            status |= sp.ST_SAMPLE_OVERRUN
        if self.clamped:
            status |= sp.ST_DAC_CLAMPED
        if any(self.sim.supply_low(k) for k in range(len(self.names))):
            status |= sp.ST_SUPPLY_LOW
            if not self.supply_reported:
                self.supply_reported = True
                self.emit("supply_low", first_low_sample=self.counts["samples_sent"])
        self.rx_error = self.overrun = self.clamped = False
        counts = []
        for ch in cfg.adc_channels:
            src = self.sources.get(ch)
            scale = self.adc_scales[ch]
            c = int(round(values[src[0]] * src[1])) if src else 0
            if c >= scale.max_count or c <= scale.min_count:
                status |= sp.ST_ADC_OVERRANGE
                c = scale.max_count if c > 0 else scale.min_count
            counts.append(c)
        enc = []
        for ch in cfg.encoder_channels:
            src = self.enc_sources.get(ch)
            enc.append(max(-2 ** 31, min(2 ** 31 - 1, int(round(values[src[0]] * src[1])))) if src else 0)
        body = self.layout.pack(status, self.last_host_seq, counts, enc)
        seq = self.sample_seq
        self.sample_seq = (seq + 1) & 0xFFFF
        self.last_sample_t = now
        self.counts["samples_sent"] += 1
        frame = sp.encode_frame(sp.SAMPLE, seq, body)
        if self.faults.garble_after_s is not None and now - self.started_at >= self.faults.garble_after_s:
            if self.garbled_at is None:
                self.garbled_at = now
                self.emit("garble", period_s=self.period, first_garbled_sample=self.counts["samples_sent"] - 1)
            frame = _garbled(frame)
        return frame


def _garbled(frame: bytes) -> bytes:
    """The frame with one byte of its body changed (never to the 0x00 delimiter): a CRC error."""
    k = len(frame) // 2
    b = frame[k] ^ 0x55 or 0xAA
    return frame[:k] + bytes((b,)) + frame[k + 1:]


class PtyLink:
    """The board's end of the link: a pty master; ``path`` links to the slave the host opens."""

    def __init__(self, path: str, faults: Faults):
        if os.path.lexists(path):
            if not os.path.islink(path):
                raise SystemExit(f"serial_board: {path} exists and is not a symlink; not replacing it")
            if os.path.exists(os.readlink(path)):
                # a live pty behind it: most likely another emulator, which would be cut off unseen
                raise SystemExit(f"serial_board: {path} already links to {os.readlink(path)} (another "
                                 "emulator running?); stop it, remove the link, or pass another --link")
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)               # no echo, no line discipline: bytes pass as they are
        os.set_blocking(self.master, False)
        self.pty = os.ttyname(self.slave)
        tmp = f"{path}.{os.getpid()}.tmp"
        os.symlink(self.pty, tmp)
        os.replace(tmp, path)                # atomic: a host never sees a half-made link
        self.path = path
        self.faults = faults
        self.rng = random.Random(faults.seed)
        self._next_corrupt = self._skip(faults.corrupt_rate)
        self._next_drop = self._skip(faults.drop_rate)
        self.tx_dropped_frames = 0
        self.corrupted = 0
        self.dropped = 0
        self.open = True

    def _skip(self, rate: float) -> float:
        """Bytes until the next fault: geometric, so every byte has probability ``rate``."""
        if rate <= 0:
            return math.inf
        if rate >= 1:
            return 0
        return int(math.log(1.0 - self.rng.random()) / math.log(1.0 - rate))

    def send(self, frame: bytes) -> None:
        if not self.open:
            return
        n = len(frame)
        if self._next_corrupt < n or self._next_drop < n:
            frame = self._inject(bytearray(frame))
        else:
            self._next_corrupt -= n
            self._next_drop -= n
        try:
            os.write(self.master, frame)
        except BlockingIOError:
            self.tx_dropped_frames += 1      # nobody reads the slave: a real UART would lose them too
        except OSError as err:
            if err.errno not in (errno.EIO, errno.EAGAIN):
                raise

    def _inject(self, buf: bytearray) -> bytes:
        out = bytearray()
        for b in buf:
            if self._next_corrupt <= 0:
                b ^= self.rng.randrange(1, 256)
                self.corrupted += 1
                self._next_corrupt = self._skip(self.faults.corrupt_rate)
            else:
                self._next_corrupt -= 1
            if self._next_drop <= 0:
                self.dropped += 1
                self._next_drop = self._skip(self.faults.drop_rate)
                continue
            self._next_drop -= 1
            out.append(b)
        return bytes(out)

    def read(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as err:
            if err.errno == errno.EIO:       # no process has the slave open (we keep ours, so rare)
                return b""
            raise

    def close(self) -> None:
        if not self.open:
            return
        self.open = False
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            if os.path.islink(self.path) and os.readlink(self.path) == self.pty:
                os.unlink(self.path)
        except OSError:
            pass


#: further behind its sample grid than this, the emulator gives up catching up and resynchronises
GIVE_UP_S = 0.1


def run(board: Board, link: PtyLink, emit, *, stop: Callable[[], bool] = lambda: False) -> None:
    """The firmware's main loop: absolute sample deadlines, host bytes handled as they come.

    Like a hardware timer, the sample grid never slips: if the process was not scheduled in time
    it catches up by sampling the missed periods back to back (flagging SAMPLE_OVERRUN), so the
    board's clock keeps the configured rate on average and the plant's time stays exact.
    """
    next_t = time.monotonic()
    period = board.period
    while not stop():
        now = time.monotonic()
        wait = next_t - now
        ready, _, _ = select.select([link.master], [], [], wait if wait > 0 else 0)
        if ready:
            data = link.read()
            if data:
                for frame in board.receive(data, time.monotonic()):
                    link.send(frame)
        if wait > 0:
            continue
        if board.period != period:           # CONFIGURE changed the rate: restart the clock
            period = board.period
            next_t = now
        late = now - next_t
        if late > board.counts["max_late_s"]:
            board.counts["max_late_s"] = late
        if late > period:
            board.overrun = True
            board.counts["overruns"] += 1
        frame = board.tick(now)
        if frame is not None:
            link.send(frame)
        next_t += period
        if now - next_t > GIVE_UP_S:
            next_t = now + period
        f = board.faults
        if board.started_at is not None and f.disconnect_after_s is not None \
                and now - board.started_at >= f.disconnect_after_s:
            board.outputs_off(now, "disconnect")
            emit("disconnect", last_sample_t=board.last_sample_t, period_s=board.period,
                 samples_sent=board.counts["samples_sent"])
            link.close()
            return


def _load(config_path: str | None):
    """Plant options, wiring and default link from a vcmd config (or the built-in defaults)."""
    if config_path is None:
        return DEFAULT_PLANT, dict(DEFAULT_WIRING), DEFAULT_LINK
    from vcmd.config import load

    cfg = load(config_path)
    plant, wiring, link = DEFAULT_PLANT, dict(DEFAULT_WIRING), DEFAULT_LINK
    for dev in cfg.devices.values():
        if dev.driver == "sim":
            plant = dev.options
        elif dev.driver == "serial_adc":
            o = dev.options
            link = o.url
            wiring = {name: Wire(c.voltage_adc, c.current_adc, c.dac, c.encoder, c.encoder_m_per_count,
                                 c.voltage_scale_v_per_v, c.current_scale_a_per_v, c.amplifier)
                      for name, c in o.channels.items()}
    missing = [n for n in wiring if n not in SimDriver.channels(plant)]
    if missing:
        raise SystemExit(f"serial_board: the plant has no channel {missing[0]!r} for the board to wire")
    return plant, wiring, link


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m vcmd.hal.emulators.serial_board",
                                description="Emulate a serial_adc ADC/DAC board on a pty, with the sim plant "
                                            "behind its converters. Events are printed as JSON lines.")
    p.add_argument("--link", help=f"symlink to create to the pty slave (default: the config's url, else {DEFAULT_LINK})")
    p.add_argument("--config", help="vcmd config: its serial_adc device gives the wiring and link, "
                                    "its sim device (if any) the plant")
    p.add_argument("--corrupt-rate", type=float, default=0.0, metavar="P", help="flip each byte sent with probability P")
    p.add_argument("--drop-rate", type=float, default=0.0, metavar="P", help="drop each byte sent with probability P")
    p.add_argument("--stall-after", type=float, metavar="S", help="stop sending samples S seconds after START")
    p.add_argument("--disconnect-after", type=float, metavar="S", help="close the pty S seconds after START, and exit")
    p.add_argument("--garble-after", type=float, metavar="S",
                   help="from S seconds after START, corrupt every SAMPLE frame (an EMI burst that does not end)")
    p.add_argument("--supply-low-after", type=float, metavar="S",
                   help="S seconds after START, collapse the amplifier's supply to 0.5 V on every channel "
                        "(SUPPLY_LOW set from then on)")
    p.add_argument("--protocol-version", type=int, default=sp.PROTOCOL_VERSION, metavar="N",
                   help="protocol version to claim in IDENTITY (to test refusal)")
    p.add_argument("--noise-v", type=float, default=0.0, metavar="V", help="extra 1-sigma voltage noise")
    p.add_argument("--noise-i", type=float, default=0.0, metavar="A", help="extra 1-sigma current noise")
    p.add_argument("--seed", type=int, default=1, help="seed of the fault injection")
    add_scheduling_arguments(p, "a board")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    for name in ("corrupt_rate", "drop_rate"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise SystemExit(f"serial_board: --{name.replace('_', '-')} must be in [0, 1]")
    try:
        plant, wiring, link_default = _load(args.config)
    except (VcmdError, OSError) as err:
        raise SystemExit(f"serial_board: {err}") from None
    faults = Faults(corrupt_rate=args.corrupt_rate, drop_rate=args.drop_rate, stall_after_s=args.stall_after,
                    disconnect_after_s=args.disconnect_after, garble_after_s=args.garble_after,
                    supply_low_after_s=args.supply_low_after,
                    protocol_version=args.protocol_version, noise_v=args.noise_v, noise_i=args.noise_i,
                    seed=args.seed)
    emit = event_emitter(sys.stdout)
    board = Board(plant, wiring, faults, emit)
    try:
        link = PtyLink(args.link or link_default, faults)
    except OSError as err:
        raise SystemExit(f"serial_board: cannot make the link {args.link or link_default}: {err.strerror}") from None
    stopping = []

    def on_signal(signum, frame):
        stopping.append(signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    run_like_firmware("serial_board", args, emit)
    emit("ready", link=link.path, pty=link.pty, pid=os.getpid(), protocol_version=faults.protocol_version)
    try:
        run(board, link, emit, stop=lambda: bool(stopping))
    finally:
        board.outputs_off(time.monotonic(), "board shutting down")
        link.close()
        emit("exit", samples_sent=board.counts["samples_sent"], host_frames=board.counts["host_frames"],
             host_bad_frames=board.counts["host_bad_frames"], overruns=board.counts["overruns"],
             max_late_s=board.counts["max_late_s"],
             bytes_corrupted=link.corrupted, bytes_dropped=link.dropped, tx_dropped_frames=link.tx_dropped_frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
