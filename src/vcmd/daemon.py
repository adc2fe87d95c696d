"""``vcmd serve``: the controller as a service - the loop thread, its commands, its shutdown.

Threads and who may do what::

    main      set-up, signals, journal, STATUS= lines, shutdown and teardown
    loop      clock.wait -> controller.tick -> apply queued commands -> WATCHDOG=1
    server    the control socket (vcmd.server): parses and validates requests
    recorder  a process of its own (vcmd.telemetry_process): drains the ring, opens, writes
              and closes recordings; a reader thread takes its answers and sees it die

The loop thread owns the controller. Other threads never call into it; they
*queue* a command (a closure) that the loop runs between two ticks, at most
:data:`COMMANDS_PER_TICK` per tick, and get the reply through a callback. A
client can therefore never block or stall the loop: the worst a flood of
requests does is wait its turn. Reads for ``status`` are attribute reads of
plain floats, safe under the GIL without stopping the loop.

Safety (docs/architecture.md): every axis starts disabled and a restart never enables
one; ``WATCHDOG=1`` is sent only from the loop thread after a good tick
(completed, not late by more than :data:`GOOD_TICK_LATENESS_S`); on SIGTERM,
SIGINT or SIGHUP every enabled axis is brought to rest at zero current (reference
blended to the flexure's rest position, then the current ramped to zero),
the amplifiers are disabled, the recording is flushed and closed, and the
process exits 0.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import signal
import threading
import time
import traceback
from typing import Any, Callable

from . import journal as jl
from .clock import make_clock
from .config import Config
from .controller import Controller, build_devices
from .errors import VcmdError
from .notify import Notifier
from .preflight import check_rate
# RESYNC_PERIODS: named here too, for the tests that account for the ticks the loop gives up
from .realtime import RESYNC_PERIODS, RealtimeSession  # noqa: F401
from .telemetry_process import ProcessTelemetry

COMMANDS_PER_TICK = 2
#: a tick later than this is not "good": no watchdog ping for it
GOOD_TICK_LATENESS_S = 0.02
#: after the shutdown ramp: ticks held disabled, so the recording's last ticks show zero current
TAIL_TICKS = 20
RATE_WINDOW_S = 0.5
STATUS_EVERY_S = 5.0
#: how long another thread may hold the GIL once the loop wants it. Shorter than vcmd run's
#: (vcmd.realtime.SWITCH_INTERVAL_S) because the daemon has a server thread that may be
#: busy for seconds (a request flood): at 200 us the fuzz test missed ~1000 ticks, at 50 us 0-100.
DAEMON_SWITCH_INTERVAL_S = 0.00005
#: how long a client's record start or stop waits for the recorder process (a stalled disk, a
#: full one: the client is told, the daemon goes on)
RECORD_TIMEOUT_S = 5.0
#: how long the shutdown waits for the recorder's last answer; past it, the recorder finishes
#: the file on its own and the daemon exits without it
RECORDER_STOP_S = 3.0
#: ... but no later than this after the stop began (SIGTERM), however long the ramp took, so the
#: whole stop stays inside the unit's TimeoutStopSec=5s with room for the interpreter's exit: with
#: one busy loop per core (a slower machine's stand-in) a stalled recorder's stop took 5.05 s
#: with the fixed 3 s wait (tests/test_daemon_hostile.py, case 2)
STOP_BUDGET_S = 3.5
EXIT_OK, EXIT_CONFIG, EXIT_SOFTWARE = 0, 1, 70


class LoopStats:
    """Counters the loop thread keeps and the server thread reads."""

    def __init__(self) -> None:
        self.started = False
        self.ticks = 0
        self.overruns = 0
        self.missed_ticks = 0
        self.worst_lateness_s = 0.0
        self.window_worst_lateness_s = 0.0
        self.measured_rate_hz = math.nan
        self.last_tick_wall = math.nan
        self.last_window_lateness_s = 0.0
        self.watchdog_pings = 0
        self.last_ping_wall = math.nan
        self.commands_applied = 0


class Daemon:
    def __init__(self, config: Config, *, journal: jl.Journal, notifier: Notifier,
                 recordings_dir: str | None = None):
        self.config = config
        self.journal = journal
        self.notifier = notifier
        self.recordings_dir = recordings_dir or config.daemon.recordings_dir
        self.dt = config.dt
        self.devices = build_devices(config)
        # the writer in its own process: off the loop's interpreter lock (benchmarks/bench_gil.py)
        self.telemetry = ProcessTelemetry(list(config.axes), int(config.telemetry.ring_s / self.dt))
        self.telemetry.on_writer_exit = self._recorder_died
        self.record_timeout_s = RECORD_TIMEOUT_S
        self.controller = Controller(config, self.devices, self.telemetry)
        self.controller.on_fault = self._on_fault
        self.axis_names = list(config.axes)
        #: what each axis is doing: disabled, hold, move, scan, stop, identify, shutdown
        self.activity = {a: "disabled" for a in self.axis_names}
        self._timers: dict[str, tuple[float, Callable[[], None]]] = {}   # axis -> (t, action)
        self.stats = LoopStats()
        #: the loop's clock, scheduling and overrun rule, as in vcmd run (vcmd.realtime): a run
        #: of loop.max_consecutive_overruns late ticks is logged, and trips while an axis is
        #: enabled; entered by run() on the main thread, so every thread inherits its scheduling
        self.session = RealtimeSession(
            make_clock(False, self.dt, config.loop.realtime, self.devices.values()),
            realtime=config.loop.realtime, max_consecutive_overruns=config.loop.max_consecutive_overruns,
            switch_interval_s=DAEMON_SWITCH_INTERVAL_S, controller=self.controller,
            on_rate_lost=self._rate_lost)
        self.monitor = self.session.monitor
        self.inbox: collections.deque = collections.deque()
        self.events: collections.deque = collections.deque()   # loop -> main (identify finished...)
        self.simulated = all(getattr(d.driver_class, "simulated", False) for d in config.devices.values())
        self.state = "starting"
        self.scheduling = None
        self._shutdown = threading.Event()
        self._hard_stop = False
        self._loop_done = threading.Event()
        self._loop_error: BaseException | None = None
        self._stall_s = 0.0
        self._opened: list = []
        self.identify_recording: str | None = None
        #: the machine's measured tick against the rate (vcmd.preflight), and why enable is refused
        self.rate_check = None
        self.enable_refusal: str | None = None

    # -- the loop thread -----------------------------------------------------------------------
    def _rate_lost(self, reason: str) -> None:
        self.journal.post(jl.WARNING, f"loop: {reason}", key="overrun-run", interval=30.0)

    def _loop(self) -> None:
        try:
            self._run_loop()
        except Exception as err:         # a bug: make the outputs safe, then let main report it
            self._loop_error = err
            for dev in self._opened:
                dev.disable()
        finally:
            self._loop_done.set()

    def _run_loop(self) -> None:
        ctl, stats, inbox, dt = self.controller, self.stats, self.inbox, self.dt
        notifier = self.notifier
        ping_every = notifier.ping_interval_s
        session = self.session
        clock = session.clock
        session.start()
        mono = time.monotonic
        window_n, window_t = 0, mono()
        next_ping = mono()
        n = 0
        shutdown_started = False
        tail = -1
        while True:
            late = session.wait(n)                # counts, resyncs, trips a lost rate (vcmd.realtime)
            # host deadlines: a late tick is a late sample, and the estimators step over the
            # time that really passed; a device-paced clock's samples are on the board's clock
            # (nominal), and it has no woke_at
            ctl.tick(clock.woke_at)
            n += 1
            now = mono()
            stats.ticks = n
            stats.last_tick_wall = now
            stats.overruns = session.monitor.count
            stats.missed_ticks = session.missed_ticks
            if late > stats.window_worst_lateness_s:
                stats.window_worst_lateness_s = late
            if n - window_n >= RATE_WINDOW_S / dt:
                stats.measured_rate_hz = (n - window_n) / (now - window_t)
                stats.worst_lateness_s = max(stats.worst_lateness_s, stats.window_worst_lateness_s)
                stats.last_window_lateness_s = stats.window_worst_lateness_s
                stats.window_worst_lateness_s = 0.0
                window_n, window_t = n, now
                if stats.overruns:
                    self.journal.post(jl.WARNING, f"loop: {stats.overruns} overruns so far, worst lateness "
                                                  f"{stats.worst_lateness_s * 1e6:.0f} us",
                                      key="overruns", interval=30.0)
            if not stats.started:
                stats.started = True
            # the watchdog: from this thread only, after a good tick
            if ping_every is not None and now >= next_ping and late <= GOOD_TICK_LATENESS_S:
                if notifier.watchdog():
                    stats.watchdog_pings += 1
                    stats.last_ping_wall = now
                next_ping = now + ping_every
            # between ticks: queued commands, then timed transitions
            k = 0
            while inbox and k < COMMANDS_PER_TICK and not shutdown_started:
                thunk, done = inbox.popleft()
                done(self._apply(thunk))
                k += 1
            if self._timers:
                self._run_timers()
            if self._stall_s:
                stall, self._stall_s = self._stall_s, 0.0
                time.sleep(stall)                 # the injected stall (simulator only; see commands)
            if self._shutdown.is_set():
                if not shutdown_started:
                    shutdown_started = True
                    self._begin_shutdown()
                if self._hard_stop and tail < 0:
                    ctl.disable()
                    tail = n + TAIL_TICKS
                if tail < 0 and not self._timers:
                    ctl.disable()
                    self._set_all("disabled")
                    tail = n + TAIL_TICKS
                if 0 <= tail <= n:
                    break

    def _apply(self, thunk: Callable[[], dict]) -> dict | BaseException:
        try:
            result = thunk()
        except (VcmdError, KeyError, ValueError) as err:
            return err
        self.stats.commands_applied += 1
        return result

    # -- timed transitions (loop thread) -------------------------------------------------------
    def at(self, axis: str, t: float, action: Callable[[], None]) -> None:
        self._timers[axis] = (t, action)

    def cancel(self, axis: str) -> None:
        self._timers.pop(axis, None)

    def _run_timers(self) -> None:
        t = self.controller.t
        for axis, (when, action) in list(self._timers.items()):
            if when <= t:
                del self._timers[axis]
                action()

    def _set_all(self, activity: str) -> None:
        for a in self.axis_names:
            self.activity[a] = activity

    def reference(self, axis: str) -> tuple[float, float, float]:
        """The axis's reference (r, r', r'') at the present time (loop thread)."""
        return self.controller.reference(axis)

    def _on_fault(self, fault) -> None:
        """Loop thread: log it (rate-limited per cause), and every axis is now disabled."""
        self.journal.post(jl.ERR, f"FAULT {fault}", key=f"fault:{fault.axis}:{fault.cause}", interval=5.0)
        self._timers.clear()
        self._set_all("disabled")
        ctl = self.controller
        for ax in ctl.axes:
            if ctl.open_loop(ax.name):    # a clear, then an enable, must not resume a test
                ctl.set_excitation(ax.name, None)

    # -- shutdown (loop thread) ----------------------------------------------------------------
    def _begin_shutdown(self) -> None:
        """Rest at zero current: reference to the flexure's rest, then the current ramped out."""
        ctl = self.controller
        ramp = self.config.daemon.shutdown_ramp_s
        t = ctl.t
        self._timers.clear()
        for ax in ctl.axes:
            if not ax.enabled:
                continue
            self.activity[ax.name] = "shutdown"
            if not ctl.open_loop(ax.name):
                ctl.blend_to(ax.name, min(max(0.0, ax.x_low), ax.x_high), 0.8 * ramp)
                self.at(ax.name, t + 0.8 * ramp, lambda ax=ax: self._ramp_current(ax, 0.2 * ramp))
            else:
                self._ramp_current(ax, ramp)

    def _ramp_current(self, ax, span: float) -> None:
        ctl = self.controller
        u0, t0 = ax.u, ctl.t
        span = max(span, 0.02)
        ctl.set_excitation(ax.name, lambda t: u0 * max(0.0, 1.0 - (t - t0) / span))
        self.at(ax.name, t0 + span + self.dt, lambda: None)

    # -- main thread ---------------------------------------------------------------------------
    def request_stop(self, hard: bool = False) -> None:
        if self._shutdown.is_set():
            self._hard_stop = True
        self._shutdown.set()
        if hard:
            self._hard_stop = True

    def submit(self, thunk: Callable[[], dict], done: Callable[[Any], None]) -> None:
        """Queue ``thunk`` for the loop (any thread); ``done`` gets its dict or its exception."""
        self.inbox.append((thunk, done))

    def stall(self, seconds: float) -> None:
        """Loop thread (from a command): stop ticking for ``seconds`` once this tick is done."""
        self._stall_s = seconds

    def run(self, server_factory) -> int:
        """Open, serve, and on a signal shut down. Returns the exit code."""
        cfg = self.config
        journal = self.journal
        # SIGHUP too: the terminal of a daemon run by hand going away must not skip the ramp
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            signal.signal(sig, lambda *_: self.request_stop())
        server = None
        loop_thread = None
        t_sig = None
        realtime_held = contextlib.ExitStack()    # the session's settings, given back in finally
        code = EXIT_OK
        try:
            server = server_factory(self)          # bind the socket before READY (and a bad path
            self._check_rate()                     # is one line); the rate before the devices open
            for dev in self.devices.values():
                dev.open()
                self._opened.append(dev)
            # before any thread starts, so all inherit it: a thread left at SCHED_OTHER holding
            # the GIL behind other processes would stall the loop (see vcmd.job)
            self.scheduling = realtime_held.enter_context(self.session).scheduling
            self.telemetry.writer_cpus = self.scheduling.other_cpus
            for note in self.scheduling.notes:
                journal.write(jl.WARNING, f"scheduling: {note}")
            threading.stack_size(4 * 1024 * 1024)  # mlockall(MCL_FUTURE) locks each thread's stack
            self.telemetry.start()
            loop_thread = threading.Thread(target=self._loop, name="vcmd-loop", daemon=True)
            loop_thread.start()
            deadline = time.monotonic() + 5.0
            while not self.stats.started and not self._loop_done.is_set() and time.monotonic() < deadline:
                time.sleep(0.005)
            if not self.stats.started:
                raise VcmdError("the control loop did not start")
            self.state = "running"
            summary = self.status_line()
            self.notifier.ready(summary)          # the socket already listens: early clients wait
            server.start()
            journal.write(jl.NOTICE, f"ready: {summary}; socket {server.path}; "
                                     f"scheduling {self.scheduling.policy} {self.scheduling.priority}"
                          + (f"; watchdog ping every {self.notifier.ping_interval_s:g} s"
                             if self.notifier.ping_interval_s else ""))
            next_status = time.monotonic() + STATUS_EVERY_S
            shown = self._status_key()
            while not self._shutdown.wait(0.05):
                journal.flush()
                self._main_events()
                if self._loop_done.is_set():
                    break
                key = self._status_key()
                if time.monotonic() >= next_status or key != shown:
                    # at once when something a person cares about changed (enable, fault, recording)
                    self.notifier.status(self.status_line())
                    shown = key
                    next_status = time.monotonic() + STATUS_EVERY_S
            if self._loop_done.is_set() and not self._shutdown.is_set():
                raise VcmdError("the control loop stopped")
            t_sig = time.monotonic()
            self.state = "stopping"
            self.notifier.stopping("stopping: bringing the axes to rest at zero current")
            journal.write(jl.NOTICE, "stopping: ramping every axis to zero current")
            if not self._loop_done.wait(cfg.daemon.shutdown_ramp_s + 0.8):
                journal.write(jl.CRIT, "stopping: the loop did not finish its ramp; disabling the outputs now")
                code = EXIT_SOFTWARE
            journal.write(jl.INFO, f"stopping: loop finished after {time.monotonic() - t_sig:.3f} s")
        except VcmdError as err:
            # refusing to start is one line, as every vcmd error is
            journal.write(jl.ERR, f"vcmd: error: {err}")
            code = EXIT_CONFIG if self.state == "starting" else EXIT_SOFTWARE
        finally:
            self._shutdown.set()
            self._hard_stop = True
            if loop_thread is not None:
                loop_thread.join(0.5)
            for dev in self._opened:
                dev.disable()
            if server is not None:
                server.close()
            wait = RECORDER_STOP_S if t_sig is None else min(RECORDER_STOP_S, t_sig + STOP_BUDGET_S - time.monotonic())
            self.telemetry.stop(max(0.5, wait))
            for dev in self._opened:
                try:
                    dev.close()
                except VcmdError as err:
                    journal.write(jl.WARNING, f"closing a device: {err}")
            realtime_held.close()
            if self._loop_error is not None:
                journal.write(jl.CRIT, "the control loop crashed (a bug in vcmd; please report): "
                              + " | ".join(traceback.format_exception_only(self._loop_error)).strip())
                for line in traceback.format_exception(self._loop_error):
                    journal.write(jl.DEBUG, line.rstrip())
                code = EXIT_SOFTWARE
            if self.stats.started:
                journal.write(jl.NOTICE, f"stopped ({self.stats.ticks} ticks, {self.stats.overruns} overruns, "
                                         f"{self.stats.missed_ticks} missed)")
            self.state = "stopped"
            self.notifier.close()
        return code

    def _check_rate(self) -> None:
        """Main thread, before the loop starts: does this machine hold the rate? If not, the
        daemon serves (status, recordings) but refuses every enable."""
        self.rate_check = check_rate(self.config)
        if self.rate_check.ok:
            self.journal.write(jl.INFO, f"rate check: {self.rate_check.message()}")
        elif self.config.loop.unsafe_skip_rate_check:
            self.journal.write(jl.WARNING, f"rate check: {self.rate_check.message()} "
                                           "(loop.unsafe_skip_rate_check: enabling anyway)")
        else:
            self.enable_refusal = self.rate_check.message()
            self.journal.write(jl.ERR, f"rate check: every enable will be refused: {self.enable_refusal}")

    def _main_events(self) -> None:
        while self.events:
            kind, payload = self.events.popleft()
            if kind == "identify-done":
                axis, test = payload
                msg = f"identify {test} on axis {axis}: excitation finished, axis back in closed loop"
                path = self.identify_recording
                if path is not None and self.telemetry.path == path:
                    self.identify_recording = None

                    def closed(rows, msg=msg, path=path) -> None:
                        self.journal.post(jl.NOTICE, f"{msg}; recording {path} ({rows} rows)"
                                          if not isinstance(rows, BaseException)
                                          else f"{msg}; closing the recording {path}: {rows}")
                    self.stop_recording(closed)
                else:
                    self.journal.write(jl.NOTICE, msg)

    def _recorder_died(self, reason: str, cut: str | None) -> None:
        """The recorder's reader thread: its process died. In the journal and in status at once;
        the next record start restarts it (vcmd.commands)."""
        if cut is not None and self.identify_recording == cut:
            self.identify_recording = None
        self.journal.post(jl.WARNING, f"recorder: the writer process died ({reason})"
                          + (f"; the recording {cut} ends at {self.telemetry.rows_in_recording} rows" if cut else "")
                          + "; the next `vcmctl record start` restarts it")

    # -- helpers for the server thread ---------------------------------------------------------
    def stop_recording(self, done: Callable[[Any], None]) -> None:
        """Close the recording once every row up to now is in it; ``done(rows)`` or
        ``done(exception)`` later, from the recorder's reader thread. Never waits: the writer
        process drains and closes, and a stalled disk stalls nothing but the recording."""
        self.telemetry.close_recording(done, self.record_timeout_s)

    def _status_key(self) -> tuple:
        ctl = self.controller
        return (self.state, tuple(a.enabled for a in ctl.axes), len(ctl.faults), self.telemetry.path,
                self.telemetry.writer_state)

    def status_line(self) -> str:
        ctl = self.controller
        enabled = [a.name for a in ctl.axes if a.enabled]
        faults = ctl.faults
        rate = self.stats.measured_rate_hz
        rate_text = f"{rate:.0f} Hz" if math.isfinite(rate) else f"{self.config.loop.rate_hz:g} Hz"
        parts = [f"{self.state}", f"loop {rate_text}", f"{self.stats.overruns} overruns",
                 f"enabled: {', '.join(enabled) or 'none'}"]
        if faults:
            parts.append(f"FAULT {faults[0]}")
        if self.telemetry.path:
            parts.append(f"recording {os.path.basename(self.telemetry.path)}")
        if self.telemetry.writer_state.startswith("dead"):
            parts.append(f"recorder {self.telemetry.writer_state}")
        return "; ".join(parts)
