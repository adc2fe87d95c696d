"""More than 10,000 malformed, oversized and random requests against a running daemon.

Every request is built to be wrong (random bytes, broken JSON, wrong envelope,
unknown commands and keys, values out of type or bounds, setpoints beyond the
limits), so the only acceptable answers are an error reply or a closed
connection. Many requests go down one connection at once, which keeps the test
to a few seconds. Afterwards the daemon must be up, no command applied and every
axis as it was; during the flood the loop must have gone on ticking, every tick due
made or counted as given up, at not much less than the share of its ticks it made
just before the flood (not at a nominal rate: how fast this machine is, is not asked).
"""

from __future__ import annotations

import json
import random
import socket
import time
from pathlib import Path

import yaml

from tests.daemon_rig import SIM_XY, Daemon
from vcmd.daemon import RESYNC_PERIODS

BATCH = 1000
BATCHES = 11
OVERSIZED = 30
MAX_REQUEST = 65536
#: What is checked is that a flood of bad requests is refused and leaves the loop running, not how
#: fast this machine ticks: at sim-xy.yaml's 10 kHz a 2-CPU VM about 3x slower than the dev machine
#: measured 6706 Hz during the flood (the test then asked for 10 kHz +- 10 %). 2 kHz is
#: config/serial-emulated.yaml's rate, with the same gains.
RATE_HZ = 2000.0
#: the stretch before the flood that the loop during it is compared with
QUIET_S = 2.0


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


def sim_xy_at(tmp_path: Path, rate_hz: float) -> Path:
    """config/sim-xy.yaml at another loop rate (its gains hold at 2 kHz: config/serial-emulated.yaml)."""
    cfg = yaml.safe_load(SIM_XY.read_text(encoding="utf-8"))
    cfg["loop"]["rate_hz"] = rate_hz
    path = tmp_path / "sim-xy.yaml"
    path.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    return path


def timed_status(d: Daemon) -> tuple[float, dict, float]:
    """(monotonic time before the request, the status, monotonic time after the reply)."""
    t0 = time.monotonic()
    status = d.request("status")
    return t0, status, time.monotonic()


def tick_account(a: tuple[float, dict, float], b: tuple[float, dict, float], rate_hz: float) -> dict:
    """Between two timed statuses: ticks made, ticks given up (missed), and the ticks due, as a
    range (each status was taken somewhere between its request and its reply); the share of the
    ticks due that were made counts from the middle of one round trip to the middle of the other."""
    (a0, sa, a1), (b0, sb, b1) = a, b
    made = sb["loop"]["ticks"] - sa["loop"]["ticks"]
    missed = sb["loop"]["missed_ticks"] - sa["loop"]["missed_ticks"]
    seconds = (b0 + b1) / 2 - (a0 + a1) / 2
    return {"made": made, "missed": missed, "due_min": (b0 - a1) * rate_hz, "due_max": (b1 - a0) * rate_hz,
            "share": made / (seconds * rate_hz), "seconds": seconds,
            # ticks due since the last one made, if the loop was held off when the second was read
            "held_at_end": sb["loop"]["last_tick_age_s"] * rate_hz}


def test_fuzz_ten_thousand_bad_requests(tmp_path):
    d = Daemon(tmp_path, config=sim_xy_at(tmp_path, RATE_HZ))
    try:
        rng = random.Random(20261212)
        # About real time: the same daemon, on the same machine at the same moment, untroubled
        # for a while, is what the flood is measured against
        quiet_from = timed_status(d)
        before = quiet_from[1]
        time.sleep(QUIET_S)
        flood_from = timed_status(d)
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
        flood_to = timed_status(d)
        after = flood_to[1]
        quiet = tick_account(quiet_from, flood_from, RATE_HZ)
        flood = tick_account(flood_from, flood_to, RATE_HZ)
        la = after["loop"]
        print(f"fuzz: {sent} requests ({answered} error replies, {closed} oversized closed) in "
              f"{flood['seconds']:.2f} s at {RATE_HZ:g} Hz; ticks made of those due: {quiet['share'] * 100:.1f} % "
              f"before, {flood['share'] * 100:.1f} % during ({flood['missed']} given up, "
              f"{la['overruns'] - before['loop']['overruns']} overruns); loop {la['measured_rate_hz']:.0f} Hz "
              f"at the end, worst lateness {la['worst_lateness_s'] * 1e3:.1f} ms")
        assert sent >= 10_000
        assert after["state"] == "running" and d.proc.poll() is None
        # every tick due was made or given up and counted (missed_ticks), never hidden: behind
        # by up to RESYNC_PERIODS (50) the loop is still catching up, beyond that it gives up
        # (and if it was held off right when a status was read, those ticks are not due yet)
        for span in (quiet, flood):
            assert span["made"] <= span["due_max"] + RESYNC_PERIODS + 1, span
            assert span["made"] + span["missed"] >= span["due_min"] - RESYNC_PERIODS - 1 - span["held_at_end"], span
        # The flood is parsed by the server thread, which shares one interpreter lock with the
        # loop: it may cost the loop ticks, not the loop itself. Relative to the same loop just
        # before (not to the nominal rate: a loaded machine is slow for both), with a wide bound:
        assert flood["share"] > 0.5 * quiet["share"], (quiet, flood)
        # and never stopped it. The worst lateness is the machine's as much as the flood's: under
        # two CPU hogs the 2 kHz loop was 0.1 s late in the quiet stretch (no tick given up in
        # the flood that run), 0.23 s at worst in 6 runs, and the old 10 kHz test saw 0.15 s; a
        # whole second is the loop held by the server, not the machine being busy
        assert la["worst_lateness_s"] < 1.0, "the loop stalled"
        assert la["commands_applied"] == before["loop"]["commands_applied"], "a fuzz request was acted on"
        assert not after["faults"]
        assert all(not a["enabled"] for a in after["axes"].values())
        assert all(a["gains"] == before["axes"][n]["gains"] and a["limits"] == before["axes"][n]["limits"]
                   for n, a in after["axes"].items())
        assert after["recording"]["path"] is None
        assert not list(tmp_path.glob("*.csv"))
        # and it goes on ticking after the flood
        later = d.request("status")
        assert later["loop"]["ticks"] > la["ticks"] and later["state"] == "running"
    finally:
        d.kill()
