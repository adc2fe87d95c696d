"""How many times faster than real time `vcmd run` goes on the simulator.

Prints a table: for each case, stage time simulated, wall time, the
real-time factor and the cost per tick. The job is exactly what `vcmd run`
does (same code path: run_job), in virtual time.

    python benchmarks/bench_speed.py [--seconds 10] [--repeat 3]

The figure is the best of --repeat runs (the machine's other load only ever
slows a run down). Rerun it on an idle machine before quoting it.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from vcmd import config
from vcmd.job import resolve_scan, run_job

ROOT = Path(__file__).resolve().parent.parent


def measure(cfg_path: Path, spec: str, seconds: float, repeat: int, record: bool) -> dict:
    cfg = config.load(cfg_path)
    best = None
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "rec.csv") if record else None
            s = run_job(cfg, resolve_scan(cfg, spec, seconds), record=out).summary
        if best is None or s["wall_time_s"] < best["wall_time_s"]:
            best = s
    return best


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=10.0, help="stage time per run")
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    cases = [
        ("sim-xy.yaml", "circle:diameter=2mm,frequency=0.15Hz", False),
        ("sim-xy.yaml", "circle:diameter=2mm,frequency=0.15Hz", True),
        ("sim-xy.yaml", "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz", False),
        ("sim-dpf.yaml", "sine:axis=x,amplitude=2.5mm,frequency=1Hz", False),
    ]
    print(f"{'config':13s} {'scan':40s} {'record':6s} {'stage s':>8s} {'wall s':>7s} {'x real time':>11s} "
          f"{'us/tick':>8s}")
    for name, spec, record in cases:
        s = measure(ROOT / "config" / name, spec, args.seconds, args.repeat, record)
        per_tick = s["wall_time_s"] / s["ticks"] * 1e6
        print(f"{name:13s} {spec:40s} {'yes' if record else 'no':6s} {s['sim_time_s']:8.2f} "
              f"{s['wall_time_s']:7.2f} {s['realtime_factor']:11.1f} {per_tick:8.1f}")
    print(f"\n{os.cpu_count()} CPUs, Python {sys.version.split()[0]}; rate 10 kHz; best of {args.repeat}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
