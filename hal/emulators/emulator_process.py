"""What the emulators share when they run as processes of their own, standing in for firmware.

A serial board or a CAN drive has a processor of its own: nothing the host does delays its
sample clock, its answers or its watchdogs. An emulator in a Python process on the host's CPUs
can only come close. It asks for a CPU of its own and a SCHED_FIFO priority above the host
loop's 80, and it takes its start-up heap out of the collector's sight. Without that, a host at
SCHED_FIFO starting up on a busy two-CPU machine kept an emulated drive from reading a SYNC for
49 ms: not what a drive does, and a fault the test had not asked for.

Events are JSON lines on stdout, stamped with ``time.monotonic()`` (comparable across
processes on one machine), which is how the tests watch an emulator from outside.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import threading
import time
from typing import Callable, TextIO

#: above the host loop's default SCHED_FIFO priority (80): the firmware is never the one waiting
FIRMWARE_PRIORITY = 90


def event_emitter(stream: TextIO) -> Callable[..., None]:
    """``emit(event, **info)``: one JSON line per event, whole lines even from several threads."""
    lock = threading.Lock()

    def emit(event: str, **info) -> None:
        line = json.dumps({"event": event, "t": time.monotonic(), **info}) + "\n"
        with lock:
            stream.write(line)
            stream.flush()
    return emit


def add_scheduling_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """``--priority N`` and ``--cpu K``, with the same meaning for every emulator."""
    parser.add_argument("--priority", type=int, default=FIRMWARE_PRIORITY, metavar="N",
                        help=f"ask for SCHED_FIFO priority N, above the host loop's 80, as {what} has its own "
                             f"CPU (0: do not ask; a refusal is reported, not fatal; default {FIRMWARE_PRIORITY})")
    parser.add_argument("--cpu", type=int, metavar="K", help="pin the emulator to CPU K")


def run_like_firmware(prog: str, args: argparse.Namespace, emit: Callable[..., None]) -> None:
    """Pin, raise the priority and freeze the heap; call before the emulator starts its threads,
    which inherit the scheduling. A CPU that cannot be had is fatal (the user asked for it by
    number); a refused priority is an event, as on a machine without LimitRTPRIO."""
    # firmware is compiled before it runs: the plant's compiled step is loaded (or built) now,
    # not at the first SYNC or frame, which would then be answered a second late
    from vcmd.kernel.compile import warm_up
    warm_up()
    if args.cpu is not None:
        try:
            os.sched_setaffinity(0, {args.cpu})
        except (OSError, ValueError) as err:
            raise SystemExit(f"{prog}: cannot pin to CPU {args.cpu}: {err}") from None
    if args.priority:
        from vcmd.clock import apply_realtime
        from vcmd.config import RealtimeConfig

        report = apply_realtime(RealtimeConfig(priority=args.priority, lock_memory=False))
        emit("scheduling", **report.as_dict())
    gc.collect()
    gc.freeze()                              # no long collector pauses in the firmware's clock
