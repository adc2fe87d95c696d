"""Where in frequency a recording's estimate error lies: its RMS per band, per axis.

The estimate error ``xhat - x`` (x the simulator's true position, so a recording of the ``sim``
driver) over the enabled rows after ``--skip`` seconds, by Welch's method, summed over bands
around the stage's resonance (from the config's model: sqrt(k / m)). A figure of the realistic
bench is one number; this says which physics it is. On sim-xy with 5 mN of floor vibration,
78-83 % of the error's power is within 0.85-1.15 of the resonance: the observer's own error
dynamics ringing at the stage's Q, not a slow drift (benchmarks/README.md, "Stop 28").

    vcmd run CONFIG --scan circle:diameter=2mm,frequency=0.15Hz --duration 20 --record rec.csv
    python benchmarks/error_spectrum.py CONFIG rec.csv
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from scipy.signal import welch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from vcmd import config, recording  # noqa: E402
from vcmd.errors import VcmdError  # noqa: E402

#: band edges as multiples of the resonance
EDGES = (0.0, 0.13, 0.5, 0.85, 1.15, 1.6, 2.6, 8.0)


def bands_um(err: np.ndarray, fs: float, f_res: float) -> tuple[float, list[tuple[float, float, float, float]]]:
    """The RMS [um] of ``err`` less its mean, from its spectrum, and ``(lo_hz, hi_hz, rms_um,
    share)`` per band of ``EDGES``, the last one up to Nyquist: the bands' powers add up to it."""
    f, psd = welch(err - err.mean(), fs=fs, nperseg=min(len(err), 2 ** 16))
    total = float(np.trapezoid(psd, f))
    out = []
    edges = [e * f_res for e in EDGES] + [fs / 2]
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (f >= lo) & (f < hi)
        power = float(np.trapezoid(psd[m], f[m])) if m.sum() > 1 else 0.0
        out.append((lo, hi, math.sqrt(power) * 1e6, power / total if total > 0 else 0.0))
    return math.sqrt(total) * 1e6, out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config", type=Path, help="the config the recording was made with (its model gives the resonance)")
    p.add_argument("recording", type=Path, help="a vcmd run --record CSV of the sim driver (it has x_m)")
    p.add_argument("--skip", type=float, default=1.0, help="seconds after the enable left out (default: 1)")
    args = p.parse_args(argv)
    if not math.isfinite(args.skip) or args.skip < 0:
        p.error(f"--skip {args.skip}: a finite number of seconds, 0 or more")
    try:
        cfg = config.load(args.config)
        rec = recording.read(args.recording)
        t, dt = rec.time_axis()
        rows = []
        for axis in rec.axes():
            if axis not in cfg.axes:
                raise VcmdError(f"{args.config} has no axis {axis!r} (the recording's: {', '.join(rec.axes())})")
            x = rec.find("x", axis, required=False)
            if x is None:
                raise VcmdError(f"{args.recording}: no {axis}.x_m column: a recording of the sim driver has it")
            on = rec.find("enabled", axis) > 0.5
            if not on.any():
                raise VcmdError(f"{args.recording}: axis {axis} is never enabled")
            first = int(np.nonzero(on)[0][0])
            keep = np.zeros_like(on)
            keep[first:] = on[first:] & (t[first:] >= t[first] + args.skip)
            if keep.sum() < 1024:
                raise VcmdError(f"{args.recording}: under 1024 enabled rows after --skip {args.skip:g} s on {axis}")
            stage = cfg.axes[axis].stage
            f_res = math.sqrt(stage.stiffness_n_per_m / stage.mass_kg) / (2 * math.pi)
            err = (rec.find("xhat", axis) - x)[keep]
            total, bands = bands_um(err, 1.0 / dt, f_res)
            rows.append(f"| {axis} | all (mean {float(np.mean(err)) * 1e6:+.3f} um; resonance {f_res:.2f} Hz) "
                        f"| {total:.3f} | 100 % |")
            rows += [f"| {axis} | {lo:.2f}-{hi:.2f} | {rms:.3f} | {share * 100:.1f} % |" for lo, hi, rms, share in bands]
        print(f"{args.recording}: estimate error xhat - x by band, after {args.skip:g} s enabled (Welch)")
        print("| axis | band Hz | RMS um | share of power |")
        print("|---|---|---|---|")
        print("\n".join(rows))
    except (VcmdError, OSError) as err:
        print(f"error_spectrum.py: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
