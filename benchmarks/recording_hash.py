"""A full-precision hash of every telemetry row of eight jobs: run it in two checkouts, compare.

A change that should not change the numbers (moving the tick into the compiled kernel, a
refactor) is checked by this: the same hash, job for job, means the same floats in every row,
bit for bit. Each job runs through ``vcmd run``'s own path (``run_job``, virtual time); the ring
is drained into the hash instead of the statistics.

    python benchmarks/recording_hash.py [--no-amplifier-model]

``--no-amplifier-model`` runs the configs with their axes' ``amplifier:`` sections removed (the
estimator's model of the amplifier and the amplifier check off): the recordings from before they
existed, to the bit.
"""

from __future__ import annotations

import hashlib
import sys
from dataclasses import replace
from pathlib import Path

from vcmd import config, job
from vcmd.config import AmplifierConfig
from vcmd.telemetry import Telemetry

ROOT = Path(__file__).resolve().parent.parent
JOBS = [("sim-xy.yaml", "circle:diameter=2mm,frequency=0.15Hz", 3.0),
        ("sim-xy.yaml", "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz", 2.0),
        ("sim-dpf.yaml", None, 2.0),
        ("sim-xy.yaml", "zigzag:amplitude=1mm,fx=2Hz,fy=3Hz", 1.0),
        ("sim-xy.yaml", "raster:width=2mm,height=1mm,lines=5,frequency=2Hz", 1.5),
        ("sim-xy.yaml", "step:amplitude=0.5mm,at=0.2s", 1.0),
        ("sim-xy.yaml", "square:amplitude=0.05mm,frequency=1Hz", 1.0),
        ("sim-xy.yaml", "triangle:amplitude=0.3mm,frequency=2Hz,phase=30deg", 1.0)]


class HashingTelemetry(Telemetry):
    """The ring drained into a hash: every row's 8-byte floats, in order."""

    digest = None
    rows = 0

    def _consume(self, block):
        HashingTelemetry.digest.update(block.tobytes())
        HashingTelemetry.rows += len(block)

def main() -> int:
    job.Telemetry = HashingTelemetry          # what run_job makes for a job without a recording
    for name, spec, seconds in JOBS:
        HashingTelemetry.digest, HashingTelemetry.rows = hashlib.sha256(), 0
        cfg = config.load(ROOT / "config" / name)
        if "--no-amplifier-model" in sys.argv[1:]:
            cfg = replace(cfg, axes={k: replace(a, amplifier=AmplifierConfig()) for k, a in cfg.axes.items()})
        result = job.run_job(cfg, job.resolve_scan(cfg, spec, seconds), virtual=True)
        print(f"{name:13s} {str(spec or cfg.scan):52s} {HashingTelemetry.rows:6d} rows  "
              f"{HashingTelemetry.digest.hexdigest()[:16]}  faults {len(result.faults)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
