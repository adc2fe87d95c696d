"""The simulator's nonlinear path (issue 14) against its exact linear one: virtual-time speed.

Runs ``vcmd run CONFIG --duration D --json`` on config/sim-xy.yaml as it is (every channel on
the exact linear step) and on a copy with every bench imperfection on both channels (alpha(x),
k(x), the magnet's temperature, an eddy branch, a parasitic mode, a payload change and a step,
a ramp and a noise disturbance: the RK4 path, with the disturbances in the kernel). The two
alternate, ``--repeats`` times each, in one run, and the table gives ``sim_time_s /
wall_time_s`` (median, range) and the simulated ticks per second of wall time.

    python benchmarks/bench_sim_plant.py [--duration 5] [--repeats 3]

``--accuracy`` prints instead the RK4 path's error against solve_ivp (tests/test_plant_bench.py's
reference: every imperfection on, 0.2 s of a 0.3 A command) for several substep sizes
(``vcmd.hal.plant.RK4_STEP_RADIUS``, ``|lambda| h``), the figures hal/plant.py quotes.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VIBRATION = "    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n"
#: every imperfection on, on both channels
CHANNEL = """        nonlinear: {reference_excursion_m: 0.001, force_constant_coefficients: [0.0, -0.02],
                    stiffness_coefficients: [0.0, 0.03]}
        eddy: {inductance_h: 0.002, resistance_ohm: 12.0}
        parasitic: {mass_kg: 0.3, frequency_hz: 400.0, damping_ratio: 0.02}
"""
BENCH = VIBRATION + """    heating: {thermal_resistance_k_per_w: 5.0, thermal_time_constant_s: 30.0,
              magnet_temperature_coefficient_per_k: -0.001, magnet_time_constant_s: 600.0}
    channels:
      x:
""" + CHANNEL + "      y:\n" + CHANNEL + """    disturbances:
      - {kind: step, channel: x, at_s: 1.0, duration_s: 1.0, force_n: 0.05}
      - {kind: ramp, channel: y, at_s: 2.0, rise_s: 0.5, force_n: 0.05}
      - {kind: noise, channel: x, at_s: 0.0, force_rms_n: 0.002, bandwidth_hz: 50.0}
    payload: [{channel: x, at_s: 3.0, mass_kg: 0.3}]
"""


def _config(tmp: Path) -> Path:
    text = (ROOT / "config" / "sim-xy.yaml").read_text()
    assert VIBRATION in text
    path = tmp / "sim-xy-bench.yaml"
    path.write_text(text.replace(VIBRATION, BENCH))
    return path


def _run(config: Path, duration: float) -> dict:
    out = subprocess.run([sys.executable, "-m", "vcmd.cli.main", "run", str(config), "--duration", str(duration),
                          "--json"], capture_output=True, text=True, cwd=ROOT)
    if out.returncode not in (0, 3):            # 3: the run ended with a fault latched
        raise SystemExit(out.stderr)
    return json.loads(out.stdout)


def step_cost_us(path: Path, calls: int = 20000, repeats: int = 5) -> float:
    """One compiled ``sim_step`` (every channel's plant, one tick), best of ``repeats`` loops of
    ``calls`` calls from Python, in microseconds (the call itself included, ~0.3 us)."""
    import time

    from vcmd import config as cfgmod
    from vcmd.controller import build_devices
    from vcmd.kernel import layout as L
    from vcmd.kernel.plant import sim_step

    dev = build_devices(cfgmod.load(path))["plant"]
    dev.ensure_noise(whole_buffer=True)
    sw, noise = dev.workspace, dev._noise
    sim_step(sw, noise)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            sw[L.SIM_AT] = 0                   # the same draws again: the buffer never runs out
            sim_step(sw, noise)
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def accuracy() -> int:
    import dataclasses

    import numpy as np

    import vcmd.hal.plant as hp
    sys.path.insert(0, str(ROOT))
    from tests import test_plant_bench as t

    p = t.BIFLEX
    for f in t.FEATURES.values():
        p = dataclasses.replace(p, **f)
    p = dataclasses.replace(p, reference_excursion_m=0.0005)
    ref = t._reference(p, 2000)
    print("| abs(lambda) h | substeps per tick | position error [m] | current error [A] | eddy current error [A] |")
    print("|---|---|---|---|---|")
    default = hp.RK4_STEP_RADIUS
    for radius in (0.05, 0.1, 0.2, 0.4, 0.8):
        hp.RK4_STEP_RADIUS = radius
        plant, ours = t._run(p, 2000)
        err = np.abs(ours - ref).max(axis=0)
        mark = " (default)" if radius == default else ""
        print(f"| {radius:g}{mark} | {plant.substeps} | {err[0]:.1e} | {err[2]:.1e} | {err[5]:.1e} |")
    hp.RK4_STEP_RADIUS = default
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--accuracy", action="store_true", help="the RK4 error against solve_ivp instead")
    args = ap.parse_args()
    if args.accuracy:
        return accuracy()
    with tempfile.TemporaryDirectory() as tmp:
        configs = {"linear (config/sim-xy.yaml)": ROOT / "config" / "sim-xy.yaml",
                   "nonlinear (every imperfection on)": _config(Path(tmp))}
        from vcmd import config as cfgmod
        from vcmd.controller import build_devices
        dev = build_devices(cfgmod.load(configs["nonlinear (every imperfection on)"]))["plant"]
        print("RK4 substeps per tick:", ", ".join(f"{ch} {p.substeps}" for ch, p in zip(dev.bound, dev.plants)))
        speed: dict[str, list[float]] = {name: [] for name in configs}
        rate = 0.0
        for _ in range(args.repeats):
            for name, path in configs.items():
                result = _run(path, args.duration)
                for f in result.get("faults") or []:
                    print(f"{name}: fault {f['cause']} on {f['axis']} at {f['t_s']} s (the run goes on)")
                speed[name].append(result["sim_time_s"] / result["wall_time_s"])
                rate = result.get("rate_hz", 10000.0)
    print(f"\nvcmd run CONFIG --duration {args.duration:g} --json, {args.repeats} runs each, alternating\n")
    print(f"| plant | sim_time_s / wall_time_s, median (range) | ticks per wall second |")
    print("|---|---|---|")
    for name, values in speed.items():
        med = statistics.median(values)
        print(f"| {name} | {med:.1f}x ({min(values):.1f}-{max(values):.1f}) | {med * rate:,.0f} |")
    lin, nl = (statistics.median(v) for v in speed.values())
    print(f"\nnonlinear / linear: {nl / lin:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        costs = [step_cost_us(ROOT / "config" / "sim-xy.yaml"), step_cost_us(_config(Path(tmp)))]
    print(f"\none sim_step (both channels' plants, one tick), best of 5 x 20000 calls: linear {costs[0]:.2f} us, "
          f"nonlinear {costs[1]:.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
