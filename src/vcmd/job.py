"""``vcmd run``: one job from start to finish, without a daemon.

The sequence is the one a careful person follows at the bench:

1. open the devices with every output at zero and disabled;
2. hold disabled for ``loop.settle_s`` (at least 1.5 periods of the stage's
   resonance) while the converters' offsets are
   averaged (the amplifier is off, so the mean readings *are* the offsets),
   and longer if the stage is still ringing from a previous job (its
   back-EMF shows in the voltage), up to ``MAX_REST_WAIT_S``;
3. enable: the reference starts at the estimate, the integrator at zero;
4. run the scan, which blends in smoothly from where the stage is;
5. disable, flush the recording, close the devices - on every exit path.

After a fault the job records a little longer (``AFTER_FAULT_S``) so the
recording shows what the stage did, then stops.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

from .clock import make_clock
from .config import Config
from .controller import Controller, build_devices
from .errors import VcmdError
from .preflight import check_rate
from .realtime import RealtimeSession
from .scan_check import check_scan
from .telemetry import Telemetry
from .telemetry_process import ProcessTelemetry
from .trajectory import Scan, parse_scan

AFTER_FAULT_S = 0.2
#: how long a job waits, disabled, for a stage still ringing from a previous job to come to rest
MAX_REST_WAIT_S = 30.0
DEFAULT_SCAN = "hold"
#: the signals that end a job (Ctrl-C; SIGTERM and SIGHUP under vcmd.cli.common.signals_interrupt)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _HeldSignals:
    """Hold :data:`STOP_SIGNALS` while the job makes the bench safe; deliver them afterwards.

    A signal that arrives in the job's ``finally`` (a ``kill`` while the recording drains, a
    second Ctrl-C) would otherwise raise there and skip every step after it: devices left
    open, the telemetry writer not stopped, its shared memory not released (``SharedMemory.
    __del__`` then prints a traceback at exit). Held, it is only noted; :meth:`release` puts
    the handlers back and raises it again, so it has its usual effect once the steps are done
    (KeyboardInterrupt, or the default action of a signal nobody handles).

    The handlers are swapped rather than the signals masked: a process-directed signal goes to
    any thread that does not mask it (numpy's BLAS threads, for one), and Python runs the
    handler in the main thread all the same. Off the main thread nothing is held: no handler
    can be set there, and none runs there either.
    """

    def __init__(self) -> None:
        self.caught: list[int] = []
        self._previous: dict = {}
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                if signal.getsignal(sig) not in (signal.SIG_IGN, None):
                    self._previous[sig] = signal.signal(sig, self._note)

    def _note(self, signum, frame) -> None:
        self.caught.append(signum)

    def release(self) -> bool:
        """Put the handlers back and raise what was held; True if that raised KeyboardInterrupt."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}
        caught, self.caught = self.caught, []
        for sig in dict.fromkeys(caught):            # each signal once, in the order it came
            try:
                signal.raise_signal(sig)
            except KeyboardInterrupt:
                return True
        return False


@dataclass
class JobResult:
    summary: dict
    faults: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.faults


def resolve_scan(config: Config, spec: str | None, duration: float | None) -> Scan:
    scan = parse_scan(spec or config.scan or DEFAULT_SCAN, list(config.axes))
    if duration is not None:
        scan.duration_s = duration
    return scan


def run_job(config: Config, scan: Scan, *, record: str | None = None,
            progress: Callable[[float, float], None] | None = None,
            virtual: bool | None = None,
            excitations: Mapping[str, Callable[[float], float]] | None = None) -> JobResult:
    """Run ``scan`` on ``config``'s devices; return the summary (errors vs the true position).

    ``excitations`` drives the named axes open loop (commissioning, ``vcmd identify``) with a
    current ``f(t)`` [A], ``t`` counted from the moment the job enables.
    """
    virtual = config.virtual_time() if virtual is None else virtual
    dt = config.dt
    devices = build_devices(config)
    rows = int(config.telemetry.ring_s / dt)
    axes = list(config.axes)
    clock = make_clock(virtual, dt, config.loop.realtime, devices.values())
    scan_ticks = int(round(scan.duration_s / dt))
    rest_wait = int(round(MAX_REST_WAIT_S / dt))
    enabled_at = None
    notes: list[str] = []
    opened = []
    interrupted = False
    faulted = False
    wall0 = time.perf_counter()
    realtime_held = contextlib.ExitStack()    # the session's settings, given back in finally
    # From the shared-memory ring on, the stop signals are held until the try below, whose
    # finally releases the ring: one arriving in between is taken there, as an interrupt.
    held = _HeldSignals()
    try:
        # A recording is written by a process of its own, off the loop's interpreter lock, which
        # outlives a SIGKILLed job and drains what the loop had pushed. In virtual time it is
        # lossless (the loop waits for it); without a recording a thread keeps the statistics.
        if not virtual:
            telemetry = ProcessTelemetry(axes, rows)
        elif record is not None:
            telemetry = ProcessTelemetry(axes, rows, lossless=True)
        else:
            telemetry = Telemetry(axes, rows, lossless=True)
        try:
            controller = Controller(config, devices, telemetry)
            # scheduling, switch interval, gc.freeze, the clock and the overrun rule
            # (vcmd.realtime); nothing is applied until the session is entered
            session = RealtimeSession(clock, realtime=config.loop.realtime,
                                      max_consecutive_overruns=config.loop.max_consecutive_overruns,
                                      controller=controller)
            # refused before any device opens, with the daemon's own check: the stage starts at
            # rest, at its flexure's rest position (or the nearest limit), and blends in from there
            check_scan(scan, controller.by_name, rate_hz=config.loop.rate_hz,
                       starts={a.name: min(max(0.0, a.x_low), a.x_high) for a in controller.axes})
        except BaseException:
            telemetry.stop()                      # a shared-memory ring is not left behind
            raise
        settle = controller.settle_ticks
        total = settle + scan_ticks               # grows if the stage needs time to come to rest
        stop_at = settle + rest_wait + scan_ticks  # until enable sets it
    except BaseException:
        if held.release():                        # a held interrupt is raised on top of the error
            raise KeyboardInterrupt
        raise
    rate_check = None
    try:
        if held.release():                        # one arrived during set-up: nothing was driven
            raise KeyboardInterrupt
        if not virtual:
            # does this machine hold the rate? measured before any device opens: refused in one
            # line that says what to do, rather than a "loop overrun" fault mid-scan
            rate_check = check_rate(config)
            if not rate_check.ok and not config.loop.unsafe_skip_rate_check:
                raise VcmdError(rate_check.message())
        for dev in devices.values():
            dev.open()
            opened.append(dev)
        telemetry.record_to(record)
        # after the devices open (an emulator they start must not inherit the loop's scheduling)
        # and before telemetry.start(): the writer process is told which CPUs the loop left it
        # (it gives up the loop's SCHED_FIFO itself, having no interpreter lock to share)
        realtime_held.enter_context(session)
        telemetry.writer_cpus = session.scheduling.other_cpus
        telemetry.start()
        session.start()
        realtime = clock.realtime
        supervisor = controller.supervisor
        sampled_at = None
        n = 0
        while n < stop_at:
            if realtime:
                # (virtual time: every tick is on time; nothing to wait for, no overrun to count)
                session.wait(n)                   # counts, resyncs, trips a lost rate (vcmd.realtime)
                # host deadlines: a late tick reads its (host-polled) converters late, and the
                # estimators are told when (Controller.tick); a device-paced clock's samples
                # are not late, and it has no woke_at
                sampled_at = clock.woke_at
            if enabled_at is None and n >= settle and not supervisor.faults:
                at_rest = controller.at_rest()
                if at_rest or n >= settle + rest_wait:
                    if not at_rest:
                        notes.append(f"the stage was still moving after {MAX_REST_WAIT_S:g} s disabled: "
                                     "enabled without zeroing the offsets")
                    elif n > settle:
                        notes.append(f"waited {(n - settle) * dt:.2f} s for the stage to come to rest")
                    controller.enable()
                    controller.start_scan(scan)
                    for name, f in (excitations or {}).items():
                        controller.set_excitation(name, lambda t, f=f, t0=controller.t: f(t - t0))
                    enabled_at = n
                    total = stop_at = n + scan_ticks
            if realtime:
                controller.tick(sampled_at)
                n += 1
            else:
                # virtual time: a block of ticks up to the next thing this loop does (the enable,
                # a progress report, the end), inside the kernel when it can (Controller.run_virtual)
                until = stop_at
                if enabled_at is None and not supervisor.faults:
                    until = min(until, max(settle, n + 1))
                if progress is not None:
                    until = min(until, (n | 1023) + 1)
                n += controller.run_virtual(until - n)
            if supervisor.faults and not faulted:
                faulted = True
                stop_at = min(stop_at, n + int(AFTER_FAULT_S / dt)) if enabled_at is not None else n
            if progress is not None and not n & 1023:
                progress(n * dt, total * dt)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        # every step on its own: a failing one must not keep the next from making the bench safe,
        # and a signal arriving now must not cut them short (held, then delivered at the end)
        held = _HeldSignals()
        try:
            controller.disable()
            for dev in opened:
                dev.disable()                      # never raises, by contract
            try:
                telemetry.stop()
            finally:
                try:
                    for dev in opened:
                        dev.close()
                finally:
                    realtime_held.close()
        finally:
            if held.release():
                interrupted = True
    wall = time.perf_counter() - wall0
    sim_time = controller.n * dt
    summary = {
        "config": config.source,
        "scan": scan.spec,
        "axes": {name: {**telemetry.stats[name].summary(),
                        "resistance_estimate_ohm": _finite(getattr(a.est, "resistance_ohm", None)),
                        "estimator": a.est.kind}
                 for name, a in controller.by_name.items()},
        "ticks": controller.n,
        "rate_hz": config.loop.rate_hz,
        "overruns": session.monitor.count,
        "missed_ticks": session.missed_ticks,
        "max_lateness_s": session.monitor.worst_s,
        "overrun_detail": session.monitor.as_dict(),
        "sim_time_s": sim_time,
        "wall_time_s": wall,
        "realtime_factor": sim_time / wall if wall > 0 else None,
        "virtual_time": virtual,
        "scheduling": session.scheduling.as_dict(),
        "rate_check": rate_check.as_dict() if rate_check else None,
        "telemetry_dropped_rows": telemetry.dropped,
        "recording": record,
        "recorded_rows": telemetry.rows_recorded,
        "recording_fsyncs": getattr(telemetry, "fsyncs", 0),   # one after each fault: kept on disk
        "recording_error": telemetry.write_error,
        "faults": [f.as_dict() for f in controller.faults],
        "devices": {name: dev.status() for name, dev in devices.items()},
        "interrupted": interrupted,
        "notes": notes,
    }
    return JobResult(summary=summary, faults=list(controller.faults))


def _finite(value):
    return value if isinstance(value, float) and math.isfinite(value) else None
