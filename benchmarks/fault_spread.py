"""Faults over a spread of scans: ticks from injection to latch, and the stage's excursion.

docs/faults.md's table is one scan (a 1 Hz circle, the fault at 0.6 s). This runs each fault on
five scans (hold, a slow and a fast circle, a Lissajous, a raster), on x and on y, at three
injection times (0.8371 s is mid-acceleration on the Lissajous), 1.6 s each in virtual time,
and prints per case the cause latched, the ticks it took and the stage's worst distance from
its path between injection and latch (what a user cares about), then per fault the median and
worst over the moving scans.

    python benchmarks/fault_spread.py                      # supply_collapse, open_coil, current_sign_flip
    python benchmarks/fault_spread.py stuck offset_step:", offset_v: 0.5"
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.test_faults import DT, faulted_config  # noqa: E402  (the test's own configs)
from vcmd import config, recording  # noqa: E402
from vcmd.job import resolve_scan, run_job  # noqa: E402

SCANS = {"hold": "hold", "circle": "circle:diameter=2mm,frequency=0.15Hz",
         "lissajous": "lissajous:amplitude=0.8mm,fx=3Hz,fy=2Hz",
         "raster": "raster:width=2mm,height=1mm,lines=10,frequency=1Hz",
         "circle1": "circle:diameter=2mm,frequency=1Hz,ramp=0.1s"}
TIMES = (0.6, 0.8371, 1.3717)
DEFAULT = ("supply_collapse:, supply_v: 0.5", "open_coil", "current_sign_flip")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("faults", nargs="*", default=list(DEFAULT),
                   help="KIND or KIND:EXTRA (the extra keys as in tests/test_faults.py)")
    p.add_argument("--track-force", action="store_true",
                   help="with the estimator's force state on (estimator.track_force: true)")
    args = p.parse_args()
    summary = {}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rec.csv"
        for spec in args.faults:
            kind, _, extra = spec.partition(":")
            moving = []
            for scan, axis, at_s in itertools.product(SCANS, "xy", TIMES):
                text = faulted_config(kind, axis, extra, at_s=at_s)
                if args.track_force:
                    text = text.replace("estimator: {kind: kalman", "estimator: {kind: kalman, track_force: true")
                cfg = config.loads(text)
                result = run_job(cfg, resolve_scan(cfg, SCANS[scan], 1.6), virtual=True, record=str(out))
                rec = recording.read(out)
                first = next((f for f in result.faults if f.axis == axis), None)
                k0 = int(round(at_s / DT))
                k1 = first.tick if first else len(rec.data) - 1
                path = rec.find("x", axis)[k0:k1 + 1] - rec.find("r", axis)[k0:k1 + 1]
                excursion = float(np.max(np.abs(path))) if len(path) else 0.0
                ticks = first.tick - k0 if first else None
                print(f"{kind:18s} {scan:9s} {axis} at {at_s:6.4f} s: {str(first.cause) if first else '(none)':26s} "
                      f"{'-' if ticks is None else ticks:>6} ticks, excursion {excursion * 1e6:5.1f} um")
                if scan != "hold":
                    moving.append((ticks if ticks is not None else 10 ** 9, excursion))
            summary[kind] = moving
    print()
    print("fault              moving scans: median / worst ticks, worst excursion [um]")
    for kind, moving in summary.items():
        ticks = [t for t, _ in moving]
        print(f"{kind:18s} {statistics.median(ticks):8.0f} / {max(ticks):6d}    {max(e for _, e in moving) * 1e6:5.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
