"""What a velocity bias costs in position, for each disturbance force the observer may assume.

An R error dR leaves ``dR i`` in the coil voltage, which the observer reads as a back-EMF, that is
as a velocity bias ``dR i / alpha``. How much of it reaches the position estimate is set by the
steady-state gain alone: the transfer from the measurement z (the back-EMF's position increment
per tick) to x through the closed observer ``s(n+1) = (I - K H) F s(n) + K z(n)``. This prints
that transfer's magnitude as metres of x per m/s of velocity bias at a few frequencies, for the
config's ``estimator.disturbance_force_n`` and the values given, and what 1 mOhm of R error at the
given current then costs. Pure design arithmetic, no simulation: exact and repeatable.

It says why a larger disturbance force, which the floor-vibration target wants, trips warm and
heating coils (benchmarks/README.md, "Stop 30"): below 1 Hz the transfer is flat and grows about
fifteenfold from 1 mN to 10 mN, while at the resonance, where vibration lives, it grows by 1.7.

    python benchmarks/observer_gain.py [--config config/sim-xy.yaml] [--force 0.001,0.003,0.01]
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from vcmd import config  # noqa: E402
from vcmd.errors import VcmdError  # noqa: E402
from vcmd.estimators.kalman import design  # noqa: E402
from vcmd.offline import sense_spec_for  # noqa: E402

#: the frequencies reported, as multiples of the stage's resonance (after 0.15 Hz, the circle's)
RATIOS = (0.26, 1.0, 2.6)


def velocity_bias_gain(coil, stage, est, dt: float, noise: tuple[float, float], f_hz: float) -> float:
    """|x error| per |velocity bias| [s] at ``f_hz``: the bias-free observer's transfer from z."""
    d = design(coil, stage, est, dt, *noise)
    n = 4                                         # [x, x', x_prev, e]: f has no gain of its own
    f, k, h = d.F[:n, :n], d.K[:n, 0], d.H[0, :n]
    closed = (np.eye(n) - np.outer(k, h)) @ f     # s(n+1) = (I - K H) F s(n) + K z(n+1)
    zf = np.exp(1j * 2 * math.pi * f_hz * dt)
    g = np.linalg.solve(np.eye(n) * zf - closed, zf * k)
    return float(abs(g[0])) * dt                  # z is a velocity times dt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "sim-xy.yaml",
                    help="the config whose first axis is designed (default: config/sim-xy.yaml)")
    ap.add_argument("--force", default="0.001,0.003,0.01",
                    help="disturbance forces to design for, comma-separated [N] (default 0.001,0.003,0.01)")
    ap.add_argument("--current", type=float, default=0.4,
                    help="the coil current the R error multiplies [A] (default 0.4, the 2 mm circle's peak)")
    args = ap.parse_args(argv)
    try:
        forces = [float(s) for s in args.force.split(",")]
        if not all(0 < f <= 1e4 for f in forces):
            raise VcmdError(f"--force {args.force}: give forces in (0, 1e4] N")
        if not 0 < args.current <= 1e3:
            raise VcmdError(f"--current {args.current}: give (0, 1e3] A")
        cfg = config.load(args.config)
    except ValueError:
        print(f"observer_gain.py: --force {args.force}: give numbers, comma-separated", file=sys.stderr)
        return 2
    except VcmdError as e:
        print(f"observer_gain.py: {e}", file=sys.stderr)
        return 2
    name = next(iter(cfg.axes))
    axis = cfg.axes[name]
    dt = 1.0 / cfg.loop.rate_hz
    spec = sense_spec_for(cfg, name)
    noise = (spec.voltage_noise_v, spec.current_noise_a)
    f_res = axis.stage.natural_frequency_rad_s / (2 * math.pi)
    freqs = [0.15] + [r * f_res for r in RATIOS]
    alpha = axis.coil.force_constant_n_per_a
    print(f"{args.config.name}, axis {name}: |x error| per velocity bias [ms = um per mm/s]; resonance "
          f"{f_res:.2f} Hz; the last column is what 1 mOhm of R error at {args.current:g} A costs below 1 Hz")
    print("| disturbance_force_n | " + " | ".join(f"{f:.2f} Hz" for f in freqs) + " | um per mOhm |")
    print("|---|" + "---|" * (len(freqs) + 1))
    for force in forces:
        est = replace(axis.estimator, disturbance_force_n=force)
        gains = [velocity_bias_gain(axis.coil, axis.stage, est, dt, noise, f) for f in freqs]
        per_mohm = gains[0] * 1e-3 * args.current / alpha * 1e6
        print(f"| {force:g} N | " + " | ".join(f"{g * 1e3:.2f}" for g in gains) + f" | {per_mohm:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
