"""What the force-step detector costs the tick on a coil warmer than its model (issue 13's real-time
budget, issue 14's warm coil).

A coil warmer than commissioning measured leaves innovations of one sign while dR converges, so
the detector's CUSUM raises an alarm every few ms for about a second, and every alarm dates a
step over the kept innovations (``vcmd.kernel.estimator._date_step``) before refusing it as a
change of R. That one tick's compiled call is what a real-time loop must fit in its period.

On sim-xy with the true coils 3 % above the model (``--warm``), circle at 0.15 Hz, virtual time:
  * alarms raised in ``--ticks`` ticks (both axes);
  * the compiled call for both axes (``kernel.tick.control_tick``), p50 and max, on the ticks
    with an alarm and on the others;
  * ``_date_step`` alone, on a copy of the workspace taken at the first alarm, mean of 200.

    python benchmarks/bench_force_step.py [--ticks 30000] [--warm 1.03]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from vcmd import bench, config
from vcmd.kernel import estimator, layout as L
from vcmd.kernel.compile import warm_up

ROOT = Path(__file__).resolve().parent.parent
SCAN = "circle:diameter=2mm,frequency=0.15Hz"


def warm_config(factor: float) -> config.Config:
    base = yaml.safe_load((ROOT / "config" / "sim-xy.yaml").read_text(encoding="utf-8"))
    resistance = base["axes"]["x"]["coil"]["resistance_ohm"]
    base["devices"]["plant"]["channels"] = {ch: {"coil": {"resistance_ohm": resistance * factor}}
                                            for ch in ("x", "y")}
    return config.loads(yaml.safe_dump(base))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ticks", type=int, default=30_000)
    p.add_argument("--warm", type=float, default=1.03, help="true coil resistance / the model's")
    args = p.parse_args(argv)
    warm_up()
    controller, devices, telemetry = bench._controller(warm_config(args.warm), virtual=True)
    telemetry.start()
    ws, bases = controller.ws, [a.base for a in controller.axes]
    kernel = controller._control_tick
    cost = np.empty(args.ticks)
    alarm = np.zeros(args.ticks, dtype=bool)
    snapshot = None
    clock = time.perf_counter_ns
    try:
        bench._start(controller, SCAN)

        def timed(ws_, ring, slot, t):
            before = [max(ws[b + L.EST_CUSUM_HI], ws[b + L.EST_CUSUM_LO]) for b in bases]
            copy_before = ws.copy()
            t0 = clock()
            found = kernel(ws_, ring, slot, t)
            cost[k] = (clock() - t0) * 1e-3
            # an alarm: a CUSUM past half its limit before, both sides reset after
            for b, was in zip(bases, before):
                if was > 0.5 * ws[b + L.EST_CUSUM_LIMIT] and ws[b + L.EST_CUSUM_HI] == 0.0 \
                        and ws[b + L.EST_CUSUM_LO] == 0.0:
                    alarm[k] = True
                    nonlocal snapshot
                    if snapshot is None and copy_before[b + L.EST_HIST_N] >= L.STEP_HISTORY:
                        snapshot = (copy_before, b)
            return found
        controller._control_tick = timed
        for k in range(args.ticks):
            controller.tick()
    finally:
        telemetry.stop()
        for dev in devices.values():
            dev.close()
    print(f"sim-xy, coils x{args.warm:g} of the model, {SCAN}, {args.ticks} ticks in virtual time")
    print(f"alarms (both axes): {int(alarm.sum())}")
    for name, part in (("with an alarm", cost[alarm]), ("without", cost[~alarm])):
        if len(part):
            print(f"compiled call, both axes, ticks {name:13s}: p50 {np.median(part):6.2f} us, "
                  f"max {part.max():7.1f} us ({len(part)} ticks)")
    if snapshot is not None:
        ws0, b = snapshot
        st = b + L.EST_STEP
        step = (ws0[st], ws0[st + 1], ws0[st + 2], ws0[st + 3], ws0[st + 10], ws0[st + 11], ws0[st + 8],
                ws0[b + L.EST_K0], ws0[b + L.EST_K1], ws0[b + L.EST_K2], ws0[b + L.EST_K3])
        scratch = ws0.copy()
        estimator._date_step(scratch, b, *step)
        t0 = time.perf_counter()
        for _ in range(200):
            scratch[:] = ws0
            estimator._date_step(scratch, b, *step)
        print(f"_date_step alone, 512 innovations kept: {(time.perf_counter() - t0) / 200 * 1e6:.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
