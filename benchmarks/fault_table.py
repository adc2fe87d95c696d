"""Re-measure docs/faults.md's table: each injected fault, what latched, and how many ticks it took.

Runs every case of tests/test_faults.py (the same configs, scan and injection time) through
``vcmd run`` in virtual time and prints the detection latency beside the documented budget.
Virtual time makes the figures exact and repeatable: the same on any machine.

    python benchmarks/fault_table.py [--estimator KEY=VALUE ...]

``--estimator track_force=false`` runs the same table with that estimator option on every axis:
there, the model check alone (its ticks against the shipped estimator's budgets, which it misses
for the faults the force-step detector finds first; docs/faults.md).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.test_faults import AT_S, BUDGET, CASES, DT, faulted_config, run_faulted  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--estimator", action="append", default=[], metavar="KEY=VALUE",
                   help="an estimator option for every axis, e.g. track_force=false")
    args = p.parse_args(argv)
    extra_keys = "".join(f", {kv.split('=', 1)[0]}: {kv.split('=', 1)[1]}" for kv in args.estimator)

    def config_text(kind, axis, extra):
        return faulted_config(kind, axis, extra).replace("estimator: {kind: kalman", "estimator: {kind: kalman" + extra_keys)

    start = int(round(AT_S / DT))
    print(f"{'fault':18s} {'detected as':22s} {'ticks':>6s} {'budget':>6s}  held")
    held = True
    with tempfile.TemporaryDirectory() as tmp:
        for kind, axis, extra, cause in CASES:
            budget = BUDGET[kind]
            result, _ = run_faulted(config_text(kind, axis, extra), Path(tmp))
            first = next((f for f in result.faults if f.axis == axis), None)
            if first is None:
                print(f"{kind:18s} {'(not detected)':22s} {'-':>6s} {budget:6d}  NO")
                held = False
                continue
            ticks = first.tick - start
            ok = str(first.cause) == cause and 0 <= ticks <= budget
            held &= ok
            print(f"{kind:18s} {str(first.cause):22s} {ticks:6d} {budget:6d}  {'yes' if ok else 'NO'}")
    print("every budget held" if held else "a budget was NOT held")
    return 0 if held else 1


if __name__ == "__main__":
    sys.exit(main())
