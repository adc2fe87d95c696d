"""``vcmd bench CONFIG``: the per-tick cost of the loop, and real-time lateness beside a bare loop."""

from __future__ import annotations

import argparse
import json

from ..errors import VcmdError
from .common import parse_seconds, prepare_kernel

EPILOG = """\
examples:
  vcmd bench config/sim-xy.yaml                         # 20000 ticks, then 10 s of real time
  vcmd bench config/sim-xy.yaml --ticks 100000 --realtime-seconds 60 --json
  vcmd bench config/sim-xy.yaml --realtime-seconds 0    # cost only

The virtual-time part times the real loop tick by tick (and the device read inside it, so the cost
without the simulator's plant integration is shown too), then each stage on its own. The real-time
part runs the loop at the configured rate and then a bare loop that only waits for the same
deadlines: the machine's own jitter, beside vcmd's.
"""


#: the help's own text: the module docstring is written for the source, in reStructuredText
DESCRIPTION = "The per-tick cost of the loop, and its real-time lateness beside a bare loop."


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="measure the tick cost and the real-time lateness of the loop",
                       description=DESCRIPTION, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config")
    p.add_argument("--ticks", type=int, default=20_000, help="ticks in virtual time (default 20000)")
    p.add_argument("--realtime-seconds", default=10.0, metavar="S",
                   help="how long to run in real time, for vcmd and then the bare loop, in s or with a unit "
                        "(30, 500ms, 1min; default 10; 0: skip)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=run)


def run(args) -> int:
    from .. import bench, config

    args.realtime_seconds = parse_seconds(args.realtime_seconds, "--realtime-seconds")
    if args.ticks < 100:
        raise VcmdError(f"--ticks must be at least 100, got {args.ticks}")
    if not args.realtime_seconds >= 0:
        raise VcmdError(f"--realtime-seconds must be >= 0, got {args.realtime_seconds}")
    cfg = config.load(args.config)
    prepare_kernel()                        # a first run's compile, said and done before any timing
    report = bench.run(cfg, ticks=args.ticks, realtime_seconds=args.realtime_seconds)
    print(json.dumps(report) if args.json else bench.format_report(report))
    return 0
