"""Cycle cost of the can402 driver per axis: read() + write() with the SYNC/PDO round trip.

Runs the driver against emulated drives on python-can's ``virtual`` bus, in
lockstep, with 1, 2 and 4 drives enabled and carrying a small current, and
prints percentiles of

* ``wall``: the round trip as the control loop sees it - SYNC out, every
  TPDO in, every RPDO out. On the virtual bus this includes the emulated
  drives' own work (plant step, PDO packing) done in this process under the
  same GIL; on a real bus that work happens in the drives;
* ``host cpu``: the CPU time of the calling thread only (``thread_time``),
  i.e. what the driver itself costs the loop, with the drives' thread
  excluded.

Not a timed test: it prints a table. Usage::

    /work/venv/bin/python benchmarks/bench_can402.py [--cycles 5000] [--rate-hz 1000]
"""

from __future__ import annotations

import argparse
import time
import uuid

from vcmd.hal.can402 import Can402Driver
from vcmd.schema import LineMap, build

PERCENTILES = (50, 90, 99, 99.9)
CHANNELS = ("a", "b", "c", "d")


def make_driver(n_axes: int, dt: float) -> Can402Driver:
    nodes = {ch: 5 + k for k, ch in enumerate(CHANNELS[:n_axes])}
    options = build(Can402Driver.Options, {
        "interface": "virtual", "channel": f"bench-{uuid.uuid4().hex[:8]}", "nodes": nodes,
        "emulate": True, "tpdo_timeout_s": 0.05, "sync_timeout_s": 0.5,
        "drive_heartbeat_consumer_s": 0.5, "heartbeat_timeout_s": 0.5,
        "emulation": {"stage": None, "channels": {ch: {
            "coil": {"resistance_ohm": 9.1, "inductance_h": 0.0042, "force_constant_n_per_a": 8.81},
            "stage": {"stiffness_n_per_m": 3688.0, "damping_n_s_per_m": 3.91, "mass_kg": 6.335}}
            for ch in nodes}},
    }, LineMap(None, None))
    return Can402Driver(options, list(nodes), dt=dt)


def percentile(sorted_values: list[float], p: float) -> float:
    k = min(len(sorted_values) - 1, max(0, int(round(p / 100.0 * (len(sorted_values) - 1)))))
    return sorted_values[k]


def measure(n_axes: int, cycles: int, dt: float) -> tuple[list[float], list[float]]:
    drv = make_driver(n_axes, dt)
    drv.open()
    try:
        amps = [0.01] * n_axes
        drv.enable()
        for _ in range(20):                         # walk the state machine to OPERATION ENABLED
            drv.read()
            drv.write(amps)
        wall, cpu = [], []
        for _ in range(cycles):
            w0, c0 = time.perf_counter(), time.thread_time()
            drv.read()
            drv.write(amps)
            cpu.append(time.thread_time() - c0)
            wall.append(time.perf_counter() - w0)
        return sorted(wall), sorted(cpu)
    finally:
        drv.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=5000)
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    args = parser.parse_args()
    dt = 1.0 / args.rate_hz
    head = " ".join(f"{'p' + format(p, 'g'):>8}" for p in PERCENTILES)
    print(f"can402 cycle cost on the virtual bus, {args.cycles} cycles, lockstep (times in us)")
    print(f"{'axes':>4} {'what':<18} {head} {'max':>8}")
    for n in (1, 2, 4):
        wall, cpu = measure(n, args.cycles, dt)
        for label, values, div in (("wall / cycle", wall, 1), ("wall / axis", wall, n),
                                   ("host cpu / cycle", cpu, 1), ("host cpu / axis", cpu, n)):
            cells = " ".join(f"{percentile(values, p) * 1e6 / div:8.1f}" for p in PERCENTILES)
            print(f"{n:>4} {label:<18} {cells} {values[-1] * 1e6 / div:8.1f}")
    print(f"budget at {args.rate_hz:g} Hz: {dt * 1e6:.0f} us per cycle for the whole tick")


if __name__ == "__main__":
    main()
