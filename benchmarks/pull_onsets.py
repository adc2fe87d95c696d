"""A cable pull at every onset of a brisk scan's first seconds: which the estimator finds.

A force step shows in the back-EMF only during its transient, so the force-step detector has one
chance at each edge, and a missed edge stays in the estimate for good. Early in a brisk scan the
stiffness filter (``track_stiffness``), as it starts to learn, competes with the detector for the
same innovations. This puts a 0.2 N pull (held 1 s) on x of the test suite's small sim-xy at each
onset of a grid, on the 5/4 Hz Lissajous, and prints x's estimate RMS over the run for dk held
beside dk tracked (the default since stop 29, where dk starts only on evidence of a stiffness
error), in one run. Virtual time: the figures are exact and the same on any machine.

    python benchmarks/pull_onsets.py                            # 0.4 to 2.0 s every 50 ms, 3 s runs
    python benchmarks/pull_onsets.py --from 1.1 --to 1.4 --step 0.01
    python benchmarks/pull_onsets.py --estimator 'stiffness_evidence_sigma2: 0'
                                                                # the tracked column with other keys
                                                                # (here: dk learning from the start)

A row is "missed" when the RMS passes --missed (15 um: the pull alone is 54 um off while it lasts;
its transients, when found, 1-4 um). tests/test_stiffness_gate.py pins six of its cells (0.8 and
1.2 s, held, tracked and tracked from the start).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.conftest import SMALL_XY  # noqa: E402
from vcmd import config  # noqa: E402
from vcmd.errors import VcmdError  # noqa: E402
from vcmd.job import resolve_scan, run_job  # noqa: E402

LISSAJOUS = "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz"
#: a grid larger than this is a typo (each onset is two runs of about a second)
MAX_ONSETS = 2000


def pulled(at_s: float, force_n: float, hold_s: float, estimator: dict) -> config.Config:
    """The small sim-xy with a pull on x's true plant and ``estimator`` keys on every axis."""
    data = yaml.safe_load(SMALL_XY)
    data["devices"]["plant"]["faults"] = [{"kind": "disturbance", "channel": "x", "at_s": at_s,
                                           "duration_s": hold_s, "force_n": force_n}]
    for axis in data["axes"].values():
        axis["estimator"] = {**axis["estimator"], **estimator}
    return config.loads(yaml.safe_dump(data))


def estimate_rms_um(cfg: config.Config, seconds: float) -> tuple[float, str]:
    result = run_job(cfg, resolve_scan(cfg, LISSAJOUS, seconds), virtual=True)
    faults = ", ".join(f"{f.axis}: {f.cause}" for f in result.faults) or "none"
    return result.summary["axes"]["x"]["estimate_error_rms_m"] * 1e6, faults


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--from", dest="first", type=float, default=0.4, help="first onset [s] (default 0.4)")
    p.add_argument("--to", dest="last", type=float, default=2.0, help="last onset [s] (default 2.0)")
    p.add_argument("--step", type=float, default=0.05, help="between onsets [s] (default 0.05)")
    p.add_argument("--force", type=float, default=0.2, help="the pull [N] (default 0.2)")
    p.add_argument("--hold", type=float, default=1.0, help="how long it is held [s] (default 1)")
    p.add_argument("--seconds", type=float, default=3.0, help="length of each run [s] (default 3)")
    p.add_argument("--missed", type=float, default=15.0, help="RMS above which a row is missed [um] (default 15)")
    p.add_argument("--estimator", metavar="KEYS", default="",
                   help="more estimator keys for the tracked column, YAML flow style without the braces")
    args = p.parse_args(argv)
    for name in ("first", "last", "step", "force", "hold", "seconds", "missed"):
        if not math.isfinite(getattr(args, name)):
            p.error(f"--{ {'first': 'from', 'last': 'to'}.get(name, name)} must be a finite number")
    if not 0 < args.first <= args.last or args.step <= 0:
        p.error("onsets: 0 < --from <= --to, --step > 0")
    if args.seconds <= 0 or args.hold <= 0 or args.missed <= 0:
        p.error("--seconds, --hold and --missed must be > 0")
    if args.first >= args.seconds:
        p.error(f"--from {args.first:g} s is past the run's end (--seconds {args.seconds:g})")
    last = min(args.last, args.seconds)
    n = int(math.floor((last - args.first) / args.step + 1e-9)) + 1
    if n > MAX_ONSETS:
        p.error(f"{n} onsets; at most {MAX_ONSETS} (a larger --step, or a shorter span)")
    try:
        extra = config.estimator_keys(args.estimator)
    except VcmdError as err:
        p.error(f"--estimator: {err}")
    if "track_stiffness" in extra:
        p.error("--estimator: the tracked column has track_stiffness on already; give the other keys")
    columns = {"dk held": {"track_stiffness": False}, "dk tracked": {"track_stiffness": True, **extra}}
    try:
        for estimator in columns.values():       # (a bad key is one line, before the first run)
            pulled(args.first, args.force, args.hold, estimator)
    except VcmdError as exc:
        p.error(str(exc))

    onsets = [round(args.first + k * args.step, 6) for k in range(n)]
    onsets = [t for t in onsets if t < args.seconds]
    print(f"{args.force:g} N on x for {args.hold:g} s, 5/4 Hz Lissajous, {args.seconds:g} s runs; "
          f"x estimate RMS [um]; tracked: {columns['dk tracked']}")
    print("| onset s | " + " | ".join(columns) + " | faults (tracked) |")
    print("|---|" + "---|" * len(columns) + "---|")
    missed = {name: 0 for name in columns}
    for k, at in enumerate(onsets, 1):
        cells = []
        faults = ""
        for name, estimator in columns.items():
            rms, faults = estimate_rms_um(pulled(at, args.force, args.hold, estimator), args.seconds)
            if rms > args.missed:
                missed[name] += 1
            cells.append(f"**{rms:.2f}**" if rms > args.missed else f"{rms:.2f}")
        print(f"| {at:.3f} | " + " | ".join(cells) + f" | {faults} |", flush=True)
        print(f"[{k}/{len(onsets)}]", file=sys.stderr, flush=True)
    print()
    print("missed (over %g um): " % args.missed + ", ".join(f"{name} {m} of {len(onsets)}" for name, m in missed.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
