"""The real-time loop against the bare loop, interleaved: which of vcmd's late ticks are its own.

``vcmd bench`` runs the vcmd loop for its whole time and then the bare loop. On a shared
virtual machine the host's own stalls come and go over minutes, so the two halves can see
different machines (60 s runs here gave the bare loop 29 to 310 overruns). This alternates
one-second segments of each in one run, so both sample the same host. The simulator's plant
advances one period per read, whatever the wall clock says, so the pauses between the vcmd
segments leave its world unchanged. ``--writer`` chooses the telemetry writer: ``process`` (what
``vcmd run`` uses in real time), or ``none``, where the rows stay in a ring nobody drains. That
one switch tells the late ticks the loop causes apart from those its writer causes on the other
core.

    python benchmarks/realtime_ab.py [--seconds 60] [--segment 1] [--writer process|none]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from vcmd import bench, config
from vcmd.clock import RealClock, make_clock
from vcmd.controller import Controller, build_devices
from vcmd.realtime import RealtimeSession
from vcmd.telemetry import Telemetry

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=ROOT / "config" / "sim-xy.yaml")
    p.add_argument("--seconds", type=float, default=60.0, help="of each loop, in all [s]")
    p.add_argument("--segment", type=float, default=1.0, help="one stretch of one loop [s]")
    p.add_argument("--writer", choices=("process", "none"), default="process")
    args = p.parse_args(argv)
    cfg = config.load(args.config)
    dt, rt = cfg.dt, cfg.loop.realtime
    per = int(round(args.segment / dt))
    segments = max(1, int(round(args.seconds / args.segment)))
    if args.writer == "process":
        controller, devices, telemetry = bench._controller(cfg, virtual=False, writer_process=True)
    else:
        devices = build_devices(cfg)
        telemetry = Telemetry(list(cfg.axes), segments * per + 100_000, lossless=False)
        telemetry.start = lambda: None              # nobody drains: the ring holds every row
        controller = Controller(cfg, devices, telemetry)
        for dev in devices.values():
            dev.open()
    loop = RealtimeSession(make_clock(False, dt, rt, devices.values()), realtime=rt,
                           max_consecutive_overruns=1 << 62, controller=controller)
    bare = RealtimeSession(RealClock(dt, rt.spin_s), max_consecutive_overruns=1 << 62)
    late_loop = np.empty((segments, per))
    late_bare = np.empty((segments, per))
    try:
        with loop:
            telemetry.writer_cpus = loop.scheduling.other_cpus
            telemetry.start()
            bench._start(controller, bench.default_scan(cfg))
            clock = loop.clock
            for s in range(segments):
                loop.start()
                for k in range(per):
                    late_loop[s, k] = loop.wait(k)
                    controller.tick(clock.woke_at)
                bare.start()
                for k in range(per):
                    late_bare[s, k] = bare.wait(k)
    finally:
        if args.writer == "process":
            telemetry.stop()
        for dev in devices.values():
            dev.close()
    us = 1e6
    over_loop, over_bare = int((late_loop > dt).sum()), int((late_bare > dt).sum())
    p99_loop, p99_bare = np.percentile(late_loop, 99) * us, np.percentile(late_bare, 99) * us
    print(f"{cfg.loop.rate_hz:g} Hz, {segments} x {args.segment:g} s of each loop, interleaved; "
          f"writer: {args.writer}; {loop.scheduling.policy}")
    print(f"{'':12s} {'overruns':>9s} {'p99 late us':>12s} {'max late us':>12s}")
    print(f"{'vcmd loop':12s} {over_loop:9d} {p99_loop:12.1f} {late_loop.max() * us:12.1f}")
    print(f"{'bare loop':12s} {over_bare:9d} {p99_bare:12.1f} {late_bare.max() * us:12.1f}")
    print(f"ratios vcmd / bare: overruns {over_loop / max(over_bare, 1):.2f}, p99 {p99_loop / max(p99_bare, 1e-9):.2f}")
    if controller.faults:
        print("faults:", "; ".join(str(f) for f in controller.faults))
    return 0


if __name__ == "__main__":
    sys.exit(main())
