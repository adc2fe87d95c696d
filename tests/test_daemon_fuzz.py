"""More than 10,000 malformed, oversized and random requests against a running daemon.

Every request is built to be wrong (random bytes, broken JSON, wrong envelope,
unknown commands and keys, values out of type or bounds, setpoints beyond the
limits), so the only acceptable answers are an error reply or a closed
connection. Many requests go down one connection at once, which keeps the test
to a few seconds. Afterwards the daemon must be up, its loop at its rate, no
command applied and every axis as it was.
"""

from __future__ import annotations

import json
import random
import socket
import time

import pytest

from tests.daemon_rig import Daemon

BATCH = 1000
BATCHES = 11
OVERSIZED = 30
MAX_REQUEST = 65536


def _invalid_requests(rng: random.Random) -> list[bytes]:
    """One batch of requests none of which may be acted on."""
    v = {"version": 1}
    templates = [
        {**v, "cmd": "enable", "axes": ["z"]},
        {**v, "cmd": "enable", "axes": "x"},
        {**v, "cmd": "enable", "axes": []},
        {**v, "cmd": "disable", "axes": [1]},
        {**v, "cmd": "move", "positions_m": {"x": 0.5}},
        {**v, "cmd": "move", "positions_m": {"x": -0.0061}},
        {**v, "cmd": "move", "positions_m": {"x": True}},
        {**v, "cmd": "move", "positions_m": {"x": "1mm"}},
        {**v, "cmd": "move", "positions_m": {"q": 0.0}},
        {**v, "cmd": "move", "positions_m": {}},
        {**v, "cmd": "move", "positions_m": {"x": 0.001}, "velocity_m_per_s": -1},
        {**v, "cmd": "move", "positions_m": {"x": 0.001}, "velocity_m_per_s": 1e9},
        {**v, "cmd": "scan", "spec": "circle:diameter=20mm,frequency=0.15Hz"},
        {**v, "cmd": "scan", "spec": "sine:amplitude=1mm"},
        {**v, "cmd": "scan", "spec": "warp:speed=9"},
        {**v, "cmd": "scan", "spec": ""},
        {**v, "cmd": "scan", "spec": 5},
        {**v, "cmd": "scan", "spec": "hold", "duration_s": -3},
        {**v, "cmd": "gains", "kp": -1},
        {**v, "cmd": "gains", "kp": "10"},
        {**v, "cmd": "gains", "ki": 1e30},
        {**v, "cmd": "gains"},
        {**v, "cmd": "gains", "axes": ["x"], "kd": [1]},
        {**v, "cmd": "limits", "position_m": [0.001, -0.001]},
        {**v, "cmd": "limits", "position_m": [0.001]},
        {**v, "cmd": "limits", "current_a": 0},
        {**v, "cmd": "limits", "following_error_m": {"a": 1}},
        {**v, "cmd": "limits"},
        {**v, "cmd": "record", "action": "delete"},
        {**v, "cmd": "record", "action": "start"},
        {**v, "cmd": "record", "action": "stop"},
        {**v, "cmd": "record", "action": "start", "path": "../../etc/passwd"},
        {**v, "cmd": "identify", "axis": "q", "test": "electrical"},
        {**v, "cmd": "identify", "axis": "x", "test": "nuclear"},
        {**v, "cmd": "identify", "axis": "x", "test": "electrical"},     # refused: not enabled
        {**v, "cmd": "watch", "decimation": 0},
        {**v, "cmd": "watch", "decimation": 1.5},
        {**v, "cmd": "watch", "decimation": 100, "count": -1},
        {**v, "cmd": "stall", "seconds": 100},
        {**v, "cmd": "stall", "seconds": 0},
        {**v, "cmd": "stall"},
        {**v, "cmd": "status", "extra": 1},
        {**v, "cmd": "clear", "axes": ["x"]},
        {**v, "cmd": "launch"},
        {**v, "cmd": None},
        {"version": 2, "cmd": "status"},
        {"version": True, "cmd": "enable"},
        {"version": "1", "cmd": "enable"},
        {"cmd": "enable"},
        {**v, "cmd": "enable", "id": {"deep": 1}},
        {**v, "cmd": "enable", "id": "x" * 100},
    ]
    raw = [
        b"", b"   ", b"{", b"}", b"[]", b"null", b"1", b'"enable"', b"{'cmd': 'enable'}",
        b'{"version": 1, "cmd": "move", "positions_m": {"x": NaN}}',
        b'{"version": 1, "cmd": "move", "positions_m": {"x": Infinity}}',
        b'{"version": 1, "cmd": "enable"', b"\xff\xfe\x00enable", b'{"version": 1, "cmd": "en\xc3able"}',
        b"[" * 5000 + b"]" * 5000, b'{"version": 1, "cmd": "enable", "axes": ' + b"[" * 3000 + b"]" * 3000 + b"}",
    ]
    out = []
    for _ in range(BATCH):
        kind = rng.random()
        if kind < 0.45:
            out.append(json.dumps(rng.choice(templates)).encode())
        elif kind < 0.6:
            out.append(rng.choice(raw))
        elif kind < 0.8:
            n = rng.randrange(1, 200)
            out.append(bytes(rng.randrange(256) for _ in range(n)).replace(b"\n", b" "))
        elif kind < 0.9:
            # a known command with a random unknown key
            cmd = rng.choice(["enable", "disable", "stop", "status", "clear", "move", "scan"])
            key = "".join(rng.choice("abcdefghijklmnop_") for _ in range(rng.randrange(1, 12)))
            out.append(json.dumps({**v, "cmd": cmd, "zz_" + key: rng.random()}).encode())
        else:
            # random JSON that is not a request object with version 1
            value = rng.choice([rng.random(), [rng.random()] * 3, {"cmd": "enable", "version": rng.random() + 1.5},
                                "x" * rng.randrange(100), {"a": {"b": [1, 2, {"c": None}]}}])
            out.append(json.dumps(value).encode())
    return out


def _send_batch(path: str, lines: list[bytes]) -> tuple[int, int]:
    """Send all lines, read until every one is answered or the connection closes."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(20)
    s.connect(path)
    s.sendall(b"\n".join(lines) + b"\n")
    f = s.makefile("rb")
    errors = 0
    for _ in lines:
        line = f.readline()
        if not line:
            break
        reply = json.loads(line)
        assert reply["version"] == 1
        assert reply["ok"] is False, reply
        assert reply["error"]["code"] in ("bad_request", "invalid", "refused", "unavailable", "busy")
        errors += 1
    f.close()
    s.close()
    return errors, len(lines)


def test_fuzz_ten_thousand_bad_requests(tmp_path):
    d = Daemon(tmp_path)
    try:
        rng = random.Random(20261212)
        before = d.request("status")
        t0 = time.monotonic()
        answered = sent = 0
        for _ in range(BATCHES):
            a, n = _send_batch(d.socket, _invalid_requests(rng))
            assert a == n, f"{n - a} requests of a batch unanswered"
            answered += a
            sent += n
        closed = 0
        for k in range(OVERSIZED):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(10)
            s.connect(d.socket)
            big = b'{"version": 1, "cmd": "enable", "pad": "' + b"A" * (MAX_REQUEST + 10 + 997 * k) + b'"}'
            try:
                s.sendall(big + (b"\n" if k % 2 else b""))
            except (BrokenPipeError, ConnectionResetError):
                pass
            f = s.makefile("rb")
            try:
                reply = f.readline()
                assert not reply or json.loads(reply)["ok"] is False
                assert f.readline() == b""              # then the connection is closed
            except ConnectionResetError:
                # closed with our unread bytes still in its buffer: the kernel resets rather than
                # ends the stream; closed either way, which is what is asked
                pass
            closed += 1
            f.close()
            s.close()
            sent += 1
        elapsed = time.monotonic() - t0
        after = d.request("status")
        lb, la = before["loop"], after["loop"]
        ticks_expected = elapsed * lb["rate_hz"]
        achieved = (la["ticks"] - lb["ticks"]) / ticks_expected
        print(f"fuzz: {sent} requests ({answered} error replies, {closed} oversized closed) in {elapsed:.2f} s; "
              f"loop {la['measured_rate_hz']:.0f} Hz, {achieved * 100:.2f} % of the ticks due, "
              f"{la['overruns'] - lb['overruns']} overruns, {la['missed_ticks'] - lb['missed_ticks']} missed")
        assert sent >= 10_000
        assert after["state"] == "running" and d.proc.poll() is None
        # wide bounds: the test machine is shared (2 CPUs, load 2-4 from other jobs), and a loop
        # in Python shares one interpreter lock with the server parsing the flood. Ticks it
        # could not make in time are given up and counted (missed_ticks), never hidden.
        assert la["measured_rate_hz"] == pytest.approx(lb["rate_hz"], rel=0.1)
        assert achieved > 0.9, "the loop fell behind during the fuzz"
        assert la["worst_lateness_s"] < 0.1, "the loop stalled"
        assert la["commands_applied"] == lb["commands_applied"], "a fuzz request was acted on"
        assert not after["faults"]
        assert all(not a["enabled"] for a in after["axes"].values())
        assert all(a["gains"] == before["axes"][n]["gains"] and a["limits"] == before["axes"][n]["limits"]
                   for n, a in after["axes"].items())
        assert after["recording"]["path"] is None
        assert not list(tmp_path.glob("*.csv"))
    finally:
        d.kill()
