"""Faults over a spread of motions: ticks from injection to latch, and the stage's excursion.

docs/faults.md's first table is one scan (a 1 Hz circle, the fault at 0.6 s). This runs each
fault on the spread of tests/test_faults.py (hold, a slow and a fast circle, a Lissajous, a
raster), on x and on y, at all three injection times (0.8371 s is mid-acceleration on the
Lissajous), 1.6 s each in virtual time. It prints per case the cause latched, the ticks it took
and the stage's worst distance from its path between injection and latch (what a user cares
about); then per fault the causes seen, the median and worst ticks over the moving scans beside
the budget tests/test_faults.py asserts, the worst excursion, and what a hold does.

    python benchmarks/fault_spread.py                      # every fault of the spread
    python benchmarks/fault_spread.py stuck open_coil      # some
    python benchmarks/fault_spread.py --no-track-force     # the estimator's force state off
    python benchmarks/fault_spread.py --estimator 'track_stiffness: false'  # dk held, the default until stop 29
    python benchmarks/fault_spread.py stuck --scans circle --times 2.5,4,6 --seconds 10
                                                           # later injections, longer runs
    python benchmarks/fault_spread.py --no-track-force --silent-amplifier supply_collapse open_coil
                                                           # the amplifier check alone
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

from tests.test_faults import (DT, SILENT_AMPLIFIER, SPREAD, SPREAD_CASES, SPREAD_RUN_S, SPREAD_TIMES,  # noqa: E402
                               faulted_config)
from vcmd import config, recording  # noqa: E402
from vcmd.errors import VcmdError  # noqa: E402
from vcmd.job import resolve_scan, run_job  # noqa: E402


def main() -> int:
    cases = {c[0]: c for c in SPREAD_CASES}
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("faults", nargs="*", default=list(cases), help=f"fault kinds (default: all: {', '.join(cases)})")
    p.add_argument("--no-track-force", action="store_true",
                   help="with the estimator's force state off (estimator.track_force: false): the "
                        "model check alone")
    p.add_argument("--estimator", metavar="KEYS", default="",
                   help="estimator keys added to every axis's estimator block, YAML flow style without "
                        "the braces, e.g. 'track_stiffness: true, stiffness_bound: 0.25' (the spread with "
                        "an opt-in state on)")
    p.add_argument("--silent-amplifier", action="store_true",
                   help="the simulated amplifier reports no undervoltage of its own "
                        "(amplifier.undervoltage_fraction: 0): vcmd's amplifier check alone")
    p.add_argument("--scans", default=",".join(SPREAD),
                   help=f"scans of the spread, comma-separated (default: all: {', '.join(SPREAD)})")
    p.add_argument("--times", default=",".join(f"{t:g}" for t in SPREAD_TIMES),
                   help="injection times [s], comma-separated (default: the spread's)")
    p.add_argument("--seconds", type=float, default=SPREAD_RUN_S,
                   help=f"length of each run [s] (default {SPREAD_RUN_S:g}, the spread's)")
    args = p.parse_args()
    unknown = [k for k in args.faults if k not in cases]
    if unknown:
        p.error(f"no fault {unknown[0]!r} in the spread; faults: {', '.join(cases)}")
    scans = {name.strip(): SPREAD.get(name.strip()) for name in args.scans.split(",") if name.strip()}
    if None in scans.values():
        p.error(f"no scan {next(n for n, v in scans.items() if v is None)!r} in the spread; scans: {', '.join(SPREAD)}")
    try:
        times = [float(t) for t in args.times.split(",") if t.strip()]
    except ValueError:
        p.error(f"--times: numbers in seconds, comma-separated, not {args.times!r}")
    if not times or any(not 0.0 < t < args.seconds for t in times):
        p.error(f"--times: each within the run, 0 < t < --seconds ({args.seconds:g} s)")
    def case_config(kind: str, axis: str, at_s: float) -> str:
        """The case's config text with the options asked for."""
        text = faulted_config(kind, axis, cases[kind][1], at_s=at_s)
        if args.silent_amplifier:
            text = text.replace(*SILENT_AMPLIFIER)
        if args.no_track_force:
            text = text.replace("estimator: {kind: kalman", "estimator: {kind: kalman, track_force: false")
        if args.estimator:
            text = text.replace("estimator: {kind: kalman", "estimator: {kind: kalman, " + args.estimator)
        return text

    # (checked once, up front: a bad option is one line here, not a traceback after the first case)
    try:
        config.loads(case_config(args.faults[0], "x", times[0]))
    except VcmdError as exc:
        p.error(f"the options give no valid config: {exc}")
    summary = {}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rec.csv"
        for kind in args.faults:
            _, _, _, budget, _ = cases[kind]
            rows = []
            for (name, scan), axis, at_s in itertools.product(scans.items(), "xy", times):
                cfg = config.loads(case_config(kind, axis, at_s))
                result = run_job(cfg, resolve_scan(cfg, scan, args.seconds), virtual=True, record=str(out))
                rec = recording.read(out)
                first = next((f for f in result.faults if f.axis == axis), None)
                k0 = int(round(at_s / DT))
                k1 = first.tick if first else len(rec.data) - 1
                path = rec.find("x", axis)[k0:k1 + 1] - rec.find("r", axis)[k0:k1 + 1]
                excursion = float(np.nanmax(np.abs(path))) if np.isfinite(path).any() else 0.0   # (a timeout: NaN)
                ticks = first.tick - k0 if first else None
                cause = str(first.cause) if first else None
                print(f"{kind:18s} {name:9s} {axis} at {at_s:6.4f} s: {cause or '(none)':26s} "
                      f"{'-' if ticks is None else ticks:>6} ticks, excursion {excursion * 1e6:7.1f} um", flush=True)
                rows.append((name, cause, ticks, excursion))
            summary[kind] = (budget, rows)
    print()
    print("| fault | latched as | moving scans: median / worst ticks | budget | worst excursion, moving | on a hold |")
    print("|---|---|---|---|---|---|")
    for kind, (budget, rows) in summary.items():
        moving = [r for r in rows if r[0] != "hold"]
        hold = [r for r in rows if r[0] == "hold"]
        causes = sorted({c for _, c, _, _ in rows if c})
        caught = [t for _, _, t, _ in moving if t is not None]
        missed = [n for n, _, t, _ in moving if t is None]
        ticks = (f"{statistics.median(caught):.0f} / {max(caught)}" if caught else "-")
        if missed:
            ticks += f"; not latched in {len(missed)} of {len(moving)} ({', '.join(sorted(set(missed)))})"
        hold_caught = [t for _, _, t, _ in hold if t is not None]
        if not hold:
            hold_text = "(not run)"
        elif len(hold_caught) == len(hold):
            hold_text = f"latched, {min(hold_caught)}-{max(hold_caught)} ticks"
        else:
            hold_text = f"not latched in {len(hold) - len(hold_caught)} of {len(hold)}"
        if hold:
            hold_text += f", within {max(e for *_, e in hold) * 1e6:.1f} um"
        excursion = f"{max(e for *_, e in moving) * 1e6:.1f} um" if moving else "(not run)"
        print(f"| `{kind}` | {', '.join(causes) or '-'} | {ticks} | {budget} | {excursion} | {hold_text} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
