"""Make a CPU slower, to try vcmd's rate check as on a machine too slow for its rate.

A SCHED_FIFO 90 thread, pinned to CPU 1, takes SHARE of every 200 us for itself (busy), so
whatever runs on CPU 1 - even at SCHED_FIFO 80, as vcmd's loop does - gets the rest, in
slices, with the wake-up jitter of a busy machine. Needs root (SCHED_FIFO)::

    python benchmarks/slow_cpu.py 0.7 60 &        # CPU 1 keeps 30 % for 60 s
    taskset -c 1 vcmd serve config/sim-xy.yaml --socket /tmp/v.sock &
    vcmctl --socket /tmp/v.sock enable            # refused: "10 kHz needs a tick under ..."
"""
import os
import sys
import time

share = float(sys.argv[1]) if len(sys.argv) > 1 else 0.6
seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 30
os.sched_setaffinity(0, {1})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
slot = 200e-6
end = time.monotonic() + seconds
while time.monotonic() < end:
    t0 = time.monotonic()
    while time.monotonic() - t0 < slot * share:
        pass
    time.sleep(slot * (1 - share))
