"""What each control-socket command does, split where the threads split.

Each handler runs in the server thread and does everything that may take
time: checking the request (types, bounds "validated like the config" through
the same schema builder, setpoints against the limits - refused, never
clamped), parsing scan specs, checking recording names. What must change the
controller it returns as a :class:`Deferred`: a closure the loop runs between
ticks (:meth:`vcmd.daemon.Daemon.submit`), which checks the state of the
moment (enabled? at rest? faulted?) and acts, or refuses.

No file is touched on the server thread: a FIFO, a stalled NFS mount or a full
disk would stall every client with it. Recordings are opened and closed by the
telemetry writer process, which answers later; such a handler returns a
:class:`Later`, and the connection waits for it while the others go on.

A handler returns a plain dict (the reply's fields), a Deferred, a Later, or
raises :class:`~vcmd.protocol.RequestError` / another :class:`~vcmd.errors.VcmdError`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from . import journal as jl
from . import protocol as pr
from .config import LimitsConfig, PidConfig, to_plain
from .error_stats import rms_max
from .errors import ConfigError, RecordingError, Refused, VcmdError
from .motion import move_duration, move_shape
from .protocol import RequestError
from .record_path import BadName, check_name
from .row import ENABLED, I, R, RES, U, V, X, XHAT, axis_base
from .scan_check import check_current, check_position, check_scan, current_bound
from .schema import LineMap, build
from .stability import unstable_reason
from .trajectory import AxisTrajectory, bounds_of, parse_scan

#: a reference slower than this counts as at rest
REST_SPEED_M_PER_S = 1e-9
#: the slowest move: slower counts as at rest. With the slowest acceleration, a move across
#: any travel a stage has takes a finite time (12 mm: 1.2e7 s at 1e-9 m/s)
MIN_MOVE_VELOCITY_M_PER_S = REST_SPEED_M_PER_S
MIN_MOVE_ACCELERATION_M_PER_S2 = 1e-9
RECENT_WINDOW_S = 0.1
MAX_STALL_S = 10.0
#: how far an axis may have moved between a scan's blend-in check and its start
BLEND_CHECK_TOLERANCE_M = 1e-6
#: the first request to a recorder just restarted: it answers once it has imported numpy (0.3 s
#: here, seconds on a loaded machine), and within vcmctl's default 10 s reply timeout
RESTARTED_RECORDER_TIMEOUT_S = 8.0


@dataclass
class Deferred:
    """Run ``apply`` in the loop thread; then ``after(result)`` in the server thread (optional)."""

    apply: Callable[[], dict]
    after: Callable[[Any], Any] | None = None


@dataclass
class Later:
    """Started by the server thread, answered from another (the recorder's reader thread).

    ``start(done)`` returns at once; ``done(result)`` is called once, from any thread, with the
    writer's reply or an exception. ``after(result)`` then runs in the server thread and gives
    the reply, an exception, or a further Deferred or Later to run.
    """

    start: Callable[[Callable[[Any], None]], None]
    after: Callable[[Any], Any] | None = None


class Commands:
    def __init__(self, daemon):
        self.d = daemon
        self.ctl = daemon.controller
        self.axes = list(daemon.axis_names)
        # imported now, before the loop starts: a first import mid-run (scipy...) would hold the
        # GIL, and so stall the loop, for most of a second
        try:
            from .identify import excitation as identify   # the live excitations only: no scipy
        except ImportError as err:
            identify = None
            self._identify_missing = str(err)
        self.identify = identify

    def handle(self, req: dict) -> dict | Deferred:
        return getattr(self, "cmd_" + req["cmd"])(req)

    # -- reads ---------------------------------------------------------------------------------
    def cmd_status(self, req: dict) -> dict:
        d, ctl, st = self.d, self.ctl, self.d.stats
        row = d.telemetry.last_rows(1)
        recent = d.telemetry.last_rows(int(RECENT_WINDOW_S / d.dt))
        now_age = None
        if math.isfinite(st.last_tick_wall):
            now_age = time.monotonic() - st.last_tick_wall
        axes = {}
        for k, ax in enumerate(ctl.axes):
            base = axis_base(k)
            r = row[0] if len(row) else np.full(d.telemetry.width, math.nan)
            x_true = float(r[base + X])
            entry = {
                "enabled": bool(ax.enabled), "activity": d.activity[ax.name],
                "estimate_m": float(r[base + XHAT]), "reference_m": float(r[base + R]),
                "current_a": float(r[base + U]), "true_position_m": x_true,
                "tracking_error_m": float(r[base + R] - x_true),
                "estimate_error_m": float(r[base + XHAT] - x_true),
                "voltage_v": float(r[base + V]), "measured_current_a": float(r[base + I]),
                "resistance_ohm": float(r[base + RES]),
                "gains": {"kp": ax.pid.kp, "ki": ax.pid.ki, "kd": ax.pid.kd},
                "limits": {"current_a": ax.i_max, "position_m": [ax.x_low, ax.x_high],
                           "following_error_m": ax.follow_max,
                           "i2t_rated_current_a": math.sqrt(ax.i2t_limit) if math.isfinite(ax.i2t_limit) else None},
            }
            if len(recent):
                on = recent[:, base + ENABLED] > 0.5
                xs = recent[on, base + X]
                if on.any() and np.isfinite(xs).all():
                    entry["recent"] = {
                        "window_s": len(recent) * d.dt,
                        "tracking_error_max_m": rms_max(recent[on, base + R] - xs)[1],
                        "estimate_error_max_m": rms_max(recent[on, base + XHAT] - xs)[1],
                    }
            axes[ax.name] = entry
        tel = d.telemetry
        return pr.ok(req, state=d.state, config=d.config.source, simulated=d.simulated,
                     loop={"rate_hz": d.config.loop.rate_hz, "measured_rate_hz": st.measured_rate_hz,
                           "ticks": st.ticks, "t_s": ctl.t, "overruns": st.overruns,
                           "missed_ticks": st.missed_ticks, "worst_lateness_s": st.worst_lateness_s,
                           "recent_worst_lateness_s": st.last_window_lateness_s,
                           "last_tick_age_s": now_age, "commands_applied": st.commands_applied,
                           "watchdog_pings": st.watchdog_pings,
                           "watchdog_interval_s": d.notifier.watchdog_s,
                           "overrun_detail": d.monitor.as_dict(),
                           "scheduling": d.scheduling.as_dict() if d.scheduling else None,
                           "rate_check": d.rate_check.as_dict() if d.rate_check else None},
                     faults=[f.as_dict() for f in list(ctl.faults)],
                     axes=axes,
                     recording={"path": tel.path, "rows": tel.rows_in_recording if tel.path else 0,
                                "dropped_rows": tel.dropped, "writer": tel.writer_state,
                                "writer_pid": tel.writer_pid})

    # -- enable / disable / clear --------------------------------------------------------------
    def cmd_enable(self, req: dict) -> Deferred:
        names = pr.axes(req, self.axes)
        if self.d.enable_refusal:
            raise RequestError("refused", f"enable: {self.d.enable_refusal}")

        def apply() -> dict:
            sel = names or self.axes
            self.ctl.enable(sel)
            for a in sel:
                if self.d.activity[a] == "disabled":
                    self.d.activity[a] = "hold"
            return pr.ok(req, enabled=[a.name for a in self.ctl.axes if a.enabled])
        return Deferred(apply)

    def cmd_disable(self, req: dict) -> Deferred:
        names = pr.axes(req, self.axes)

        def apply() -> dict:
            sel = names or self.axes
            for a in sel:
                self.d.cancel(a)
                self.d.activity[a] = "disabled"
            self.ctl.disable(sel)                         # open loop ends with it
            return pr.ok(req, enabled=[a.name for a in self.ctl.axes if a.enabled])
        return Deferred(apply)

    def cmd_clear(self, req: dict) -> Deferred:
        def apply() -> dict:
            cleared = self.ctl.clear()                    # disabled, closed loop: no test resumes
            for ax in self.ctl.axes:
                self.d.cancel(ax.name)
                self.d.activity[ax.name] = "disabled"
            return pr.ok(req, cleared=[f.as_dict() for f in cleared])
        return Deferred(apply)

    # -- motion --------------------------------------------------------------------------------
    def _at_rest(self, names) -> None:
        """Loop thread: refuse unless each axis is enabled, closed loop and its reference at rest."""
        for a in names:
            ax = self.ctl.by_name[a]
            if not ax.enabled:
                if self.ctl.faults:
                    raise RequestError("refused", f"axis {a} is not enabled: FAULT {self.ctl.faults[0]} is "
                                                  "latched; `vcmctl clear`, then `vcmctl enable`")
                raise RequestError("refused", f"axis {a} is not enabled (`vcmctl enable`)")
            if self.ctl.open_loop(a) or self.d.activity[a] not in ("hold",):
                raise RequestError("refused", f"axis {a} is busy ({self.d.activity[a]}); stop it first")
            _, rd, _ = self.d.reference(a)
            if abs(rd) > REST_SPEED_M_PER_S:
                raise RequestError("refused", f"axis {a} is moving; stop it first")

    def _check_position(self, a: str, p: float, what: str) -> None:
        try:
            check_position(self.ctl.by_name[a], a, p, what)
        except Refused as err:
            raise RequestError("refused", str(err)) from None

    def _check_current(self, a: str, r: float, rd: float, rdd: float, what: str) -> None:
        try:
            check_current(self.ctl.by_name[a], a, r, rd, rdd, what)
        except Refused as err:
            raise RequestError("refused", str(err)) from None

    def cmd_move(self, req: dict) -> Deferred:
        targets = req.get("positions_m")
        if not isinstance(targets, dict) or not targets:
            raise RequestError("invalid", "move: 'positions_m' must be a mapping axis -> position [m]")
        cfg = self.d.config.daemon
        # floors, not just > 0: at 5e-324 m/s (or m/s2) a move took inf s, was answered with a
        # duration of null, never arrived and held the axis "busy (move)" until a stop
        v = pr.number(req, "velocity_m_per_s", default=cfg.move_velocity_m_per_s, ge=MIN_MOVE_VELOCITY_M_PER_S,
                      le=10)
        acc = pr.number(req, "acceleration_m_per_s2", default=cfg.move_acceleration_m_per_s2,
                        ge=MIN_MOVE_ACCELERATION_M_PER_S2, le=1000)
        goals = {}
        for a, p in targets.items():
            if a not in self.axes:
                raise RequestError("invalid", f"move: no axis {a!r}; axes: {', '.join(self.axes)}")
            if isinstance(p, bool) or not isinstance(p, (int, float)) or not math.isfinite(p):
                raise RequestError("invalid", f"move: position of {a} must be a finite number [m]")
            self._check_position(a, float(p), "move")
            self._check_current(a, float(p), v, acc, "move")
            goals[a] = float(p)

        def apply() -> dict:
            self._at_rest(goals)
            t = self.ctl.t
            out = {}
            for a, p in goals.items():
                self._check_position(a, p, "move")          # limits may have changed since
                r0 = self.d.reference(a)[0]
                self.ctl.set_trajectory(a, AxisTrajectory(move_shape(r0, p, v, acc), t, r0, 1e-9))
                span = move_duration(p - r0, v, acc)
                self.d.activity[a] = "move"
                self.d.at(a, t + span, lambda a=a: self.d.activity.__setitem__(a, "hold"))
                out[a] = {"from_m": r0, "to_m": p, "duration_s": span}
            return pr.ok(req, moves=out)
        return Deferred(apply)

    def cmd_scan(self, req: dict) -> Deferred:
        spec = pr.string(req, "spec", max_len=400)
        scan = parse_scan(spec, self.axes)
        duration = pr.number(req, "duration_s", default=scan.duration_s, ge=0, le=1e6)
        names = list(scan.shapes) or None
        # the whole path must stay inside the limits, the current budget and what the loop can
        # follow (vcmd run's check, exact); the blend-in again below, from where the axes are
        # The blend-in is checked here too, from where the axes hold now (their references, plain
        # floats), off the loop thread: a grid check may take milliseconds. apply() refuses if an
        # axis has moved since.
        checked = {a: self.ctl.by_name[a].r for a in (names or self.axes)}
        try:
            check_scan(scan, self.ctl.by_name, rate_hz=self.d.config.loop.rate_hz, starts=checked)
        except Refused as err:
            raise RequestError("refused", str(err)) from None

        def apply() -> dict:
            sel = names or [ax.name for ax in self.ctl.axes if ax.enabled]
            if not sel:
                raise RequestError("refused", "scan: no axis is enabled")
            self._at_rest(sel)
            t = self.ctl.t
            starts = {a: self.d.reference(a)[0] for a in sel}
            for a, p0 in starts.items():
                if a in scan.shapes and not abs(p0 - checked.get(a, math.inf)) <= BLEND_CHECK_TOLERANCE_M:
                    raise RequestError("refused", f"scan: axis {a} moved since its blend-in was checked; "
                                                  "send the scan again")
            for a, traj in scan.start(t, starts).items():
                self.ctl.set_trajectory(a, traj)
                self.d.activity[a] = "scan"
                if duration > 0:
                    self.d.at(a, t + duration, lambda a=a: self._stop_axis(a))
            return pr.ok(req, spec=spec, axes=sel, duration_s=duration or None, ramp_s=scan.ramp_s)
        return Deferred(apply)

    def _stop_axis(self, a: str) -> float:
        """Loop thread: bring axis ``a``'s reference smoothly to rest; return how long it takes."""
        self.d.cancel(a)
        if not self.ctl.by_name[a].enabled:
            return 0.0
        if self.ctl.open_loop(a):
            self.ctl.hold(a)                              # the excitation ends: hold at the estimate
            self.d.activity[a] = "hold"
            return 0.0
        t = self.ctl.t
        span = self.ctl.stop(a, self.d.config.daemon.move_acceleration_m_per_s2)
        self.d.activity[a] = "stop"
        self.d.at(a, t + span, lambda: self.d.activity.__setitem__(a, "hold"))
        return span

    def cmd_stop(self, req: dict) -> Deferred:
        names = pr.axes(req, self.axes)

        def apply() -> dict:
            sel = names or self.axes
            return pr.ok(req, stopping={a: self._stop_axis(a) for a in sel if self.ctl.by_name[a].enabled})
        return Deferred(apply)

    # -- run-time gains and limits, validated like the config ----------------------------------
    def cmd_gains(self, req: dict) -> Deferred:
        """New gains, validated like the config, within ``pid.max_runtime_gain_ratio`` of the
        commissioned ones, and refused when the axis's model says the loop would be unstable."""
        names = pr.axes(req, self.axes) or self.axes
        given = {k: req[k] for k in ("kp", "ki", "kd") if k in req}
        if not given:
            raise RequestError("invalid", "gains: give at least one of kp [A/m], ki [A/(m s)], kd [A s/m]")
        new = {}
        for a in names:
            ax = self.ctl.by_name[a]
            commissioned = ax.cfg.pid
            merged = {**to_plain(commissioned), "kp": ax.pid.kp, "ki": ax.pid.ki, "kd": ax.pid.kd, **given}
            p = _validated(PidConfig, merged, ("axes", a, "pid"))
            ratio = commissioned.max_runtime_gain_ratio
            for key in ("kp", "ki", "kd"):
                ceiling = ratio * getattr(commissioned, key)
                if getattr(p, key) > ceiling:
                    raise RequestError("refused", f"gains: axis {a}'s {key} {getattr(p, key):g} is above "
                                                  f"{ratio:g} x its commissioned {getattr(commissioned, key):g} "
                                                  "(pid.max_runtime_gain_ratio; change the config to go further)")
            reason = unstable_reason(ax.cfg, self.d.dt, p.kp, p.ki, p.kd)
            if reason:
                raise RequestError("refused", f"gains: axis {a}: {reason}")
            new[a] = p

        def apply() -> dict:
            for a, p in new.items():
                self.ctl.set_gains(a, p.kp, p.ki, p.kd)
            return pr.ok(req, gains={a: {"kp": p.kp, "ki": p.ki, "kd": p.kd} for a, p in new.items()})
        return Deferred(apply)

    def cmd_limits(self, req: dict) -> Deferred:
        """New limits, validated like the config, and only ever narrower than the config's own:
        a run-time change may tighten a protection, never widen or switch one off."""
        names = pr.axes(req, self.axes) or self.axes
        given = {k: req[k] for k in ("current_a", "position_m", "following_error_m") if k in req}
        if not given:
            raise RequestError("invalid", "limits: give at least one of current_a, position_m, following_error_m")
        new = {}
        for a in names:
            ax = self.ctl.by_name[a]
            merged = {**to_plain(ax.limits), **given}
            lim = _validated(LimitsConfig, merged, ("axes", a, "limits"))
            _within_config(a, lim, ax.cfg.limits)
            try:
                dataclasses.replace(ax.cfg, limits=lim).validate()     # I2t against the new clamp
            except ConfigError as err:
                raise RequestError("refused", f"limits: axes.{a}.{err}") from None
            new[a] = lim

        def apply() -> dict:
            for a, lim in new.items():
                ax = self.ctl.by_name[a]
                low, high = lim.position_m
                for what, p in (("estimate", ax.xhat), ("reference", ax.r)):
                    if not low <= p <= high:
                        raise RequestError("refused", f"limits: axis {a}'s {what} {p * 1e3:.4g} mm is outside "
                                                      f"the new position limits")
                self._motion_fits(a, lim)
            for a, lim in new.items():
                self.ctl.set_limits(a, lim)
            return pr.ok(req, limits={a: to_plain(lim) for a, lim in new.items()})
        return Deferred(apply)

    def _motion_fits(self, a: str, lim: LimitsConfig) -> None:
        """Loop thread: refuse limits the motion in progress breaks (its shape's bounds, O(1)): a
        clamp below what the scan needs would not protect anything, only stop it by a fault."""
        ax = self.ctl.by_name[a]
        if not ax.enabled or ax.trajectory is None or self.d.activity[a] in ("hold", "disabled"):
            return
        b = bounds_of(ax.trajectory.shape)
        if b is None:
            return
        low, high = lim.position_m
        need = current_bound(ax, b)
        if b.low < low or b.high > high or need > lim.current_a:
            raise RequestError("refused", f"limits: axis {a}'s {self.d.activity[a]} in progress reaches "
                                          f"[{b.low * 1e3:.4g}, {b.high * 1e3:.4g}] mm and needs {need:.3g} A; "
                                          "the new limits would stop it by a fault (stop it first)")

    # -- recordings ----------------------------------------------------------------------------
    def _record_error(self, err: BaseException) -> RequestError:
        """What the recorder's failure means to the client, in one line."""
        if isinstance(err, RequestError):
            return err
        if isinstance(err, RecordingError):
            text = " ".join(str(err).split())
            return RequestError("refused", text if text.startswith("record:") else f"record: {text}")
        if isinstance(err, TimeoutError):
            return RequestError("refused", f"record: {err} (a stalled disk?); `vcmctl status` shows whether "
                                           "it is recording")
        return RequestError("refused", f"record: {' '.join(str(err).split())}; the next record start restarts it")

    def _ensure_writer(self) -> bool:
        """A dead writer is restarted by the next record start, or the start says why it cannot be.
        Whether it was restarted.

        Starting a process is a fork and an exec, not a file operation on the recordings disk:
        it cannot stall on it.
        """
        tel = self.d.telemetry
        if not tel.writer_state.startswith("dead"):
            return False
        was = tel.writer_state
        try:
            tel.restart_writer()
        except OSError as err:
            raise RequestError("refused", f"record: the recorder process is {was} and cannot be restarted: "
                                          f"{err.strerror or err}") from None
        self.d.journal.post(jl.NOTICE, f"recorder: restarted as pid {tel.writer_pid} (the last one was {was})")
        return True

    def start_recording(self, name: object, overwrite: bool, then: Callable[[dict], Any]) -> Later:
        """Check the name here, have the writer process open it there; ``then(reply)`` on success.

        The name must be relative to the recordings dir (vcmd.record_path); nothing but a
        string check runs on this thread.
        """
        try:
            name = check_name(name)
        except BadName as err:
            raise RequestError(err.code, err.message) from None
        tel = self.d.telemetry
        if tel.path:
            raise RequestError("refused", f"record: already recording to {tel.path}; stop it first")
        if tel.busy:
            raise RequestError("busy", "record: the recorder has not answered the last request yet")
        # a new writer imports numpy before it reads its first request: give it longer
        timeout = RESTARTED_RECORDER_TIMEOUT_S if self._ensure_writer() else self.d.record_timeout_s

        def start(done: Callable[[Any], None]) -> None:
            tel.record_in_dir(self.d.recordings_dir, name, overwrite, done, timeout)

        def after(result: Any) -> Any:
            if isinstance(result, BaseException):
                return self._record_error(result)
            return then(result)
        return Later(start, after)

    def cmd_record(self, req: dict) -> Later:
        action = pr.string(req, "action", max_len=10)
        tel = self.d.telemetry
        if action == "start":
            overwrite = req.get("overwrite", False)
            if not isinstance(overwrite, bool):
                raise RequestError("invalid", "record: 'overwrite' must be true or false")
            if "path" not in req:
                raise RequestError("invalid", "record: missing 'path' (a name in the recordings dir)")
            return self.start_recording(req["path"], overwrite, lambda reply: pr.ok(req, recording=reply["path"]))
        if action == "stop":
            if "path" in req or "overwrite" in req:
                raise RequestError("invalid", "record stop takes no path")
            if not tel.path:
                raise RequestError("refused", "record: not recording")
            if tel.busy:
                raise RequestError("busy", "record: the recorder has not answered the last request yet")
            path = tel.path
            if self.d.identify_recording == path:
                self.d.identify_recording = None

            def after(result: Any) -> Any:
                if isinstance(result, BaseException):
                    return self._record_error(result)
                return pr.ok(req, recording=path, rows=result, dropped_rows=tel.dropped)
            return Later(self.d.stop_recording, after)
        raise RequestError("invalid", f"record: 'action' must be start or stop, got {action!r}")

    # -- commissioning -------------------------------------------------------------------------
    def cmd_identify(self, req: dict) -> Deferred | Later:
        identify = self.identify
        if identify is None:
            raise RequestError("unavailable", f"identify: not available ({self._identify_missing})")
        plan = getattr(identify, "plan_excitation", None)
        tests = getattr(identify, "TESTS", ())
        if plan is None:
            raise RequestError("unavailable", "identify: this build has no live excitations")
        axis = pr.string(req, "axis", max_len=64)
        if axis not in self.axes:
            raise RequestError("invalid", f"identify: no axis {axis!r}; axes: {', '.join(self.axes)}")
        test = pr.string(req, "test", max_len=32)
        if test not in tests:
            raise RequestError("invalid", f"identify: unknown test {test!r}; tests: {', '.join(tests)}")
        exc = plan(test, self.d.config.axes[axis], self.d.config.loop.rate_hz)
        ax = self.ctl.by_name[axis]
        if not ax.enabled:
            raise RequestError("refused", f"axis {axis} is not enabled")

        def deferred(path: str | None) -> Deferred:
            def apply() -> dict:
                self._at_rest([axis])
                t0 = self.ctl.t
                f = exc.current
                self.ctl.set_excitation(axis, lambda t: f(t - t0))
                self.d.activity[axis] = "identify"

                def done() -> None:
                    self.ctl.set_excitation(axis, None)
                    self.d.activity[axis] = "hold"
                    self.d.events.append(("identify-done", (axis, test)))
                self.d.at(axis, t0 + exc.duration_s, done)
                return pr.ok(req, axis=axis, test=test, excitation=exc.description, duration_s=exc.duration_s,
                             recording=path,
                             analyse=f"vcmd identify CONFIG {path or 'RECORDING.csv'} --axis {axis} --test {test} "
                                     f"-o {axis}-{test}.yaml")

            def after(result):
                if isinstance(result, BaseException) and path is not None:
                    self.d.identify_recording = None
                    self.d.stop_recording(lambda _: None)     # refused: the recording is not wanted
                return result
            return Deferred(apply, after)

        if "record" not in req:
            return deferred(None)

        def recording_started(reply: dict) -> Deferred:
            self.d.identify_recording = reply["path"]
            return deferred(reply["path"])
        return self.start_recording(req["record"], False, recording_started)

    # -- test hook: an injected stall of the loop (simulator only) ----------------------------
    def cmd_stall(self, req: dict) -> Deferred:
        """Stop the loop thread for ``seconds``: how the watchdog is shown to stop when the loop does.

        Only on a config made of simulators: on hardware a stalled loop holds the last current.
        """
        if not self.d.simulated:
            raise RequestError("refused", "stall: only on a simulator config")
        seconds = pr.number(req, "seconds", gt=0, le=MAX_STALL_S)

        def apply() -> dict:
            self.d.stall(seconds)
            return pr.ok(req, stalled_s=seconds)
        return Deferred(apply)


def _within_config(axis: str, lim: LimitsConfig, config: LimitsConfig) -> None:
    """Refuse run-time limits wider than the config's: they may only narrow."""
    low, high = lim.position_m
    c_low, c_high = config.position_m
    wider = []
    if lim.current_a > config.current_a:
        wider.append(f"current_a {lim.current_a:g} A > {config.current_a:g} A")
    if low < c_low or high > c_high:
        wider.append(f"position_m [{low:g}, {high:g}] m outside [{c_low:g}, {c_high:g}] m")
    if lim.following_error_m > config.following_error_m:
        wider.append(f"following_error_m {lim.following_error_m:g} m > {config.following_error_m:g} m")
    if wider:
        raise RequestError("refused", f"limits: axis {axis}: {'; '.join(wider)}: wider than the config "
                                      "(run-time limits can only narrow)")


def _validated(cls, data: dict, path: tuple):
    for key, value in data.items():
        if isinstance(value, list) and len(value) > 16:
            raise RequestError("invalid", f"{'.'.join(path)}.{key}: too long")
    try:
        return build(cls, data, LineMap(None, None), path)
    except ConfigError as err:
        raise RequestError("invalid", str(err)) from None
    except (TypeError, VcmdError) as err:
        raise RequestError("invalid", f"{'.'.join(path)}: {err}") from None

