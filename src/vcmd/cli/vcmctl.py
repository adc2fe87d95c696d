"""``vcmctl``: the client of a running ``vcmd serve``, through its Unix socket.

Values take units as on ``vcmd run`` (``1mm``, ``5mm/s``, ``2A``); the wire
protocol (vcmd.protocol) is SI only. Human output by default; ``--json``
prints the daemon's reply as it is, one object per line.

``--json``, ``--socket`` and ``--timeout`` go before or after the command
(``vcmctl status --json`` and ``vcmctl --json status`` are the same); given
twice, the last one on the line counts.

Exit codes, for scripts::

    0  done
    1  the daemon answered with an error (refused, invalid, unavailable, internal)
    2  usage error (from argparse, or a value vcmctl cannot send), in one line
    3  status: a fault is latched
    4  no daemon to talk to (no socket, nothing listening on it, permission denied)
    5  the connection broke or timed out mid-request
    6  busy: the daemon did not take the request (too many clients, too many requests
       queued, its connection queue full); nothing was done, so trying again is safe
    130 interrupted

Busy is its own code because it is the one failure a script should retry. However it
shows (a ``busy`` reply to the request, a ``busy`` reply the daemon sent while refusing
the connection before the request could be written, or a connect that the full listen
queue turned away with EAGAIN), it is exit 6.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys

from .. import __version__
from ..errors import VcmdError
from ..protocol import VERSION
from ..units import format_milli, format_milli_range, parse_quantity
from .common import OneLineParser

EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_FAULT, EXIT_NO_DAEMON, EXIT_BROKEN, EXIT_BUSY = 0, 1, 2, 3, 4, 5, 6
EXIT_INTERRUPTED = 130
EXIT_CODES_HELP = ("exit codes: 0 done, 1 refused by the daemon, 2 usage, 3 fault latched (status), "
                   "4 no daemon / no permission, 5 connection broke or timed out, 6 busy (nothing done: "
                   "try again), 130 interrupted")
DEFAULT_SOCKET = "/run/vcmd/vcmd.sock"


class ClientError(VcmdError):
    def __init__(self, message: str, code: int):
        self.code = code
        super().__init__(message)


def exit_code(reply: dict) -> int:
    """The exit code for an error reply: busy is the one a script should retry."""
    err = reply.get("error") or {}
    return EXIT_BUSY if isinstance(err, dict) and err.get("code") == "busy" else EXIT_REFUSED


class Client:
    """One connection; :meth:`request` sends a request and returns its reply."""

    def __init__(self, path: str, timeout: float = 10.0):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        try:
            self.sock.connect(path)
        except FileNotFoundError:
            raise ClientError(f"no daemon socket at {path} (is vcmd serve running? --socket PATH)",
                              EXIT_NO_DAEMON) from None
        except PermissionError:
            raise ClientError(f"permission denied on {path} (join the socket's group, e.g. vcmd)",
                              EXIT_NO_DAEMON) from None
        except BlockingIOError:
            # EAGAIN from connect(2) on a Unix socket: its listen queue is full
            raise ClientError(f"busy: the daemon's connection queue on {path} is full; try again",
                              EXIT_BUSY) from None
        except ConnectionRefusedError:
            raise ClientError(f"nothing listens on {path} (a stale socket: is vcmd serve running?)",
                              EXIT_NO_DAEMON) from None
        except TimeoutError:
            raise ClientError(f"connecting to {path} timed out", EXIT_BROKEN) from None
        except OSError as err:
            raise ClientError(f"cannot connect to {path}: {err.strerror}", EXIT_NO_DAEMON) from None
        self._file = self.sock.makefile("rb")
        self._id = 0
        self._early: dict | None = None

    def send(self, cmd: str, **args) -> int:
        self._id += 1
        req = {"version": VERSION, "id": self._id, "cmd": cmd, **args}
        try:
            line = json.dumps(req, allow_nan=False)
        except ValueError:
            raise VcmdError(f"{cmd}: a value is not a finite number") from None
        try:
            self.sock.sendall((line + "\n").encode())
        except OSError as err:
            # the daemon may have answered and closed before the request went out: a daemon with
            # every client slot taken does that (a busy reply, then close). Its answer is still
            # in our receive buffer, and it is the answer to give.
            try:
                self._early = self.receive()
            except ClientError:
                raise ClientError(f"connection to the daemon broke: {err.strerror or err}",
                                  EXIT_BROKEN) from None
        return self._id

    def receive(self) -> dict:
        if self._early is not None:
            early, self._early = self._early, None
            return early
        try:
            line = self._file.readline()
        except TimeoutError:
            raise ClientError("the daemon did not answer in time", EXIT_BROKEN) from None
        except OSError as err:
            raise ClientError(f"connection to the daemon broke: {err.strerror or err}", EXIT_BROKEN) from None
        if not line:
            raise ClientError("the daemon closed the connection", EXIT_BROKEN)
        try:
            return json.loads(line)
        except ValueError:
            raise ClientError("the daemon sent something that is not JSON", EXIT_BROKEN) from None

    def request(self, cmd: str, **args) -> dict:
        self.send(cmd, **args)
        return self.receive()

    def close(self) -> None:
        self._file.close()
        self.sock.close()


# -- argument helpers -----------------------------------------------------------------------

def _length(text: str) -> float:
    return parse_quantity(text, "length", name="position")


def _acceleration(text: str) -> float:
    for unit, factor in (("mm/s2", 1e-3), ("mm/s^2", 1e-3), ("m/s2", 1.0), ("m/s^2", 1.0)):
        if text.endswith(unit):
            return float(parse_quantity(text[:-len(unit)], "number", name="acceleration")) * factor
    return parse_quantity(text, "number", name="acceleration")


def _build(args) -> tuple[str, dict]:
    """The request for the parsed command line."""
    c = args.command
    if c == "watch":
        # (0 or less is a mistake, not "the default": said in one line before anything connects)
        for name, value in (("--decimation", args.decimation), ("--count", args.count)):
            if value is not None and value < 1:
                raise VcmdError(f"watch: {name} must be at least 1, got {value}")
    if c in ("enable", "disable", "stop"):
        return c, ({"axes": args.axes} if args.axes else {})
    if c == "move":
        targets = {}
        targets_text: dict[str, str] = {}
        for item in args.targets:
            if "=" not in item:
                raise VcmdError(f"move: {item!r} must be AXIS=POSITION, for example x=1mm")
            axis, value = item.split("=", 1)
            if axis in targets:
                raise VcmdError(f"move: axis {axis!r} given twice ({axis}={targets_text[axis]} and {item}); give each axis once")
            targets[axis] = _length(value)
            targets_text[axis] = value
        req: dict = {"positions_m": targets}
        if args.velocity:
            req["velocity_m_per_s"] = parse_quantity(args.velocity, "velocity", name="--velocity")
        if args.acceleration:
            req["acceleration_m_per_s2"] = _acceleration(args.acceleration)
        return c, req
    if c == "scan":
        req = {"spec": args.spec}
        if args.duration is not None:
            req["duration_s"] = parse_quantity(args.duration, "time", name="--duration")
        return c, req
    if c == "gains":
        req = {k: float(getattr(args, k)) for k in ("kp", "ki", "kd") if getattr(args, k) is not None}
        if args.axis:
            req["axes"] = args.axis
        return c, req
    if c == "limits":
        req = {}
        if args.current:
            req["current_a"] = parse_quantity(args.current, "current", name="--current")
        if args.position:
            if ":" not in args.position:
                raise VcmdError("--position must be LOW:HIGH, for example -5mm:5mm")
            low, high = args.position.split(":", 1)
            req["position_m"] = [_length(low), _length(high)]
        if args.following_error:
            req["following_error_m"] = _length(args.following_error)
        if args.axis:
            req["axes"] = args.axis
        return c, req
    if c == "record":
        if args.action == "start":
            if not args.path:
                raise VcmdError("record start needs a file name in the daemon's recordings dir")
            req = {"action": "start", "path": args.path}
            if args.overwrite:
                req["overwrite"] = True
            return c, req
        return c, {"action": "stop"}
    if c == "identify":
        req = {"axis": args.axis, "test": args.test}
        if args.record:
            req["record"] = args.record
        return c, req
    if c == "stall":
        return c, {"seconds": parse_quantity(args.seconds, "time", name="seconds")}
    return c, {}


# -- human output ---------------------------------------------------------------------------

def _mm(v) -> str:
    """A table cell in mm. A metre or more (an estimate run away) does not fit one: it shows as
    ``>1 m``, where printing it in mm would give hundreds of digits, or 'inf' for 1e308 m. The
    number itself is in ``--json``. None (non-finite, sent as null) is ``-``."""
    if v is None:
        return "      -"
    return f"{v * 1e3:8.4f}" if abs(v) < 1.0 else f"{'>1 m' if v > 0 else '<-1 m':>8s}"


def _um(v) -> str:
    if v is None:
        return "     -"
    return f"{v * 1e6:7.2f}" if abs(v) < 1.0 else f"{'>1 m' if v > 0 else '<-1 m':>7s}"


def format_status(s: dict) -> str:
    loop = s["loop"]
    rate = loop.get("measured_rate_hz")
    lines = [f"vcmd {s['state']}: {s.get('config')}  loop {rate or 0:.0f} Hz (of {loop['rate_hz']:g}), "
             f"t={loop['t_s']:.1f} s, {loop['overruns']} overruns, {loop['missed_ticks']} missed, worst late "
             f"{(loop['worst_lateness_s'] or 0) * 1e6:.0f} us"]
    lines.append(f"{'axis':5s} {'state':9s} {'estimate':>9s} {'reference':>9s} {'true':>9s} {'track':>7s} "
                 f"{'current':>8s} {'R est':>7s}")
    lines.append(f"{'':5s} {'':9s} {'[mm]':>9s} {'[mm]':>9s} {'[mm]':>9s} {'[um]':>7s} {'[A]':>8s} {'[ohm]':>7s}")
    for name, a in s["axes"].items():
        state = a["activity"] if a["enabled"] else "disabled"
        cur = a["current_a"]
        res = a["resistance_ohm"]
        lines.append(f"{name:5s} {state:9s} {_mm(a['estimate_m'])}  {_mm(a['reference_m'])}  "
                     f"{_mm(a['true_position_m'])} {_um(a['tracking_error_m'])} "
                     f"{'-' if cur is None else f'{cur:8.4f}':>8s} {'-' if res is None else f'{res:7.3f}':>7s}")
    rec = s.get("recording") or {}
    if rec.get("path"):
        lines.append(f"recording: {rec['path']} ({rec['rows']} rows)")
    if str(rec.get("writer", "running")).startswith("dead"):
        lines.append(f"recorder: {rec['writer']} (the next record start restarts it)")
    for f in s["faults"]:
        lines.append(f"FAULT axis {f['axis']}: {f['cause']} at t={f['t_s']:.4f} s"
                     + (f": {f['detail']}" if f.get("detail") else ""))
    return "\n".join(lines)


def format_reply(cmd: str, r: dict) -> str:
    if cmd == "status":
        return format_status(r)
    if cmd in ("enable", "disable"):
        return f"enabled: {', '.join(r['enabled']) or 'none'}"
    if cmd == "move":
        return "\n".join(f"{a}: {format_milli(m['from_m'], 'm', '.4f')} -> {format_milli(m['to_m'], 'm', '.4f')} "
                         f"in {m['duration_s']:.3f} s" for a, m in r["moves"].items())
    if cmd == "scan":
        until = f"for {r['duration_s']:.2f} s" if r.get("duration_s") else "until stop"
        return f"scan {r['spec']} on {', '.join(r['axes'])} {until}"
    if cmd == "stop":
        return "\n".join(f"{a}: at rest in {t:.3f} s" for a, t in r["stopping"].items()) or "nothing moving"
    if cmd == "gains":
        return "\n".join(f"{a}: kp={g['kp']:g} A/m ki={g['ki']:g} A/(m s) kd={g['kd']:g} A s/m"
                         for a, g in r["gains"].items())
    if cmd == "limits":
        return "\n".join(f"{a}: current {lim['current_a']:g} A, position "
                         f"{format_milli_range(*lim['position_m'], 'm')}, following error "
                         f"{lim['following_error_m'] * 1e6:g} um" for a, lim in r["limits"].items())
    if cmd == "record":
        if "rows" in r:
            return f"recording {r['recording']} closed: {r['rows']} rows"
        return f"recording to {r['recording']}"
    if cmd == "clear":
        return f"cleared {len(r['cleared'])} fault(s); every axis is disabled"
    if cmd == "identify":
        return (f"identify {r['test']} on {r['axis']}: {r['excitation']} for {r['duration_s']:.2f} s"
                + (f"\nrecording: {r['recording']}" if r.get("recording") else "")
                + f"\nthen: {r['analyse']}")
    if cmd == "stall":
        return f"loop stalled for {r['stalled_s']:g} s"
    return json.dumps(r)


def _watch(client: Client, args) -> int:
    req: dict = {}
    if args.decimation is not None:
        req["decimation"] = args.decimation
    if args.count is not None:
        req["count"] = args.count
    first = client.request("watch", **req)
    if not first.get("ok"):
        return _error(first, args)
    if args.json:
        print(json.dumps(first), flush=True)
    axes = first["axes"]
    tty = sys.stdout.isatty()
    while True:
        msg = client.receive()
        if "watch" not in msg:
            if tty and not args.json:
                print()
            if msg.get("ok") is False:
                # the daemon ended the stream with an error (busy: closed to make room for another)
                return _error(msg, args)
            if args.json:
                print(json.dumps(msg), flush=True)
            return EXIT_OK
        if args.json:
            print(json.dumps(msg), flush=True)
            continue
        w = msg["watch"]
        parts = [f"t={w['t_s']:9.3f} s"]
        for name in axes:
            xhat, r, u, x, on = w["axes"][name]
            err = "" if x is None or r is None else f" err {_um(r - x)} um"
            parts.append(f"{name} {'ON ' if on else 'off'} {_mm(xhat)} mm -> {_mm(r)} mm{err} "
                         f"{'-' if u is None else f'{u:7.4f}':>7s} A")
        if w.get("fault"):
            parts.append(f"FAULT {w['fault']}")
        line = "  ".join(parts)
        if tty:
            print("\r" + line, end="", flush=True)
        else:
            print(line, flush=True)


def _error(reply: dict, args) -> int:
    if args.json:
        print(json.dumps(reply))
    else:
        err = reply.get("error") or {}
        print(f"vcmctl: {err.get('code', 'error')}: {err.get('message', reply)}", file=sys.stderr)
    return exit_code(reply)


def _timeout(text: str) -> float:
    """--timeout: seconds, or a time with its unit (500ms), as every other time vcmctl takes."""
    try:
        value = parse_quantity(text, "time", name="--timeout")
    except VcmdError as err:
        # argparse names the option itself: "argument --timeout: '5x': unknown unit 'x', ..."
        raise argparse.ArgumentTypeError(str(err).removeprefix("--timeout=")) from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return value


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def _common_options(parser: argparse.ArgumentParser, *, defaults: bool) -> None:
    """--socket, --json and --timeout, on the top-level parser (with the defaults) and again on
    every command (``defaults=False``: SUPPRESS, so a command's parser sets only what was given
    after the command and never overwrites a value given before it with its default). argparse
    parses the command's part last, so of two values the last on the line counts."""
    default = (lambda value: value) if defaults else (lambda value: argparse.SUPPRESS)
    parser.add_argument("--socket", metavar="PATH", default=default(os.environ.get("VCMD_SOCKET", DEFAULT_SOCKET)),
                        help=f"the daemon's socket (default: $VCMD_SOCKET or {DEFAULT_SOCKET})")
    parser.add_argument("--json", action="store_true", default=default(False),
                        help="print the daemon's JSON replies as they are")
    parser.add_argument("--timeout", type=_timeout, default=default(10.0), metavar="S",
                        help="wait this long for a reply, in s or with a unit: 2.5, 500ms (default 10)")


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="vcmctl", description="Command a running vcmd serve through its socket. "
                                "--socket, --json and --timeout go before or after the command.",
                                epilog=EXIT_CODES_HELP)
    # the package's version: vcmctl ships with the vcmd it talks to
    p.add_argument("--version", action="version", version=f"vcmd {__version__}")
    _common_options(p, defaults=True)
    common = argparse.ArgumentParser(add_help=False)
    _common_options(common, defaults=False)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    def command(name: str, **kw) -> argparse.ArgumentParser:
        return sub.add_parser(name, parents=[common], epilog=EXIT_CODES_HELP, **kw)
    command("status", help="state, faults, per-axis estimate/reference/current, loop rate")
    for name, text in (("enable", "enable axes (all by default): reference at the estimate"),
                       ("disable", "disable axes (all by default): zero current"),
                       ("stop", "bring moving axes smoothly to rest")):
        sp = command(name, help=text)
        sp.add_argument("axes", nargs="*", metavar="AXIS")
    mv = command("move", help="move to positions, velocity- and acceleration-limited: move x=1mm y=0")
    mv.add_argument("targets", nargs="+", metavar="AXIS=POS")
    mv.add_argument("--velocity", metavar="V", help="for example 5mm/s (default: daemon.move_velocity_m_per_s)")
    mv.add_argument("--acceleration", metavar="A", help="for example 50mm/s2")
    sc = command("scan", help="run a trajectory spec, e.g. circle:diameter=2mm,frequency=0.15Hz")
    sc.add_argument("spec")
    sc.add_argument("--duration", metavar="S", help="how long (default: the spec's; 0 = until stop)")
    g = command("gains", help="set PID gains at run time (SI: kp A/m, ki A/(m s), kd A s/m)")
    g.add_argument("--axis", action="append", help="axis (repeatable; default: all)")
    for k in ("kp", "ki", "kd"):
        g.add_argument(f"--{k}", type=_finite)
    lim = command("limits", help="set limits at run time")
    lim.add_argument("--axis", action="append", help="axis (repeatable; default: all)")
    lim.add_argument("--current", metavar="I", help="current clamp, e.g. 1.5A")
    lim.add_argument("--position", metavar="LOW:HIGH", help="soft position limits, e.g. -5mm:5mm")
    lim.add_argument("--following-error", metavar="E", help="e.g. 0.5mm")
    rec = command("record", help="record start FILE | record stop")
    rec.add_argument("action", choices=("start", "stop"))
    rec.add_argument("path", nargs="?", help="a name in the daemon's recordings dir (a/b.csv: under it)")
    rec.add_argument("--overwrite", action="store_true")
    command("clear", help="clear latched faults (every axis stays disabled)")
    ident = command("identify", help="run a commissioning excitation live: identify AXIS TEST")
    ident.add_argument("axis")
    ident.add_argument("test", help="electrical, step or sweep (see docs/commissioning.md)")
    ident.add_argument("--record", metavar="FILE", help="record the test to FILE")
    w = command("watch", help="a live status line from the telemetry stream",
                       description="One line per row: per axis ON/off (enabled), the estimate -> the "
                                   "reference, the tracking error against the true position where the "
                                   "device knows it (the simulator does), and the current; then "
                                   "FAULT and its cause while one is latched (every axis is off then).")
    w.add_argument("--decimation", type=int, help="one row every N ticks")
    w.add_argument("--count", type=int, help="stop after N rows")
    st = command("stall", help="test hook: stop the loop for SECONDS (simulator configs only)")
    st.add_argument("seconds")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        cmd, req = _build(args)
        client = Client(args.socket, args.timeout)
        try:
            if cmd == "watch":
                return _watch(client, args)
            reply = client.request(cmd, **req)
        finally:
            client.close()
    except ClientError as err:
        print(f"vcmctl: {err}", file=sys.stderr)
        return err.code
    except VcmdError as err:
        print(f"vcmctl: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK
    if not reply.get("ok"):
        return _error(reply, args)
    if args.json:
        print(json.dumps(reply))
    else:
        print(format_reply(cmd, reply))
    if cmd == "status" and reply.get("faults"):
        return EXIT_FAULT
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
