"""Where a real-time loop's late ticks come from: each tick's own work beside its lateness.

``vcmd bench`` says how many ticks were late; this says which, and what the tick before them
cost. It runs sim-xy's loop at its rate in a RealtimeSession (as ``vcmd bench`` does, with the
overrun trip off so a bad stretch is seen whole), times every ``Controller.tick`` and the
simulator's noise top-ups, and prints the spikes, the overrun episodes and overruns per second.

    python benchmarks/realtime_ticks.py [SECONDS] [--config PATH]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from vcmd import bench, config
from vcmd.clock import make_clock
from vcmd.realtime import RealtimeSession

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("seconds", nargs="?", type=float, default=10.0)
    p.add_argument("--config", type=Path, default=ROOT / "config" / "sim-xy.yaml")
    args = p.parse_args(argv)
    cfg = config.load(args.config)
    dt, rt = cfg.dt, cfg.loop.realtime
    n = int(args.seconds / dt)
    controller, devices, telemetry = bench._controller(cfg, virtual=False, writer_process=True)
    session = RealtimeSession(make_clock(False, dt, rt, devices.values()), realtime=rt,
                              max_consecutive_overruns=1 << 62, controller=controller)
    work, late, top_ups = np.empty(n), np.empty(n), []
    with session:
        telemetry.writer_cpus = session.scheduling.other_cpus
        telemetry.start()
        bench._start(controller, bench.default_scan(cfg))
        for dev in devices.values():
            if hasattr(dev, "ensure_noise"):
                inner = dev.ensure_noise

                def timed(*a, inner=inner, **k):
                    t0 = time.perf_counter()
                    inner(*a, **k)
                    top_ups.append(time.perf_counter() - t0)
                dev.ensure_noise = timed
        clock, pc = session.clock, time.perf_counter
        session.start()
        for k in range(n):
            late[k] = session.wait(k)
            t0 = pc()
            controller.tick(clock.woke_at)
            work[k] = pc() - t0
    telemetry.stop()
    us = 1e6
    print(f"{cfg.loop.rate_hz:g} Hz for {args.seconds:g} s, {session.scheduling.policy}")
    print("tick work p50 / p99 / p99.9 / max us: " + " / ".join(
        f"{x:.1f}" for x in (*np.percentile(work, [50, 99, 99.9]) * us, work.max() * us)))
    if top_ups:
        t = np.array(top_ups) * us
        print(f"noise top-ups: {len(t)}, p50 / p99 / max us: {np.median(t):.1f} / {np.percentile(t, 99):.1f} / {t.max():.1f}")
    over = np.flatnonzero(late > dt)
    print(f"overruns: {len(over)}")
    if len(over):
        starts = over[np.r_[True, np.diff(over) > 1]]
        print(f"overrun episodes: {len(starts)}; the first 20 at ticks {starts[:20].tolist()}")
        print("  work of the tick before each [us]:", np.round(work[np.maximum(starts[:20] - 1, 0)] * us).tolist())
        print("overruns per second:", np.bincount(over // int(round(1 / dt)),
                                                   minlength=int(args.seconds)).tolist())
    return 0


if __name__ == "__main__":
    sys.exit(main())
