"""What the GIL costs the real-time loop, with Python's defaults and with vcmd's settings.

A telemetry writer *thread* formats the CSV recording and folds statistics
with numpy; while it holds the GIL the loop cannot run, for up to the
interpreter's switch interval (5 ms by default) per hand-over. A shorter
switch interval and small drains help a little; a writer *process* on a
shared-memory ring (what vcmd uses in real time) removes the contention.
This runs `vcmd bench`'s real-time part with a recording on (so the writer
works) each way, and prints the loop's lateness beside the bare loop's.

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
    cases = [("writer thread, Python's 5 ms switch, 4096-row drains", 0.005, 4096, False),
             ("writer thread, 0.2 ms switch, 256-row drains", 0.0002, 256, False),
             ("writer process (vcmd's real time)", 0.0002, 256, True)]
    print(f"real time at {cfg.loop.rate_hz:g} Hz, {args.seconds:g} s each, recording every tick to CSV")
    print(f"{'case':52s} {'p50':>7s} {'p99':>7s} {'p99.9':>8s} {'max':>8s} {'overruns':>9s} | bare p99")
    for label, switch, chunk, process in cases:
        with tempfile.TemporaryDirectory() as tmp:
            r = bench.realtime_part(cfg, args.seconds, switch_interval_s=switch, chunk_rows=chunk,
                                    record=str(Path(tmp) / "rec.csv"), writer_process=process)
        lat, bare = r["lateness_us"], r["bare_lateness_us"]
        print(f"{label:52s} {lat['p50']:7.1f} {lat['p99']:7.1f} {lat['p999']:8.1f} {lat['max']:8.1f} "
              f"{r['overruns']:9d} | {bare['p99']:7.1f}   [us]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
