"""The simulator's bench imperfections (issue 14): each against scipy's solve_ivp, their bounds,
off-by-default equality, and the compiled kernel against plain Python on the nonlinear path.

Each solve_ivp reference below is written from the equations in hal/plant.py's docstring
("The nonlinear path"), not from the kernel: the extended state ``[x, x', i, z, w, i2, x2, x2']``
with the inputs held over each tick, the supply unclipped (the commands stay well inside it).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from vcmd import config
from vcmd.errors import ConfigError
from vcmd.hal.plant import AxisPlant, PlantParams
from vcmd.hal.sim import SimDriver

from .conftest import SMALL_XY
from .test_kernel import _dump

DT = 1e-4
BIFLEX = PlantParams(9.1, 0.0042, 8.81, 3688.0, 3.91, 6.335, amplifier_bandwidth_hz=2000.0, supply_v=24.0)


def _command(n: int) -> float:
    """A 2 Hz, 0.3 A sine with a 150 Hz ripple: it moves the stage by ~0.7 mm and rings the
    fast modes too."""
    t = n * DT
    return 0.3 * math.sin(2 * math.pi * 2.0 * t) + 0.05 * math.sin(2 * math.pi * 150.0 * t)


def _poly(coef, s):
    return 1.0 + sum(c * s ** (k + 1) for k, c in enumerate(coef))


def _reference(p: PlantParams, ticks: int, force=lambda n: 0.0, temps=None, command=_command):
    """solve_ivp (DOP853, rtol 1e-12) of the nonlinear equations, tick by tick; the stage's
    position after every tick. ``temps(n)`` gives the magnet's alpha factor for tick n."""
    wc = 2 * math.pi * p.amplifier_bandwidth_hz
    kp, ki = p.inductance_h * wc, p.resistance_ohm * wc
    m2 = p.parasitic_mass_kg
    xr = p.reference_excursion_m
    r2 = p.eddy_resistance_ohm if p.eddy_inductance_h > 0 else 0.0
    r2_l2 = r2 / p.eddy_inductance_h if p.eddy_inductance_h > 0 else 0.0
    payload = sorted((round(at / DT), dm) for at, dm in p.payload)

    def rhs(t, y, u, f, m1, k2, c2, scale):
        x, xd, i, z, w, i2, x2, xd2 = y
        xc, vc = (x2, xd2) if m2 > 0 else (x, xd)
        alpha = scale * p.force_constant_n_per_a * _poly(p.force_constant_coefficients, xc / xr)
        spring = p.stiffness_n_per_m * _poly(p.stiffness_coefficients, x / xr) * x
        v = kp * (w - i) + ki * z
        di = (v - p.resistance_ohm * i - r2 * (i - i2) - alpha * vc) / p.inductance_h
        if m2 > 0:
            fs = k2 * (x2 - x) + c2 * (xd2 - xd)
            return [xd, (f - spring - p.damping_n_s_per_m * xd + fs) / m1, di, w - i, wc * (u - w),
                    r2_l2 * (i - i2), xd2, (alpha * i - fs) / m2]
        return [xd, (f + alpha * i - spring - p.damping_n_s_per_m * xd) / m1, di, w - i, wc * (u - w),
                r2_l2 * (i - i2), 0.0, 0.0]

    m1 = p.mass_kg - m2
    mu = m1 * m2 / (m1 + m2) if m2 > 0 else 0.0
    k2 = (2 * math.pi * p.parasitic_frequency_hz) ** 2 * mu
    c2 = 2 * p.parasitic_damping_ratio * math.sqrt(k2 * mu)
    y = np.zeros(8)
    out = []
    for n in range(ticks):
        for start, dm in payload:
            if start == n:
                m1 += dm
        scale = temps(n) if temps else 1.0
        y = solve_ivp(rhs, (0, DT), y, args=(command(n), force(n), m1, k2, c2, scale), method="DOP853",
                      rtol=1e-12, atol=1e-16).y[:, -1]
        out.append(y.copy())
    return np.array(out)


def _run(p: PlantParams, ticks: int, force=lambda n: 0.0):
    plant = AxisPlant(p, DT)
    out = []
    for n in range(ticks):
        plant.step(_command(n), force(n))
        out.append(plant.extended_state)
    return plant, np.array(out)


FEATURES = {
    "force_constant_x": dict(force_constant_coefficients=(0.0, -0.2, 0.05)),
    "stiffness_x": dict(stiffness_coefficients=(0.03, 0.3)),
    "eddy": dict(eddy_inductance_h=0.002, eddy_resistance_ohm=12.0),
    "parasitic": dict(parasitic_mass_kg=0.4, parasitic_frequency_hz=350.0, parasitic_damping_ratio=0.03),
    "payload": dict(payload=((0.1, 0.6), (0.25, -0.3))),
}


@pytest.mark.parametrize("feature", list(FEATURES))
def test_each_imperfection_matches_solve_ivp(feature):
    """1200 ticks (0.12 s; the payload's 2600, past both its changes) of the nonlinear path
    against an adaptive integration of the same equations: position within 1e-11 m (the linear
    path's own bound, test_hal.py), current within 1e-7 A (the converter's noise is 7.6e-5 A)."""
    p = dataclasses.replace(BIFLEX, reference_excursion_m=0.0005, **FEATURES[feature])
    ticks = 2600 if feature == "payload" else 1200
    plant, ours = _run(p, ticks)
    assert plant.nonlinear
    ref = _reference(p, ticks)
    assert np.abs(ref[:, 0]).max() > 2e-4                       # it moved: the polynomials matter
    assert np.abs(ours[:, 0] - ref[:, 0]).max() < 1e-11
    assert np.abs(ours[:, 2] - ref[:, 2]).max() < 1e-7
    if feature == "parasitic":
        assert np.abs(ours[:, 6] - ref[:, 6]).max() < 1e-11
        assert np.abs(ours[:, 6] - ours[:, 0]).max() > 1e-9     # the body moves against the stage


def test_every_imperfection_at_once_matches_solve_ivp():
    p = BIFLEX
    for f in FEATURES.values():
        p = dataclasses.replace(p, **f)
    p = dataclasses.replace(p, reference_excursion_m=0.0005)
    _, ours = _run(p, 1100, force=lambda n: 0.2 if n >= 500 else 0.0)
    ref = _reference(p, 1100, force=lambda n: 0.2 if n >= 500 else 0.0)
    assert np.abs(ours[:, 0] - ref[:, 0]).max() < 1e-11
    assert np.abs(ours[:, 2] - ref[:, 2]).max() < 1e-7


def test_the_nonlinear_path_with_nothing_on_is_the_exact_linear_step():
    """Forced onto the RK4 path with every imperfection at zero, the plant is the linear one:
    the substeps' error is far below any noise (position 1e-13 m; current 2e-7 A, 400 times below
    the converter's noise)."""
    exact = AxisPlant(BIFLEX, DT)
    rk4 = AxisPlant(dataclasses.replace(BIFLEX, payload=((0.0, 0.0),)), DT)
    assert rk4.nonlinear and not exact.nonlinear
    worst_x = worst_i = 0.0
    for n in range(5000):
        exact.step(_command(n), 0.0)
        rk4.step(_command(n), 0.0)
        worst_x = max(worst_x, abs(exact.s[0] - rk4.s[0]))
        worst_i = max(worst_i, abs(exact.s[2] - rk4.s[2]))
    assert worst_x < 1e-13 and worst_i < 2e-7


def test_the_magnet_warms_behind_the_coil_and_weakens_alpha():
    """The magnet's node against its own definition: Tm' = (coupling T - Tm) / tau, stepped as
    the coil's is; alpha(t) then drives a solve_ivp reference of the stage."""
    p = dataclasses.replace(BIFLEX, thermal_resistance_k_per_w=200.0, thermal_time_constant_s=0.05,
                            magnet_temperature_coefficient_per_k=-0.002, magnet_time_constant_s=0.1,
                            magnet_coupling=0.8)
    plant = AxisPlant(p, DT)
    coil, magnet = [], []
    for n in range(3000):
        coil.append(plant.temperature_rise_k)
        magnet.append(plant.magnet_temperature_rise_k)
        plant.step(_command(n), 0.0)
    tm, expect = 0.0, []
    for n in range(3000):
        expect.append(tm)
        tm += (0.8 * coil[n] - tm) * (DT / 0.1)
    np.testing.assert_allclose(magnet, expect, rtol=1e-12, atol=1e-15)
    assert max(magnet) > 0.05 and max(magnet) < 0.8 * max(coil)     # it lags the coil
    # the position against solve_ivp with that alpha(t) and the heated R
    res = [9.1 * (1 + 0.0039 * c) for c in coil]
    worst = 0.0
    wc = 2 * math.pi * 2000.0
    kp, ki = 0.0042 * wc, 9.1 * wc

    def rhs(t, y, u, a, r):
        x, xd, i, z, w = y
        v = kp * (w - i) + ki * z
        return [xd, (a * i - 3688.0 * x - 3.91 * xd) / 6.335, (v - r * i - a * xd) / 0.0042, w - i, wc * (u - w)]

    y = np.zeros(5)
    plant2 = AxisPlant(p, DT)
    for n in range(3000):
        y = solve_ivp(rhs, (0, DT), y, args=(_command(n), 8.81 * (1 - 0.002 * magnet[n]), res[n]),
                      method="DOP853", rtol=1e-12, atol=1e-16).y[:, -1]
        plant2.step(_command(n), 0.0)
        worst = max(worst, abs(plant2.s[0] - y[0]))
    assert worst < 1e-11


def _sim(extra: str, write_config, bits: int = 0):
    text = SMALL_XY.replace("    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n", extra)
    if bits == 0:
        text = text.replace("bits: 16", "bits: 0").replace("voltage_noise_v: 0.0006", "voltage_noise_v: 0.0") \
            .replace("current_noise_a: 0.000076", "current_noise_a: 0.0")
    cfg = config.load(write_config(text))
    dev = SimDriver(cfg.devices["plant"].options, ["x", "y"], dt=DT)
    dev.open()
    dev.enable()
    return dev


def test_disturbances_are_the_forces_their_keys_say(write_config):
    """Step, ramp (a trapezoid) and noise as applied tick by tick; the held force is the one
    the stage integrates (the step's response against solve_ivp)."""
    dev = _sim("""    disturbances:
      - {kind: step, channel: x, at_s: 0.01, duration_s: 0.02, force_n: 0.2}
      - {kind: ramp, channel: y, at_s: 0.005, duration_s: 0.03, rise_s: 0.01, force_n: -0.5}
""", write_config)
    fx, fy, xs = [], [], []
    for n in range(600):
        xs.append(dev.read()[2])
        fx.append(dev.applied_force[0])
        fy.append(dev.applied_force[1])
    # read n steps from t(n-1) to t(n): the force over it is the one evaluated at tick n - 1
    m = np.arange(600) - 1
    np.testing.assert_array_equal(fx[1:], np.where((m[1:] >= 100) & (m[1:] < 300), 0.2, 0.0))
    up = np.clip((m - 50) * DT / 0.01, 0, 1)
    down = np.where(m >= 350, 1 - (m - 350) * DT / 0.01, 1.0)
    np.testing.assert_allclose(fy[1:], (-0.5 * np.clip(np.minimum(up, down), 0, 1))[1:], atol=1e-15)
    # the x stage under the held step, the amplifier holding zero current: solve_ivp
    ref = _reference(dev.plants[0].p, 599, force=lambda n: fx[n + 1], command=lambda n: 0.0)
    assert max(abs(v) for v in xs) > 1e-6
    assert np.abs(ref[:, 0] - xs[1:]).max() < 1e-12


def test_noise_disturbance_has_its_rms_and_bandwidth(write_config):
    dev = _sim("""    disturbances:
      - {kind: noise, channel: x, at_s: 0.1, force_rms_n: 0.05, bandwidth_hz: 50.0}
""", write_config)
    f = []
    for _ in range(60000):
        dev.read()
        f.append(dev.applied_force[0])
    f = np.array(f)
    assert np.all(f[:1001] == 0.0) and f[1002] != 0.0          # nothing before it starts
    steady = f[5000:]
    assert np.std(steady) == pytest.approx(0.05, rel=0.1)
    # two poles at 50 Hz: the power at 500 Hz is 1/100 of that at 5 Hz and below
    spec = np.abs(np.fft.rfft(steady - steady.mean())) ** 2
    freq = np.fft.rfftfreq(len(steady), DT)
    low = spec[(freq > 1) & (freq < 5)].mean()
    high = spec[(freq > 450) & (freq < 550)].mean()
    assert high < low / 100


BAD = [
    ("channels: {x: {nonlinear: {force_constant_coefficients: [0.1, 0.2, 0.3, 0.1, 0.1]}}}",
     "channels.x.nonlinear.force_constant_coefficients", "at most 4"),
    ("channels: {x: {nonlinear: {stiffness_coefficients: [0, -2]}}}",
     "channels.x.nonlinear.stiffness_coefficients", "unphysical"),
    ("channels: {x: {nonlinear: {stiffness_coefficients: [11]}}}",
     "channels.x.nonlinear.stiffness_coefficients[0]", "must be <= 10"),
    ("channels: {x: {nonlinear: {reference_excursion_m: 0}}}", "channels.x.nonlinear.reference_excursion_m", "> 0"),
    ("channels: {x: {eddy: {inductance_h: -0.001}}}", "channels.x.eddy.inductance_h", ">= 0"),
    ("channels: {x: {eddy: {inductance_h: 0.001, resistance_ohm: 0}}}", "channels.x.eddy.resistance_ohm", "> 0"),
    ("channels: {x: {parasitic: {mass_kg: 7.0}}}", "channels.x.parasitic", "leaves the stage no mass"),
    ("channels: {x: {parasitic: {mass_kg: 0.1, frequency_hz: 0}}}", "channels.x.parasitic.frequency_hz", "> 0"),
    ("heating: {magnet_temperature_coefficient_per_k: -0.001}", "heating.magnet_temperature_coefficient_per_k",
     "thermal_resistance_k_per_w"),
    ("heating: {thermal_resistance_k_per_w: 10, magnet_temperature_coefficient_per_k: 0.001}",
     "heating.magnet_temperature_coefficient_per_k", "<= 0"),
    ("payload: [{channel: z, at_s: 1, mass_kg: 0.5}]", "payload.0.channel", "no channel 'z'"),
    ("payload: [{channel: x, at_s: 1, mass_kg: -7}]", "payload", "leaves the stage"),
    ("disturbances: [{kind: pull, channel: x}]", "disturbances[0].kind", "one of"),
    ("disturbances: [{kind: ramp, channel: x, rise_s: 0}]", "disturbances[0].rise_s", "> 0"),
    ("disturbances: [{kind: noise, channel: x, force_rms_n: -1}]", "disturbances[0].force_rms_n", ">= 0"),
]


@pytest.mark.parametrize("yaml_line, path, words", BAD)
def test_a_bad_value_is_a_one_line_config_error(write_config, yaml_line, path, words):
    text = SMALL_XY.replace("    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n",
                            "    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n    " + yaml_line + "\n")
    with pytest.raises(ConfigError) as err:
        config.load(write_config(text))
    message = str(err.value)
    assert "\n" not in message
    assert path in message and words in message, message


def test_every_key_off_is_the_linear_plant_to_the_bit(write_config):
    """The keys given at their defaults: every plant on the exact linear path, and the same
    samples as a config without them, to the bit."""
    plain = _sim("    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n", write_config, bits=16)
    keyed = _sim("""    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}
    heating: {magnet_temperature_coefficient_per_k: 0.0}
    channels:
      x: {nonlinear: {force_constant_coefficients: [], stiffness_coefficients: [0.0]},
          eddy: {inductance_h: 0.0}, parasitic: {mass_kg: 0.0}}
    disturbances: []
    payload: []
""", write_config, bits=16)
    assert not any(p.nonlinear for p in plain.plants + keyed.plants)
    for n in range(3000):
        u = [_command(n), -_command(n)]
        plain.write(u)
        keyed.write(u)
        assert np.array_equal(plain.read(), keyed.read())


BENCH = """    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}
    heating: {thermal_resistance_k_per_w: 20.0, thermal_time_constant_s: 30.0,
              magnet_temperature_coefficient_per_k: -0.001, magnet_time_constant_s: 300.0}
    channels:
      x:
        nonlinear: {reference_excursion_m: 0.001, force_constant_coefficients: [0.0, -0.03],
                    stiffness_coefficients: [0.0, 0.04]}
        eddy: {inductance_h: 0.002, resistance_ohm: 12.0}
        parasitic: {mass_kg: 0.3, frequency_hz: 400.0, damping_ratio: 0.02}
      y:
        nonlinear: {force_constant_coefficients: [0.01]}
    disturbances:
      - {kind: step, channel: x, at_s: 0.06, duration_s: 0.05, force_n: 0.2}
      - {kind: ramp, channel: y, at_s: 0.07, rise_s: 0.02, force_n: -0.1}
      - {kind: noise, channel: y, at_s: 0.055, force_rms_n: 0.01, bandwidth_hz: 30.0}
    payload: [{channel: x, at_s: 0.08, mass_kg: 0.6}]
"""


def test_compiled_and_plain_python_record_the_same_rows_on_the_nonlinear_path(tmp_path, write_config):
    cfg_path = write_config(SMALL_XY.replace("    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n", BENCH))
    spec = "circle:diameter=2mm,frequency=5Hz"
    plain = _dump(tmp_path, cfg_path, spec, 1500, "plain", disable_jit=True)
    compiled = _dump(tmp_path, cfg_path, spec, 1500, "compiled", disable_jit=False)
    assert np.abs(compiled[:, 1 + 12 * 0 + 5]).max() > 0.01
    np.testing.assert_allclose(compiled, plain, rtol=1e-12, atol=1e-18)


def test_a_bench_runs_in_kernel_blocks_as_tick_by_tick(write_config):
    """Disturbances and payload are evaluated in the kernel: virtual time still runs blocks,
    and they give what single ticks give."""
    from .test_kernel import _rows_and_faults

    cfg = config.load(write_config(SMALL_XY.replace("    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n",
                                                    BENCH)))
    one, faults_one, n_one = _rows_and_faults(cfg, blocks=False, ticks=3000)
    block, faults_block, n_block = _rows_and_faults(cfg, blocks=True, ticks=3000)
    assert n_one == n_block and [f.as_dict() for f in faults_one] == [f.as_dict() for f in faults_block]
    assert np.array_equal(one, block)


def _phasor(signal: np.ndarray, f: float, dt: float) -> complex:
    """The amplitude and phase of ``signal``'s component at ``f`` (a whole number of periods)."""
    t = np.arange(len(signal)) * dt
    basis = np.column_stack([np.cos(2 * np.pi * f * t), np.sin(2 * np.pi * f * t), np.ones_like(t)])
    c, s, _ = np.linalg.lstsq(basis, signal, rcond=None)[0]
    return complex(c, -s)


@pytest.mark.parametrize("f", [50.0, 400.0, 1000.0])
def test_the_terminal_voltage_includes_the_eddy_branch(f):
    """Driven by a sine of current, the terminal voltage (the amplifier's output, what the
    converter reads) over the current is R + j w L + (j w L2 || R2) + the motional impedance.
    At a 1 us step, so that the DAC's hold (images at the sample rate) does not alias into the
    ratio of the sampled signals."""
    dt = 1e-6
    p = dataclasses.replace(BIFLEX, eddy_inductance_h=0.002, eddy_resistance_ohm=12.0)
    plant = AxisPlant(p, dt)
    settle, keep = round(0.02 / dt), round(2.0 / f / dt)
    v, i = [], []
    for k in range(settle + keep):
        plant.step(0.1 * math.sin(2 * math.pi * f * k * dt), 0.0)
        if k >= settle:
            v.append(plant.v)
            i.append(plant.current_a)
    z = _phasor(np.array(v), f, dt) / _phasor(np.array(i), f, dt)
    jw = 2j * math.pi * f
    eddy = jw * 0.002 * 12.0 / (12.0 + jw * 0.002)
    motional = 8.81 ** 2 / (jw * 6.335 + 3.91 + 3688.0 / jw)
    expect = 9.1 + jw * 0.0042 + eddy + motional
    assert abs(z - expect) < 1e-3 * abs(expect), (z, expect)
    assert abs(z - (expect - eddy)) > 0.1 * abs(eddy)                # the branch shows


def test_the_parasitic_mode_rings_at_its_frequency():
    """k2 from frequency_hz: the linearised plant has a lightly damped pair there (within 2 %)."""
    p = dataclasses.replace(BIFLEX, parasitic_mass_kg=0.4, parasitic_frequency_hz=350.0,
                            parasitic_damping_ratio=0.03)
    eig = np.linalg.eigvals(AxisPlant(p, DT).nonlinear_matrix())
    modes = [abs(e) / (2 * math.pi) for e in eig if e.imag > 0 and -e.real / abs(e) < 0.2]
    assert any(abs(m - 350.0) < 7.0 for m in modes), modes


def test_the_config_limits_fit_the_plant_block():
    from vcmd.hal import plant_config
    from vcmd.kernel import layout as L

    assert plant_config.MAX_PAYLOAD == L.PL_PAYLOAD_ROOM
    assert plant_config.MAX_DISTURBANCES == L.PL_DIST_ROOM
    assert plant_config.MAX_COEFFICIENTS == L.PL_K_POLY - L.PL_A_POLY == 4


def test_the_supply_clips_on_the_nonlinear_path_as_on_the_linear_one():
    """The same amplifier on both paths: a 2 A step needs 18 V of a 5 V supply; clipped, the
    current-loop integrator holds. Forced onto the RK4 path with nothing on, the plant follows
    the exact clipped step (the clip decided at each tick's start on both). A 2 A step in one
    tick is RK4's worst case: 2e-5 A in that tick (1e-5 of the step, a quarter of the
    converter's noise), decaying in the ticks after it."""
    p = dataclasses.replace(BIFLEX, supply_v=5.0)
    exact = AxisPlant(p, DT)
    rk4 = AxisPlant(dataclasses.replace(p, payload=((0.0, 0.0),)), DT)
    worst = 0.0
    for n in range(3000):
        u = 2.0 if n < 2000 else 0.0
        exact.step(u, 0.0)
        rk4.step(u, 0.0)
        assert abs(rk4.v) <= 5.0
        worst = max(worst, abs(exact.s[2] - rk4.s[2]))
        if n == 100:
            assert worst < 3e-5 and abs(exact.s[2] - rk4.s[2]) < 1e-7
    assert worst < 3e-5
    assert exact.current_a == pytest.approx(rk4.current_a, abs=1e-6)
