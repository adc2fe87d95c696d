"""``sim``: the built-in plant, behind converters as a real board would have them.

Each channel is an :class:`~vcmd.hal.plant.AxisPlant` (stage, coil and a
linear current amplifier). The driver adds what a bench adds: ADC range,
resolution, noise and offsets on the voltage and current readings, a
ground-vibration force, XY cross-coupling of the flexure and coil heating.
It also returns the true position, as the paper's optical encoder did, so
every run can be scored.

Timing: ``read()`` at tick n advances the plant from t(n-1) to t(n) with the
command written at tick n-1 held, then samples. The first ``read()`` samples
the initial state at t = 0.

Everything random comes from one seeded generator, so a run is repeatable to
the bit.

Fault injection (``faults:`` in the options, or :meth:`SimDriver.inject` from
a test): each fault starts at ``at_s`` on one channel and lasts ``duration_s``
(default: to the end). The kinds are what a bench does when it breaks, so the
controller's protections can be seen to catch every one (docs/faults.md):

=====================  ==========================================================
``stuck``              a hard stop: the stage stays where it is, whatever the force
``open_coil``          no current can flow; the amplifier rails trying
``shorted_coil``       the coil's terminals shorted: current flows, no force, ~0 V
``current_sign_flip``  the current sensor wired backwards
``offset_step``        the converters' offsets jump by ``offset_v`` / ``offset_a``
``nan_reading``        the voltage reads NaN
``out_of_range``       the current reads at full scale (a clipped converter)
``daq_timeout``        ``read()`` raises :class:`~vcmd.errors.DaqTimeout`
``frozen``             the same sample returned again and again (a hung ADC)
``supply_collapse``    the amplifier supply drops to ``supply_v``: it saturates. Under
                       ``amplifier.undervoltage_fraction`` of its supply the amplifier
                       reports it, as a drive does: ``read()`` raises
                       :class:`~vcmd.errors.SupplyLost` once, at the drop
``disturbance``        a sudden external force ``force_n``
``stall``              ``read()`` sleeps ``stall_s`` once (real time only: in
                       virtual time a stall costs nothing and is not a fault)
=====================  ==========================================================

Faults cost the healthy per-tick path one integer comparison.

A bench's imperfections (issue 14), for the true plant only, each off by default. The
physics, and why the RK4 path is accurate enough, are in :mod:`vcmd.hal.plant` ("The
nonlinear path"): a channel with alpha(x), k(x), the magnet's coefficient, an eddy branch, a
parasitic mode or a payload runs that path from its first tick, every other channel the exact
linear step, unchanged to the bit::

    devices:
      plant:
        driver: sim
        heating:                       # the magnet: needs the coil heating on
          thermal_resistance_k_per_w: 20.0
          magnet_temperature_coefficient_per_k: -0.001    # NdFeB: alpha falls 0.1 %/K
          magnet_time_constant_s: 600.0                   # its own node, behind the coil's
          magnet_coupling: 0.5                            # steady rise: half the coil's
        channels:
          x:
            nonlinear:                 # alpha(x), k(x): polynomials in x / reference_excursion_m
              reference_excursion_m: 0.001
              force_constant_coefficients: [0.0, -0.03]   # alpha 3 % down at +-1 mm
              stiffness_coefficients: [0.0, 0.05]         # spring force k(x) x, 5 % stiffer there
            eddy: {inductance_h: 0.002, resistance_ohm: 12.0}   # L2 || R2 in series with R, L
            parasitic: {mass_kg: 0.3, frequency_hz: 400.0, damping_ratio: 0.02}
        payload:                       # mass added to the stage (negative: removed)
          - {channel: x, at_s: 5.0, mass_kg: 0.6}
        disturbances:                  # external forces on the stage, evaluated in the kernel
          - {kind: step, channel: x, at_s: 2.0, duration_s: 3.0, force_n: 0.2}
          - {kind: ramp, channel: y, at_s: 1.0, duration_s: 4.0, rise_s: 0.5, force_n: 0.1}
          - {kind: noise, channel: x, at_s: 0.0, force_rms_n: 0.005, bandwidth_hz: 50.0}

* ``force_constant_coefficients`` ``[c1, ..., c4]``: ``alpha(x) = alpha0 (1 + c1 s + c2 s^2 +
  ...)``, ``s = x / reference_excursion_m``, so each ``c`` is the relative change at that
  excursion; ``stiffness_coefficients`` likewise for ``k(x)``, the spring force being
  ``k(x) x``. Each polynomial must stay > 0 at ``+-reference_excursion_m``.
* ``parasitic``: the coil body, ``mass_kg`` of the stage's mass, on a stiff spring to the
  rest of the stage; the two masses ring against each other at ``frequency_hz``. The coil
  force and the back-EMF are the body's, the flexure, the disturbances and the encoder's
  position the stage's.
* ``payload``: at most 4 per channel, ``at_s`` rounded to ticks; the stage's mass must stay
  > 0.
* ``disturbances``: at most 8 per channel. The force over the step from tick n to n + 1 is
  the one at tick n (``at_s`` and ``duration_s`` rounded to ticks), held over it as every
  force here is; they need no RK4 path. A ``step`` holds ``force_n`` from ``at_s`` for
  ``duration_s``; a ``ramp`` rises from 0 to ``force_n`` over ``rise_s`` from ``at_s`` and,
  at ``at_s + duration_s``, falls back over ``rise_s`` (a trapezoid); ``noise`` is white noise
  through two first-order low-passes at ``bandwidth_hz``, scaled to ``force_rms_n``, one draw
  of the seeded stream per tick while it lasts (so the converters' noise after its start
  differs from a run without it). ``duration_s`` defaults to the end of the run.
  The fault kind ``disturbance`` and ``vibration`` are unchanged.

The RK4 path costs about four times the linear one per channel-tick
(``benchmarks/bench_sim_plant.py``; benchmarks/README.md, issue 14); disturbances cost a few
comparisons per tick. Both stay inside the kernel's blocks of virtual-time ticks.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Literal, Mapping, Sequence

import numpy as np

from vcmd.errors import ConfigError, DaqTimeout, SupplyLost
from vcmd.schema import bounds

from vcmd.kernel import layout as L
from vcmd.kernel.compile import direct
from vcmd.kernel.plant import NO_NOISE, NOISE_AHEAD, READ, sim_read, sim_read_into, sim_sample, sim_step

from .base import Driver, SenseSpec
from .plant import AxisPlant
# the true plant's description, shared with the emulated CAN drives (hal/plant_config.py)
from .plant_config import (MAX_DISTURBANCES, MAX_PAYLOAD, PRESETS, AmplifierOptions, CoilOverride,  # noqa: F401
                           DisturbanceOptions, HeatingOptions, PayloadOptions, PlantParams, SimChannelOptions,
                           StageOverride, _apply, check_masses, plant_params)


@dataclass(frozen=True)
class AdcOptions:
    bits: int = bounds(ge=0, le=32, default=16, doc="0 = ideal, unquantised converters")
    voltage_range_v: float = bounds(gt=0, le=1e4, default=25.0, doc="full scale is +-range; keep it above the supply")
    current_range_a: float = bounds(gt=0, le=1e3, default=2.5)
    voltage_noise_v: float = bounds(ge=0, le=10, default=0.0006, doc="1-sigma, about 1 LSB at 16 bits")
    current_noise_a: float = bounds(ge=0, le=10, default=0.000076)
    voltage_offset_v: float = bounds(ge=-10, le=10, default=0.0)
    current_offset_a: float = bounds(ge=-10, le=10, default=0.0)


@dataclass(frozen=True)
class VibrationOptions:
    force_rms_n: float = bounds(ge=0, le=1e3, default=0.0, doc="ground-vibration force on each axis")
    bandwidth_hz: float = bounds(gt=0, le=1e5, default=20.0)


#: the noise buffer, in blocks of vcmd.kernel.layout.NOISE_BLOCK draws
NOISE_BLOCKS = 16
#: draws added at a time while ticking one by one: a top-up every ~170 ticks of two channels.
#: Each call costs tens of microseconds in a real-time loop whose caches go cold while it
#: sleeps, nearly all of it fixed: 128 at a time made ten times the overruns at 10 kHz
NOISE_TOP_UP = 1024

FAULT_KINDS = ("stuck", "open_coil", "shorted_coil", "current_sign_flip", "offset_step", "nan_reading",
               "out_of_range", "daq_timeout", "frozen", "supply_collapse", "disturbance", "stall")


@dataclass(frozen=True)
class FaultOptions:
    """One injected fault: what, on which channel, from when, for how long."""

    kind: Literal["stuck", "open_coil", "shorted_coil", "current_sign_flip", "offset_step", "nan_reading",
                  "out_of_range", "daq_timeout", "frozen", "supply_collapse", "disturbance", "stall"]
    channel: str
    at_s: float = bounds(ge=0, le=1e6, doc="when the fault starts, from the first read()")
    duration_s: float | None = bounds(gt=0, le=1e6, default=None, doc="default: to the end of the run")
    offset_v: float = bounds(ge=-100, le=100, default=0.5, doc="offset_step: voltage offset added")
    offset_a: float = bounds(ge=-100, le=100, default=0.0, doc="offset_step: current offset added")
    force_n: float = bounds(ge=-1e4, le=1e4, default=20.0, doc="disturbance: the external force")
    supply_v: float = bounds(gt=0, le=1000, default=0.5, doc="supply_collapse: what is left of the supply")
    stall_s: float = bounds(gt=0, le=60, default=0.01, doc="stall: how long read() sleeps, once")


class _Active:
    """A fault at run time: its window in ticks and the plant state it needs."""

    __slots__ = ("f", "k", "start", "end", "on", "held", "saved", "report")

    def __init__(self, f: FaultOptions, k: int, dt: float):
        self.f, self.k = f, k
        self.start = int(round(f.at_s / dt))
        self.end = self.start + int(round(f.duration_s / dt)) if f.duration_s is not None else None
        self.on = False
        self.held = None       # stuck: the position held; frozen: the sample repeated
        self.saved = None      # what the fault replaced, put back when it ends
        self.report = None     # supply_collapse: what the amplifier's monitor says, once


class SimDriver(Driver):
    name = "sim"
    simulated = True
    samples_when_read = False          # the plant advances exactly dt per read(), in any clock
    #: read() raises SupplyLost at a supply drop (the driver's part); an emulator that reports
    #: the drop its own way (a board's flag, a drive's EMCY) sets this False and asks supply_low()
    reports_undervoltage = True

    @dataclass(frozen=True)
    class Options:
        stage: Literal["biflex-xy", "dpf"] | None = None
        seed: int = bounds(ge=0, le=2**63 - 1, default=1)
        amplifier: AmplifierOptions = field(default_factory=AmplifierOptions)
        adc: AdcOptions = field(default_factory=AdcOptions)
        heating: HeatingOptions = field(default_factory=HeatingOptions)
        vibration: VibrationOptions = field(default_factory=VibrationOptions)
        xy_coupling_n_per_m: float = bounds(ge=-1e9, le=1e9, default=0.0,
                                            doc="stiffness coupling channel x and channel y")
        channels: Mapping[str, SimChannelOptions] = field(default_factory=dict)
        #: injected faults (tests, docs/faults.md); never on a bench, the sim only
        faults: tuple[FaultOptions, ...] = ()
        #: external forces (steps, ramps, band-limited noise), evaluated in the kernel
        disturbances: tuple[DisturbanceOptions, ...] = ()
        #: payload mass changes
        payload: tuple[PayloadOptions, ...] = ()

        def validate(self) -> None:
            preset = PRESETS.get(self.stage, {}) if self.stage else {}
            if not preset and not self.channels:
                raise ConfigError("give a 'stage' preset (biflex-xy, dpf) or 'channels' with the true plant")
            names = list(preset) + [n for n in self.channels if n not in preset]
            for key in ("faults", "disturbances", "payload"):
                for n, f in enumerate(getattr(self, key)):
                    if f.channel not in names:
                        raise ConfigError(f"no channel {f.channel!r}; channels: {', '.join(names)}",
                                          path=f"{key}.{n}.channel")
            for key, most in (("disturbances", MAX_DISTURBANCES), ("payload", MAX_PAYLOAD)):
                for name in names:
                    count = sum(1 for f in getattr(self, key) if f.channel == name)
                    if count > most:
                        raise ConfigError(f"at most {most} on channel {name!r}, got {count}", path=key)
            for name, ch in self.channels.items():
                coil, stage = preset.get(name, (None, None))
                for part, base, over in (("coil", coil, ch.coil), ("stage", stage, ch.stage)):
                    try:
                        _apply(base, over)
                    except ConfigError as err:
                        raise ConfigError(err.message, path=f"channels.{name}.{part}") from None
            for name in names:
                try:
                    check_masses(type(self)._plant_params(self, name))
                except ConfigError as err:
                    where = "payload" if any(p.channel == name for p in self.payload) else f"channels.{name}.parasitic"
                    raise ConfigError(err.message, path=where) from None

        def _plant_params(self, channel: str) -> PlantParams:
            return plant_params(self.stage, self.amplifier, self.heating, self.channels, channel, self.payload)

    @classmethod
    def channels(cls, options: "SimDriver.Options") -> Sequence[str]:
        names = list(PRESETS.get(options.stage, {})) if options.stage else []
        names += [n for n in options.channels if n not in names]
        return names

    @classmethod
    def plant_params(cls, options: "SimDriver.Options", channel: str) -> PlantParams:
        """The true plant of ``channel`` (also used by the board and drive emulators)."""
        return options._plant_params(channel)

    def __init__(self, options: "SimDriver.Options", channels: Sequence[str], *, dt: float):
        super().__init__(options, channels, dt=dt)
        n = len(self.bound)
        #: the simulator's workspace (vcmd.kernel.layout SIM_*, PL_*): what the compiled read steps
        self.workspace = sw = np.zeros(L.sim_size(n))
        self.plants = [AxisPlant(self.plant_params(options, ch), dt) for ch in self.bound]
        for k, plant in enumerate(self.plants):
            plant.bind(sw, L.sim_plant_at(n, k))
        words = slice(L.SIM_HEADER, L.SIM_HEADER + L.SIM_CHANNEL_WORDS * n)
        #: per-channel views into the workspace: the commands held, and extra force [N] that tests
        #: and fault injection set
        self._commands = sw[words][L.SIM_CMD::L.SIM_CHANNEL_WORDS]
        self.external_force = sw[words][L.SIM_FORCE::L.SIM_CHANNEL_WORDS]
        self.sample = sw[L.sim_sample_at(n):L.sim_sample_at(n) + 3 * n]
        sw[L.SIM_N] = n
        adc = options.adc
        self._lsb_v = 2.0 * adc.voltage_range_v / 2 ** adc.bits if adc.bits else 0.0
        self._lsb_i = 2.0 * adc.current_range_a / 2 ** adc.bits if adc.bits else 0.0
        sw[L.SIM_LSB_V], sw[L.SIM_LSB_I] = self._lsb_v, self._lsb_i
        sw[L.SIM_NOISE_V], sw[L.SIM_NOISE_I] = adc.voltage_noise_v, adc.current_noise_a
        sw[L.SIM_OFFSET_V], sw[L.SIM_OFFSET_I] = adc.voltage_offset_v, adc.current_offset_a
        self._range_v, self._range_i = adc.voltage_range_v, adc.current_range_a
        sw[L.SIM_RANGE_V], sw[L.SIM_RANGE_I] = adc.voltage_range_v, adc.current_range_a
        # every random number comes from one seeded generator, as one stream (drawn a little at
        # a time in real time, a whole buffer at a time in virtual time: the same numbers)
        self._rng = np.random.default_rng(options.seed)
        self._noise = np.empty(NOISE_BLOCKS * L.NOISE_BLOCK)
        vib = options.vibration
        sw[L.SIM_VIB_A] = vib_a = math.exp(-2.0 * math.pi * vib.bandwidth_hz * dt)
        sw[L.SIM_VIB_B] = vib.force_rms_n * math.sqrt(1.0 - vib_a ** 2)
        sw[L.SIM_PAIR_X] = sw[L.SIM_PAIR_Y] = -1
        if options.xy_coupling_n_per_m and "x" in self.bound and "y" in self.bound:
            sw[L.SIM_PAIR_X], sw[L.SIM_PAIR_Y] = self.bound.index("x"), self.bound.index("y")
            sw[L.SIM_COUPLING] = options.xy_coupling_n_per_m
        self._set_disturbances(options.disturbances)
        self._heats = any(p.p.thermal_resistance_k_per_w > 0.0 for p in self.plants)
        self._enabled = False
        self._read_for, self._read = None, sim_read_into
        #: read() and the plant step are this class's own: read_into may take one compiled call
        self._plain_read = type(self).read is SimDriver.read and type(self)._step_plants is SimDriver._step_plants
        self._faults: list[_Active] = []
        self._next_fault = None        # the tick at which a fault starts or ends next (None: never)
        for f in options.faults:
            if f.channel in self.bound:
                self.inject(f)

    def _set_disturbances(self, disturbances: Sequence[DisturbanceOptions]) -> None:
        """Each bound channel's disturbances into its plant block (``PL_DIST``), in ticks: the
        kernel evaluates them (:func:`vcmd.kernel.plant.disturbance_force`)."""
        sw, dt, n = self.workspace, self.dt, len(self.bound)
        kinds = {"step": L.DIST_STEP, "ramp": L.DIST_RAMP, "noise": L.DIST_NOISE}
        for d in disturbances:
            if d.channel not in self.bound:
                continue
            p = L.sim_plant_at(n, self.bound.index(d.channel))
            j = int(sw[p + L.PL_DIST_N])
            if j >= L.PL_DIST_ROOM:
                raise ValueError(f"at most {L.PL_DIST_ROOM} disturbances on channel {d.channel!r}")
            at = p + L.PL_DIST + L.DIST_WORDS * j
            start = round(d.at_s / dt)
            end = start + round(d.duration_s / dt) if d.duration_s is not None else math.inf
            a = math.exp(-2.0 * math.pi * d.bandwidth_hz * dt)
            # white noise through 1 / (1 - a z^-1) twice, (1 - a) sqrt(1 - a^2) in front, has
            # variance (1 + a^2) / (1 + a)^2: b sets the rms
            b = d.force_rms_n * math.sqrt(1.0 - a * a) * (1.0 + a) / math.sqrt(1.0 + a * a)
            sw[at:at + L.DIST_WORDS] = (kinds[d.kind], start, end, d.force_n, dt / d.rise_s, a, b, 0.0, 0.0)
            sw[p + L.PL_DIST_N] = j + 1
            sw[L.SIM_DISTURBED] = 1.0

    @property
    def applied_force(self) -> list[float]:
        """The external force [N] each channel's last step was given: faults', vibration,
        disturbances and the XY coupling together."""
        n = len(self.bound)
        return self.workspace[L.SIM_HEADER + L.SIM_SCRATCH:L.SIM_HEADER + L.SIM_CHANNEL_WORDS * n:
                              L.SIM_CHANNEL_WORDS].tolist()

    @property
    def commands(self) -> list[float]:
        """The current commands held per channel [A] (a copy; write() sets them)."""
        return self._commands.tolist()

    @property
    def ticks(self) -> int:
        """Samples taken so far (the first read() samples the initial state)."""
        return int(self.workspace[L.SIM_TICKS])

    @property
    def enabled(self) -> bool:
        return self._enabled

    @enabled.setter
    def enabled(self, on: bool) -> None:
        self._enabled = bool(on)
        self.workspace[L.SIM_ENABLED] = 1.0 if on else 0.0

    @property
    def _noise_at(self) -> int:
        return int(self.workspace[L.SIM_AT])

    @property
    def runs_in_blocks(self) -> bool:
        """Whether a block of ticks may run inside one kernel call (vcmd.kernel.block): the
        plain simulator, with no fault injected (faults switch and act in Python)."""
        return type(self) is SimDriver and not self._faults and "read" not in self.__dict__

    def ensure_noise(self, whole_buffer: bool = False) -> None:
        """Have the next tick's draws in the buffer (``whole_buffer``: as many as it holds, for a
        block of ticks). Drawn :data:`NOISE_TOP_UP` at a time, so a real-time tick never waits
        for thousands of draws."""
        sw, noise, B = self.workspace, self._noise, L.NOISE_BLOCK
        at, filled = int(sw[L.SIM_AT]), int(sw[L.SIM_FILLED])
        if not whole_buffer and filled - at >= NOISE_AHEAD + NOISE_TOP_UP:
            return
        if at >= B and filled + (len(noise) if whole_buffer else NOISE_TOP_UP) > len(noise):
            drop = (at // B) * B                       # whole blocks behind the next draw
            noise[:filled - drop] = noise[drop:filled]
            at, filled = at - drop, filled - drop
            sw[L.SIM_AT] = at
        end = len(noise) if whole_buffer else min(len(noise), max(filled + NOISE_TOP_UP, at + NOISE_AHEAD))
        if end > filled:
            self._rng.standard_normal(out=noise[filled:end])
            sw[L.SIM_FILLED] = end

    def after_block(self) -> None:
        """What a block of compiled ticks leaves for Python: a plant to rediscretise."""
        if self._heats:
            for plant in self.plants:
                plant.rediscretise_if_needed()

    # -- fault injection -----------------------------------------------------------------------
    def inject(self, kind: str | FaultOptions, channel: str | None = None, at_s: float = 0.0,
               **params: float) -> FaultOptions:
        """Inject a fault (a test's way in; the config's ``faults:`` list comes here too).

        ``inject("open_coil", "x", at_s=1.0)``; ``at_s`` counts from the first read().
        """
        f = kind if isinstance(kind, FaultOptions) else FaultOptions(kind=kind, channel=channel, at_s=at_s,
                                                                     **params)
        if f.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {f.kind!r}; kinds: {', '.join(FAULT_KINDS)}")
        if f.channel not in self.bound:
            raise ValueError(f"channel {f.channel!r} is not bound; bound: {', '.join(self.bound)}")
        self._faults.append(_Active(f, self.bound.index(f.channel), self.dt))
        self._schedule()
        return f

    def _schedule(self) -> None:
        n = self.ticks
        edges = [max(a.start, n) for a in self._faults if not a.on and (a.end is None or a.end > n)] + \
                [a.end for a in self._faults if a.on and a.end is not None]
        self._next_fault = min(edges) if edges else None

    def _switch_faults(self) -> None:
        """Start and end faults at this tick (off the healthy path: only on a fault edge)."""
        n = self.ticks
        for a in self._faults:
            if not a.on and a.start <= n and (a.end is None or n < a.end):
                a.on = True
                self._begin(a)
            elif a.on and a.end is not None and n >= a.end:
                a.on = False
                self._finish(a)
        self._schedule()

    def _begin(self, a: _Active) -> None:
        plant, f = self.plants[a.k], a.f
        if f.kind == "stuck":
            a.held = plant.s[0]
        elif f.kind == "supply_collapse":
            a.saved = plant.p
            plant.p = dataclasses.replace(plant.p, supply_v=f.supply_v)
            if self.reports_undervoltage and self.supply_low(a.k):
                amp = self.options.amplifier
                a.report = (f"sim: channel {f.channel!r}: amplifier undervoltage, supply {f.supply_v:g} V "
                            f"of {amp.supply_v:g} V (its limit {amp.undervoltage_fraction * amp.supply_v:g} V)")
        elif f.kind == "disturbance":
            self.external_force[a.k] += f.force_n
        elif f.kind == "shorted_coil":
            a.saved = self.external_force[a.k]
        elif f.kind == "frozen":
            a.held = None               # taken from the first sample of the fault
        elif f.kind == "stall":
            time.sleep(f.stall_s)       # once, inside read(): the loop misses its deadline

    def _finish(self, a: _Active) -> None:
        if a.f.kind == "supply_collapse" and a.saved is not None:
            self.plants[a.k].p = a.saved
        elif a.f.kind == "disturbance":
            self.external_force[a.k] -= a.f.force_n
        elif a.f.kind == "shorted_coil":
            self.external_force[a.k] = a.saved

    def _during_step(self) -> None:
        """Faults that change the physics, applied after each plant step."""
        for a in self._faults:
            if not a.on:
                continue
            plant, kind = self.plants[a.k], a.f.kind
            s = plant.s
            if kind == "stuck":
                s[0], s[1] = a.held, 0.0
            elif kind == "open_coil":
                s[2] = 0.0                                   # no current; the PI winds up to the rail
                v = plant.kp * (s[4] - s[2]) + plant.ki * s[3]
                vs = plant.p.supply_v
                plant.v = vs if v > vs else (-vs if v < -vs else v)
            elif kind == "shorted_coil":
                # the amplifier's current flows through the short: no force on the stage (undo
                # what the step applied), and the sense wires see only the short's drop
                alpha = plant.p.force_constant_n_per_a
                self.external_force[a.k] = -alpha * s[2] + (a.saved or 0.0)
                plant.v = 0.01 * s[2]

    def _on_sample(self, out: list[float]) -> None:
        """Faults that change what the converters report, applied to this tick's sample."""
        for a in self._faults:
            if not a.on:
                continue
            kind, k = a.f.kind, 3 * a.k
            if kind == "current_sign_flip":
                out[k + 1] = -out[k + 1]
            elif kind == "offset_step":
                out[k] += a.f.offset_v
                out[k + 1] += a.f.offset_a
            elif kind == "nan_reading":
                out[k] = math.nan
            elif kind == "out_of_range":
                out[k + 1] = self._range_i
            elif kind == "frozen":
                if a.held is None:
                    a.held = (out[k], out[k + 1])
                out[k], out[k + 1] = a.held
            elif kind == "daq_timeout":
                raise DaqTimeout(f"sim: injected DAQ timeout on channel {a.f.channel!r} at tick {self.ticks - 1}")
            elif kind == "supply_collapse" and a.report is not None:
                report, a.report = a.report, None
                raise SupplyLost(f"{report} at tick {self.ticks - 1}", channel=a.f.channel, sample=out)

    def supply_low(self, k: int) -> bool:
        """Whether channel ``k``'s amplifier supply is under its undervoltage limit now (what a
        board's supply flag says; the board emulator sets its flag from it)."""
        amp = self.options.amplifier
        return self.plants[k].p.supply_v < amp.undervoltage_fraction * amp.supply_v

    # -- the driver contract -------------------------------------------------------------------
    def open(self) -> None:
        self.enabled = False

    def enable(self) -> None:
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False
        self._commands[:] = 0.0

    def close(self) -> None:
        self.disable()

    def write(self, amps: Sequence[float]) -> None:
        if self._enabled:
            self._commands[:len(amps)] = amps
        # disabled: commands stay zero whatever is asked

    def read(self):
        """Step every plant from the last sample (held command), then sample the converters.

        Returns the sample ``[v, i, x]`` per channel, a view the next read overwrites.
        """
        if self._next_fault is not None and self.ticks >= self._next_fault:
            self._switch_faults()
        self.ensure_noise()
        sw, noise = self.workspace, self._noise
        if self._faults or type(self)._step_plants is not SimDriver._step_plants:
            # faults act between the step and the sample, and on the sample
            if sw[L.SIM_TICKS] != 0.0:
                self._step_plants(noise, self._noise_at)
                if self._faults:
                    self._during_step()
            sim_sample(sw, noise)
            if self._faults:
                self._on_sample(self.sample)
        else:
            sim_read(sw, noise)
        if self._heats:
            self.after_block()
        return self.sample

    def read_into(self, workspace, at: int) -> None:
        if self._faults or not self._plain_read or "read" in self.__dict__:
            # faults, and a read() replaced (a subclass, a test): read() itself, then the copy
            workspace[at:at + 3 * len(self.bound)] = self.read()
            return
        if workspace is not self._read_for:     # the controller's workspace: its entry point, once
            self._read_for, self._read = workspace, direct(sim_read_into, self.workspace, self._noise, workspace, at)
        done = self._read(self.workspace, self._noise, workspace, at)
        if done != READ:
            self.ensure_noise()                 # a few more draws (or, at the start, the first)
            if done == NO_NOISE:
                self._read(self.workspace, self._noise, workspace, at)
        if self._heats:
            self.after_block()

    def _step_plants(self, noise, at: int) -> int:
        """Advance every plant one tick under its command and external force
        (:func:`vcmd.kernel.plant.sim_step`); returns the new position in the noise buffer."""
        sim_step(self.workspace, noise)
        return self._noise_at

    def sense_spec(self, channel: str) -> SenseSpec:
        adc = self.options.adc
        return SenseSpec(voltage_noise_v=math.hypot(adc.voltage_noise_v, self._lsb_v / math.sqrt(12)),
                         current_noise_a=math.hypot(adc.current_noise_a, self._lsb_i / math.sqrt(12)),
                         voltage_range_v=adc.voltage_range_v, current_range_a=adc.current_range_a)

    def status(self) -> dict:
        out = {"resistance_ohm": {ch: p.resistance for ch, p in zip(self.bound, self.plants)}}
        if any(p.nonlinear for p in self.plants):
            # the true plant as it is now, for a benchmark to compare with what was estimated
            out["bench"] = {ch: {"stage_mass_kg": p._get(L.PL_MASS), "coil_temperature_rise_k": p.temperature_rise_k,
                                 "magnet_temperature_rise_k": p.magnet_temperature_rise_k}
                            for ch, p in zip(self.bound, self.plants) if p.nonlinear}
        return out
