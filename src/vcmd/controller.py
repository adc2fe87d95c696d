"""The tick: read, supervise, estimate, control, limit, write, record.

::

    daq.read() -> supervisor checks -> estimator.update(v, i) -> xhat
    trajectory.at(t) -> r, r', r'' -> pid(r - xhat) + feedforward(r) -> u
    clamp(u) -> amplifier.write(u) -> telemetry ring

:class:`Controller` owns the axes and the devices' command buffers and does
exactly one tick per :meth:`tick` call; *when* ticks happen is the clock's
business (:mod:`vcmd.loop`), so the same controller runs in virtual time for
``vcmd run`` on the simulator and in real time in the daemon.

Safety (docs/architecture.md): every axis starts disabled; :meth:`enable` starts the
reference at the estimate and the integrator at zero; a fault zeroes and
disables every output in the tick it is found and stays latched until
:meth:`clear` (or :meth:`clear_faults`), after which every axis is still disabled.

Everything else changes an axis through the methods of the "commands" section (enable,
set_trajectory, hold, stop, set_limits, set_gains, set_excitation, clear); the daemon's
commands never assign an :class:`Axis` field.
"""

from __future__ import annotations

import math
from typing import Callable, Mapping, Sequence

from vcmd.hal.base import Driver

from .config import AxisConfig, Config, LimitsConfig
from .errors import DaqTimeout, DriverError, FrameError, LinkLost, Refused, SafetyTrip
from .estimators import make_estimator
from .pid import PID
from .motion import blend_to, stop_duration, stop_shape
from .row import AXIS_WIDTH, ENABLED, FIRST_AXIS, T, U, axis_base
from .supervisor import Fault, FaultCause, Supervisor
from .telemetry import Telemetry
from .trajectory import AxisTrajectory, Scan
from .units import format_milli, format_milli_range

_DRIVER_CAUSE = {DaqTimeout: FaultCause.DAQ_TIMEOUT, LinkLost: FaultCause.LINK_LOST,
                 FrameError: FaultCause.FRAME_ERROR}
_DRIVER_CAUSES = frozenset(_DRIVER_CAUSE.values()) | {FaultCause.DRIVER_ERROR}
#: a disabled stage whose voltage spreads more than this many times the converter noise is moving
REST_SPREAD_FACTOR = 2.0
#: the fewest identical (v, i) samples in a row that make a frozen reading, at any rate. A quiet
#: stage held at rest repeats both readings by chance in about 9 % of ticks (sim-xy's 16-bit
#: converters), 6 in a row at most in 120 000 ticks; 20 in a row by chance is about 0.09**20.
#: With only the 10 ms window, 200 Hz was 2 samples and tripped a healthy stage in under 1 s.
FROZEN_MIN_TICKS = 20


def rest_window_ticks(cfg: AxisConfig, settle_s: float, dt: float) -> int:
    """Length of the windows of disabled readings: ``settle_s``, but at least 1.5 periods of
    the stage's resonance, or a ringing stage caught near a turning point would look still."""
    period = 2.0 * math.pi / cfg.stage.natural_frequency_rad_s
    return max(1, int(round(max(settle_s, 1.5 * period) / dt)))


class Axis:
    """One axis at run time: its estimator, PID, limits, reference and bookkeeping."""

    def __init__(self, name: str, cfg: AxisConfig, dt: float, sense: Driver, sense_slot: int,
                 drive: Driver, drive_slot: int):
        self.name = name
        self.cfg = cfg
        self.sense, self.sense_slot = sense, sense_slot
        self.drive, self.drive_slot = drive, drive_slot
        spec = sense.sense_spec(cfg.sense.channel)
        self.v_range, self.i_range = spec.voltage_range_v, spec.current_range_a
        self.est = make_estimator(cfg, dt, spec.voltage_noise_v, spec.current_noise_a)
        lim = cfg.limits
        #: the limits in force: the config's, or narrower ones set at run time (set_limits)
        self.limits = lim
        self.i_max = lim.current_a
        self.x_low, self.x_high = lim.position_m
        self.follow_max = lim.following_error_m
        p = cfg.pid
        self.pid = PID(p.kp, p.ki, p.kd, dt, derivative_filter_hz=p.derivative_filter_hz,
                       integral_limit=p.integral_limit_a or lim.current_a)
        alpha = cfg.coil.force_constant_n_per_a
        st = cfg.stage
        self.feedforward = p.feedforward
        self.ff_m, self.ff_c, self.ff_k = st.mass_kg / alpha, st.damping_n_s_per_m / alpha, st.stiffness_n_per_m / alpha
        self.enabled = False
        self.trajectory: AxisTrajectory | None = None
        self.r = 0.0
        self.u = 0.0
        self.xhat = 0.0
        #: open-loop current command ``f(t) -> A`` replacing PID + feedforward (commissioning)
        self.excitation: Callable[[float], float] | None = None
        self.sense_index = 0                   # set by the Controller
        self.sense_at = 3 * sense_slot         # where this axis's v, i, x are in its device's sample
        #: the sense device samples when read (a host-polled DAQ): a late tick is a late sample
        self.host_sampled = sense.samples_when_read
        self.drive_commands: list[float] = []  # the drive device's command buffer
        # while disabled, readings are summed over windows of loop.settle_s: the latest complete
        # window gives the converters' offsets, and its voltage spread says whether the stage
        # is at rest (a ringing stage shows its back-EMF)
        self.voltage_noise_v = spec.voltage_noise_v
        self.off_n = 0
        self.off_v = 0.0
        self.off_i = 0.0
        self.off_v2 = 0.0
        self.window: tuple[int, float, float, float] | None = None   # (n, sum v, sum i, sum v^2)
        self.window_ticks = 1                  # set by the Controller
        self._arm_protections(cfg, dt, sense.max_held_samples)

    def _arm_protections(self, cfg: AxisConfig, dt: float, held: int = 0) -> None:
        """Per-axis protection state, as plain floats (docs/faults.md).

        A protection switched off (``unsafe_disable_*``) gets an infinite threshold rather
        than a flag, so the tick runs the same few comparisons either way.
        """
        pr = cfg.protection
        inf = math.inf
        # model consistency: an exponential average of "innovation beyond k sigma" (0 or 1).
        # Counting misses, not summing innovation^2, is what tells a fault from a transient: a
        # hard reversal gives tens of sigmas for a few ms (a sum would trip), a stuck or open
        # coil gives a few sigmas for ever (docs/faults.md has the measurements)
        var = getattr(getattr(self.est, "d", None), "innovation_var", None)
        self.mc_gain = min(1.0, dt / pr.model_check_s)
        self.mc_miss = pr.model_check_sigma ** 2 * float(var) if var else math.inf   # backemf: no check
        # while the current slews the innovation carries a fixed share of the L di term (12-16 %
        # measured on the simulator, step and Lissajous starts): the miss threshold is widened by
        # inductance_error() of it, 0.25 from 5 kHz and 0.5 below (docs/faults.md)
        slew = pr.model_check_sigma * pr.inductance_error(1.0 / dt) * cfg.coil.inductance_h \
            / cfg.coil.force_constant_n_per_a
        self.mc_slew = slew * slew
        self.mc_limit = inf if pr.unsafe_disable_model_check or not var else pr.model_check_fraction
        self.mc_armed = self.mc_limit          # what mc_limit goes back to after an excitation
        self.mc = 0.0
        # I2t: a first-order thermal model, i^2 averaged over the coil's time constant
        rated = pr.rated_current_a or cfg.limits.current_a
        self.i2t_gain = min(1.0, dt / pr.thermal_time_constant_s)
        self.i2t_limit = inf if pr.unsafe_disable_i2t else rated * rated
        self.i2t = 0.0
        self.v_max = inf if pr.unsafe_disable_overspeed else pr.max_velocity_m_per_s
        # a driver that repeats a sample it missed (``held`` times at most) repeats it exactly:
        # that is counted by the driver, not a frozen converter. And a quiet stage repeats a
        # (v, i) pair by chance: the window is never shorter than FROZEN_MIN_TICKS samples
        self.frozen_ticks = max(FROZEN_MIN_TICKS, held + 2, int(round(pr.frozen_reading_s / dt)))
        if pr.unsafe_disable_frozen_check:
            self.frozen_ticks = 1 << 62
        self.frozen_n = 0
        self.last_v = self.last_i = math.nan

    def at_rest(self) -> bool | None:
        """Whether the latest disabled window looks like a stage at rest (None: no window yet).

        At rest the voltage only shows converter noise; a stage still ringing from a previous
        job shows its back-EMF, alpha x', far above it.
        """
        if self.window is None:
            return None
        n, sv, _, sv2 = self.window
        spread = math.sqrt(max(0.0, sv2 / n - (sv / n) ** 2))
        return spread <= REST_SPREAD_FACTOR * max(self.voltage_noise_v, 1e-4)


class Controller:
    def __init__(self, config: Config, devices: Mapping[str, Driver], telemetry: Telemetry):
        self.config = config
        self.dt = config.dt
        self.devices = dict(devices)
        self.telemetry = telemetry
        self.supervisor = Supervisor()
        self.n = 0
        self.axes: list[Axis] = []
        for name, cfg in config.axes.items():
            sdev, ddev = self.devices[cfg.sense.device], self.devices[cfg.drive.device]
            self.axes.append(Axis(name, cfg, self.dt, sdev, sdev.bound.index(cfg.sense.channel),
                                  ddev, ddev.bound.index(cfg.drive.channel)))
        self.by_name = {a.name: a for a in self.axes}
        self._device_list = list(self.devices.values())
        self._commands = {id(d): [0.0] * len(d.bound) for d in self._device_list}
        self._device_commands = [(d, self._commands[id(d)]) for d in self._device_list]
        self._samples: list[list[float]] = [[math.nan] * (3 * len(d.bound)) for d in self._device_list]
        for axis in self.axes:
            axis.sense_index = self._device_list.index(axis.sense)
            axis.drive_commands = self._commands[id(axis.drive)]
        for axis in self.axes:
            axis.window_ticks = rest_window_ticks(axis.cfg, config.loop.settle_s, self.dt)
        #: ticks to hold disabled before every axis has a first complete window
        self.settle_ticks = max(a.window_ticks for a in self.axes)
        #: called with each new Fault (the daemon logs them; tests watch them)
        self.on_fault: Callable[[Fault], None] | None = None
        #: the estimators to tell of a late or early sample (axes whose device samples when read)
        self._interval_setters = [a.est.set_interval for a in self.axes
                                  if a.host_sampled and hasattr(a.est, "set_interval")]
        self._sampled_at: float | None = None   # when the previous host-timed sample was taken
        self._off_nominal = False              # the estimators were last set to an interval != dt

    # -- commands (called between ticks, from the loop's thread or under its lock) -------------
    # The only way in: nothing outside this class assigns an Axis field (tests/test_controller_api.py
    # holds that), so each change keeps what goes with it together - a new reference with the PID
    # that follows it, the limits with what derives from them, open loop with the model check.
    @property
    def t(self) -> float:
        """The time [s] of the next tick: the one a command applied now takes effect at."""
        return self.n * self.dt

    def enable(self, names: Sequence[str] | None = None) -> None:
        """Enable axes: reference at the estimate, integrator at zero. Refused while faulted."""
        if self.supervisor.tripped:
            first = self.supervisor.faults[0]
            raise SafetyTrip(first.axis, "fault latched; clear it first", first.cause)
        selected = self._select(names)
        for axis in selected:
            v_last, i_last = self._last_reading(axis)
            if not axis.enabled and not (math.isfinite(v_last) and math.isfinite(i_last)):
                raise SafetyTrip(axis.name, "no valid reading yet", "enable after a good tick")
        for axis in selected:
            if axis.enabled:
                continue
            est = axis.est
            if axis.cfg.estimator.zero_offsets and axis.at_rest():
                # the amplifier was off and the stage at rest: the mean readings are the
                # converters' offsets, and the stage sits at position zero
                n, sv, si, _ = axis.window
                v_last, i_last = self._last_reading(axis)
                est.set_offsets(sv / n, si / n)
                est.reset(v_last, i_last, x0=0.0)
                axis.xhat = est.position
            axis.window = None                 # spent: the next enable needs a fresh one
            self._hold_at(axis, axis.xhat)
            axis.pid.reset(axis.xhat)
            axis.mc = 0.0
            axis.frozen_n = 0
            axis.enabled = True
        for dev in {id(a.drive): a.drive for a in self._select(names)}.values():
            dev.enable()

    def disable(self, names: Sequence[str] | None = None) -> None:
        """Disable axes: zero current from the next tick. A disabled axis is closed loop again,
        so an enable never resumes an excitation that was running."""
        for axis in self._select(names):
            axis.enabled = False
            self._end_excitation(axis)
            axis.off_n, axis.off_v, axis.off_i, axis.off_v2 = 0, 0.0, 0.0, 0.0
            axis.window = None
        if all(not a.enabled for a in self.axes):
            for dev in self._device_list:
                dev.disable()

    def start_scan(self, scan: Scan) -> None:
        """Start ``scan`` now from where each enabled axis is (no jump at the start)."""
        positions = {a.name: a.xhat for a in self.axes if a.enabled}
        for name, traj in scan.start(self.t, positions).items():
            self.set_trajectory(name, traj)

    def set_trajectory(self, name: str, trajectory: AxisTrajectory) -> None:
        """Make ``trajectory`` axis ``name``'s reference from the next tick (at :attr:`t`) on.

        The caller starts it where the reference is (``Scan.start``, ``AxisTrajectory``'s
        start position from :meth:`reference`): the controller does not blend a jump. Refused
        on a disabled axis (enable puts the reference at the estimate) and open loop (the end
        of an excitation does), where it would be dropped unseen.
        """
        axis = self._select([name])[0]
        if not axis.enabled:
            raise Refused(f"axis {name} is not enabled")
        if axis.excitation is not None:
            raise Refused(f"axis {name} is driven open loop; stop it first")
        axis.trajectory = trajectory

    def reference(self, name: str) -> tuple[float, float, float]:
        """Axis ``name``'s reference ``(r, r', r'')`` at the next tick; the estimate, at rest,
        when the axis is disabled or open loop (what an enable or the excitation's end holds)."""
        axis = self._select([name])[0]
        if not axis.enabled or axis.trajectory is None or axis.excitation is not None:
            return axis.xhat, 0.0, 0.0
        return axis.trajectory.at(self.t)

    def open_loop(self, name: str) -> bool:
        """Whether axis ``name`` is driven by an excitation rather than PID and feedforward."""
        return self._select([name])[0].excitation is not None

    def hold(self, name: str) -> float:
        """Hold axis ``name`` where its reference is; returns that position [m].

        Bumpless: the next tick's reference is the one it would have had, and the PID (its
        integrator carrying the load) goes on untouched. A moving reference stops dead, a step
        in velocity: bring a moving axis to rest with :meth:`stop`. Open loop, the excitation
        ends and the axis holds at the estimate (``set_excitation(name, None)``). A disabled
        axis has nothing to hold.
        """
        axis = self._select([name])[0]
        if axis.excitation is not None:
            self.set_excitation(name, None)
            return axis.xhat
        r = self.reference(name)[0]
        if axis.enabled:
            self._hold_at(axis, r)
        return r

    def stop(self, name: str, acceleration_m_per_s2: float) -> float:
        """A controlled stop of axis ``name``; returns how long it takes [s].

        The reference goes from its present position and velocity to rest with a deceleration
        of at most ``acceleration_m_per_s2`` (:func:`vcmd.motion.stop_shape`), continuous in
        position and velocity. Open loop, the excitation ends at once (:meth:`hold`); a
        disabled axis is stopped already.
        """
        axis = self._select([name])[0]
        if not axis.enabled:
            return 0.0
        if axis.excitation is not None:
            self.hold(name)
            return 0.0
        r, rd, _ = self.reference(name)
        axis.trajectory = AxisTrajectory(stop_shape(r, rd, acceleration_m_per_s2), self.t, r, 1e-9)
        return stop_duration(rd, acceleration_m_per_s2)

    def blend_to(self, name: str, target: float, span_s: float) -> None:
        """Take axis ``name``'s running reference to rest at ``target`` over ``span_s``
        (:func:`vcmd.motion.blend_to`): continuous in position and velocity even mid-scan, which
        is how a shutdown brings a moving stage to the flexure's rest."""
        axis = self._select([name])[0]
        if not axis.enabled or axis.excitation is not None or axis.trajectory is None:
            raise Refused(f"axis {name} has no closed-loop reference to blend")
        t = self.t
        old = axis.trajectory
        axis.trajectory = AxisTrajectory(blend_to(old.at, target, t, span_s), t, old.at(t)[0], 1e-9)

    def set_excitation(self, name: str, excitation: Callable[[float], float] | None) -> None:
        """Drive axis ``name`` open loop with ``excitation(t)`` [A], or back to closed loop (None).

        Going back to closed loop restarts the PID bumplessly from the present estimate.
        """
        axis = self._select([name])[0]
        axis.excitation = excitation
        # open loop (commissioning) the model check is off: a sweep to hundreds of Hz goes past
        # what the sampled observer model claims, and the DPF sweep tripped it at 13 s. Limits,
        # I2t, over-speed, frozen and reading checks stay armed (docs/faults.md)
        axis.mc_limit = math.inf if excitation is not None else axis.mc_armed
        axis.mc = 0.0
        if excitation is None and axis.enabled:
            self._hold_at(axis, axis.xhat)
            axis.pid.reset(axis.xhat)

    def at_rest(self) -> bool:
        """Every axis has a complete disabled window that looks like a stage at rest."""
        return all(a.at_rest() for a in self.axes)

    def set_gains(self, name: str, kp: float, ki: float, kd: float) -> None:
        """New PID gains for axis ``name``, without a bump (vcmd.commands has checked them)."""
        self.by_name[name].pid.set_gains(kp, ki, kd)

    def set_limits(self, name: str, limits: LimitsConfig) -> None:
        """New limits for axis ``name``, and everything derived from them: the integral clamp
        and the I2t rating when the config leaves them to ``limits.current_a``."""
        axis = self.by_name[name]
        axis.limits = limits
        axis.i_max = limits.current_a
        axis.x_low, axis.x_high = limits.position_m
        axis.follow_max = limits.following_error_m
        axis.pid.integral_limit = axis.cfg.pid.integral_limit_a or limits.current_a
        pr = axis.cfg.protection
        if not pr.unsafe_disable_i2t:
            rated = pr.rated_current_a or limits.current_a
            axis.i2t_limit = rated * rated

    def clear(self) -> list[Fault]:
        """Clear the latched faults and start clean: every axis disabled and closed loop, so an
        enable after a clear never resumes a test. Returns the faults cleared."""
        cleared = self.clear_faults()
        for axis in self.axes:
            self._end_excitation(axis)
        return cleared

    def clear_faults(self) -> list[Fault]:
        """Reset latched faults. Every axis stays disabled (:meth:`clear` also ends excitations)."""
        for axis in self.axes:
            axis.enabled = False
        return self.supervisor.clear()

    @property
    def faults(self) -> list[Fault]:
        return self.supervisor.faults

    def _hold_at(self, axis: Axis, p: float) -> None:
        axis.trajectory = AxisTrajectory(lambda t, p=p: (p, 0.0, 0.0), self.t, p, 1.0)

    def _end_excitation(self, axis: Axis) -> None:
        """Back to closed loop, model check armed again, for an axis that is disabled."""
        if axis.excitation is not None:
            axis.excitation = None
            axis.mc_limit = axis.mc_armed
            axis.mc = 0.0

    def _select(self, names: Sequence[str] | None) -> list[Axis]:
        if names is None:
            return list(self.axes)
        unknown = [n for n in names if n not in self.by_name]
        if unknown:
            raise KeyError(f"no axis {unknown[0]!r}; axes: {', '.join(self.by_name)}")
        return [self.by_name[n] for n in names]

    def _last_reading(self, axis: Axis) -> tuple[float, float]:
        s = self._samples[axis.sense_index]
        k = axis.sense_at
        return s[k], s[k + 1]

    # -- faults --------------------------------------------------------------------------------
    def trip(self, axis: str, cause: FaultCause, detail: str = "") -> Fault:
        """The one fault path: latch, then zero and disable every output in this tick."""
        fault = self.supervisor.trip(axis, cause, detail, self.n, self.t)
        for a in self.axes:
            a.enabled = False
            a.u = 0.0
            # the stage was moving until now: no earlier window may say it is at rest
            a.off_n, a.off_v, a.off_i, a.off_v2 = 0, 0.0, 0.0, 0.0
            a.window = None
        for dev in self._device_list:
            cmds = self._commands[id(dev)]
            for k in range(len(cmds)):
                cmds[k] = 0.0
            dev.disable()
        self.telemetry.flush_soon()          # keep the recording: fsync it once the fault row is out
        if self.on_fault is not None:
            self.on_fault(fault)
        return fault

    # -- the tick ------------------------------------------------------------------------------
    def tick(self, sampled_at: float | None = None) -> None:
        """One control period. Cheap by construction: plain floats, no allocation but the row.

        ``sampled_at``: in host-paced real time, the monotonic time [s] this tick began, so
        that the estimators of axes whose device samples when read step their model over the
        true time since the previous sample (a late tick's sample is late). None in virtual
        time and for device-paced loops, whose samples are one nominal period apart.
        """
        if sampled_at is not None and self._interval_setters:
            self._sample_interval(sampled_at)
        t = self.n * self.dt
        faults = self.supervisor.faults
        faults_before = len(faults)
        samples = self._samples
        for k, dev in enumerate(self._device_list):
            try:
                samples[k] = dev.read()
            except DriverError as err:
                samples[k] = [math.nan] * (3 * len(dev.bound))
                self._driver_fault(dev, err)
        row = self.telemetry.row
        row[T] = t
        base = FIRST_AXIS
        for axis in self.axes:
            s = samples[axis.sense_index]
            k = axis.sense_at
            v, i, x_true = s[k], s[k + 1], s[k + 2]
            est = axis.est
            # a NaN fails every comparison, so this one test also catches NaN and inf
            v_range, i_range = axis.v_range, axis.i_range
            if -v_range < v < v_range and -i_range < i < i_range:
                xhat = est.update(v, i)
                valid = True
            else:
                xhat = est.position if est.started else 0.0   # never feed a bad sample
                valid = False
                self._bad_reading(axis, v, i)
            axis.xhat = xhat
            enabled = axis.enabled
            if enabled:
                i_max = axis.i_max
                if axis.excitation is not None:
                    # open loop: commissioning tests drive the current themselves (no PID, no
                    # following error; every other protection stays armed)
                    r = xhat
                    u = axis.excitation(t)
                    ff = p_term = i_term = d_term = 0.0
                else:
                    r, rd, rdd = axis.trajectory.at(t)
                    ff = (axis.ff_m * rdd + axis.ff_c * rd + axis.ff_k * r) if axis.feedforward else 0.0
                    pid = axis.pid
                    u = ff + pid.update(r, xhat, -i_max - ff, i_max - ff, rd)
                    p_term, i_term, d_term = pid.p, pid.i, pid.d
                    follow = axis.follow_max
                    if not -follow <= r - xhat <= follow:
                        self.trip(axis.name, FaultCause.FOLLOWING_ERROR,
                                  f"|r - xhat| = {abs(r - xhat) * 1e6:.1f} um > {follow * 1e6:.1f} um")
                if not -i_max <= u <= i_max:
                    if u != u:                 # NaN passes every clamp: never send it
                        u = 0.0
                        self.trip(axis.name, FaultCause.COMMAND_NAN, f"r={r!r}, xhat={xhat!r}")
                    else:
                        u = i_max if u > 0.0 else -i_max
                row[base:base + AXIS_WIDTH] = (v, i, x_true, xhat, r, u, ff, p_term, i_term, d_term,
                                       est.resistance_ohm, 1.0)
            else:
                r = xhat
                u = 0.0
                if valid:
                    self._accumulate_rest(axis, v, i)
                row[base:base + AXIS_WIDTH] = (v, i, x_true, xhat, r, 0.0, 0.0, 0.0, 0.0, 0.0, est.resistance_ohm,
                                       0.0)
            axis.r = r
            axis.u = u
            if valid:
                # protections (docs/faults.md): plain floats, a few multiply-adds per tick
                i2t = axis.i2t
                axis.i2t = i2t = i2t + (i * i - i2t) * axis.i2t_gain
                if i2t > axis.i2t_limit:
                    self._protection_fault(axis, FaultCause.I2T,
                                           f"rms current {math.sqrt(axis.i2t):.3f} A over the rating "
                                           f"{math.sqrt(axis.i2t_limit):.3f} A")
                if axis.enabled:               # (not if a trip earlier in this tick disabled it)
                    self._check_model(axis, est, v, i)
                axis.last_v, axis.last_i = v, i
            if not axis.x_low <= xhat <= axis.x_high:
                self._position_fault(axis, xhat)
            axis.drive_commands[axis.drive_slot] = u
            base += AXIS_WIDTH
        if len(faults) != faults_before:
            # a trip anywhere this tick: every output is zero in this very tick, and the
            # recording says so
            for k in range(len(self.axes)):
                row[axis_base(k) + U] = 0.0
                row[axis_base(k) + ENABLED] = 0.0
            for _, commands in self._device_commands:
                for k in range(len(commands)):
                    commands[k] = 0.0
        for dev, commands in self._device_commands:
            dev.write(commands)
        self.telemetry.push()
        self.n += 1

    def _accumulate_rest(self, axis: Axis, v: float, i: float) -> None:
        """Disabled: sum the readings over windows (the converters' offsets, and whether the
        stage is at rest; see :meth:`Axis.at_rest`)."""
        axis.off_n += 1
        axis.off_v += v
        axis.off_i += i
        axis.off_v2 += v * v
        if axis.off_n >= axis.window_ticks:
            axis.window = (axis.off_n, axis.off_v, axis.off_i, axis.off_v2)
            axis.off_n, axis.off_v, axis.off_i, axis.off_v2 = 0, 0.0, 0.0, 0.0

    def _check_model(self, axis: Axis, est, v: float, i: float) -> None:
        """The enabled axis's model-consistency, over-speed and frozen-reading checks."""
        inn = est.innovation
        di = i - axis.last_i
        miss = inn * inn > axis.mc_miss + axis.mc_slew * di * di
        mc = axis.mc
        axis.mc = mc = mc + ((1.0 if miss else 0.0) - mc) * axis.mc_gain
        if mc > axis.mc_limit:
            self._protection_fault(axis, FaultCause.MODEL,
                                   f"innovation beyond {axis.cfg.protection.model_check_sigma:g} "
                                   f"sigma in {axis.mc * 100:.0f} % of recent ticks: "
                                   "stuck, disconnected or mis-wired")
        vel = est.velocity
        v_max = axis.v_max
        if not -v_max <= vel <= v_max:
            self._protection_fault(axis, FaultCause.OVERSPEED,
                                   f"|v| = {format_milli(abs(vel), 'm/s', '.1f')} > {format_milli(v_max, 'm/s')}")
        if v == axis.last_v and i == axis.last_i:
            axis.frozen_n += 1
            if axis.frozen_n >= axis.frozen_ticks:
                self._protection_fault(axis, FaultCause.FROZEN,
                                       f"v and i unchanged for {axis.frozen_n} ticks")
        else:
            axis.frozen_n = 0

    def _sample_interval(self, sampled_at: float) -> None:
        """Tell the estimators of host-sampled axes how long it has been since the last sample.

        With absolute deadlines a late tick is followed by short ones while the loop catches
        up; the model must step over the time that really passed, or it drifts (issue 8).
        Within half a microsecond of dt every estimator is left at (or put back to) its
        nominal step, so an on-time loop pays one subtraction per tick.
        """
        prev, self._sampled_at = self._sampled_at, sampled_at
        if prev is None:
            return
        h = sampled_at - prev
        nominal = -0.5e-6 < h - self.dt < 0.5e-6
        if nominal and not self._off_nominal:
            return
        self._off_nominal = not nominal
        interval = self.dt if nominal else h
        for setter in self._interval_setters:
            setter(interval)

    def _driver_fault(self, dev: Driver, err: DriverError) -> None:
        cause = next((c for k, c in _DRIVER_CAUSE.items() if isinstance(err, k)), FaultCause.DRIVER_ERROR)
        for axis in self.axes:
            if (axis.sense is dev or axis.drive is dev) and not self._has_fault(axis.name, cause):
                self.trip(axis.name, cause, str(err))

    def _bad_reading(self, axis: Axis, v: float, i: float) -> None:
        cause = FaultCause.READING_NAN if not (math.isfinite(v) and math.isfinite(i)) else FaultCause.READING_RANGE
        if any(f.axis == axis.name and f.cause in _DRIVER_CAUSES for f in self.supervisor.faults):
            return      # the driver failed: the NaN placeholders that follow are not another fault
        if not self._has_fault(axis.name, cause):
            self.trip(axis.name, cause, f"v={v:.6g} V, i={i:.6g} A")

    def _position_fault(self, axis: Axis, xhat: float) -> None:
        if not self._has_fault(axis.name, FaultCause.POSITION_LIMIT):
            self.trip(axis.name, FaultCause.POSITION_LIMIT,
                      f"xhat = {format_milli(xhat, 'm', '.4f')} outside "
                      f"{format_milli_range(axis.x_low, axis.x_high, 'm')}")

    def _protection_fault(self, axis: Axis, cause: FaultCause, detail: str) -> None:
        if not self._has_fault(axis.name, cause):
            self.trip(axis.name, cause, detail)

    def _has_fault(self, axis: str, cause: FaultCause) -> bool:
        return any(f.axis == axis and f.cause == cause for f in self.supervisor.faults)


def build_devices(config: Config) -> dict[str, Driver]:
    """One driver per device, bound to the channels the axes use, in axis order."""
    used: dict[str, list[str]] = {name: [] for name in config.devices}
    for axis in config.axes.values():
        for ref in (axis.sense, axis.drive):
            if ref.channel not in used[ref.device]:
                used[ref.device].append(ref.channel)
    return {name: dev.driver_class(dev.options, used[name], dt=config.dt)
            for name, dev in config.devices.items() if used[name]}
