"""Telemetry with its writer in another process: in real time, and for every recording.

A writer *thread* shares the interpreter's lock with the control loop: while
it formats a chunk of CSV or folds statistics, the loop cannot run, and after
every sleep it must wait to take the lock back. Measured at 10 kHz
(benchmarks/bench_gil.py): p99 lateness 700 us with a writer thread against
100 us without one. A writer *process* shares nothing with the loop but
memory: the ring lives in a shared mapping, the loop writes rows and its
``head`` into it exactly as before, and the writer process drains it and
advances ``tail`` there.

Everything else - the CSV format, the statistics, ``record_to`` while
running, ``last_rows``/``rows_since`` for status and watch streams - is
:class:`~vcmd.telemetry.Telemetry`'s own code, run on the shared ring; the
writer process is a ``Telemetry`` in consumer mode. It also watches its
parent: if the controller dies (SIGKILL), the writer drains what the loop
had pushed, flushes the recording and exits, so a crash loses nothing the
loop had pushed. In virtual time the ring is lossless: a full ring makes
the loop wait for the writer.

The ring is an anonymous memory file (``memfd_create``) handed to the writer
as an inherited file descriptor. It has no name: nothing in ``/dev/shm`` that a
client could name (a recording opened on ``/dev/shm/psm_...`` truncated a
named ring under the loop, which then died of SIGBUS), and nothing left behind
when both processes are SIGKILLed together (a cgroup kill runs no ``finally``).
The kernel frees it when the last of the two processes unmaps it.

The writer is supervised. Requests go to it as JSON lines without waiting: the
reply comes back on a reader thread, which calls the requester back, or with a
timeout if the writer does not answer in time (a stalled disk). So a caller
that must never block, the daemon's server thread, never waits on a file. If
the writer dies, the reader thread sees its pipe close, fails what was pending,
says why in :attr:`ProcessTelemetry.writer_state` and calls
:attr:`ProcessTelemetry.on_writer_exit`; :meth:`ProcessTelemetry.restart_writer`
starts another on the same ring.
"""

from __future__ import annotations

import collections
import json
import mmap
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Sequence

import numpy as np

from .errors import RecordingError
from .telemetry import AxisStats, Telemetry

#: the only words the two processes both touch: head (the loop's), tail (the writer's), fsync
#: requests (the loop's: a count, so that none is lost between two drains) and the rows written
#: to recordings so far (the writer's: live, so that a status mid-recording has the count)
_CTL = struct.Struct("qqqq")
_TAIL_WORD = 8
_ROWS_WORD = 24
_put_word = struct.Struct("q").pack_into       # one control word, format compiled once
#: the writer sleeps between drains for as long as the ring takes to fill an eighth
#: (:func:`next_sleep_s`), within these bounds: in real time at 10 kHz, 50 ms (500 rows of a
#: 20 000-row ring); in virtual time, where the loop fills it in milliseconds, 5 ms
_POLL_MIN_S = 0.005
_POLL_MAX_S = 0.05
#: how long a synchronous request (vcmd run, the start-up handshake, the final stop) waits for
#: the writer; its first answer comes after it has imported numpy, seconds on a loaded machine
SYNC_TIMEOUT_S = 60.0
#: how often the reader thread looks for requests the writer has not answered in time
_EXPIRE_POLL_S = 0.05

Done = Callable[[Any], None]


def describe_exit(code: int | None) -> str:
    """How a process ended, in words: ``killed by SIGKILL``, ``exit code 1``."""
    if code is None:
        return "closed its pipe but is still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _anonymous_memory(size: int) -> int:
    """A file descriptor of ``size`` bytes of shared memory that has no name anywhere."""
    try:
        fd = os.memfd_create("vcmd-telemetry", os.MFD_CLOEXEC)
    except (AttributeError, OSError):             # no memfd (old kernel, seccomp): an unnamed tmpfile
        fd = os.open("/dev/shm" if os.path.isdir("/dev/shm") else "/tmp",
                     os.O_TMPFILE | os.O_RDWR | os.O_CLOEXEC, 0o600)
    try:
        os.ftruncate(fd, size)
    except OSError:
        os.close(fd)
        raise
    return fd


class _Pending:
    """One request to the writer: ``effect`` runs on its reply (always, even after a timeout, so
    the parent's idea of the recording follows the writer's); ``done`` is told once."""

    __slots__ = ("request", "done", "effect", "timeout", "deadline", "told")

    def __init__(self, request: dict, done: Done, effect: Callable[[dict], Any] | None, timeout: float):
        self.request = request
        self.done = done
        self.effect = effect
        self.timeout = timeout
        self.deadline = time.monotonic() + timeout
        self.told = False

    def tell(self, result: Any) -> None:
        if not self.told:
            self.told = True
            self.done(result)


class _Writer:
    """One writer process and the thread that reads its replies."""

    def __init__(self, argv: list[str], ring_fd: int, on_exit: Callable[["_Writer", str], None],
                 on_late: Callable[["_Writer", bool], None]):
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0,
                                     pass_fds=(ring_fd,))
        self.pid = self.proc.pid
        self._in = self.proc.stdin.fileno()
        os.set_blocking(self._in, False)          # a writer that stops reading fails a request,
        self._out = self.proc.stdout.fileno()     # it never blocks the requester
        self._on_exit = on_exit
        self._on_late = on_late
        self._lock = threading.Lock()             # a request's line and its place in the queue
        self.pending: collections.deque[_Pending] = collections.deque()
        self.exit_reason: str | None = None
        self._thread = threading.Thread(target=self._read, name="vcmd-recorder-link", daemon=True)
        self._thread.start()

    @property
    def busy(self) -> bool:
        return bool(self.pending)

    def send(self, request: dict, done: Done, timeout: float, effect: Callable[[dict], Any] | None = None) -> None:
        """Queue ``request``; ``done`` gets ``effect(reply)`` (or the reply), or an exception."""
        entry = _Pending(request, done, effect, timeout)
        data = (json.dumps(request) + "\n").encode("ascii")
        failure = None
        with self._lock:
            if self.exit_reason is not None:
                failure = OSError(f"the recorder process ended ({self.exit_reason})")
            else:
                try:
                    sent = os.write(self._in, data)
                except BlockingIOError:
                    failure = TimeoutError("the recorder process is not reading its requests")
                except OSError as err:
                    failure = OSError(f"the recorder process is gone ({err.strerror})")
                else:
                    if sent == len(data):         # a short line on a pipe: all or nothing (PIPE_BUF)
                        self.pending.append(entry)
                    else:
                        failure = OSError("the recorder process took half a request")
        if failure is not None:
            entry.tell(failure)

    def call(self, request: dict, timeout: float, effect: Callable[[dict], Any] | None = None) -> Any:
        """``send`` and wait for the answer: for callers that may wait (vcmd run, start, stop)."""
        answered = threading.Event()
        box: list = []

        def done(result: Any) -> None:
            box.append(result)
            answered.set()
        self.send(request, done, timeout, effect)
        answered.wait(timeout + 2 * _EXPIRE_POLL_S + 1.0)
        result = box[0] if box else TimeoutError(f"the recorder process did not answer within {timeout:g} s")
        if isinstance(result, BaseException):
            raise result
        return result

    def _read(self) -> None:
        buf = b""
        late = False
        while True:
            try:
                ready, _, _ = select.select([self._out], [], [], _EXPIRE_POLL_S)
                chunk = os.read(self._out, 65536) if ready else None
            except OSError:
                chunk = b""
            if chunk == b"":
                break
            if chunk:
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    self._answer(line)
                if late and not any(p.told for p in self.pending):
                    late = False
                    self._on_late(self, False)
            now = time.monotonic()
            for entry in list(self.pending):
                if not entry.told and now >= entry.deadline:
                    late = True
                    self._on_late(self, True)
                    entry.tell(TimeoutError(f"the recorder process did not answer within {entry.timeout:g} s"))
        try:
            code = self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            code = None
        reason = describe_exit(code)
        with self._lock:
            self.exit_reason = reason
            left, self.pending = list(self.pending), collections.deque()
        for entry in left:
            entry.tell(OSError(f"the recorder process ended ({reason})"))
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except OSError:
                pass
        self._on_exit(self, reason)

    def _answer(self, line: bytes) -> None:
        with self._lock:
            entry = self.pending.popleft() if self.pending else None
        if entry is None:
            return                                # nothing asked: ignore it
        try:
            reply = json.loads(line)
            if "error" in reply:
                result: Any = RecordingError(str(reply["error"]))
            else:
                result = entry.effect(reply) if entry.effect is not None else reply
        except Exception as err:  # noqa: BLE001 - a garbled reply fails its request, not the thread
            result = RecordingError(f"the recorder answered nonsense ({type(err).__name__})")
        entry.tell(result)

    def close(self) -> None:
        """Close its stdin: it drains the ring, closes the recording and exits by itself."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass


class ProcessTelemetry(Telemetry):
    """A :class:`Telemetry` whose ring is shared memory and whose writer is a child process."""

    def __init__(self, axes: Sequence[str], capacity_rows: int, *, lossless: bool = False):
        # lossless (virtual time): a full ring makes the loop wait for the writer, as the
        # thread writer's does; otherwise (real time) a row that finds it full is counted lost
        super().__init__(axes, capacity_rows, lossless=lossless)
        self._size = _CTL.size + 8 * self.width * self.capacity
        self._ring_fd: int | None = _anonymous_memory(self._size)
        self._mm: mmap.mmap | None = mmap.mmap(self._ring_fd, self._size)
        self._mem = memoryview(self._mm)
        self.buf = self._mem[_CTL.size:]
        self._ctl = self._mem[:_CTL.size]
        self._view = np.ndarray((self.capacity, self.width), dtype=np.float64, buffer=self.buf)
        _CTL.pack_into(self._ctl, 0, 0, 0, 0, 0)
        self._tail_seen = 0
        self._fsync_requests = 0
        self._fsync_pending = False
        self.fsyncs = 0                            # what the writer did, known after stop()
        #: CPUs for the writer process (set before start(): the CPUs the loop was not pinned to);
        #: None: wherever it is started
        self.writer_cpus: list[int] | None = None
        self._writer: _Writer | None = None
        self._pending_path: str | None = None
        self._stopping = False
        self._rows_at_start = 0
        #: "not started", "running", "not answering", "dead: killed by SIGKILL", "stopped"
        self.writer_state = "not started"
        #: called (from the reader thread) when the writer dies: (reason, the recording it cut or None)
        self.on_writer_exit: Callable[[str, str | None], None] | None = None

    # -- producer side (the loop) --------------------------------------------------------------
    @property
    def tail(self) -> int:
        return _CTL.unpack_from(self._ctl, 0)[1]

    @tail.setter
    def tail(self, value: int) -> None:          # Telemetry.__init__ sets it; the child owns it
        pass

    @property
    def rows_recorded(self) -> int:
        """Rows the writer has written to recordings so far: its live count while the ring is
        shared (a reply from the writer comes only at a record request or the stop, and a
        status ten seconds into a recording must not say 0), its last reply after stop()."""
        if getattr(self, "_ctl", None) is not None:
            return _CTL.unpack_from(self._ctl, 0)[3]
        return self._rows_final

    @rows_recorded.setter
    def rows_recorded(self, value: int) -> None:   # the writer's replies; kept for after stop()
        self._rows_final = value

    @property
    def rows_in_recording(self) -> int:
        """Rows written to the present (or last) recording, not to the ones before it."""
        return max(0, self.rows_recorded - self._rows_at_start)

    def reserve(self) -> int:
        """The ring slot for this tick's row, or -1 when it is lost.

        Never blocks unless ``lossless``; then it waits for the writer, and stops waiting
        (counting the row lost) only if the writer process is gone.
        """
        head = self.head
        if head - self._tail_seen >= self.capacity:
            self._tail_seen = self.tail
            if head - self._tail_seen >= self.capacity and not self._wait_for_room(head):
                self.dropped += 1
                return -1
        return head % self.capacity

    def room(self) -> int:
        self._tail_seen = self.tail
        return self.capacity - (self.head - self._tail_seen)

    def commit(self, rows: int = 1) -> None:
        """Publish the new head to the writer (and an fsync request a fault left pending)."""
        head = self.head + rows
        self.head = head
        _put_word(self._ctl, 0, head)
        if self._fsync_pending:
            self._fsync_pending = False
            self._fsync_requests += 1
            _put_word(self._ctl, 16, self._fsync_requests)

    def advance(self) -> int:
        """Publish this tick's row (as :meth:`commit`) and return the next tick's slot, or -1 when
        the ring looks full (that tick asks :meth:`reserve`)."""
        self.commit()
        head = self.head
        if head - self._tail_seen >= self.capacity:
            return -1
        return head % self.capacity

    def _wait_for_room(self, head: int) -> bool:
        if not self.lossless:
            return False
        while True:
            time.sleep(0.0002)
            self._tail_seen = self.tail
            if head - self._tail_seen < self.capacity:
                return True
            proc = self._proc
            if proc is None or proc.poll() is not None:
                self.lossless = False            # nobody drains any more: do not wait for ever
                return False

    @property
    def _proc(self) -> subprocess.Popen | None:
        w = self._writer
        return w.proc if w is not None else None

    # -- the writer process --------------------------------------------------------------------
    @property
    def writer_pid(self) -> int | None:
        w = self._writer
        return w.pid if w is not None and w.exit_reason is None else None

    @property
    def busy(self) -> bool:
        """A request is with the writer and not answered yet."""
        w = self._writer
        return w is not None and w.busy

    def start(self) -> None:
        """Start the writer: ``python -m vcmd.telemetry_process``, JSON lines on its stdin/stdout.

        A plain subprocess rather than multiprocessing: no re-import of the parent's main
        module, so it works from any entry point (a console script, ``-m``, a test). Waits for
        its first answer, so that the writer is draining before the loop starts.
        """
        self._spawn()
        self._call({"cmd": "record", "path": self._pending_path}, SYNC_TIMEOUT_S)

    def _spawn(self) -> None:
        argv = [sys.executable, "-m", "vcmd.telemetry_process", str(self._ring_fd), str(self._size),
                str(self.capacity), json.dumps(self.axes), str(os.getpid()), json.dumps(self.writer_cpus)]
        self._writer = _Writer(argv, self._ring_fd, self._writer_ended, self._writer_late)
        self.writer_state = "running"

    def restart_writer(self) -> None:
        """A new writer on the same ring, after the last one died. OSError if it cannot start.

        The rows pushed while nobody drained were never written anywhere: the new writer starts
        at the loop's head, not at the dead one's tail (no writer runs now to race for the tail).
        """
        w = self._writer
        if w is not None and w.exit_reason is None:
            return
        _put_word(self._ctl, _TAIL_WORD, self.head)
        self._spawn()

    def _writer_ended(self, writer: _Writer, reason: str) -> None:
        """Reader thread: the writer's pipe closed."""
        if writer is not self._writer or self._stopping:
            return
        cut = self.path
        self.path = None
        self.writer_state = f"dead: {reason}"
        if self.on_writer_exit is not None:
            self.on_writer_exit(reason, cut)

    def _writer_late(self, writer: _Writer, late: bool) -> None:
        if writer is self._writer and writer.exit_reason is None:
            self.writer_state = "not answering" if late else "running"

    def _request(self, request: dict, done: Done, timeout: float,
                 effect: Callable[[dict], Any] | None = None) -> None:
        w = self._writer
        if w is None:
            done(OSError("the recorder process is not running"))
            return
        w.send(request, done, timeout, effect)

    def _call(self, request: dict, timeout: float, effect: Callable[[dict], Any] | None = None) -> Any:
        w = self._writer
        if w is None:
            raise OSError("the recorder process is not running")
        return w.call(request, timeout, effect)

    def record_to(self, path: str | None, fd: int | None = None) -> None:
        """Start or stop the CSV recording at ``path`` (the caller's own path: vcmd run), waiting."""
        if self._writer is None:                  # before start(): the child opens it at start
            self._pending_path = path
            self.path = path
            return
        reply = self._call({"cmd": "record", "path": path}, SYNC_TIMEOUT_S)
        self.path = path
        self.rows_recorded = reply["rows"]

    def record_in_dir(self, directory: str, name: str, overwrite: bool, done: Done, timeout: float) -> None:
        """Start recording to ``name`` under ``directory`` (the daemon's clients), not waiting.

        The writer process opens the file (:func:`vcmd.record_path.open_in_dir`); ``done`` gets
        the writer's reply ``{"path": ..., "rows": ...}`` or an exception (RecordingError: refused
        with a reason; TimeoutError; OSError: the writer is gone).
        """
        def effect(reply: dict) -> dict:
            self._rows_at_start = int(reply["rows"])
            self.path = reply["path"]
            return reply
        self._request({"cmd": "record", "dir": directory, "name": name, "overwrite": bool(overwrite)},
                      done, timeout, effect)

    def close_recording(self, done: Done, timeout: float) -> None:
        """Write every row pushed so far, close the recording, then ``done(rows in it)``, not waiting.

        The writer drains the whole ring before it reads the request, so every row up to the
        moment of the call is in the file.
        """
        def effect(reply: dict) -> int:
            self.path = None
            return max(0, int(reply["rows"]) - self._rows_at_start)
        self._request({"cmd": "record", "path": None}, done, timeout, effect)

    def drain(self, max_rows: int | None = None) -> int:
        return 0                                  # the writer process drains

    def flush_soon(self) -> None:
        """A fault: the writer process fsyncs the recording once the fault's row is in the ring.

        The fault is latched mid-tick and its row pushed at the tick's end, so the request is
        published by the next push(), after that row: a drain in between cannot fsync without it.
        """
        self._fsync_pending = True

    def stop(self, timeout: float = SYNC_TIMEOUT_S) -> None:
        """Let the writer drain everything, collect its statistics, release the shared ring.

        A writer that does not answer within ``timeout`` (a stalled disk) is left to finish on
        its own: its stdin is closed, and it drains what it has, closes the file and exits. It is
        not killed, and the caller does not wait for it. The ring is released whatever happens
        on the way (an interrupt while waiting for the reply included).
        """
        w = self._writer
        answered = False
        try:
            if w is not None:
                self._stopping = True
                try:
                    reply = w.call({"cmd": "stop"}, timeout)
                    answered = True
                    self.rows_recorded = reply["rows"]
                    self.write_error = reply.get("write_error")
                    self.fsyncs = reply.get("fsyncs", 0)
                    for axis, values in reply["stats"].items():
                        self.stats[axis] = AxisStats.from_dict(values)
                except (OSError, RecordingError, KeyError, TypeError):
                    pass                          # a dead or stuck writer: nothing more to collect
        finally:
            if w is not None:
                w.close()
                # one that answered exits at once; one that did not is not waited for (a second
                # more for a stalled writer took the daemon's stop past TimeoutStopSec=5s under
                # load: 5.05 s with one busy loop per core, tests/test_daemon_hostile.py case 2)
                if answered:
                    try:
                        w.proc.wait(timeout=1.0)
                    except subprocess.TimeoutExpired:
                        pass
                self.writer_state = "stopped"
            self.path = None
            self._release()

    def _release(self) -> None:
        if self._mm is not None:
            # the writer's own count survives the ring, even if it ended without a last reply
            self._rows_final = max(self._rows_final, _CTL.unpack_from(self._ctl, 0)[3])
            self._view = None
            for view in (self.buf, self._ctl, self._mem):
                try:
                    view.release()
                except (BufferError, AttributeError):
                    pass
            self.buf = self._ctl = self._mem = None
            try:
                self._mm.close()
            except BufferError:                   # a reader still holds a view: the GC frees it
                pass
            self._mm = None
        if self._ring_fd is not None:
            os.close(self._ring_fd)
            self._ring_fd = None


class _SharedRing(Telemetry):
    """The writer process's view: ``Telemetry``'s drain, stats and CSV code on the shared ring."""

    def __init__(self, mem: memoryview, axes: list[str], capacity: int):
        super().__init__(axes, capacity, lossless=False)
        self._ctl = mem[:_CTL.size]
        self.buf = mem[_CTL.size:]
        self._view = np.ndarray((self.capacity, self.width), dtype=np.float64, buffer=self.buf)
        # a restarted writer carries the count on, so the parent's per-recording arithmetic holds
        self._rows = _CTL.unpack_from(self._ctl, 0)[3]
        self._fsync_seen = _CTL.unpack_from(self._ctl, 0)[2]
        self.fsyncs = 0                            # done, reported at stop

    @property
    def rows_recorded(self) -> int:
        return self._rows

    @rows_recorded.setter
    def rows_recorded(self, value: int) -> None:
        """Publish every change (one per drained chunk) for the loop's process to read live."""
        self._rows = value
        if getattr(self, "_ctl", None) is not None:          # not while Telemetry.__init__ runs
            _put_word(self._ctl, _ROWS_WORD, value)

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
            _put_word(self._ctl, _TAIL_WORD, value)


def _become_a_writer(cpus: list[int] | None) -> None:
    """Leave the loop's signals, priority and CPU to the loop.

    The writer is started by the loop's thread and inherits all three. Signals: a Ctrl-C (to
    the terminal's process group) or systemd's SIGTERM (to the unit's cgroup) must not kill it
    before it has drained the ring; it ends when the loop's pipe closes, on every exit path.
    Priority: CSV formatting at the loop's SCHED_FIFO would compete with the loop for a CPU,
    and no interpreter lock is shared any more. CPU: ``cpus`` are the ones the loop was not
    pinned to (``loop.realtime.cpus``), so the formatting keeps off the CPU set aside for it.
    """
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


def _handle(ring: _SharedRing, line: bytes) -> dict:
    """One request. Whatever it holds, the answer is a reply: a bad request never ends the writer
    (a name it could not encode once did, and every later recording failed)."""
    from .record_path import BadName, check_name, open_in_dir

    try:
        request = json.loads(line)
        if request.get("cmd") != "record":
            return {"error": f"the recorder knows no request {str(request.get('cmd'))[:40]!r}"}
        if request.get("dir") is not None:
            name = check_name(request.get("name"))
            fd = open_in_dir(str(request["dir"]), name, bool(request.get("overwrite")))
            ring.record_to(os.path.join(str(request["dir"]), name), fd=fd)
        else:
            ring.record_to(request.get("path"))
        return {"ok": True, "rows": ring.rows_recorded, "path": ring.path}
    except BadName as err:
        return {"error": err.message}
    except RecordingError as err:
        return {"error": " ".join(str(err).split())}
    except Exception as err:  # noqa: BLE001 - answered, so that the writer lives on
        return {"error": f"the recorder could not do it: {type(err).__name__}: {' '.join(str(err).split())[:200]}"}


def drain_published(ring: Telemetry) -> int:
    """Drain the rows the loop has published by now, not the ones it publishes meanwhile; return
    how many. A drain's own cost (about 0.1 ms for the statistics of any number of rows) is a tick
    at 10 kHz: draining until the ring is empty took a row or two at a time and never slept, a
    whole CPU beside the loop (93 %, measured; about 6 % with a 5 ms sleep between)."""
    start = ring.tail
    end = ring.head
    while ring.tail < end and ring.drain(end - ring.tail):
        pass
    return ring.tail - start


def next_sleep_s(rows: int, elapsed_s: float, capacity: int, previous_s: float = _POLL_MIN_S) -> float:
    """How long the writer may sleep after a drain that took ``rows`` published over ``elapsed_s``.

    Every wake-up of the writer is a second CPU woken beside the loop's, and on a virtual machine
    that costs the loop late ticks (benchmarks/README.md, "Stop 24"); so it wakes no more often
    than the ring needs: at the rate the rows came in, an eighth of the ring fills in this time.
    With no rows to go by, the sleep stays as it was (``previous_s``); the first is the shortest,
    since a loop in virtual time may fill the ring within a few milliseconds of its start.
    """
    if rows <= 0 or elapsed_s <= 0.0:
        return previous_s
    return min(_POLL_MAX_S, max(_POLL_MIN_S, capacity / 8 * elapsed_s / rows))


def _writer_main(ring_fd: int, size: int, capacity: int, axes: list[str], parent_pid: int,
                 cpus: list[int] | None = None) -> int:
    """The writer process: drain the shared ring; obey JSON requests on stdin; reply on stdout."""
    _become_a_writer(cpus)
    mm = mmap.mmap(ring_fd, size)
    os.close(ring_fd)                             # the mapping keeps the memory; no fd to leak
    mem = memoryview(mm)
    ring = _SharedRing(mem, axes, capacity)
    fd_in, fd_out = sys.stdin.fileno(), sys.stdout.fileno()

    def reply(obj: dict) -> None:
        data = (json.dumps(obj) + "\n").encode("ascii")
        while data:
            data = data[os.write(fd_out, data):]

    def drain_all() -> None:
        drain_published(ring)

    inbuf = b""
    last = time.monotonic()
    sleep_s = _POLL_MIN_S
    try:
        while True:
            rows = drain_published(ring)
            now = time.monotonic()
            sleep_s = next_sleep_s(rows, now - last, capacity, sleep_s)
            last = now
            ready, _, _ = select.select([fd_in], [], [], sleep_s)
            if not ready:
                if os.getppid() != parent_pid:        # the controller died: keep what it pushed
                    break
                continue
            chunk = os.read(fd_in, 65536)
            if not chunk:                             # the controller closed the pipe (or died)
                break
            inbuf += chunk
            *lines, inbuf = inbuf.split(b"\n")
            for line in lines:
                drain_all()                           # every row pushed before the request
                try:
                    request = json.loads(line)
                except ValueError:
                    request = None
                if isinstance(request, dict) and request.get("cmd") == "stop":
                    ring.record_to(None)
                    reply({"stats": {a: s.as_dict() for a, s in ring.stats.items()}, "rows": ring.rows_recorded,
                           "write_error": ring.write_error, "fsyncs": ring.fsyncs})
                    return 0
                reply(_handle(ring, line))
    except OSError:                                   # the controller's end of a pipe is gone
        pass
    finally:
        drain_all()
        ring.record_to(None)
        ring._view = None
        for view in (ring.buf, ring._ctl, mem):
            try:
                view.release()
            except BufferError:
                pass
        ring.buf = ring._ctl = None
        try:
            mm.close()
        except BufferError:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(_writer_main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), json.loads(sys.argv[4]),
                          int(sys.argv[5]), json.loads(sys.argv[6]) if len(sys.argv) > 6 else None))
