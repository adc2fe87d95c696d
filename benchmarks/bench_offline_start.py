"""`vcmd estimate` on recordings that start with the stage moving (issue 14).

Each case runs the simulator closed loop (`vcmd run CONFIG --scan SPEC --duration D
--record full.csv`), cuts the first CUT_S seconds off the recording, so that it
starts mid-motion with the axis enabled (no rest window: the offsets are not
zeroed either), and estimates the rest three ways, side by side:

  guess     the old offline path: the live loop's start (the stage at rest, x from the
            static deflection of the first sample) and the steady-state gain
            (`estimate(..., smooth=False, start="rest")`)
  forward   the causal pass from an unknown state: time-varying gain from a large
            initial covariance, then the steady-state gain (`vcmd estimate --causal`)
  smoothed  that pass, then the RTS smoother backwards (`vcmd estimate`, the default)

against the simulator's true position (the recording's x column): RMS and max error
from 0.5 s after the first row, and the convergence time (from the first row to the
last sample off by more than CONVERGED_M; "never" if the last one is).

    python benchmarks/bench_offline_start.py            # the issue's six cases, about a minute
    python benchmarks/bench_offline_start.py --speed    # and the time per hour of 10 kHz samples
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vcmd import config, recording
from vcmd.offline import estimate

ROOT = Path(__file__).resolve().parents[1]
CUT_S = 2.0            # seconds cut off the front: the recording starts this far into the scan
SKIP_S = 0.5           # scored from this long after the first row
CONVERGED_M = 2e-6     # the bound on the biflex stage

CASES = [  # (label, config, scan, seconds recorded after the cut)
    ("biflex circle 1 mm 1 Hz", "sim-xy.yaml", "circle:diameter=1mm,frequency=1Hz", 10.0),
    ("biflex circle 1 mm 5 Hz", "sim-xy.yaml", "circle:diameter=1mm,frequency=5Hz", 10.0),
    ("Table 1 sine 2.5 mm 1 Hz", "sim-dpf.yaml", "sine:axis=x,amplitude=2.5mm,frequency=1Hz", 4.0),
    ("Table 1 sine 2.5 mm 2 Hz", "sim-dpf.yaml", "sine:axis=x,amplitude=2.5mm,frequency=2Hz", 4.0),
    ("Table 1 sine 2.5 mm 5 Hz", "sim-dpf.yaml", "sine:axis=x,amplitude=2.5mm,frequency=5Hz", 4.0),
    ("Table 1 sine 2.5 mm 10 Hz", "sim-dpf.yaml", "sine:axis=x,amplitude=2.5mm,frequency=10Hz", 4.0),
]
PATHS = [("guess", dict(smooth=False, start="rest")), ("forward", dict(smooth=False)), ("smoothed", {})]


def cut_recording(cfg_name: str, scan: str, seconds: float, workdir: Path) -> Path:
    full = workdir / "full.csv"
    proc = subprocess.run([sys.executable, "-m", "vcmd.cli.main", "run", str(ROOT / "config" / cfg_name),
                           "--scan", scan, "--duration", str(CUT_S + seconds), "--record", str(full)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"vcmd run failed: {proc.stderr}")
    rec = recording.read(full)
    keep = rec.data[:, 0] >= CUT_S
    cut = workdir / "cut.csv"
    recording.write_columns(cut, rec.columns, [rec.data[keep, j] for j in range(len(rec.columns))])
    return cut


def score(t: np.ndarray, x: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    e = x - truth
    late = t - t[0] >= SKIP_S
    off = np.nonzero(np.abs(e) > CONVERGED_M)[0]
    if len(off) and off[-1] == len(e) - 1:
        conv = float("inf")
    else:
        conv = float(t[off[-1] + 1] - t[0]) if len(off) else 0.0
    return float(np.sqrt(np.mean(e[late] ** 2))), float(np.max(np.abs(e[late]))), conv


def accuracy_table() -> None:
    print(f"recordings cut {CUT_S:g} s into a closed-loop run; errors [um] from {SKIP_S:g} s after the first row; "
          f"convergence: last sample off by more than {CONVERGED_M * 1e6:g} um [s]")
    head = "".join(f" | {p:^23s}" for p, _ in PATHS)
    print(f"{'case':27s}{head}")
    print(f"{'':27s}" + " | rms     max     conv   " * len(PATHS))
    for label, cfg_name, scan, seconds in CASES:
        with tempfile.TemporaryDirectory() as tmp:
            path = cut_recording(cfg_name, scan, seconds, Path(tmp))
            cfg = config.load(ROOT / "config" / cfg_name)
            rec = recording.read(path)
            truth = rec.find("x", "x")
            cells = []
            for _, kw in PATHS:
                t, x, _ = estimate(cfg, rec, "x", **kw)
                rms, mx, conv = score(t, x, truth)
                conv_s = "never" if conv == float("inf") else f"{conv:.2f}"
                cells.append(f" | {rms * 1e6:6.3f} {mx * 1e6:7.3f} {conv_s:>6s}")
            print(f"{label:27s}" + "".join(cells), flush=True)


def speed_table(seconds: float) -> None:
    """Wall time of each path per hour of 10 kHz samples, on a synthetic recording of
    ``seconds`` (a sine current through the biflex model, converter noise)."""
    from vcmd.recording import Recording

    cfg = config.load(ROOT / "config" / "sim-xy.yaml")
    n = int(seconds * cfg.loop.rate_hz)
    rng = np.random.default_rng(1)
    t = np.arange(n) / cfg.loop.rate_hz
    i = 0.1 * np.sin(2 * np.pi * t) + 7.6e-5 * rng.standard_normal(n)
    v = 9.1 * i + 6e-4 * rng.standard_normal(n)
    rec = Recording(path="synthetic.csv", columns=["t_s", "v_V", "i_A"], data=np.column_stack((t, v, i)))
    print(f"\nspeed: {n / 1e6:.1f} M samples ({seconds:g} s at 10 kHz), wall seconds per hour of recording")
    for name, kw in PATHS:
        t0 = time.perf_counter()
        estimate(cfg, rec, "x", **kw)
        wall = time.perf_counter() - t0
        print(f"  {name:9s} {wall:7.2f} s for {seconds:g} s -> {wall * 3600 / seconds:6.1f} s per hour", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speed", action="store_true", help="also time each path on a synthetic recording")
    ap.add_argument("--speed-seconds", type=float, default=600.0, help="its length [s] (3600: a whole hour)")
    args = ap.parse_args()
    accuracy_table()
    if args.speed:
        speed_table(args.speed_seconds)


if __name__ == "__main__":
    main()
