"""The fuzzer's second half: valid commands with hostile values, against a daemon that scans.

tests/test_daemon_fuzz.py sends malformed requests; this sends well-formed ones, every key right
and every value wrong (huge, tiny, absurd but finite, the wrong axis, paths out of the recordings
dir, specs the limits or the loop rate refuse), generated from a fixed seed.
"""

from __future__ import annotations

import json
import random
import time

from tests.daemon_rig import Daemon
from tests.test_daemon_fuzz import BATCH, _send_batch


# -- valid commands with hostile values ----------------------------------------------------------

HOSTILE_NUMBERS = [1e308, -1e308, 1e300, 5e-324, -5e-324, 1e-300, 0.0, -0.0, -1.0, 1e9, 1e12, -1e6,
                   2.0001, 1.0, 0.0061, -0.0061, 7e-3, 2**63, -(2**63), 10**400]
HOSTILE_PATHS = ["/etc/passwd", "/proc/self/comm", "/dev/shm/psm_vcmd", "/dev/zero", "../escape.csv",
                 "a/../../b.csv", "/tmp/../etc/x.csv", "\ud800.csv", "a\u0000b.csv", "", ".", "..", "/",
                 "x" * 5000, "~root/x.csv", "//etc//passwd"]
HOSTILE_AXES = ["z", "", "X", "x ", "xx", "*", "../x", 0, True, ["x", "x", "q"], {"x": 1}]
HOSTILE_SPECS = ["circle:diameter=20mm,frequency=0.15Hz", "circle:diameter=2,frequency=0.15Hz",
                 "sine:axis=x,amplitude=50mm,frequency=999.5Hz", "sine:axis=x,amplitude=1nm,frequency=4kHz",
                 "sine:axis=x,amplitude=4mm,frequency=0.1Hz,phase=90deg,ramp=5ms",
                 "sine:axis=x,amplitude=1e308mm,frequency=1Hz", "lissajous:amplitude=1mm,fx=1e308Hz,fy=1Hz",
                 "square:axis=x,amplitude=1mm,frequency=50Hz", "raster:width=20mm,height=2mm,frequency=1Hz",
                 "step:axis=x,amplitude=1mm,rise=1us", "hold:position=1e300m", "sine:axis=q,amplitude=1mm,frequency=1Hz",
                 "circle:diameter=2mm,frequency=0.15Hz,ramp=1e-9s", "circle:diameter=-2mm,frequency=0.15Hz"]


def _hostile_values(rng: random.Random) -> list[bytes]:
    """Requests with every key right and every value wrong: huge, tiny, absurd, the wrong axis, a path
    outside the recordings dir. Each must be refused; none may change the daemon."""
    v = {"version": 1}

    def num():
        return rng.choice(HOSTILE_NUMBERS)

    def axes():
        return rng.choice([[rng.choice(HOSTILE_AXES)], rng.choice(HOSTILE_AXES)])

    makers = [
        lambda: {**v, "cmd": "gains", rng.choice(["kp", "ki", "kd"]): rng.choice([1e9, 1e12, 1e7, 1e300, -1.0,
                                                                                     10**400, 5 * 270000.0])},
        lambda: {**v, "cmd": "gains", "axes": axes(), "kp": 10900.0},
        lambda: {**v, "cmd": "limits", "current_a": rng.choice([1000.0, 2.0001, 1e308, -1.0, 0.0, 5e-324])},
        lambda: {**v, "cmd": "limits", "position_m": rng.choice([[-1e300, 1e300], [-0.0061, 0.006], [-0.006, 7e-3],
                                                                 [-10**400, 0.001], [5e-324, 1e308]])},
        lambda: {**v, "cmd": "limits", "position_m": [num(), num(), num()]},
        lambda: {**v, "cmd": "limits", "following_error_m": rng.choice([1.0, 0.001, 1e308, -1e-9, 0.0])},
        lambda: {**v, "cmd": "limits", "axes": axes(), "current_a": 1.0},
        lambda: {**v, "cmd": "move", "positions_m": {"x": rng.choice([1e308, -1e308, 0.0061, -7e-3, 1e300])}},
        lambda: {**v, "cmd": "move", "positions_m": {rng.choice(HOSTILE_AXES[:8]): 0.0}},
        lambda: {**v, "cmd": "move", "positions_m": {"x": 1e-3}, "velocity_m_per_s": num()},
        lambda: {**v, "cmd": "scan", "spec": rng.choice(HOSTILE_SPECS)},
        lambda: {**v, "cmd": "scan", "spec": "circle:diameter=2mm,frequency=0.15Hz", "duration_s": rng.choice(
            [-1.0, 1e308, 1e7, -5e-324])},
        lambda: {**v, "cmd": "record", "action": "start", "path": rng.choice(HOSTILE_PATHS),
                 "overwrite": rng.choice([True, False])},
        lambda: {**v, "cmd": "identify", "axis": rng.choice(HOSTILE_AXES[:8]), "test": "electrical"},
        lambda: {**v, "cmd": "identify", "axis": "x", "test": rng.choice(["", "sweep2", "../step", "e" * 300])},
        lambda: {**v, "cmd": "identify", "axis": "x", "test": "electrical", "record": rng.choice(HOSTILE_PATHS)},
        lambda: {**v, "cmd": "watch", "decimation": rng.choice([0, -1, 10**12, 1.5, 2**63]),
                 "count": rng.choice([0, -5, 1.5])},
        lambda: {**v, "cmd": rng.choice(["enable", "disable", "stop"]), "axes": axes()},
    ]
    out = []
    for _ in range(BATCH):
        out.append(json.dumps(rng.choice(makers)()).encode())
    return out


def test_fuzz_valid_commands_with_hostile_values(tmp_path):
    """Issue 12: every key right, every value wrong, against a daemon scanning a circle. Each one is
    refused; afterwards the scan is still enabled, faultless and on track, and nothing changed."""
    d = Daemon(tmp_path)
    try:
        assert d.vcmctl("enable").returncode == 0
        assert d.vcmctl("scan", "circle:diameter=2mm,frequency=0.15Hz", "--duration", "0").returncode == 0
        time.sleep(1.2)                                   # past the blend-in
        before = d.request("status")
        rng = random.Random(20261218)
        sent = 0
        for _ in range(3):
            a, n = _send_batch(d.socket, _hostile_values(rng))
            assert a == n, f"{n - a} requests of a batch unanswered"
            sent += n
        after = d.request("status")
        print(f"hostile values: {sent} requests, every one refused; "
              f"{after['loop']['commands_applied'] - before['loop']['commands_applied']} applied")
        assert after["state"] == "running" and not after["faults"]
        assert after["loop"]["commands_applied"] == before["loop"]["commands_applied"]
        for name, a in after["axes"].items():
            assert a["enabled"] and a["activity"] == "scan"
            assert abs(a["tracking_error_m"]) < 5e-6
            assert a["gains"] == before["axes"][name]["gains"] and a["limits"] == before["axes"][name]["limits"]
        assert after["recording"]["path"] is None
        assert not list(tmp_path.glob("*.csv")) and not (tmp_path.parent / "escape.csv").exists()
    finally:
        d.kill()
