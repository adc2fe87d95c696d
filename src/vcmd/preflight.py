"""Does this machine hold the configured rate? Measured before a real-time loop starts.

A loop that cannot finish its tick within the period does not control the
stage at the rate it was tuned for: it falls behind, then latches "loop
overrun" mid-scan, with the stage moving. So ``vcmd serve`` and ``vcmd run``
in real time first measure what a tick of *their own config* costs on this
machine, and what the machine's wake-up jitter is at that rate, and refuse
to enable when the two do not fit the period with margin. The refusal is one
line that says what to do::

    10 kHz needs a tick under 58 us (60% of the period, less 2 us wake-up), 90 % of them under
    96 us; this machine takes 56 us (p90 130 us, p99 216 us): set loop.rate_hz to 5000 or less,
    or see `vcmd bench` (loop.unsafe_skip_rate_check: true runs anyway)

The rule (docs/daemon.md, "Rate check"): the median tick plus the median
wake-up lateness of a bare loop must fit in :data:`TICK_SHARE` of the period,
and the 90th percentiles of both in the whole period. The rest of the period
is left to the operating system, the server thread and the recording. The
tail is judged at p90, not p99: in half a second of measurement the 1 % tail
is a handful of ticks that one passing preemption decides (an 0.9 ms p99
wake-up was measured at 2 kHz on a loaded 2-CPU VM, whose loop then held its
rate), while the loop's own overrun rule tolerates such blemishes and trips
only on a run of late ticks. ``loop.unsafe_skip_rate_check: true`` runs anyway.

The tick is measured in virtual time on a controller built like the loop's,
ticking a Lissajous scan (estimator, trajectory, feedforward, PID, every
protection and the telemetry push all do real work). For a simulated device
the simulator's plant is part of the tick, as it is in the loop. A real
device cannot be opened twice, so it is stood in for by the simulator on the
axes' own model, and its read is left out: a real driver's I/O (a frame from
a board, a PDO) is not measured here; ``vcmd bench`` on the bench measures it.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from .clock import apply_realtime, release_realtime
from .config import Config, DeviceConfig

#: the share of the period a median tick (plus wake-up jitter) may take
TICK_SHARE = 0.6
#: ticks timed, and how long the bare loop's wake-ups are sampled
TICKS = 3000
JITTER_S = 0.2
#: rates offered when the configured one does not fit, highest first
RATE_LADDER_HZ = (20_000, 10_000, 8_000, 5_000, 4_000, 2_500, 2_000, 1_000, 500, 250, 100)


@dataclass(frozen=True)
class RateCheck:
    """What was measured [s], and whether it fits the period."""

    rate_hz: float
    tick_p50_s: float
    tick_p90_s: float
    tick_p99_s: float
    jitter_p50_s: float
    jitter_p90_s: float
    includes_driver_io: bool

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def fits(self, rate_hz: float | None = None) -> bool:
        period = 1.0 / (rate_hz or self.rate_hz)
        return (self.tick_p50_s + self.jitter_p50_s <= TICK_SHARE * period
                and self.tick_p90_s + self.jitter_p90_s <= period)

    @property
    def ok(self) -> bool:
        return self.fits()

    def suggested_rate_hz(self) -> float | None:
        """The highest rate of :data:`RATE_LADDER_HZ`, below the configured one, that fits
        (None when the configured rate fits, or none does)."""
        if self.ok:
            return None
        for rate in RATE_LADDER_HZ:
            if rate < self.rate_hz and self.fits(rate):
                return float(rate)
        return None

    def message(self) -> str:
        """One line: what the rate needs, what the machine takes, and what to do."""
        need = TICK_SHARE * self.period_s - self.jitter_p50_s
        tail = self.period_s - self.jitter_p90_s
        rate = f"{self.rate_hz / 1000:g} kHz" if self.rate_hz >= 1000 else f"{self.rate_hz:g} Hz"
        head = (f"{rate} needs a tick under {max(need, 0) * 1e6:.0f} us ({TICK_SHARE:.0%} of the period, "
                f"less {self.jitter_p50_s * 1e6:.0f} us wake-up), 90 % of them under "
                f"{max(tail, 0) * 1e6:.0f} us; this machine takes {self.tick_p50_s * 1e6:.0f} us "
                f"(p90 {self.tick_p90_s * 1e6:.0f} us, p99 {self.tick_p99_s * 1e6:.0f} us)")
        if self.ok:
            return head
        suggest = self.suggested_rate_hz()
        what = f"set loop.rate_hz to {suggest:g} or less" if suggest else "this machine cannot hold a loop"
        return f"{head}: {what}, or see `vcmd bench` (loop.unsafe_skip_rate_check: true runs anyway)"

    def as_dict(self) -> dict:
        return {"rate_hz": self.rate_hz, "ok": self.ok, "tick_p50_s": self.tick_p50_s,
                "tick_p90_s": self.tick_p90_s, "tick_p99_s": self.tick_p99_s,
                "jitter_p50_s": self.jitter_p50_s, "jitter_p90_s": self.jitter_p90_s,
                "includes_driver_io": self.includes_driver_io,
                "suggested_rate_hz": None if self.ok else self.suggested_rate_hz(),
                "message": self.message()}


def stand_in_config(config: Config) -> tuple[Config, bool]:
    """``config`` with each real device replaced by the simulator on the axes' own model.

    Returns the config and whether every device was simulated already (so a tick's device
    read is part of what the loop pays).
    """
    from .hal.sim import CoilOverride, SimChannelOptions, SimDriver, StageOverride

    devices = dict(config.devices)
    every_simulated = True
    for name, dev in config.devices.items():
        if getattr(dev.driver_class, "simulated", False):
            continue
        every_simulated = False
        channels = {}
        for axis in config.axes.values():
            if axis.sense.device == name or axis.drive.device == name:
                plant = SimChannelOptions(coil=CoilOverride(**dataclasses.asdict(axis.coil)),
                                          stage=StageOverride(**dataclasses.asdict(axis.stage)))
                for ref in (axis.sense, axis.drive):
                    if ref.device == name:
                        channels[ref.channel] = plant
        devices[name] = DeviceConfig("sim", SimDriver.Options(channels=channels), SimDriver)
    return dataclasses.replace(config, devices=devices), every_simulated


def measure_tick(config: Config, ticks: int = TICKS) -> tuple[np.ndarray, bool]:
    """Per-tick cost [s] of ``config``'s loop in virtual time; and whether it includes device I/O."""
    from .bench import virtual_part

    stand_in, every_simulated = stand_in_config(config)
    part = virtual_part(stand_in, ticks, stages=False, samples=True)
    return (part["tick_s"] if every_simulated else part["tick_excluding_read_s"]), every_simulated


def measure_jitter(dt: float, seconds: float = JITTER_S, spin_s: float = 0.00005) -> np.ndarray:
    """Wake-up lateness [s] of waits for deadlines one period ``dt`` after each wake-up, as the
    loop waits (sleep, then spin the last ``spin_s``), at the calling thread's scheduling: call
    it after :func:`vcmd.clock.apply_realtime`.

    Each deadline is set from the last wake-up, not on a fixed grid, so what is measured is the
    machine's oversleep alone, whatever the rate: on a grid, a machine that cannot keep up piles
    lateness on lateness, and that says nothing about a lower rate it could hold.
    """
    n = max(100, int(seconds / dt))
    late = np.empty(n)
    mono, sleep = time.monotonic, time.sleep
    for k in range(n):
        deadline = mono() + dt
        ahead = deadline - mono() - spin_s
        if ahead > 0:
            sleep(ahead)
        now = mono()
        while now < deadline:
            now = mono()
        late[k] = now - deadline
    return late


def check_rate(config: Config, ticks: int = TICKS) -> RateCheck:
    """Measure this machine against ``config``'s rate (about half a second).

    Measured at the scheduling the loop asks for (``loop.realtime``), given back afterwards.
    Call it before the devices open: a device with a watchdog (a CAN drive's heartbeat
    consumer) must not wait out the measurement.
    """
    sched = apply_realtime(config.loop.realtime)
    try:
        tick, with_io = measure_tick(config, ticks)
        late = measure_jitter(config.dt, spin_s=config.loop.realtime.spin_s)
    finally:
        release_realtime(sched)
    p50, p90, p99 = (float(x) for x in np.percentile(tick, [50, 90, 99]))
    j50, j90 = (float(x) for x in np.percentile(late, [50, 90]))
    return RateCheck(rate_hz=config.loop.rate_hz, tick_p50_s=p50, tick_p90_s=p90, tick_p99_s=p99,
                     jitter_p50_s=j50, jitter_p90_s=j90, includes_driver_io=with_io)


__all__ = ["RateCheck", "check_rate", "measure_tick", "measure_jitter", "stand_in_config", "TICK_SHARE"]
