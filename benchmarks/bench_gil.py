"""What the GIL costs the real-time loop, with Python's defaults and with vcmd's settings.

The telemetry writer thread formats the CSV recording and folds statistics
with numpy; while it holds the GIL the loop cannot run, for up to the
interpreter's switch interval (5 ms by default) per hand-over. vcmd runs
real time with a 0.2 ms switch interval and drains the ring in chunks of
256 rows, so the writer lets go often. This runs `vcmd bench`'s real-time
part with a recording on (so the writer works), both ways, and prints the
lateness of the loop beside the bare loop's.

    python benchmarks/bench_gil.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from vcmd import bench, config

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--config", default=str(ROOT / "config" / "sim-xy.yaml"))
    args = p.parse_args(argv)
    cfg = config.load(args.config)
    cases = [("Python defaults: 5 ms switch, 4096-row drains", 0.005, 4096),
             ("vcmd: 0.2 ms switch, 256-row drains", 0.0002, 256)]
    print(f"real time at {cfg.loop.rate_hz:g} Hz, {args.seconds:g} s each, recording every tick to CSV")
    print(f"{'case':48s} {'p50':>7s} {'p99':>7s} {'p99.9':>8s} {'max':>8s} {'overruns':>9s} | bare p99")
    for label, switch, chunk in cases:
        with tempfile.TemporaryDirectory() as tmp:
            r = bench.realtime_part(cfg, args.seconds, switch_interval_s=switch, chunk_rows=chunk,
                                    record=str(Path(tmp) / "rec.csv"))
        lat, bare = r["lateness_us"], r["bare_lateness_us"]
        print(f"{label:48s} {lat['p50']:7.1f} {lat['p99']:7.1f} {lat['p999']:8.1f} {lat['max']:8.1f} "
              f"{r['overruns']:9d} | {bare['p99']:7.1f}   [us]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
