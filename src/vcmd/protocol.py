"""The control socket's wire format: one JSON object per line, each way, with a version.

Request::

    {"version": 1, "id": 7, "cmd": "move", "positions_m": {"x": 0.001}}

Reply (``id`` echoed when given)::

    {"version": 1, "id": 7, "ok": true, ...}
    {"version": 1, "id": 7, "ok": false, "error": {"code": "refused", "message": "..."}}

Decoding is strict because a request can move a stage: the bytes must be
UTF-8, the JSON must be one object without NaN or Infinity (Python's json
accepts them by default), no object may give a key twice (Python's json keeps
the last, so ``{"cmd": "status", "cmd": "enable"}`` would read as an enable
that a log or a proxy showing the first key calls a status), ``version`` must
be :data:`VERSION`, ``cmd`` a known command, and every other key one that
command takes. Anything else is a :class:`RequestError` and is answered, never
acted on.
"""

from __future__ import annotations

import json
import math
from typing import Any, Mapping

from .errors import VcmdError

VERSION = 1
MAX_BRACKETS = 64

#: command -> the request keys it accepts (besides version, id, cmd)
COMMANDS: dict[str, frozenset[str]] = {
    "status": frozenset(),
    "enable": frozenset({"axes"}),
    "disable": frozenset({"axes"}),
    "move": frozenset({"positions_m", "velocity_m_per_s", "acceleration_m_per_s2"}),
    "scan": frozenset({"spec", "duration_s"}),
    "stop": frozenset({"axes"}),
    "gains": frozenset({"axes", "kp", "ki", "kd"}),
    "limits": frozenset({"axes", "current_a", "position_m", "following_error_m"}),
    "record": frozenset({"action", "path", "overwrite"}),
    "clear": frozenset(),
    "identify": frozenset({"axis", "test", "record"}),
    "watch": frozenset({"decimation", "count"}),
    "stall": frozenset({"seconds"}),
}

#: error codes: bad_request (malformed, unknown), invalid (a value out of bounds),
#: refused (valid, but not now or not allowed), unavailable, busy, internal
CODES = ("bad_request", "invalid", "refused", "unavailable", "busy", "internal")


class RequestError(VcmdError):
    """A request that is malformed, unknown, out of bounds or refused. Part of the VcmdError tree."""

    def __init__(self, code: str, message: str):
        self.code = code
        self.message = message
        super().__init__(message)


def _no_constants(name: str) -> Any:
    raise RequestError("bad_request", f"{name} is not a number JSON allows")


#: the most digits an integer in a request may have: every number vcmd takes is a float at heart
#: (a gain, a count, a decimation), and a longer one cannot become a float (10**400 overflowed
#: inside the gain check, answered as an internal error)
MAX_INT_DIGITS = 18


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise RequestError("bad_request", f"integer of {len(text.lstrip('-'))} digits: at most "
                                          f"{MAX_INT_DIGITS} (write large values as floats, e.g. 1e9)")
    return int(text)


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict:
    """``object_pairs_hook`` for every object, at any depth: a key given twice is refused.

    The config loader refuses duplicate keys for the same reason: whichever copy a reader
    takes, some other reader (a person, a log, another JSON library) takes the other one.
    """
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise RequestError("bad_request", f"key {_short(key)} given twice (refused: "
                                              "which one would count is not obvious)")
        out[key] = value
    return out


def decode(line: bytes) -> dict:
    """Parse and check the envelope of one request line (without its newline)."""
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError:
        raise RequestError("bad_request", "request is not UTF-8") from None
    if not text.strip():
        raise RequestError("bad_request", "empty request")
    if text.count("[") + text.count("{") > MAX_BRACKETS:
        # no request nests or lists this much; refusing before parsing keeps a pathological
        # line from holding the GIL (and so the loop) for milliseconds
        raise RequestError("bad_request", f"more than {MAX_BRACKETS} brackets: not a request")
    try:
        req = json.loads(text, parse_constant=_no_constants, object_pairs_hook=_no_duplicates,
                         parse_int=_bounded_int)
    except RequestError:
        raise
    except (ValueError, RecursionError) as err:
        raise RequestError("bad_request", f"not JSON: {str(err)[:80]}") from None
    if not isinstance(req, dict):
        raise RequestError("bad_request", "a request is a JSON object")
    version = req.get("version")
    if version != VERSION or isinstance(version, bool):
        raise RequestError("bad_request", f"'version' must be {VERSION} (got {_short(version)})")
    cmd = req.get("cmd")
    if not isinstance(cmd, str) or cmd not in COMMANDS:
        raise RequestError("bad_request", f"unknown cmd {_short(cmd)}; commands: {', '.join(COMMANDS)}")
    ident = req.get("id")
    if ident is not None and not (isinstance(ident, (int, str)) and not isinstance(ident, bool)
                                  and len(str(ident)) <= 64):
        raise RequestError("bad_request", "'id' must be a short string or integer")
    extra = set(req) - COMMANDS[cmd] - {"version", "id", "cmd"}
    if extra:
        raise RequestError("bad_request", f"{cmd}: unknown key {_short(sorted(extra)[0])}; "
                                          f"keys: {', '.join(sorted(COMMANDS[cmd])) or 'none'}")
    return req


def encode(obj: Mapping) -> bytes:
    """One reply line. Non-finite floats become null: JSON has no NaN."""
    return (json.dumps(finite_or_null(obj), allow_nan=False, separators=(",", ":")) + "\n").encode("utf-8")


def ok(req: Mapping | None, **fields: Any) -> dict:
    out: dict[str, Any] = {"version": VERSION}
    if req is not None and req.get("id") is not None:
        out["id"] = req["id"]
    out["ok"] = True
    out.update(fields)
    return out


def error(req: Mapping | None, code: str, message: str) -> dict:
    out: dict[str, Any] = {"version": VERSION}
    if req is not None and isinstance(req, Mapping) and req.get("id") is not None:
        out["id"] = req["id"]
    out["ok"] = False
    out["error"] = {"code": code, "message": message}
    return out


# -- typed getters for request values (raise RequestError naming the key) -------------------

def number(req: Mapping, key: str, *, default: Any = ..., gt: float | None = None,
           ge: float | None = None, le: float | None = None) -> float:
    if key not in req:
        if default is ...:
            raise RequestError("invalid", f"{req['cmd']}: missing {key!r} (a number)")
        return default
    value = req[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise RequestError("invalid", f"{req['cmd']}: {key!r} must be a finite number, got {_short(value)}")
    value = float(value)
    if gt is not None and not value > gt:
        raise RequestError("invalid", f"{req['cmd']}: {key!r} must be > {gt:g} (got {value:g})")
    if ge is not None and not value >= ge:
        raise RequestError("invalid", f"{req['cmd']}: {key!r} must be >= {ge:g} (got {value:g})")
    if le is not None and not value <= le:
        raise RequestError("invalid", f"{req['cmd']}: {key!r} must be <= {le:g} (got {value:g})")
    return value


def string(req: Mapping, key: str, *, default: Any = ..., max_len: int = 4096) -> str:
    if key not in req:
        if default is ...:
            raise RequestError("invalid", f"{req['cmd']}: missing {key!r} (a string)")
        return default
    value = req[key]
    if not isinstance(value, str) or not value or len(value) > max_len or "\0" in value:
        raise RequestError("invalid", f"{req['cmd']}: {key!r} must be a non-empty string, got {_short(value)}")
    return value


def axes(req: Mapping, known: list[str], key: str = "axes") -> list[str] | None:
    """``axes``: omitted or null for all, else a list of axis names."""
    value = req.get(key)
    if value is None:
        return None
    if not isinstance(value, list) or not value or not all(isinstance(a, str) for a in value):
        raise RequestError("invalid", f"{req['cmd']}: {key!r} must be a list of axis names")
    for a in value:
        if a not in known:
            raise RequestError("invalid", f"{req['cmd']}: no axis {_short(a)}; axes: {', '.join(known)}")
    return list(dict.fromkeys(value))


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def finite_or_null(obj: Any) -> Any:
    """JSON has no infinity or NaN: such a number (an unbounded range, no estimate) prints as null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v) for v in obj]
    return obj
