"""vcmd's tick against the same loop written plainly with filterpy and simple-pid.

Both loops do, per axis and tick: the observer (vcmd's KalmanEstimator vs a
filterpy ``KalmanFilter`` built from the very same design, with
``predict(u)`` / ``update(z)``), the trajectory, the model feedforward and
the PID (vcmd's PID vs ``simple_pid.PID``). Both read the same recorded
samples, so the plant integration is excluded from both; the telemetry push
is included in vcmd's. The two are timed side by side in one run, and the
estimates are compared so the plain loop is known to compute the same thing.

    pip install simple-pid        # only this benchmark needs it
    python benchmarks/bench_tick.py [--ticks 20000]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from vcmd import config
from vcmd.controller import Controller, build_devices
from vcmd.kernel import layout as K
from vcmd.telemetry import Telemetry
from vcmd.trajectory import parse_scan

ROOT = Path(__file__).resolve().parent.parent
SPEC = "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz"


def record(cfg, ticks):
    """Samples from a real closed-loop run, to feed both loops the same data."""
    devices = build_devices(cfg)
    ctl = Controller(cfg, devices, Telemetry(list(cfg.axes), ticks + 10, lossless=False))
    for d in devices.values():
        d.open()
    while not ctl.at_rest():
        ctl.tick()
    ctl.enable()
    ctl.start_scan(parse_scan(SPEC, list(cfg.axes)))
    out = []
    for _ in range(ticks):
        ctl.tick()
        s = devices["plant"].sample
        out.append([(s[3 * a.sense_slot], s[3 * a.sense_slot + 1]) for a in ctl.axes])
    return ctl, out


def plain_loop(cfg, ctl, samples):
    """The same observer as a plain filterpy KalmanFilter (vcmd's reference form) + simple-pid."""
    from simple_pid import PID

    from vcmd.estimators.kalman import reference_filter

    dt = cfg.dt
    axes = []
    for a in ctl.axes:
        c = a.cfg
        kf, step = reference_filter(c.coil, c.stage, c.estimator, dt, *a.est.noise)
        pid = PID(c.pid.kp, c.pid.ki, c.pid.kd, setpoint=0.0, sample_time=None,
                  output_limits=(-c.limits.current_a, c.limits.current_a))
        axes.append((a, kf, step, pid))
    prev = samples[0]
    per_tick = np.empty(len(samples) - 1)
    xs = np.empty((len(samples) - 1, len(axes)))
    for n in range(1, len(samples)):
        ts = time.perf_counter()
        t = n * dt
        for k, (a, kf, step, pid) in enumerate(axes):
            v, i = samples[n][k]
            xhat = step(kf, v, i, *prev[k])                     # predict(u), update(z)
            r, rd, rdd = a.trajectory.at(t)
            ff = a.ff_m * rdd + a.ff_c * rd + a.ff_k * r
            pid.setpoint = r
            _ = ff + pid(xhat, dt=dt)
            xs[n - 1, k] = xhat
        prev = samples[n]
        per_tick[n - 1] = time.perf_counter() - ts
    return per_tick, xs


def vcmd_loop(cfg, ctl, samples):
    """vcmd's tick as Controller.tick does it, on the same samples: the one compiled call for
    every axis (vcmd.kernel.tick.control_tick: estimator, trajectory, feedforward, PID,
    protections, the telemetry row) and the ring's slot. The samples are put into the
    workspace before the clock starts, as a driver's read_into does (driver I/O, excluded from
    both loops)."""
    from vcmd.kernel.tick import control_tick

    axes = ctl.axes
    for k, a in enumerate(axes):
        a.est.set_offsets(0.0, 0.0)          # the plain filter has no offset zeroing
        a.est.reset(*samples[0][k])
        # replayed samples are not this loop's own (its commands go nowhere): the protections
        # still run every comparison, with thresholds no replay can reach
        a.follow_max = a.mc_limit = a.v_max = a.i2t_limit = a.x_high = math.inf
        a.x_low = -math.inf
        a.frozen_ticks = 1 << 62
    tel = ctl.telemetry
    ws = ctl.ws
    at = [int(ws[a.base + K.AX_SENSE_AT]) for a in axes]
    per_tick = np.empty(len(samples) - 1)
    xs = np.empty((len(samples) - 1, len(axes)))
    dt = cfg.dt
    view = tel._view
    clock = time.perf_counter
    for n in range(1, len(samples)):
        for k in range(len(axes)):
            ws[at[k]], ws[at[k] + 1] = samples[n][k]
        ts = clock()
        slot = tel.reserve()
        found = control_tick(ws, view, slot, n * dt)
        tel.commit()
        per_tick[n - 1] = clock() - ts
        if found:
            raise SystemExit(f"bench_tick: the replayed run tripped at tick {n} (the figures would be of "
                             "disabled axes)")
        for k, a in enumerate(axes):
            xs[n - 1, k] = ws[a.base + K.AX_XHAT]
        if tel.head - tel.tail >= tel.capacity - 1:
            tel.tail = tel.head                  # no writer here: the ring is only written
    return per_tick, xs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ticks", type=int, default=20_000)
    args = p.parse_args(argv)
    try:
        import simple_pid  # noqa: F401
    except ImportError:
        print("bench_tick: needs simple-pid for the plain loop: pip install simple-pid", file=sys.stderr)
        return 2
    cfg = config.load(ROOT / "config" / "sim-xy.yaml")
    ctl, samples = record(cfg, args.ticks)
    fast, x_fast = vcmd_loop(cfg, ctl, samples)
    plain, x_plain = plain_loop(cfg, ctl, samples)
    f50, f99 = np.percentile(fast, [50, 99]) * 1e6
    p50, p99 = np.percentile(plain, [50, 99]) * 1e6
    print(f"two axes, {len(fast)} ticks of recorded samples ({SPEC}), plant integration excluded")
    print(f"{'loop':44s} {'p50 us':>8s} {'p99 us':>8s}")
    print(f"{'vcmd (the compiled tick, ring slot)':44s} {f50:8.2f} {f99:8.2f}")
    print(f"{'plain (filterpy KalmanFilter, simple-pid)':44s} {p50:8.2f} {p99:8.2f}")
    print(f"vcmd is {p50 / f50:.1f}x cheaper at the median; the two estimates differ by at most "
          f"{np.max(np.abs(x_fast - x_plain)) * 1e9:.0f} nm\n(the plain filter takes every innovation at face value for R; vcmd averages them over "
          f"resistance_averaging_s and updates R every 10 ms.\n tests/test_estimators.py holds the two equal to 1e-12 m "
          f"when configured alike)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
