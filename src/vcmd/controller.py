"""The controller: the axes, their commands, and the tick around the compiled kernel.

::

    Driver.read_into(ws)        Python: each device's v, i, x into the workspace
    kernel.tick.control_tick    compiled: estimate, reference, feedforward, PID, clamp,
                                protections, the telemetry row, the commands into ws
    Controller._latch_events    Python: the faults it found, latched and named
    Driver.write(commands)      Python: each device's command slots

:class:`Controller` owns the axes and the workspace ``ws`` the kernel works on
(:mod:`vcmd.kernel.layout`) and does exactly one tick per :meth:`tick` call, or a block of
virtual-time ticks per :meth:`run_virtual`; *when* ticks happen is the clock's business
(:mod:`vcmd.realtime`), so the same controller runs in virtual time for ``vcmd run`` on the
simulator and in real time in the daemon (docs/architecture.md, "One sample").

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

import numpy as np

from .config import AxisConfig, Config, LimitsConfig
from .errors import AmplifierLimit, DaqTimeout, DriverError, FrameError, LinkLost, Refused, SafetyTrip, SupplyLost
from .estimators import make_estimator
from .estimators.kalman import DK_PINNED_S
from .kernel import layout as K
from .kernel.block import BLOCK_FAULT, BLOCK_REDISC, run_block
from .kernel.compile import direct, warm_up
from .kernel.estimator import clear_motion_check
from .kernel.tick import control_tick, trip_all
from .kernel.views import counter, flag, scalar
from .motion import blend_to, stop_duration, stop_shape
from .pid import PID
from .supervisor import Fault, FaultCause, Supervisor
from .telemetry import Telemetry
from .trajectory import AxisTrajectory, Scan, constant
from .units import format_milli, format_milli_range

_DRIVER_CAUSE = {DaqTimeout: FaultCause.DAQ_TIMEOUT, LinkLost: FaultCause.LINK_LOST,
                 FrameError: FaultCause.FRAME_ERROR, SupplyLost: FaultCause.SUPPLY_LOST,
                 AmplifierLimit: FaultCause.AMP_SATURATED}
#: a disabled stage whose voltage spreads more than this many times the converter noise is moving
REST_SPREAD_FACTOR = 2.0
#: the fewest identical (v, i) samples in a row that make a frozen reading, at any rate. A quiet
#: stage held at rest repeats both readings by chance in about 9 % of ticks (sim-xy's 16-bit
#: converters), 6 in a row at most in 120 000 ticks; 20 in a row by chance is about 0.09**20.
#: With only the 10 ms window, 200 Hz was 2 samples and tripped a healthy stage in under 1 s.
FROZEN_MIN_TICKS = 20
#: the amplifier check allows a share of the modelled current's peak over about this long [s]:
#: a period of anything from 50 Hz up, where a model slightly off in phase is off by most
AMPLIFIER_PEAK_S = 0.02
#: the motion check takes its verdict this often [s] (a 2x2 solve; its window is 0.5 s)
MOTION_VERDICT_S = 0.01


def rest_window_ticks(cfg: AxisConfig, settle_s: float, dt: float) -> int:
    """Length of the windows of disabled readings: ``settle_s``, but at least 1.5 periods of
    the stage's resonance, or a ringing stage caught near a turning point would look still."""
    period = 2.0 * math.pi / cfg.stage.natural_frequency_rad_s
    return max(1, int(round(max(settle_s, 1.5 * period) / dt)))


class Axis:
    """One axis at run time: its estimator, PID, limits, reference and bookkeeping.

    Its numbers are a block of the controller's workspace (:mod:`vcmd.kernel.layout`), which
    the compiled tick reads and writes; the attributes below are views onto them.
    """

    enabled = flag(K.AX_ENABLED)
    xhat = scalar(K.AX_XHAT, "the position estimate of the last tick [m]")
    r = scalar(K.AX_R, "the reference of the last tick [m]")
    u = scalar(K.AX_U, "the current command of the last tick [A]")
    i_max = scalar(K.AX_I_MAX)
    x_low = scalar(K.AX_X_LOW)
    x_high = scalar(K.AX_X_HIGH)
    follow_max = scalar(K.AX_FOLLOW)
    v_range = scalar(K.AX_V_RANGE)
    i_range = scalar(K.AX_I_RANGE)
    feedforward = flag(K.AX_FF_ON)
    ff_m = scalar(K.AX_FF_M)
    ff_c = scalar(K.AX_FF_C)
    ff_k = scalar(K.AX_FF_K)
    mc_gain = scalar(K.PR_MC_GAIN)
    mc_miss = scalar(K.PR_MC_MISS)
    mc_slew = scalar(K.PR_MC_SLEW)
    mc_limit = scalar(K.PR_MC_LIMIT)
    mc_armed = scalar(K.PR_MC_ARMED)
    mc = scalar(K.PR_MC)
    mv_limit = scalar(K.PR_MV_LIMIT)
    mv_armed = scalar(K.PR_MV_ARMED)
    i2t_gain = scalar(K.PR_I2T_GAIN)
    i2t_limit = scalar(K.PR_I2T_LIMIT)
    i2t = scalar(K.PR_I2T)
    v_max = scalar(K.PR_V_MAX)
    frozen_ticks = counter(K.PR_FROZEN_TICKS)
    frozen_n = counter(K.PR_FROZEN_N)
    last_v = scalar(K.PR_LAST_V)
    last_i = scalar(K.PR_LAST_I)
    off_n = counter(K.RW_N)
    off_v = scalar(K.RW_V)
    off_i = scalar(K.RW_I)
    off_v2 = scalar(K.RW_V2)
    window_ticks = counter(K.RW_TICKS)

    def __init__(self, name: str, cfg: AxisConfig, dt: float, sense: Driver, sense_slot: int,
                 drive: Driver, drive_slot: int, workspace: np.ndarray | None = None, base: int = 0):
        self.name = name
        self.cfg = cfg
        self.dt = dt
        if workspace is None:                  # an axis on its own (tests): a block of its own
            workspace, base = np.zeros(K.AXIS_BLOCK), 0
        self._ws, self._b = workspace, base
        #: where this axis's block starts in the controller's workspace
        self.base = base
        self.sense, self.sense_slot = sense, sense_slot
        self.drive, self.drive_slot = drive, drive_slot
        spec = sense.sense_spec(cfg.sense.channel)
        self.v_range, self.i_range = spec.voltage_range_v, spec.current_range_a
        self.est = make_estimator(cfg, dt, spec.voltage_noise_v, spec.current_noise_a)
        self.est.bind(workspace, base, K.EST_FIELDS)
        lim = cfg.limits
        #: the limits in force: the config's, or narrower ones set at run time (set_limits)
        self.limits = lim
        self.i_max = lim.current_a
        self.x_low, self.x_high = lim.position_m
        self.follow_max = lim.following_error_m
        p = cfg.pid
        self.pid = PID(p.kp, p.ki, p.kd, dt, derivative_filter_hz=p.derivative_filter_hz,
                       integral_limit=p.integral_limit_a or lim.current_a)
        self.pid.bind(workspace, base, K.PID_FIELDS)
        alpha = cfg.coil.force_constant_n_per_a
        st = cfg.stage
        self.feedforward = p.feedforward
        self.ff_m, self.ff_c, self.ff_k = st.mass_kg / alpha, st.damping_n_s_per_m / alpha, st.stiffness_n_per_m / alpha
        self.enabled = False
        self._trajectory: AxisTrajectory | None = None
        self._excitation: Callable[[float], float] | None = None
        #: called when the axis starts or stops needing Python each tick (set by the Controller)
        self.on_python_change: Callable[[], None] | None = None
        self.sense_index = 0                   # set by the Controller
        self.sense_at = 3 * sense_slot         # where this axis's v, i, x are in its device's sample
        #: the sense device samples when read (a host-polled DAQ): a late tick is a late sample
        self.host_sampled = sense.samples_when_read
        # while disabled, readings are summed over windows of loop.settle_s: the latest complete
        # window gives the converters' offsets, and its voltage spread says whether the stage
        # is at rest (a ringing stage shows its back-EMF)
        self.voltage_noise_v = spec.voltage_noise_v
        self.window_ticks = 1                  # set by the Controller
        self._arm_protections(cfg, dt, sense.max_held_samples, spec.current_noise_a)

    @property
    def trajectory(self) -> AxisTrajectory | None:
        """The reference from its start on; the compiled tick evaluates it when it can."""
        return self._trajectory

    @trajectory.setter
    def trajectory(self, traj: AxisTrajectory | None) -> None:
        self._trajectory = traj
        ws, b = self._ws, self._b
        params = traj.kernel_params() if traj is not None else None
        if params is None:
            ws[b + K.TR_KIND] = K.SHAPE_EXTERNAL
        else:
            ws[b + K.TR_KIND:b + K.TR_KIND + len(params)] = params
        if self.on_python_change is not None:
            self.on_python_change()

    @property
    def excitation(self) -> Callable[[float], float] | None:
        """Open-loop current command ``f(t) -> A`` replacing PID + feedforward (commissioning)."""
        return self._excitation

    @excitation.setter
    def excitation(self, f: Callable[[float], float] | None) -> None:
        self._excitation = f
        self._ws[self._b + K.AX_OPEN_LOOP] = 0.0 if f is None else 1.0
        if self.on_python_change is not None:
            self.on_python_change()

    @property
    def needs_python(self) -> bool:
        """Whether each enabled tick needs Python: an excitation, or a shape the kernel lacks."""
        return self._excitation is not None or (
            self._trajectory is not None and self._ws[self._b + K.TR_KIND] == K.SHAPE_EXTERNAL)

    @property
    def window(self) -> tuple[int, float, float, float] | None:
        """The latest complete disabled window ``(n, sum v, sum i, sum v^2)``, or None."""
        ws, b = self._ws, self._b
        if ws[b + K.RW_OK] == 0.0:
            return None
        return (int(ws[b + K.RW_WIN_N]), float(ws[b + K.RW_WIN_V]), float(ws[b + K.RW_WIN_I]),
                float(ws[b + K.RW_WIN_V2]))

    @window.setter
    def window(self, value: tuple[int, float, float, float] | None) -> None:
        ws, b = self._ws, self._b
        if value is None:
            ws[b + K.RW_OK] = 0.0
        else:
            ws[b + K.RW_WIN_N:b + K.RW_WIN_V2 + 1] = value
            ws[b + K.RW_OK] = 1.0

    def restart_motion_check(self) -> None:
        """Forget what the motion check has summed: an excitation's motion is not the loop's."""
        clear_motion_check(self._ws, self._b)

    def _arm_protections(self, cfg: AxisConfig, dt: float, held: int = 0, current_noise_a: float = 0.0) -> None:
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
        # while the current slews the innovation carries a fixed share of the L di term: the
        # miss threshold is widened by inductance_error() of it (docs/faults.md)
        slew = pr.model_check_sigma * pr.inductance_error(1.0 / dt) * cfg.coil.inductance_h \
            / cfg.coil.force_constant_n_per_a
        self.mc_slew = slew * slew
        self.mc_limit = inf if pr.unsafe_disable_model_check or not var else pr.model_check_fraction
        self.mc_armed = self.mc_limit          # what mc_limit goes back to after an excitation
        self.mc = 0.0
        # the motion check (kalman): is the back-EMF showing the motion the model predicts? Its
        # sums live in the estimator's part of the block, which kalman_update folds them into
        ws, b = self._ws, self._b
        kalman = var is not None
        ws[b + K.EST_MV_LAMBDA] = math.exp(-dt / pr.motion_check_s) if kalman else 0.0
        ws[b + K.EST_MV_EVERY] = max(1, int(round(MOTION_VERDICT_S / dt)))
        ws[b + K.EST_MV_FRACTION] = pr.motion_check_fraction
        ws[b + K.EST_MV_M2_MIN] = (pr.motion_check_velocity_m_per_s * dt) ** 2
        self.mv_limit = inf if pr.unsafe_disable_motion_check or not kalman else pr.motion_check_sigma
        self.mv_armed = self.mv_limit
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
        # the amplifier check (with the amplifier modelled): the current off the model's answer
        # to the commands by more than the sensor's noise allows, plus a share of the current
        # for the amplifier's gain and the model's own error, floored at 0.1 % of the current
        # limit (ideal converters), on every tick for amplifier_check_s
        modelled = cfg.amplifier.bandwidth_hz is not None
        self._ws[self._b + K.PR_AMP_MISS] = max(pr.amplifier_check_sigma * current_noise_a,
                                                1e-3 * cfg.limits.current_a)
        self._ws[self._b + K.PR_AMP_FRAC] = pr.amplifier_check_fraction
        ticks = max(1, int(round(pr.amplifier_check_s / dt)))
        self._ws[self._b + K.PR_AMP_TICKS] = ticks if modelled and not pr.unsafe_disable_amplifier_check else 0
        self._ws[self._b + K.PR_AMP_N] = 0
        self._ws[self._b + K.PR_AMP_SUPPLY] = cfg.amplifier.supply_v or 0.0
        self._ws[self._b + K.PR_AMP_PEAK] = 0.0
        self._ws[self._b + K.PR_AMP_DECAY] = math.exp(-dt / AMPLIFIER_PEAK_S)

    def at_rest(self) -> bool | None:
        """Whether the latest disabled window looks like a stage at rest (None: no window yet).

        At rest the voltage only shows converter noise; a stage still ringing from a previous
        job shows its back-EMF, alpha x', far above it.
        """
        window = self.window
        if window is None:
            return None
        n, sv, _, sv2 = window
        spread = math.sqrt(max(0.0, sv2 / n - (sv / n) ** 2))
        return spread <= REST_SPREAD_FACTOR * max(self.voltage_noise_v, 1e-4)

    def latch(self, cause: FaultCause) -> None:
        """Mark ``cause`` latched for this axis: the kernel does not report it again."""
        self._ws[self._b + K.LATCH + cause.code] = 1.0

    def clear_latches(self) -> None:
        self._ws[self._b + K.LATCH:self._b + K.LATCH + 16] = 0.0


class Controller:
    def __init__(self, config: Config, devices: Mapping[str, Driver], telemetry: Telemetry):
        warm_up()                              # the kernel ready (and not stale) before any tick
        self.config = config
        self.dt = config.dt
        self.devices = dict(devices)
        self.telemetry = telemetry
        self.supervisor = Supervisor()
        self.n = 0
        self._device_list = list(self.devices.values())
        n_axes = len(config.axes)
        # the workspace: header, one block per axis, then each device's sample and command slots
        sample_at, at = [], K.WS_HEADER + n_axes * K.AXIS_BLOCK
        for d in self._device_list:
            sample_at.append(at)
            at += 3 * len(d.bound)
        cmd_at = at
        command_at = []
        for d in self._device_list:
            command_at.append(at)
            at += len(d.bound)
        #: everything the compiled tick reads and writes (vcmd.kernel.layout)
        self.ws = ws = np.zeros(at)
        ws[K.WS_NAXES] = n_axes
        ws[K.WS_CMD_AT], ws[K.WS_CMD_N] = cmd_at, at - cmd_at
        ws[sample_at[0] if sample_at else 0:cmd_at] = math.nan
        self.axes: list[Axis] = []
        for k, (name, cfg) in enumerate(config.axes.items()):
            sdev, ddev = self.devices[cfg.sense.device], self.devices[cfg.drive.device]
            self.axes.append(Axis(name, cfg, self.dt, sdev, sdev.bound.index(cfg.sense.channel),
                                  ddev, ddev.bound.index(cfg.drive.channel), ws, K.axis_base(k)))
        self.by_name = {a.name: a for a in self.axes}
        self._reads = [(d, sample_at[k], 3 * len(d.bound)) for k, d in enumerate(self._device_list)]
        self._writes = [(d, ws[command_at[k]:command_at[k] + len(d.bound)])
                        for k, d in enumerate(self._device_list)]
        for axis in self.axes:
            axis.sense_index = self._device_list.index(axis.sense)
            b = axis.base
            ws[b + K.AX_SENSE_AT] = sample_at[axis.sense_index] + axis.sense_at
            ws[b + K.AX_DRIVE_AT] = command_at[self._device_list.index(axis.drive)] + axis.drive_slot
            ws[b + K.AX_DELAYED] = 1.0 if getattr(axis.drive, "command_delay_ticks", 0) >= 1 else 0.0
            axis.window_ticks = rest_window_ticks(axis.cfg, config.loop.settle_s, self.dt)
            axis.on_python_change = self._find_python_axes
        #: ticks to hold disabled before every axis has a first complete window
        self.settle_ticks = max(a.window_ticks for a in self.axes)
        #: called with each new Fault (the daemon logs them; tests watch them)
        self.on_fault: Callable[[Fault], None] | None = None
        #: the estimators to tell of a late or early sample (axes whose device samples when read)
        self._interval_setters = [a.est.set_interval for a in self.axes
                                  if a.host_sampled and hasattr(a.est, "set_interval")]
        self._sampled_at: float | None = None   # when the previous host-timed sample was taken
        self._off_nominal = False              # the estimators were last set to an interval != dt
        self._python_axes: list[Axis] = []     # axes whose enabled ticks need Python (see tick)
        self._lost_row = np.zeros((1, telemetry.width))   # where a row the ring cannot take goes
        self._ring, self._reserve, self._advance = telemetry._view, telemetry.reserve, telemetry.advance
        self._slot = -1                        # the ring slot reserved for the next tick's row (-1: ask)
        self._one_device = (self._device_list[0], self._reads[0][1], self._reads[0][2], self._writes[0][1]) \
            if len(self._device_list) == 1 else None
        # the tick's one compiled call, its argument types fixed here: the workspace and the ring
        self._control_tick = direct(control_tick, ws, self._ring, 0, 0.0)
        #: the one device, when it is a simulator that can run blocks of ticks in the kernel
        #: (asked again before each block: a fault injected later rules it out)
        self._block_sim = self._device_list[0] if len(self._device_list) == 1 \
            and hasattr(self._device_list[0], "runs_in_blocks") else None

    def _find_python_axes(self) -> None:
        self._python_axes = [a for a in self.axes if a.needs_python]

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
        # what the sampled observer model claims. Limits, I2t, over-speed, frozen and reading
        # checks stay armed (docs/faults.md)
        axis.mc_limit = math.inf if excitation is not None else axis.mc_armed
        axis.mc = 0.0
        axis.mv_limit = math.inf if excitation is not None else axis.mv_armed
        axis.restart_motion_check()
        hold = getattr(axis.est, "hold_force_steps", None)     # (the force-step detector likewise)
        if hold is not None:
            hold(excitation is not None)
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
            axis.clear_latches()
        return self.supervisor.clear()

    @property
    def faults(self) -> list[Fault]:
        return self.supervisor.faults

    def _hold_at(self, axis: Axis, p: float) -> None:
        axis.trajectory = AxisTrajectory(constant(p), self.t, p, 1.0)

    def _end_excitation(self, axis: Axis) -> None:
        """Back to closed loop, model check armed again, for an axis that is disabled."""
        if axis.excitation is not None:
            axis.excitation = None
            axis.mc_limit = axis.mc_armed
            axis.mc = 0.0
            axis.mv_limit = axis.mv_armed
            axis.restart_motion_check()

    def _select(self, names: Sequence[str] | None) -> list[Axis]:
        if names is None:
            return list(self.axes)
        unknown = [n for n in names if n not in self.by_name]
        if unknown:
            raise KeyError(f"no axis {unknown[0]!r}; axes: {', '.join(self.by_name)}")
        return [self.by_name[n] for n in names]

    def _last_reading(self, axis: Axis) -> tuple[float, float]:
        at = int(self.ws[axis.base + K.AX_SENSE_AT])
        return float(self.ws[at]), float(self.ws[at + 1])

    # -- faults --------------------------------------------------------------------------------
    def trip(self, axis: str, cause: FaultCause | str, detail: str = "") -> Fault:
        """The one fault path: latch, then zero and disable every output in this tick."""
        fault = self._latch(axis, cause, detail)
        trip_all(self.ws)
        return fault

    def _latch(self, axis: str, cause: FaultCause | str, detail: str) -> Fault:
        """Latch a fault whose outputs are zero already (the kernel zeroed them), and report it."""
        fault = self.supervisor.trip(axis, cause, detail, self.n, self.t)
        if isinstance(cause, FaultCause) and axis in self.by_name:
            self.by_name[axis].latch(cause)
        for dev in self._device_list:
            dev.disable()
        self.telemetry.flush_soon()          # keep the recording: fsync it once the fault row is out
        if self.on_fault is not None:
            self.on_fault(fault)
        return fault

    def _latch_events(self, count: int) -> None:
        """The faults the kernel found in the last tick, latched in the order it found them."""
        ws = self.ws
        for j in range(min(count, K.MAX_EVENTS)):
            e = K.WS_EVENT0 + j * K.EVENT_SIZE
            axis = self.axes[int(ws[e])]
            cause = FaultCause.from_code(int(ws[e + 1]))
            self._latch(axis.name, cause, _detail(axis, cause, float(ws[e + 2]), float(ws[e + 3])))

    # -- the tick ------------------------------------------------------------------------------
    def tick(self, sampled_at: float | None = None) -> None:
        """One control period: read every device, one compiled tick (vcmd.kernel.tick), write.

        ``sampled_at``: in host-paced real time, the monotonic time [s] this tick began, so
        that the estimators of axes whose device samples when read step their model over the
        true time since the previous sample (a late tick's sample is late). None in virtual
        time and for device-paced loops, whose samples are one nominal period apart.
        """
        if sampled_at is not None and self._interval_setters:
            self._sample_interval(sampled_at)
        n = self.n
        t = n * self.dt
        ws = self.ws
        one = self._one_device
        if one is not None:                    # the common case, without the loops
            dev, at, width, commands = one
            try:
                dev.read_into(ws, at)
            except DriverError as err:         # a report with a good sample keeps it
                ws[at:at + width] = math.nan if err.sample is None else err.sample
                self._driver_fault(dev, err)
        else:
            for dev, at, width in self._reads:
                try:
                    dev.read_into(ws, at)
                except DriverError as err:         # a report with a good sample keeps it
                    ws[at:at + width] = math.nan if err.sample is None else err.sample
                    self._driver_fault(dev, err)
        if self._python_axes:
            for axis in self._python_axes:
                if axis.enabled:
                    self._python_reference(axis, t)
        slot = self._slot
        if slot < 0:                           # none reserved at the last tick's end: ask now
            slot = self._reserve()
        if slot >= 0:
            found = self._control_tick(ws, self._ring, slot, t)
        else:                                  # (the dispatcher: the lost row may be another array type)
            found = control_tick(ws, self._lost_row, 0, t)
        if found:
            self._latch_events(found)
        if one is not None:
            dev.write(commands)
        else:
            for dev, commands in self._writes:
                dev.write(commands)
        # publish the row and take the next tick's slot in one call
        self._slot = self._advance() if slot >= 0 else -1
        self.n = n + 1

    def _python_reference(self, axis: Axis, t: float) -> None:
        """What the kernel cannot evaluate: an excitation's current, or a run-time shape."""
        ws, b = self.ws, axis.base
        if axis.excitation is not None:
            ws[b + K.AX_U_EXC] = axis.excitation(t)
        else:
            ws[b + K.TR_EXT:b + K.TR_EXT + 3] = axis.trajectory.at(t)

    def run_virtual(self, count: int) -> int:
        """Up to ``count`` ticks in virtual time; returns how many ran.

        With the plain simulator as the only device and no axis needing Python, they run in
        blocks inside the kernel (vcmd.kernel.block), each ending early only for what Python
        must do (a fault to latch, the ring to drain, noise to draw). Otherwise tick by tick.
        A fault ends the run after the tick that found it, as ``tick()`` would leave it.
        """
        sim = self._block_sim
        if sim is None or self._python_axes or not sim.runs_in_blocks:
            for k in range(count):
                faults = len(self.supervisor.faults)
                self.tick()
                if len(self.supervisor.faults) != faults:
                    return k + 1
            return count
        telemetry, ws = self.telemetry, self.ws
        sense_at = self._reads[0][1]
        cmd_at = int(ws[K.WS_CMD_AT])
        done = 0
        while done < count:
            room = telemetry.room()
            if room <= 0:                      # the ring is full: tick() waits for the writer
                faults = len(self.supervisor.faults)
                self.tick()
                done += 1
                if len(self.supervisor.faults) != faults:
                    return done
                continue
            sim.ensure_noise(whole_buffer=True)
            ran, why = run_block(sim.workspace, sim._noise, ws, telemetry._view, telemetry.head, room,
                                 self.n, count - done, self.dt, sense_at, cmd_at)
            telemetry.commit(ran)
            self._slot = -1                    # the block moved the head: the next tick asks again
            self.n += ran
            done += ran
            if why == BLOCK_FAULT:
                self.n -= 1                    # the faults belong to the tick that found them
                self._latch_events(int(ws[K.WS_EVENTS]))
                self.n += 1
                return done
            if why == BLOCK_REDISC:
                sim.after_block()
        return done

    def _sample_interval(self, sampled_at: float) -> None:
        """Tell the estimators of host-sampled axes how long it has been since the last sample.

        With absolute deadlines a late tick is followed by short ones while the loop catches
        up; the model must step over the time that really passed, or it drifts. Within half a
        microsecond of dt every estimator is left at (or put back to) its nominal step, so an
        on-time loop pays one subtraction per tick.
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
        served = [a for a in self.axes if a.sense is dev or a.drive is dev]
        # a report that names its channel is that axis's (a link's failure is all of them)
        blamed = [a for a in served if err.channel in (a.cfg.sense.channel, a.cfg.drive.channel)]
        for axis in blamed or served:
            if not self._has_fault(axis.name, cause):
                self.trip(axis.name, cause, str(err))

    def _has_fault(self, axis: str, cause: str) -> bool:
        return any(f.axis == axis and f.cause == cause for f in self.supervisor.faults)


def _detail(axis: Axis, cause: FaultCause, a: float, b: float) -> str:
    """The words of a fault the kernel found, from the two values it kept."""
    if cause is FaultCause.FOLLOWING_ERROR:
        return f"|r - xhat| = {a * 1e6:.1f} um > {b * 1e6:.1f} um"
    if cause is FaultCause.COMMAND_NAN:
        return f"r={a!r}, xhat={b!r}"
    if cause in (FaultCause.READING_NAN, FaultCause.READING_RANGE):
        return f"v={a:.6g} V, i={b:.6g} A"
    if cause is FaultCause.POSITION_LIMIT:
        return (f"xhat = {format_milli(a, 'm', '.4f')} outside "
                f"{format_milli_range(axis.x_low, axis.x_high, 'm')}")
    if cause is FaultCause.I2T:
        return f"rms current {math.sqrt(a):.3f} A over the rating {math.sqrt(b):.3f} A"
    if cause is FaultCause.FORCE_IMPLAUSIBLE:
        return (f"an external force of {a:.2f} N measured, beyond the {b:.2f} N a bench may apply "
                "(estimator.force_step_max_n): stuck, disconnected or mis-wired")
    if cause is FaultCause.MODEL and b != 0.0:
        # (the stiffness filter on its bound: a, dk; b, the bound's size then)
        return (f"the stiffness error track_stiffness learns has sat on its bound ({a:+.0f} N/m; the bound "
                f"{b:.0f} N/m from estimator.stiffness_bound, widened below by payload_bound on a brisk "
                f"scan) for {DK_PINNED_S:g} s: the stage's stiffness or payload is further from the model "
                "than that; commission it again (docs/faults.md)")
    if cause is FaultCause.MODEL:
        # (a healthy stage far enough from its model trips this too, near its resonance: the
        # words name that as well, and docs/faults.md what to do)
        return (f"innovation beyond {axis.cfg.protection.model_check_sigma:g} sigma in {a * 100:.0f} % "
                "of recent ticks: stuck, disconnected or mis-wired, or the stage is no longer the "
                "model commissioning measured (docs/faults.md)")
    if cause is FaultCause.NOT_MOVING:
        return (f"the back-EMF shows {a:.2f} of the motion the model predicts (a moving stage shows 1; "
                f"protection.motion_check_fraction {b:g}): stuck or blocked")
    if cause is FaultCause.CURRENT_MISMATCH:
        return (f"the current is {a * 1e3:+.1f} mA off what its commands make (the coil at {b:.2f} V): "
                "a reversed or failing current sensor, or a mis-wired drive")
    if cause in (FaultCause.AMP_SATURATED, FaultCause.SUPPLY_LOST):
        amp = axis.cfg.amplifier
        supply = f" of its {amp.supply_v:g} V supply" if amp.supply_v else ""
        what = ("the supply is lost or has collapsed" if cause is FaultCause.SUPPLY_LOST else
                "the amplifier is at its limit or its supply, or the coil is open")
        return (f"the current is {a * 1e3:+.1f} mA off what its commands make, the coil at {b:.2f} V"
                f"{supply}: {what}")
    if cause is FaultCause.OVERSPEED:
        return f"|v| = {format_milli(a, 'm/s', '.1f')} > {format_milli(b, 'm/s')}"
    if cause is FaultCause.FROZEN:
        return f"v and i unchanged for {int(a)} ticks"
    return ""


def build_devices(config: Config) -> dict[str, Driver]:
    """One driver per device, bound to the channels the axes use, in axis order."""
    used: dict[str, list[str]] = {name: [] for name in config.devices}
    for axis in config.axes.values():
        for ref in (axis.sense, axis.drive):
            if ref.channel not in used[ref.device]:
                used[ref.device].append(ref.channel)
    return {name: dev.driver_class(dev.options, used[name], dt=config.dt)
            for name, dev in config.devices.items() if used[name]}
