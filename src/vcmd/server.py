"""The control socket: a Unix stream socket, one selector thread, newline-delimited JSON.

One thread serves every client with :mod:`selectors`, so many clients cost
no threads and a slow or hostile client cannot hold anything but its own
buffers. Per connection, requests are answered in order; a request the loop
must apply (a :class:`~vcmd.commands.Deferred`) is queued to the loop and
the connection waits for its reply while the others go on. The loop hands
replies back through a deque and a wake-up pipe, never blocking. A request
the recorder process must answer (a :class:`~vcmd.commands.Later`: opening or
closing a recording, file work this thread never does) comes back the same way.

Defences, each answered rather than acted on:

* a line longer than ``daemon.max_request_bytes``: an error reply, then the
  connection is closed (there is no telling where the next request starts);
* bytes that are not UTF-8 JSON of the protocol: an error reply;
* a client that sends no complete request for ``daemon.client_idle_s``
  (nothing, half a line, a huge line sent slowly, or output it never reads)
  is closed with a one-line error, unless it is watching or waiting on a
  reply from the loop: idle clients must not hold the slots;
* a new connection is always accepted: when ``daemon.max_clients`` are
  connected, the least recently active one is closed to make room (an idle
  one first, a watch stream next, one waiting on the loop last), so an
  operator's ``vcmctl disable`` gets through however the table was filled;
* a client that does not read its replies: closed once its output buffer
  passes :data:`MAX_OUTPUT_BYTES`, or once it has taken none of it for
  ``client_idle_s``; watch streams drop rows instead, before encoding them.
* a client that queues requests faster than they are answered (above all
  while it waits on the loop or the recorder, when none of its requests is
  answered): a busy line and the connection is closed once more than
  :data:`MAX_QUEUED_BYTES` (or :data:`MAX_QUEUED_REQUESTS`) are waiting.

Nothing here waits: every socket is non-blocking and is written only as far
as the kernel takes, and the journal is written by the main thread (a stderr
pipe nobody drains would block its writer), never from this one.

The socket file is created with the configured mode (0660 by default) and
group under a umask that never lets it be wider, even for an instant; an
existing file there is taken over only when it is a socket nobody answers on.
"""

from __future__ import annotations

import collections
import errno
import grp
import math
import os
import selectors
import socket
import stat
import threading
import time
from typing import Any

from . import journal as jl
from . import protocol as pr
from .commands import Commands, Deferred, Later
from .errors import VcmdError
from .protocol import RequestError
from .row import ENABLED, R, T, U, X, XHAT, axis_base

MAX_OUTPUT_BYTES = 4 * 1024 * 1024
WATCH_BUFFER_BYTES = 256 * 1024
POLL_S = 0.02
#: how many connections one pass accepts while there are free slots. With the table full it
#: accepts one per pass (each closing the least recently active connection), so that a burst
#: of connections cannot cycle the whole table, a just-connected operator included, before the
#: server has read the request that operator already sent.
ACCEPT_PER_PASS = 64
#: requests one connection has answered per pass; the rest of its pipeline waits for the next
#: pass, after every other connection has had its turn. Without it, four clients each sending
#: 64 KiB of ``{}`` lines kept a fifth one's ``status`` waiting 6-7 s (2 kHz sim-xy, loaded
#: 2-CPU VM): one recv's worth of lines, thousands of requests, was answered in one go.
REQUESTS_PER_PASS = 32
#: and at most this long: a turn ends after its first request past it. Counting alone did not
#: bound a pass: a scan the check refuses after its 20 000-point grid costs 8-16 ms, so 15 clients
#: each pipelining those held every pass for 7-12 s, and an operator's ``vcmctl status`` timed
#: out (30 s) or was closed as idle before the server had read it
TURN_S = 0.005
#: and the turns of one pass, over every connection left with requests, at most this long: the
#: ones not reached go first in the next pass. Without it, a pass was a turn for each of up to
#: ``max_clients`` connections, and a turn always takes its first request however long: with 14
#: clients pipelining scans the check refuses (8-16 ms each, more beside the 10 kHz loop), a pass
#: took about a second, and an operator who connected waited one pass to be accepted and another
#: to be read (``status`` 1.2-1.9 s on the 2-CPU VM, 2.5-4.7 s beside the test suite's other
#: worker). Between passes the server accepts and reads, so a newcomer waits about two of them.
PASS_S = 0.02
#: the most request bytes one connection may have queued, read but not yet answered (at least
#: four of the longest requests). A connection waiting on the loop or the recorder is not
#: answered, but it is still read: without a bound, a client that sent a command the loop was
#: slow to take (or a record start on a stalled disk) and then streamed 60 KiB lines had the
#: daemon take 1.4 GB into memory in 2.5 s, and up to 100 000 such lines per connection.
MAX_QUEUED_BYTES = 4 * 1024 * 1024
#: the most requests one connection may have queued, however short
MAX_QUEUED_REQUESTS = 100_000


class Connection:
    def __init__(self, sock: socket.socket, number: int, now: float):
        self.sock = sock
        self.number = number
        #: when it was last of use (monotonic): accepted, sent a whole request, got the loop's
        #: reply it was waiting on, or took some of its output. Bytes short of a newline do not
        #: count, so half a line, or a huge line sent a byte at a time, runs into the idle rule.
        self.active = now
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.lines: collections.deque = collections.deque()
        self.queued = 0               # bytes in lines
        self.busy = False
        self.closing = False          # close once the output is written
        self.watch: dict | None = None
        self.requests = 0


class Server:
    def __init__(self, daemon, path: str, *, mode: int, group: str | None):
        self.d = daemon
        self.path = path
        self.commands = Commands(daemon)
        self.max_line = daemon.config.daemon.max_request_bytes
        self.max_queued = max(MAX_QUEUED_BYTES, 4 * self.max_line)
        self.max_clients = daemon.config.daemon.max_clients
        self.idle_s = daemon.config.daemon.client_idle_s
        self._next_expiry = 0.0
        self.sel = selectors.DefaultSelector()
        self.conns: dict[int, Connection] = {}
        self.done: collections.deque = collections.deque()
        #: connections with requests left over from their turn (REQUESTS_PER_PASS)
        self._pending: dict[int, Connection] = {}
        self._count = 0
        self._stop = False
        self._thread: threading.Thread | None = None
        self.requests = 0
        self.errors = 0
        self.listener = _bind(path, mode, group)
        self.listener.setblocking(False)
        self._wake_r, self._wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self.sel.register(self.listener, selectors.EVENT_READ, "listen")
        self.sel.register(self._wake_r, selectors.EVENT_READ, "wake")

    # -- thread --------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="vcmd-server", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop = True
        self._wake()
        if self._thread is not None:
            self._thread.join(1.0)
        for conn in list(self.conns.values()):
            self._drop(conn)
        try:
            self.sel.unregister(self.listener)
        except (KeyError, ValueError):
            pass
        self.listener.close()
        try:
            if stat.S_ISSOCK(os.lstat(self.path).st_mode):
                os.unlink(self.path)
        except OSError:
            pass
        os.close(self._wake_r)
        os.close(self._wake_w)

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"!")
        except (BlockingIOError, OSError):
            pass                      # the pipe is full: the server is being woken anyway

    def _run(self) -> None:
        # clients wait, the loop does not: this thread leaves SCHED_FIFO (inherited from the
        # daemon's set-up) so it only gets the CPU the loop leaves. Measured under the
        # 10,000-request fuzz on a 2-CPU VM shared with other jobs: 0-660 ticks missed of
        # ~30,000, against 860-1180 with the server at the loop's FIFO priority.
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (OSError, AttributeError):
            pass
        while not self._stop:
            for key, events in self.sel.select(0 if self._pending else POLL_S):
                tag = key.data
                if tag == "listen":
                    self._accept()
                elif tag == "wake":
                    try:
                        os.read(self._wake_r, 4096)
                    except BlockingIOError:
                        pass
                else:
                    conn = tag
                    if events & selectors.EVENT_READ and conn.number in self.conns:
                        self._read(conn)
                    if events & selectors.EVENT_WRITE and conn.number in self.conns:
                        self._flush(conn)
            self._completions()
            # (a connection pumped here and left with requests goes back in at the end of
            # _pending, so the ones a pass does not reach are the first of the next: PASS_S)
            until = time.monotonic() + PASS_S
            for conn in list(self._pending.values()):
                if time.monotonic() >= until:
                    break
                del self._pending[conn.number]
                self._pump(conn)
            self._watches()
            self._expire(time.monotonic())

    # -- connections ---------------------------------------------------------------------------
    def _accept(self) -> None:
        for _ in range(ACCEPT_PER_PASS):
            full = len(self.conns) >= self.max_clients
            try:
                sock, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:
                self.d.journal.post(jl.WARNING, f"socket: accept failed: {err.strerror}", key="accept")
                return
            sock.setblocking(False)
            if full:
                self._make_room()
            self._count += 1
            conn = Connection(sock, self._count, time.monotonic())
            self.conns[conn.number] = conn
            self.sel.register(sock, selectors.EVENT_READ, conn)
            if full:
                return                # one eviction per pass: see ACCEPT_PER_PASS

    def _make_room(self) -> None:
        """The table is full and a client is connecting: close the connection that is least
        in use, so that the newcomer (maybe an operator's ``disable``) is served. Refusing the
        newcomer instead would let anyone who fills the table lock every operator out."""
        victim = min(self.conns.values(), key=_eviction_order)
        self._close_with(victim, pr.error(None, "busy", f"closed to make room for a new client (at most "
                                                        f"{self.max_clients}; this connection was the least "
                                                        f"recently active)"))

    def _expire(self, now: float) -> None:
        """Close the connections that have been of no use for ``client_idle_s``."""
        if now < self._next_expiry:
            return
        self._next_expiry = now + min(0.1, self.idle_s / 4)
        for conn in list(self.conns.values()):
            if conn.busy or conn.watch is not None or conn.lines or now - conn.active <= self.idle_s:
                continue              # waiting on the loop or on its turn, or receiving a stream
            if not conn.closing and _unread(conn.sock):
                continue              # it sent something this thread has not read yet: not idle
                                      # (a closing one's input is thrown away: no reason to wait)
            self._close_with(conn, pr.error(None, "busy", f"no complete request in {self.idle_s:g} s "
                                                          f"(daemon.client_idle_s); closing the connection"))

    def _close_with(self, conn: Connection, obj: dict) -> None:
        """Close ``conn`` now, after the one-line error ``obj`` if it can go without waiting: not
        when the client has left earlier output unread (it would not read this either)."""
        self.errors += 1
        if not conn.outbuf:
            try:
                conn.sock.send(pr.encode(obj))
            except OSError:
                pass
        try:
            conn.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._drop(conn)

    def _drop(self, conn: Connection) -> None:
        self.conns.pop(conn.number, None)
        try:
            self.sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        conn.sock.close()

    def _read(self, conn: Connection) -> None:
        try:
            data = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(conn)
            return
        if not data:
            self._drop(conn)
            return
        if conn.closing:
            return
        # only the new bytes can hold a newline: searching the whole buffer on every recv would
        # cost a line sent in small pieces its length squared (16 MB at the largest bound)
        search = len(conn.inbuf)
        conn.inbuf += data
        queued = len(conn.lines)
        pos = 0
        while True:
            nl = conn.inbuf.find(b"\n", search)
            if nl < 0:
                if len(conn.inbuf) - pos > self.max_line:
                    self._oversized(conn)
                break
            if nl - pos > self.max_line:
                self._oversized(conn)
                break
            conn.lines.append(bytes(conn.inbuf[pos:nl]))
            conn.queued += nl - pos
            pos = search = nl + 1
        del conn.inbuf[:pos]                  # (emptied already when oversized)
        if len(conn.lines) > queued:
            conn.active = time.monotonic()
        if conn.watch is not None and conn.lines:
            self._end_watch(conn)
        if conn.number not in self._pending:
            # (one with requests left over waits for its turn in the pass, PASS_S: more of a
            # pipeline read is no new turn. Fourteen floods still sending were each pumped here
            # on every read, and a pass took a turn for each, over the bound: an operator's first
            # status waited 2.5 s)
            self._pump(conn)
        if conn.number in self.conns and not conn.closing and (
                len(conn.lines) > MAX_QUEUED_REQUESTS or conn.queued > self.max_queued):
            self._reply(conn, pr.error(None, "busy", f"too many requests queued on this connection ("
                                                     f"{len(conn.lines)} requests, {conn.queued} bytes not "
                                                     f"yet answered; at most {MAX_QUEUED_REQUESTS} and "
                                                     f"{self.max_queued}); closing the connection"))
            conn.lines.clear()
            conn.queued = 0
            conn.closing = True
            self._flush(conn)

    def _oversized(self, conn: Connection) -> None:
        self.errors += 1
        conn.inbuf.clear()
        conn.lines.clear()
        conn.queued = 0
        self._reply(conn, pr.error(None, "bad_request",
                                   f"request longer than {self.max_line} bytes; closing the connection"))
        conn.closing = True
        self._flush(conn)

    def _reply(self, conn: Connection, obj: dict) -> None:
        if not obj.get("ok", True):
            self.errors += 1
        conn.outbuf += pr.encode(obj)
        if len(conn.outbuf) > MAX_OUTPUT_BYTES:
            self._drop(conn)              # it does not read its replies
            return
        self._flush(conn)

    def _flush(self, conn: Connection) -> None:
        if conn.number not in self.conns:
            return
        if conn.outbuf:
            try:
                sent = conn.sock.send(conn.outbuf)
                del conn.outbuf[:sent]
                if sent:
                    conn.active = time.monotonic()
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(conn)
                return
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if conn.outbuf else 0)
        if conn.closing and not conn.outbuf:
            try:
                conn.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._drop(conn)
            return
        try:
            self.sel.modify(conn.sock, want, conn)
        except (KeyError, ValueError):
            pass

    # -- requests ------------------------------------------------------------------------------
    def _pump(self, conn: Connection) -> None:
        """Answer this connection's queued requests in order, at most :data:`REQUESTS_PER_PASS`
        and about :data:`TURN_S` now: the rest are left for the next pass, so no pipeline holds
        the others up."""
        turn = REQUESTS_PER_PASS
        until = time.monotonic() + TURN_S
        while conn.lines and not conn.busy and conn.watch is None and not conn.closing \
                and conn.number in self.conns:
            if turn == 0 or (turn < REQUESTS_PER_PASS and time.monotonic() >= until):
                self._pending[conn.number] = conn
                return
            turn -= 1
            line = conn.lines.popleft()
            conn.queued -= len(line)
            # hand the interpreter lock to the loop between requests, if it is waiting: a
            # flood of 11 000 bad requests cost the 10 kHz loop 2 900 late ticks per second
            # without this, and 500 with it (tests/test_daemon_fuzz.py, -s prints them)
            time.sleep(0)
            self.requests += 1
            conn.requests += 1
            req = None
            try:
                req = pr.decode(line)
                if req["cmd"] == "watch":
                    self._start_watch(conn, req)
                    continue
                result = self.commands.handle(req)
            except RequestError as err:
                self._reply(conn, pr.error(req, err.code, err.message))
                continue
            except VcmdError as err:
                self._reply(conn, pr.error(req, "invalid", str(err)))
                continue
            except Exception as err:       # a bug in a handler: answer it, keep serving
                self.d.journal.post(jl.ERR, f"socket: internal error on {req and req.get('cmd')}: "
                                            f"{type(err).__name__}: {err}", key="internal")
                self._reply(conn, pr.error(req, "internal", f"{type(err).__name__}: {err}"))
                continue
            if isinstance(result, (Deferred, Later)):
                conn.busy = True
                self._dispatch(conn, req, result)
            else:
                self._reply(conn, result)

    def _dispatch(self, conn: Connection, req: dict, job: Deferred | Later) -> None:
        """Hand a Deferred to the loop, or start a Later; either answers through ``_loop_done``."""
        def done(res: Any, c=conn, r=req, a=job.after) -> None:
            self._loop_done(c, r, res, a)
        if isinstance(job, Deferred):
            self.d.submit(job.apply, done)
        else:
            try:
                job.start(done)
            except Exception as err:       # noqa: BLE001 - answered like a handler's bug
                done(err)

    def _loop_done(self, conn: Connection, req: dict, result: Any, after) -> None:
        """Called in the loop thread (or the recorder's reader thread): hand over and wake, nothing more."""
        self.done.append((conn, req, result, after))
        self._wake()

    def _completions(self) -> None:
        while self.done:
            conn, req, result, after = self.done.popleft()
            if after is not None:
                try:
                    result = after(result)
                except RequestError as err:
                    result = err
                except Exception as err:   # a bug in a follow-up: answered, the server goes on
                    self.d.journal.post(jl.ERR, f"socket: internal error after {req.get('cmd')}: "
                                                f"{type(err).__name__}: {err}", key="internal")
                    result = RequestError("internal", f"{type(err).__name__}: {err}")
            if isinstance(result, (Deferred, Later)):
                self._dispatch(conn, req, result)   # a next step (identify after its recording opened)
                continue
            conn.busy = False
            conn.active = time.monotonic()        # its idle time starts from the reply
            if conn.number not in self.conns:
                continue
            if isinstance(result, RequestError):
                self._reply(conn, pr.error(req, result.code, result.message))
            elif isinstance(result, BaseException):
                self._reply(conn, pr.error(req, "refused", str(result).strip("'\"")))
            else:
                self._reply(conn, result)
            self._pump(conn)

    # -- watch streams -------------------------------------------------------------------------
    def _start_watch(self, conn: Connection, req: dict) -> None:
        rate = self.d.config.loop.rate_hz
        smallest = max(1, math.ceil(rate / self.d.config.daemon.watch_max_rate_hz))
        dec = req.get("decimation", max(smallest, int(rate / 10)))
        if isinstance(dec, bool) or not isinstance(dec, int) or not smallest <= dec <= 10_000_000:
            raise RequestError("invalid", f"watch: 'decimation' must be a whole number >= {smallest} "
                                          f"(at most {self.d.config.daemon.watch_max_rate_hz:g} rows/s)")
        count = req.get("count")
        if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
            raise RequestError("invalid", "watch: 'count' must be a whole number >= 1")
        head = self.d.telemetry.head
        conn.watch = {"req": req, "dec": dec, "next": head, "left": count, "dropped": 0}
        self._reply(conn, pr.ok(req, watching=True, decimation=dec, rate_hz=rate / dec,
                                axes=list(self.d.axis_names),
                                fields=["t_s", "estimate_m", "reference_m", "current_a", "true_position_m",
                                        "enabled"]))

    def _end_watch(self, conn: Connection) -> None:
        w = conn.watch
        conn.watch = None
        if w is not None and conn.number in self.conns:
            self._reply(conn, pr.ok(w["req"], watching=False, dropped_rows=w["dropped"]))

    def _watches(self) -> None:
        for conn in list(self.conns.values()):
            w = conn.watch
            if w is None:
                continue
            first, rows = self.d.telemetry.rows_since(w["next"])
            if not len(rows):
                continue
            dec = w["dec"]
            skip = (-(first - w["next"])) % dec if first > w["next"] else 0
            picked = rows[skip::dec]
            w["next"] = first + skip + len(picked) * dec
            if w["left"] is not None:
                picked = picked[:w["left"]]
            taken = len(picked)
            if len(conn.outbuf) > WATCH_BUFFER_BYTES:
                # a reader that does not keep up loses rows (counted), and costs no encoding
                w["dropped"] += taken
                picked = picked[:0]
            out = bytearray()
            faults = self.d.controller.faults
            fault = str(faults[0]) if faults else None          # latched: every axis is off
            for row in picked:
                axes = {}
                for k, name in enumerate(self.d.axis_names):
                    b = axis_base(k)
                    axes[name] = [float(row[b + XHAT]), float(row[b + R]), float(row[b + U]),
                                  float(row[b + X]), bool(row[b + ENABLED] > 0.5)]
                out += pr.encode({"version": pr.VERSION,
                                  "watch": {"t_s": float(row[T]), "axes": axes, "fault": fault}})
            if out:
                conn.outbuf += out
                self._flush(conn)
            if w["left"] is not None:
                w["left"] -= taken
                if w["left"] <= 0:
                    self._end_watch(conn)
                    self._pump(conn)


def _unread(sock: socket.socket) -> bool:
    """Whether bytes wait in the kernel for this thread to read them. A pass can last longer than
    ``client_idle_s`` (0.2 s is allowed; a flood of requests that are slow to check, a loaded
    machine): a client that connected and sent its request at once was closed as idle, with
    "no complete request in 0.2 s", before the server had read the request."""
    try:
        return bool(sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT))
    except OSError:                   # nothing waiting (EAGAIN), or the connection is gone
        return False


def _eviction_order(conn: Connection) -> tuple:
    """Which connection :meth:`Server._make_room` closes first: one already being closed, then
    an idle one, then a watch stream (a person can start it again), and last one waiting on
    the loop (its command is applied all the same; only the reply is lost), the least recently
    active first within each."""
    if conn.closing:
        rank = 0
    elif conn.busy:
        rank = 3
    elif conn.watch is not None:
        rank = 2
    else:
        rank = 1
    return rank, conn.active


def _bind(path: str, mode: int, group: str | None) -> socket.socket:
    """Create the listening socket at ``path`` with ``mode`` and ``group``, never wider."""
    gid = -1
    if group is not None:
        try:
            gid = int(group) if group.isdigit() else grp.getgrnam(group).gr_gid
        except KeyError:
            raise VcmdError(f"socket group {group!r} does not exist") from None
    directory = os.path.dirname(path) or "."
    if not os.path.isdir(directory):
        raise VcmdError(f"socket directory {directory} does not exist (systemd's RuntimeDirectory=vcmd "
                        f"makes /run/vcmd; by hand: --socket PATH)")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        pass
    else:
        if not stat.S_ISSOCK(st.st_mode):
            raise VcmdError(f"{path} exists and is not a socket; refusing to replace it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(path)
        except OSError:
            os.unlink(path)           # stale: left by a daemon that was killed
        else:
            raise VcmdError(f"{path}: another vcmd serve is answering there")
        finally:
            probe.close()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    old = os.umask(0o777 & ~mode)
    try:
        sock.bind(path)
    except OSError as err:
        sock.close()
        raise VcmdError(f"cannot create the socket {path}: {err.strerror}") from None
    finally:
        os.umask(old)
    try:
        if gid != -1:
            os.chown(path, -1, gid)
        os.chmod(path, mode)
    except OSError as err:
        sock.close()
        os.unlink(path)
        hint = " (the daemon's user must be in that group)" if err.errno == errno.EPERM else ""
        raise VcmdError(f"cannot set the socket's group/mode: {err.strerror}{hint}") from None
    sock.listen(64)
    return sock
