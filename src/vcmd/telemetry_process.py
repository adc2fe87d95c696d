"""Telemetry with its writer in another process: in real time, and for every recording.

A writer *thread* shares the interpreter's lock with the control loop: while
it formats a chunk of CSV or folds statistics, the loop cannot run, and after
every sleep it must wait to take the lock back. Measured at 10 kHz
(benchmarks/bench_gil.py): p99 lateness 700 us with a writer thread against
100 us without one. A writer *process* shares nothing with the loop but
memory: the ring lives in a ``multiprocessing.shared_memory`` block, the
loop writes rows and its ``head`` into it exactly as before, and the writer
process drains it and advances ``tail`` there.

Everything else - the CSV format, the statistics, ``record_to`` while
running, ``last_rows``/``rows_since`` for status and watch streams - is
:class:`~vcmd.telemetry.Telemetry`'s own code, run on the shared ring; the
writer process is a ``Telemetry`` in consumer mode. It also watches its
parent: if the controller dies (SIGKILL), the writer drains what the loop
had pushed, flushes the recording and exits, so a crash loses nothing the
loop had pushed. In virtual time the ring is lossless: a full ring makes
the loop wait for the writer.
"""

from __future__ import annotations

import json
import os
import struct
import time
from multiprocessing import shared_memory
from typing import Sequence

import numpy as np

from .errors import RecordingError
from .telemetry import AxisStats, Telemetry

#: the only words the two processes both touch: head (the loop's), tail (the writer's), and
#: fsync requests (the loop's: a count, so that none is lost between two drains)
_CTL = struct.Struct("qqq")
_put_word = struct.Struct("q").pack_into       # one control word, format compiled once
_POLL_S = 0.005


class ProcessTelemetry(Telemetry):
    """A :class:`Telemetry` whose ring is shared memory and whose writer is a child process."""

    def __init__(self, axes: Sequence[str], capacity_rows: int, *, lossless: bool = False):
        # lossless (virtual time): a full ring makes the loop wait for the writer, as the
        # thread writer's does; otherwise (real time) a row that finds it full is counted lost
        super().__init__(axes, capacity_rows, lossless=lossless)
        size = _CTL.size + 8 * self.width * self.capacity
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self.buf = self._shm.buf[_CTL.size:]
        self._ctl = self._shm.buf[:_CTL.size]
        self._view = np.ndarray((self.capacity, self.width), dtype=np.float64, buffer=self.buf)
        _CTL.pack_into(self._ctl, 0, 0, 0, 0)
        self._tail_seen = 0
        self._fsync_requests = 0
        self._fsync_pending = False
        self.fsyncs = 0                            # what the writer did, known after stop()
        #: CPUs for the writer process (set before start(): the CPUs the loop was not pinned to);
        #: None: wherever it is started
        self.writer_cpus: list[int] | None = None
        self._conn = None
        self._proc = None
        self._pending_path: str | None = None

    # -- producer side (the loop) --------------------------------------------------------------
    @property
    def tail(self) -> int:
        return _CTL.unpack_from(self._ctl, 0)[1]

    @tail.setter
    def tail(self, value: int) -> None:          # Telemetry.__init__ sets it; the child owns it
        pass

    def push(self) -> None:
        """Copy ``self.row`` into the shared ring and publish the new head.

        Never blocks unless ``lossless``; then it waits for the writer, and stops waiting
        (counting the row lost) only if the writer process is gone.
        """
        head = self.head
        if head - self._tail_seen >= self.capacity:
            self._tail_seen = self.tail
            if head - self._tail_seen >= self.capacity and not self._wait_for_room(head):
                self.dropped += 1
                return
        self._pack(self.buf, (head % self.capacity) * self._row_bytes, *self.row)
        self.head = head + 1
        _put_word(self._ctl, 0, head + 1)
        if self._fsync_pending:
            self._fsync_pending = False
            self._fsync_requests += 1
            _put_word(self._ctl, 16, self._fsync_requests)

    def _wait_for_room(self, head: int) -> bool:
        if not self.lossless:
            return False
        while True:
            time.sleep(0.0002)
            self._tail_seen = self.tail
            if head - self._tail_seen < self.capacity:
                return True
            if self._proc is None or self._proc.poll() is not None:
                self.lossless = False            # nobody drains any more: do not wait for ever
                return False

    # -- the writer process --------------------------------------------------------------------
    def start(self) -> None:
        """Start the writer: ``python -m vcmd.telemetry_process``, JSON lines on its stdin/stdout.

        A plain subprocess rather than multiprocessing: no re-import of the parent's main
        module, so it works from any entry point (a console script, ``-m``, a test).
        """
        import subprocess
        import sys

        self._proc = subprocess.Popen(
            [sys.executable, "-m", "vcmd.telemetry_process", self._shm.name, str(self.capacity),
             json.dumps(self.axes), str(os.getpid()), json.dumps(self.writer_cpus)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self._send({"cmd": "record", "path": self._pending_path})

    def _send(self, request: dict) -> dict:
        try:
            self._proc.stdin.write(json.dumps(request) + "\n")
            self._proc.stdin.flush()
            line = self._proc.stdout.readline()
        except (BrokenPipeError, OSError):
            line = ""
        if not line:
            raise OSError(f"the telemetry writer process ended (exit code {self._proc.poll()})")
        reply = json.loads(line)
        if "error" in reply:
            raise RecordingError(reply["error"])
        return reply

    def record_to(self, path: str | None) -> None:
        """Start or stop the CSV recording; the writer process opens and closes the file."""
        if self._proc is None:                    # before start(): the child opens it at start
            self._pending_path = path
            self.path = path
            return
        reply = self._send({"cmd": "record", "path": path})
        self.path = path
        self.rows_recorded = reply["rows"]

    def drain(self, max_rows: int | None = None) -> int:
        return 0                                  # the writer process drains

    def flush_soon(self) -> None:
        """A fault: the writer process fsyncs the recording once the fault's row is in the ring.

        The fault is latched mid-tick and its row pushed at the tick's end, so the request is
        published by the next push(), after that row: a drain in between cannot fsync without it.
        """
        self._fsync_pending = True

    def stop(self) -> None:
        """Let the writer drain everything, collect its statistics, release the shared ring.

        The writer is ended and the ring released whatever happens on the way (an exception
        while waiting for the writer's reply included): a ring left behind is a leaked segment,
        and ``SharedMemory.__del__`` prints a traceback at exit.
        """
        try:
            if self._proc is not None:
                try:
                    reply = self._send({"cmd": "stop"})
                    self.rows_recorded = reply["rows"]
                    self.write_error = reply.get("write_error")
                    self.fsyncs = reply.get("fsyncs", 0)
                    for axis, values in reply["stats"].items():
                        st = AxisStats()
                        st.__dict__.update(values)
                        self.stats[axis] = st
                except OSError:
                    pass
        finally:
            proc, self._proc = self._proc, None
            if proc is not None:
                try:
                    proc.stdin.close()           # one that missed the stop drains and ends on EOF
                except OSError:
                    pass
                try:
                    proc.wait(timeout=5.0)
                except Exception:  # noqa: BLE001 - a stuck writer must not keep the controller from exiting
                    proc.kill()
                proc.stdout.close()
            self.path = None
            self._release()

    def _release(self) -> None:
        if self._shm is not None:
            self._view = None
            self.buf = self._ctl = None
            try:
                self._shm.close()
                self._shm.unlink()
            except (FileNotFoundError, BufferError):
                pass
            self._shm = None


class _SharedRing(Telemetry):
    """The writer process's view: ``Telemetry``'s drain, stats and CSV code on the shared ring."""

    def __init__(self, shm: shared_memory.SharedMemory, axes: list[str], capacity: int):
        super().__init__(axes, capacity, lossless=False)
        self._ctl = shm.buf[:_CTL.size]
        self.buf = shm.buf[_CTL.size:]
        self._view = np.ndarray((self.capacity, self.width), dtype=np.float64, buffer=self.buf)
        self._fsync_seen = 0
        self.fsyncs = 0                            # done, reported at stop

    def drain(self, max_rows: int | None = None) -> int:
        requests = _CTL.unpack_from(self._ctl, 0)[2]
        if requests != self._fsync_seen:          # the loop latched a fault: fsync what follows
            self._fsync_seen = requests
            self._fsync = True
        pending = self._fsync
        n = super().drain(max_rows)
        if pending and not self._fsync:
            self.fsyncs += 1
        return n

    @property
    def head(self) -> int:
        return _CTL.unpack_from(self._ctl, 0)[0]

    @head.setter
    def head(self, value: int) -> None:          # the loop owns it
        pass

    @property
    def tail(self) -> int:
        return _CTL.unpack_from(self._ctl, 0)[1]

    @tail.setter
    def tail(self, value: int) -> None:
        if getattr(self, "_ctl", None) is not None:          # not while Telemetry.__init__ runs
            _put_word(self._ctl, 8, value)


def _become_a_writer(cpus: list[int] | None) -> None:
    """Leave the loop's signals, priority and CPU to the loop.

    The writer is started by the loop's thread and inherits all three. Signals: a Ctrl-C (to
    the terminal's process group) or systemd's SIGTERM (to the unit's cgroup) must not kill it
    before it has drained the ring; it ends when the loop's pipe closes, on every exit path.
    Priority: CSV formatting at the loop's SCHED_FIFO would compete with the loop for a CPU,
    and no interpreter lock is shared any more. CPU: ``cpus`` are the ones the loop was not
    pinned to (``loop.realtime.cpus``), so the formatting keeps off the CPU set aside for it.
    """
    import signal

    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, signal.SIG_IGN)
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
        except OSError:                          # not in this cpuset: stay where it is
            pass


def _writer_main(shm_name: str, capacity: int, axes: list[str], parent_pid: int,
                 cpus: list[int] | None = None) -> int:
    """The writer process: drain the shared ring; obey JSON requests on stdin; reply on stdout."""
    import select
    import sys
    from multiprocessing import resource_tracker

    _become_a_writer(cpus)
    shm = shared_memory.SharedMemory(name=shm_name)
    try:
        # the parent owns the segment and unlinks it; the child must not count it as its own
        resource_tracker.unregister(shm._name, "shared_memory")
    except (KeyError, ValueError, AttributeError):
        pass
    ring = _SharedRing(shm, axes, capacity)

    def reply(obj: dict) -> None:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()

    try:
        while True:
            while ring.drain():
                pass
            ready, _, _ = select.select([sys.stdin], [], [], _POLL_S)
            if not ready:
                if os.getppid() != parent_pid:        # the controller died: keep what it pushed
                    break
                continue
            line = sys.stdin.readline()
            if not line:                              # the controller closed the pipe (or died)
                break
            request = json.loads(line)
            while ring.drain():
                pass
            if request["cmd"] == "stop":
                ring.record_to(None)
                reply({"stats": {a: vars(s) for a, s in ring.stats.items()}, "rows": ring.rows_recorded,
                       "write_error": ring.write_error, "fsyncs": ring.fsyncs})
                return 0
            try:
                ring.record_to(request.get("path"))
                reply({"ok": True, "rows": ring.rows_recorded})
            except RecordingError as err:
                reply({"error": str(err)})
        while ring.drain():
            pass
        ring.record_to(None)
        return 0
    finally:
        ring._view = None
        ring.buf = ring._ctl = None
        shm.close()


if __name__ == "__main__":
    import sys

    sys.exit(_writer_main(sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3]), int(sys.argv[4]),
                          json.loads(sys.argv[5]) if len(sys.argv) > 5 else None))
