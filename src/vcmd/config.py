"""The configuration: YAML in, frozen dataclasses out, SI units in every key name.

The dataclasses below are the whole schema (see :mod:`vcmd.schema`). The
``coil`` and ``stage`` keys are a contract (docs/commissioning.md): tools outside vcmd
read and write them (``vcmd identify`` writes sections you can paste back here).

Loading never executes anything from the file (a safe loader only, see :func:`vcmd.schema.load_yaml`),
rejects unknown keys, checks every bound, and reports the first problem as one
line naming file, line and key path.
"""

from __future__ import annotations

import math
import os
import stat
import types
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal, Mapping

from .errors import ConfigError
from .schema import MAX_CONFIG_BYTES, LineMap, bounds, build, dotted, load_yaml


@dataclass(frozen=True)
class CoilConfig:
    """The voice coil, paper eq. 1: ``v = R i + L di/dt + alpha xdot``."""

    resistance_ohm: float = bounds(gt=0, le=1e4, doc="coil resistance R at the commissioning temperature")
    inductance_h: float = bounds(ge=0, le=10, doc="coil inductance L")
    force_constant_n_per_a: float = bounds(gt=0, le=1e4, doc="alpha: force constant = back-EMF constant [V s/m]")


@dataclass(frozen=True)
class StageConfig:
    """The flexure stage, paper eq. 2 side: ``m xddot + c xdot + k x = alpha i + f``."""

    stiffness_n_per_m: float = bounds(gt=0, le=1e9, doc="flexure stiffness k")
    damping_n_s_per_m: float = bounds(ge=0, le=1e7, doc="viscous damping c")
    mass_kg: float = bounds(gt=0, le=1e4, doc="moving mass m")

    @property
    def natural_frequency_rad_s(self) -> float:
        return math.sqrt(self.stiffness_n_per_m / self.mass_kg)

    @property
    def damping_ratio(self) -> float:
        return self.damping_n_s_per_m / (2.0 * math.sqrt(self.stiffness_n_per_m * self.mass_kg))


#: at most this many coefficients per polynomial (x^1 .. x^4): the kernel's room for them
MAX_COEFFICIENTS = 4


def padded_coefficients(coef) -> list[float]:
    """A polynomial's coefficients as the kernel holds them: MAX_COEFFICIENTS, zeros after."""
    return [float(c) for c in coef] + [0.0] * (MAX_COEFFICIENTS - len(coef))


@dataclass(frozen=True)
class NonlinearConfig:
    """alpha(x) and k(x), as a loudspeaker's Bl(x) and Kms(x): dimensionless polynomials in
    x / reference_excursion_m, so each coefficient is the relative change at that excursion.

    The same type describes the simulator's true plant (``devices.<sim>.channels.<ch>.nonlinear``)
    and an axis's model (``axes.<name>.nonlinear``, what ``vcmd identify --test nonlinear``
    measures), so a commissioning result pastes into either. ``k(x)`` is the secant stiffness:
    the spring force is ``k(x) x``, its slope ``k0 (1 + 2 c1 s + 3 c2 s^2 + ...)``."""

    reference_excursion_m: float = bounds(gt=0, le=1, default=0.001, doc="x_ref of the polynomials")
    force_constant_coefficients: tuple[float, ...] = bounds(
        ge=-10, le=10, default=(),
        doc="[c1, c2, ...]: alpha(x) = alpha0 (1 + c1 (x/x_ref) + c2 (x/x_ref)^2 + ...); at most 4; [] = constant")
    stiffness_coefficients: tuple[float, ...] = bounds(
        ge=-10, le=10, default=(),
        doc="[c1, c2, ...]: spring force k(x) x, k(x) = k0 (1 + c1 (x/x_ref) + ...); at most 4; [] = linear")

    def validate(self) -> None:
        for name in ("force_constant_coefficients", "stiffness_coefficients"):
            coef = getattr(self, name)
            if len(coef) > MAX_COEFFICIENTS:
                raise ConfigError(f"at most {MAX_COEFFICIENTS} coefficients (x^1 .. x^4), got {len(coef)}", path=name)
            for s in (-1.0, 1.0):
                if 1.0 + sum(c * s ** (n + 1) for n, c in enumerate(coef)) <= 0.0:
                    raise ConfigError(f"the polynomial is <= 0 at x = {s:+g} x_ref: the stage would be unphysical",
                                      path=name)


    @property
    def is_linear(self) -> bool:
        return not any(self.force_constant_coefficients) and not any(self.stiffness_coefficients)


@dataclass(frozen=True)
class AmplifierConfig:
    """How the current amplifier answers a command, for the estimator's sampled model.

    The estimator integrates the coil equation over each tick from the samples at its two ends
    (the trapezoid rule). Inside a tick the current slews towards the new command at the
    amplifier's bandwidth, and the voltage sampled at each end carries ``L di/dt`` at that
    instant: the trapezoid of those two values is not ``L (i(n) - i(n-1))``. The difference
    looks like an error in L, and it follows the command, so it biases what the estimator
    learns from the back-EMF (docs/estimator.md, "The amplifier inside a tick"). Given the
    response below, the estimator runs a noise-free model of the amplifier on the commands it
    sent and removes that difference. The response is ``i'' + 2 z w0 i' + w0^2 i = w0^2 u`` with
    the command held for each tick, what a PI current loop behind a reconstruction filter is;
    ``vcmd identify electrical`` measures it (``details.current_loop``). Leave ``bandwidth_hz``
    unset for no model (the trapezoid alone).
    """

    bandwidth_hz: float | None = bounds(gt=0, le=1e6, default=None,
                                        doc="natural frequency of the current's response to a command "
                                            "(second order); unset: no model")
    damping_ratio: float = bounds(gt=0, le=20, default=1.0,
                                  doc="its damping; 1 = a reconstruction filter and a loop at one bandwidth")
    supply_v: float | None = bounds(gt=0, le=1000, default=None,
                                    doc="the amplifier's supply: a current that stops following its command "
                                        "with the coil voltage well below it is 'supply lost'")


@dataclass(frozen=True)
class ChannelRef:
    """Which device and which of its channels an axis reads (``sense``) or drives (``drive``)."""

    device: str
    channel: str


@dataclass(frozen=True)
class EstimatorConfig:
    """How x is estimated from v and i. ``kalman`` is the default; ``backemf`` is the paper's eq. 3."""

    kind: Literal["kalman", "backemf"] = "kalman"
    track_resistance: bool = True
    zero_offsets: bool = True
    voltage_noise_v: float | None = bounds(ge=0, le=10, default=None,
                                           doc="1-sigma voltage noise; default: from the sense device")
    current_noise_a: float | None = bounds(ge=0, le=10, default=None,
                                           doc="1-sigma current noise; default: from the sense device")
    voltage_model_error_v: float = bounds(ge=0, le=10, default=0.01,
                                          doc="what the sampled coil model misses between samples, "
                                              "as an equivalent voltage noise")
    disturbance_force_n: float = bounds(ge=0, le=1e4, default=1e-3,
                                        doc="RMS of unmodelled force (ground vibration, cable drag)")
    disturbance_bandwidth_hz: float = bounds(gt=0, le=1e5, default=50.0,
                                             doc="bandwidth of that unmodelled force")
    resistance_drift_ohm_per_sqrt_s: float = bounds(ge=0, le=100, default=0.05,
                                                    doc="random-walk rate of R (coil heating)")
    resistance_averaging_s: float = bounds(gt=0, le=1000, default=1.0,
                                           doc="time over which the R estimate averages innovations")
    resistance_update_s: float = bounds(gt=0, le=10, default=0.01,
                                        doc="the R estimate is updated once per this interval")
    offset_drift_v_per_sqrt_s: float = bounds(ge=0, le=10, default=1e-5,
                                              doc="random-walk rate of the voltage-equivalent offset")
    track_force: bool | None = bounds(
        default=None,
        doc="the force-step detector; default (null): on where it was measured to hold, with the "
            "amplifier's response modelled (axes.<name>.amplifier.bandwidth_hz) or at 10 kHz and up; "
            "below that without the model it takes the sampled model's L di error on brisk scans for "
            "steps (60-570 um off, unseen, at 1-5 kHz)")
    force_step_n: float = bounds(gt=0, le=1e4, default=1.0,
                                 doc="track_force: 1-sigma prior size of an external force step")
    force_step_max_n: float = bounds(gt=0, le=1e4, default=2.0,
                                     doc="track_force: a step measured beyond this, or a total "
                                         "external force it brings beyond it, is a fault, not a force")
    force_step_s: float = bounds(gt=0, le=100, default=0.1,
                                 doc="track_force: how long a detected step is measured before it is folded in")
    force_step_sigma: float = bounds(gt=0, le=1e6, default=20.0,
                                     doc="track_force: CUSUM limit on the innovation that detects a step [sigmas]")
    force_step_drift_sigma: float = bounds(ge=0, le=100, default=0.35,
                                           doc="track_force: the CUSUM's allowance per tick [sigmas]")
    track_stiffness: bool | None = bounds(
        default=None,
        doc="track the stiffness error dk (docs/estimator.md): holds brisk scans on a stage whose "
            "stiffness or payload changed; dk starts only once the innovations show such an error "
            "(stiffness_evidence_sigma2). Default (null): on where the amplifier's response is modelled "
            "(axes.<name>.amplifier.bandwidth_hz); without the model the sampled L di error reads as a "
            "stiffness error (57 um at 2 kHz)")
    stiffness_uncertainty: float = bounds(gt=0, le=0.5, default=0.03,
                                          doc="track_stiffness: 1-sigma relative error of the commissioned k")
    stiffness_bound: float = bounds(gt=0, le=0.5, default=0.1,
                                    doc="track_stiffness: |k - k0| / k0 is held within this")
    payload_bound: float = bounds(
        ge=0, le=1, default=0.15,
        doc="track_stiffness: on a brisk scan dk may also take up a payload added since commissioning, up "
            "to this share of the moving mass: a mass dm reads as a stiffness error of -w^2 dm at the "
            "scan's frequency w, so dk may go below -stiffness_bound k0 by that much")
    stiffness_drift_per_sqrt_s: float = bounds(ge=0, le=1, default=1e-3,
                                               doc="track_stiffness: relative random-walk rate of k; also how "
                                                   "fast dk forgets what it learned while it converged")
    stiffness_averaging_s: float = bounds(gt=0, le=1000, default=1e-4,
                                          doc="track_stiffness: time over which innovations count as one")
    stiffness_evidence_sigma2: float = bounds(
        ge=0, le=1e6, default=50.0,
        doc="track_stiffness: dk starts to learn only once a stiffness error fits the innovations of the "
            "last 0.25 s by this much [sigma^2]; a cable pull reaches 18-40, a stage 4 % off its model "
            "100 within half a second; 0: dk learns from the start")
    stiffness_min_frequency_ratio: float = bounds(
        ge=0, le=100, default=0.2,
        doc="track_stiffness: dk learns only while the scan's frequency (sqrt of mean x'^2 / x^2) is at least "
            "this share of the resonance; below it R's ripple as the coil heats looks like a stiffness error")


@dataclass(frozen=True)
class PidConfig:
    """PID on the estimate, simple-pid style. Gains in SI: kp [A/m], ki [A/(m s)], kd [A s/m]."""

    kp: float = bounds(ge=0, le=1e9, default=0.0)
    ki: float = bounds(ge=0, le=1e12, default=0.0)
    kd: float = bounds(ge=0, le=1e6, default=0.0)
    derivative_filter_hz: float = bounds(gt=0, le=1e5, default=500.0,
                                         doc="first-order low-pass on the derivative term")
    integral_limit_a: float | None = bounds(gt=0, le=1e3, default=None,
                                            doc="clamp of the integral term; default: limits.current_a")
    feedforward: bool = True
    max_runtime_gain_ratio: float = bounds(ge=1, le=100, default=4.0,
                                           doc="run-time gains (vcmctl gains) may be at most this multiple "
                                               "of the gains above, which commissioning set")


#: the widest soft position limits a config may give [m]
MAX_TRAVEL_M = 1.0


@dataclass(frozen=True)
class LimitsConfig:
    """The supervisor's bounds for one axis. Any breach latches a fault."""

    current_a: float = bounds(gt=0, le=1e3, doc="amplifier command clamp")
    position_m: tuple[float, float] = bounds(default=(-0.005, 0.005), doc="soft limits on the estimate")
    following_error_m: float = bounds(gt=0, le=1.0, default=0.0005, doc="max |reference - estimate|")

    def validate(self) -> None:
        low, high = self.position_m
        if not low < high:
            raise ConfigError(f"lower limit {low:g} must be below upper limit {high:g}", path="position_m")
        if not (-MAX_TRAVEL_M <= low and high <= MAX_TRAVEL_M):
            # no flexure stage travels a metre: limits out there are soft limits switched off in effect
            raise ConfigError(f"[{low:g}, {high:g}] m reaches past +-{MAX_TRAVEL_M:g} m, which switches the soft "
                              "limits off in effect", path="position_m")
        if self.following_error_m >= high - low:
            # the estimate leaves the position limits before it could trip: off in effect
            raise ConfigError(f"must be below the width of position_m ({high - low:g} m), or it can never "
                              f"trip (got {self.following_error_m:g})", path="following_error_m")


@dataclass(frozen=True)
class ProtectionConfig:
    """Per-axis protections beyond the limits (docs/faults.md). Every one is on by default.

    The bounds are where a protection still protects: a value past them would switch it off
    in effect, so it is refused, and switching one off takes an explicit ``unsafe_`` key.
    """

    model_check_sigma: float = bounds(ge=2, le=20, default=3.0,
                                      doc="an innovation beyond this many of its design sigmas is a miss")
    model_check_s: float = bounds(gt=0, le=1.0, default=0.03,
                                  doc="time constant of the exponential average of misses")
    model_check_fraction: float = bounds(ge=0.2, le=0.95, default=0.6,
                                         doc="trip when that average exceeds this fraction of ticks")
    model_check_inductance_error: float | None = bounds(
        ge=0, le=1, default=None,
        doc="allowance, as a fraction of the L di term, for what the sampled model misses while the "
            "current slews; default 0.25 at 5 kHz and above (measured 12-16 % at 10 kHz), 0.5 below "
            "(hard starts at 1 and 2 kHz tripped 0.25)")
    rated_current_a: float | None = bounds(gt=0, le=1e3, default=None,
                                           doc="the coil's continuous rating, for I2t; default: limits.current_a")
    thermal_time_constant_s: float = bounds(gt=0, le=3600, default=30.0,
                                            doc="the coil's thermal time constant, for I2t")
    max_velocity_m_per_s: float = bounds(gt=0, le=10, default=0.5, doc="over-speed on |estimated velocity|")
    frozen_reading_s: float = bounds(gt=0, le=1.0, default=0.01,
                                     doc="trip when v and i both repeat exactly for this long (and 20 samples at least)")
    amplifier_check_sigma: float = bounds(ge=3, le=1000, default=10.0,
                                          doc="the amplifier check: the measured current off the amplifier "
                                              "model's by more than this many sigmas of the current sensor ...")
    amplifier_check_fraction: float = bounds(ge=0.005, le=0.5, default=0.05,
                                             doc="... plus this fraction of the modelled current's recent peak ...")
    amplifier_check_s: float = bounds(gt=0, le=0.05, default=0.001,
                                      doc="... on every tick for this long latches 'amplifier saturated', "
                                          "'supply lost' or 'current off its command' (docs/faults.md; needs "
                                          "axes.<name>.amplifier)")
    motion_check_sigma: float = bounds(ge=3, le=1000, default=10.0,
                                       doc="the motion check: the back-EMF showing less than "
                                           "motion_check_fraction of the motion the model predicts, by this "
                                           "many standard errors, latches 'stage not moving' ...")
    motion_check_fraction: float = bounds(ge=0.1, le=0.9, default=0.5,
                                          doc="... (a healthy stage shows 1, a stuck one 0) ...")
    motion_check_s: float = bounds(ge=0.05, le=10.0, default=0.5,
                                   doc="... over a window of this length, exponentially forgotten (kalman only), ...")
    motion_check_velocity_m_per_s: float = bounds(ge=1e-6, le=0.1, default=5e-5,
                                                  doc="... while the estimate moves faster than this (RMS over "
                                                      "the window); slower, there is no motion to miss")
    unsafe_disable_model_check: bool = False
    unsafe_disable_motion_check: bool = False
    unsafe_disable_amplifier_check: bool = False
    unsafe_disable_i2t: bool = False
    unsafe_disable_overspeed: bool = False
    unsafe_disable_frozen_check: bool = False

    def inductance_error(self, rate_hz: float) -> float:
        """``model_check_inductance_error``, or its default for this loop rate."""
        if self.model_check_inductance_error is not None:
            return self.model_check_inductance_error
        return 0.25 if rate_hz >= 5000.0 else 0.5


@dataclass(frozen=True)
class AxisConfig:
    coil: CoilConfig
    stage: StageConfig
    sense: ChannelRef
    drive: ChannelRef
    limits: LimitsConfig
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    pid: PidConfig = field(default_factory=PidConfig)
    protection: ProtectionConfig = field(default_factory=ProtectionConfig)
    amplifier: AmplifierConfig = field(default_factory=AmplifierConfig)
    nonlinear: NonlinearConfig = field(default_factory=NonlinearConfig)

    def validate(self) -> None:
        rated = self.protection.rated_current_a
        if rated is not None and rated > 2.0 * self.limits.current_a:
            raise ConfigError(f"{rated:g} A is over twice limits.current_a, so I2t could never trip; "
                              "to switch it off say unsafe_disable_i2t: true", path="protection.rated_current_a")


@dataclass(frozen=True)
class RealtimeConfig:
    """Scheduling asked for in real-time mode; what could not be had is reported, not fatal."""

    priority: int = bounds(ge=0, le=99, default=80, doc="SCHED_FIFO priority; 0 = do not ask")
    lock_memory: bool = True
    timer_slack_ns: int = bounds(ge=1, le=10_000_000, default=1)
    cpus: tuple[int, ...] = bounds(ge=0, le=4095, default=(),
                                   doc="CPUs the loop thread may run on, e.g. [3] for one kept free of "
                                       "other work (isolcpus); empty: any. The telemetry writer keeps off them")
    spin_s: float = bounds(ge=0, le=0.01, default=0.00005,
                           doc="busy-wait before a deadline; keep it well under a period (a SCHED_FIFO "
                               "thread that always spins is throttled by the kernel)")


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = bounds(ge=1, le=100_000, default=10_000.0)
    clock: Literal["auto", "virtual", "real"] = "auto"
    settle_s: float = bounds(ge=0, le=60, default=0.05,
                             doc="time held disabled at start, for offset zeroing, before a job enables")
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    max_consecutive_overruns: int = bounds(ge=1, le=1_000_000, default=200,
                                           doc="this many ticks in a row over a period late is a fault "
                                               "(200: 20 ms at 10 kHz; a board's frames arrive in bursts "
                                               "after a link hiccup)")
    unsafe_skip_rate_check: bool = bounds(default=False,
                                          doc="run in real time even when this machine's measured tick "
                                              "does not fit the period (vcmd.preflight)")


@dataclass(frozen=True)
class TelemetryConfig:
    ring_s: float = bounds(gt=0, le=60, default=2.0, doc="telemetry ring length in seconds of ticks")


@dataclass(frozen=True)
class DaemonConfig:
    """``vcmd serve``: where its control socket and recordings live, and its run-time limits."""

    socket_path: str = "/run/vcmd/vcmd.sock"
    socket_mode: int = bounds(ge=0, le=0o777, default=0o660,
                              doc="file mode of the socket (YAML 0660 is octal); who may command the stage")
    unsafe_world_writable_socket: bool = bounds(
        default=False, doc="accept a socket_mode that lets every local user connect (the o+w bit, e.g. 0666, "
                           "0777): anyone logged in could then move the stage and switch protections")
    socket_group: str | None = None
    recordings_dir: str = "/var/lib/vcmd"
    max_clients: int = bounds(ge=1, le=1024, default=16)
    max_request_bytes: int = bounds(ge=256, le=16_777_216, default=65536)
    client_idle_s: float = bounds(ge=0.2, le=3600, default=5.0,
                                  doc="a client that sends no complete request for this long is closed "
                                      "(unless it is watching or waiting on a reply): idle clients "
                                      "must not hold the slots an operator's disable needs")
    watch_max_rate_hz: float = bounds(gt=0, le=10_000, default=1000.0, doc="fastest telemetry stream")
    move_velocity_m_per_s: float = bounds(gt=0, le=10, default=0.005, doc="default move speed")
    move_acceleration_m_per_s2: float = bounds(gt=0, le=1000, default=0.05, doc="default move acceleration")
    shutdown_ramp_s: float = bounds(gt=0, le=1.5, default=0.3,
                                    doc="on SIGTERM: reference to rest, then current to zero, within this")

    def validate(self) -> None:
        # connecting to a Unix socket needs write permission on it, so o+w is "any local user"
        if self.socket_mode & 0o002 and not self.unsafe_world_writable_socket:
            raise ConfigError(f"{self.socket_mode:04o} lets every local user command the stage (o+w); use "
                              "0660 with socket_group, or say unsafe_world_writable_socket: true",
                              path="socket_mode")


@dataclass(frozen=True)
class DeviceConfig:
    """A device: one driver instance. ``options`` is the driver's own option dataclass."""

    driver: str
    options: Any
    driver_class: Any = field(compare=False, repr=False)


@dataclass(frozen=True)
class Config:
    loop: LoopConfig
    devices: Mapping[str, DeviceConfig]
    axes: Mapping[str, AxisConfig]
    telemetry: TelemetryConfig
    scan: str | None = None
    source: str | None = None
    daemon: DaemonConfig = field(default_factory=DaemonConfig)

    @property
    def dt(self) -> float:
        return 1.0 / self.loop.rate_hz

    def virtual_time(self) -> bool:
        """``auto`` means virtual time when every device is a simulator."""
        if self.loop.clock != "auto":
            return self.loop.clock == "virtual"
        return all(getattr(d.driver_class, "simulated", False) for d in self.devices.values())


@dataclass(frozen=True)
class _TopLevel:
    loop: LoopConfig = field(default_factory=LoopConfig)
    devices: Mapping[str, Any] = field(default_factory=dict)
    axes: Mapping[str, Any] = field(default_factory=dict)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    scan: str | None = None
    daemon: DaemonConfig = field(default_factory=DaemonConfig)


def load(path: str | Path) -> Config:
    """Load and validate a config file. Raises :class:`ConfigError` with file, line and key.

    Only a regular file of at most :data:`~vcmd.schema.MAX_CONFIG_BYTES` is read: ``/dev/zero``
    would be read until memory runs out, and a FIFO would block the open (and so ``vcmd
    serve``) until something writes to it. The file is opened non-blocking and checked with
    ``fstat`` on that same descriptor, so nothing can be swapped in between a check and the read.
    """
    path = str(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise ConfigError(f"no such file ({_examples_hint(path)})", file=path) from None
    except OSError as err:
        raise ConfigError(f"cannot read: {err.strerror}", file=path) from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
                    else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
                    else "a socket" if stat.S_ISSOCK(mode) else "a special file")
            raise ConfigError(f"is {kind}, not a regular file: a config is a YAML text file", file=path)
        with os.fdopen(fd, "rb", closefd=False) as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as err:
        raise ConfigError(f"cannot read: {err.strerror}", file=path) from None
    finally:
        os.close(fd)
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"larger than {MAX_CONFIG_BYTES / 2**20:g} MiB: not a vcmd config (a real one is a "
                          "few kB)", file=path)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError("not a UTF-8 text file", file=path) from None
    return loads(text, file=path)


def _examples_hint(path: str) -> str:
    """Where to get a config: after ``pip install vcmd`` there is no checkout, so the README's
    ``config/sim-xy.yaml`` is not there, but the same files ship inside the package. Names the
    example the missing file is named after, if there is one."""
    from . import examples

    name = examples.name_of(Path(path).name) or "sim-xy"
    return (f"the example configs ship with vcmd: `vcmd example` lists them, "
            f"`vcmd example {name} > {name}.yaml` writes one")


def estimator_keys(text: str) -> dict:
    """Estimator keys written on a command line, YAML flow style without the braces
    (``'disturbance_force_n: 0.01, track_stiffness: true'``): the mapping, or a ConfigError. Only
    the form is checked here; the keys and their values are checked by the config they go into.
    For the benchmark scripts that run an estimator variant (benchmarks/)."""
    try:
        data, _ = load_yaml("{" + text + "}")
    except ConfigError:
        data = None
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise ConfigError(f"{text!r}: estimator keys in YAML flow style without the braces, "
                          "e.g. 'disturbance_force_n: 0.01, resistance_averaging_s: 0.1'")
    return data


def loads(text: str, file: str | None = None) -> Config:
    """Validate config text (the string form of :func:`load`)."""
    data, lines = load_yaml(text, file)
    if data is None:
        raise ConfigError("the file is empty; it needs at least 'devices' and 'axes'", file=file, line=1)
    top = build(_TopLevel, data, lines)
    return _resolve(top, data, lines, file)


def _resolve(top: _TopLevel, data: dict, lines: LineMap, file: str | None) -> Config:
    from vcmd.hal.registry import resolve_driver  # late: the registry imports drivers lazily

    if not top.devices:
        raise lines.error(("devices",), "at least one device is needed (for example: plant: {driver: sim})")
    if not top.axes:
        raise lines.error(("axes",), "at least one axis is needed")
    devices = {}
    for name, raw in top.devices.items():
        where = ("devices", name)
        if not isinstance(raw, dict):
            raise lines.error(where, "must be a mapping with at least 'driver'")
        if "driver" not in raw:
            raise lines.error(where + ("driver",), "missing required key (a driver name such as 'sim')")
        driver_name = raw["driver"]
        if not isinstance(driver_name, str):
            raise lines.error(where + ("driver",), f"must be a driver name, got {driver_name!r}")
        try:
            cls = resolve_driver(driver_name)
        except ConfigError as err:
            raise lines.error(where + ("driver",), err.message) from None
        options_data = {k: v for k, v in raw.items() if k != "driver"}
        options = build(cls.Options, options_data, lines, where)
        devices[name] = DeviceConfig(driver=driver_name, options=options, driver_class=cls)
    axes = {}
    for name, raw in top.axes.items():
        axis = build(AxisConfig, raw, lines, ("axes", name))
        for role in ("sense", "drive"):
            ref: ChannelRef = getattr(axis, role)
            where = ("axes", name, role)
            if ref.device not in devices:
                known = ", ".join(devices)
                raise lines.error(where + ("device",), f"no device {ref.device!r}; devices: {known}")
            dev = devices[ref.device]
            channels = dev.driver_class.channels(dev.options)
            if channels is not None and ref.channel not in channels:
                raise lines.error(where + ("channel",),
                                  f"device {ref.device!r} has no channel {ref.channel!r}; "
                                  f"channels: {', '.join(channels)}")
        axes[name] = axis
    used = {}
    for name, axis in axes.items():
        key = (axis.drive.device, axis.drive.channel)
        if key in used:
            raise lines.error(("axes", name, "drive", "channel"),
                              f"channel already driven by axis {used[key]!r}")
        used[key] = name
    if top.scan is not None:
        from .trajectory import parse_scan  # validate the default scan now, not mid-run

        try:
            parse_scan(top.scan, list(axes))
        except ConfigError as err:
            raise lines.error(("scan",), err.message) from None
    return Config(loop=top.loop, devices=types.MappingProxyType(devices),
                  axes=types.MappingProxyType(axes), telemetry=top.telemetry,
                  scan=top.scan, source=file, daemon=top.daemon)


def to_plain(obj: Any) -> Any:
    """The resolved config as plain data (what ``vcmd check`` prints)."""
    if isinstance(obj, Config):
        return {
            "loop": to_plain(obj.loop),
            "devices": {n: {"driver": d.driver, **to_plain(d.options)} for n, d in obj.devices.items()},
            "axes": {n: to_plain(a) for n, a in obj.axes.items()},
            "telemetry": to_plain(obj.telemetry),
            "daemon": to_plain(obj.daemon),
            **({"scan": obj.scan} if obj.scan else {}),
        }
    if is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in fields(obj) if not f.name.startswith("_")
                and f.repr}
    if isinstance(obj, Mapping):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return [to_plain(v) for v in obj]
    return obj


__all__ = ["AxisConfig", "ChannelRef", "CoilConfig", "Config", "ConfigError", "DaemonConfig", "DeviceConfig",
           "EstimatorConfig", "LimitsConfig", "LoopConfig", "PidConfig", "ProtectionConfig", "StageConfig", "load",
           "loads", "to_plain", "dotted"]
