"""The HAL: registry lookups, and the simulator's plant against an independent integration."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from vcmd import config
from vcmd.errors import ConfigError
from vcmd.hal.plant import AxisPlant, PlantParams
from vcmd.hal.registry import available, resolve_driver
from vcmd.hal.sim import SimDriver

from .conftest import SMALL_XY


def test_registry_names_and_import_paths():
    assert {"sim", "serial_adc", "can402"} <= set(available())
    assert resolve_driver("sim") is SimDriver
    assert resolve_driver("vcmd.hal.sim:SimDriver") is SimDriver
    with pytest.raises(ConfigError, match="unknown driver 'nope'"):
        resolve_driver("nope")
    with pytest.raises(ConfigError, match="has no 'Nope'"):
        resolve_driver("vcmd.hal.sim:Nope")
    with pytest.raises(ConfigError, match="not a vcmd.hal.base.Driver"):
        resolve_driver("math:sqrt")


def test_driver_by_import_path_in_config(write_config):
    cfg = config.load(write_config(SMALL_XY.replace("driver: sim", "driver: vcmd.hal.sim:SimDriver")))
    assert cfg.devices["plant"].driver_class is SimDriver


def test_importing_hal_has_no_side_effects():
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-c", "import sys, vcmd.hal, vcmd.hal.registry; "
                          "print(sorted(m for m in sys.modules if m.split('.')[0] in ('serial', 'can', 'canopen')))"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_plant_matches_solve_ivp():
    """The exact (expm) step against an adaptive integration of the same equations."""
    p = PlantParams(9.1, 0.0042, 8.81, 3688.0, 3.91, 6.335, amplifier_bandwidth_hz=2000.0, supply_v=24.0)
    dt = 1e-4
    plant = AxisPlant(p, dt)
    wc = 2 * math.pi * 2000.0
    kp, ki = p.inductance_h * wc, p.resistance_ohm * wc
    cmd = lambda n: 0.3 * math.sin(2 * math.pi * 2.0 * n * dt)  # noqa: E731

    def rhs(t, y, u):
        x, xd, i, z, w = y
        v = kp * (w - i) + ki * z
        return [xd, (p.force_constant_n_per_a * i - p.stiffness_n_per_m * x - p.damping_n_s_per_m * xd) / p.mass_kg,
                (v - p.resistance_ohm * i - p.force_constant_n_per_a * xd) / p.inductance_h, w - i, wc * (u - w)]

    y = np.zeros(5)
    worst = 0.0
    for n in range(3000):
        u = cmd(n)
        y = solve_ivp(rhs, (0, dt), y, args=(u,), method="DOP853", rtol=1e-12, atol=1e-16).y[:, -1]
        plant.step(u, 0.0)
        worst = max(worst, abs(plant.s[0] - y[0]))
    assert worst < 1e-11


def test_supply_clips():
    p = PlantParams(9.1, 0.0042, 8.81, 3688.0, 3.91, 6.335, supply_v=5.0)
    plant = AxisPlant(p, 1e-4)
    for _ in range(2000):
        plant.step(2.0, 0.0)                      # 2 A needs 18 V: the 5 V supply cannot
    assert abs(plant.v) <= 5.0
    assert plant.current_a == pytest.approx(5.0 / 9.1, rel=0.05)


def test_coil_heating_raises_resistance():
    p = PlantParams(9.1, 0.0042, 8.81, 3688.0, 3.91, 6.335, thermal_resistance_k_per_w=20.0,
                    thermal_time_constant_s=1.0)
    plant = AxisPlant(p, 1e-3)
    for _ in range(8000):
        plant.step(0.5, 0.0)
    # steady state: T = i^2 R(T) Rth and R = R0 (1 + tc T); solved by fixed-point iteration
    r = 9.1
    for _ in range(100):
        r = 9.1 * (1 + 0.0039 * 20.0 * 0.25 * r)
    assert plant.resistance == pytest.approx(r, rel=0.01)


def test_sim_readings_are_quantised_and_offset(write_config):
    cfg = config.load(write_config(SMALL_XY))
    dev = SimDriver(cfg.devices["plant"].options, ["x", "y"], dt=1e-4)
    dev.open()
    v0 = [dev.read()[0] for _ in range(2000)]
    lsb = 2 * cfg.devices["plant"].options.adc.voltage_range_v / 2 ** 16
    assert all(abs(v / lsb - round(v / lsb)) < 1e-9 for v in v0)
    assert np.mean(v0) == pytest.approx(0.002, abs=lsb)        # the configured offset
    dev.write([1.0, 1.0])
    assert dev.commands == [0.0, 0.0]                            # disabled: writes are ignored
