"""A real ``vcmd serve`` subprocess for the daemon tests, driven only through its socket and vcmctl.

These are the suite's only real-time tests (docs/architecture.md keeps every other test in
virtual time): the daemon's job is to run in real time, so that is what they
measure. Bounds are wide where timing is involved and say why.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SIM_XY = ROOT / "config" / "sim-xy.yaml"
#: The daemon tests' rate. They test what the daemon does, not how fast this machine is, so
#: they run sim-xy (same gains) at a rate any machine of this kind holds with a wide margin:
#: a 2-core 2 GHz VM took 56 us (p50) and 216 us (p99) a tick, against this 500 us period.
#: vcmd serve's own rate check (vcmd.preflight) would refuse to enable at 10 kHz there.
TEST_RATE_HZ = 2000
DT = 1.0 / TEST_RATE_HZ
SIM_XY_TEXT = SIM_XY.read_text(encoding="utf-8").replace("rate_hz: 10000 ", f"rate_hz: {TEST_RATE_HZ} ", 1)
assert f"rate_hz: {TEST_RATE_HZ} " in SIM_XY_TEXT
#: python, numpy, scipy and the daemon's set-up: 7 s under two CPU hogs on the 2-CPU VM, and past
#: 20 s while other real-time processes (SCHED_FIFO) took most of both CPUs
START_TIMEOUT_S = 60.0


class Conn:
    """One control-socket connection speaking the protocol by hand (no vcmctl code)."""

    def __init__(self, path: str, timeout: float = 10.0):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        self.sock.connect(path)
        self.file = self.sock.makefile("rb")

    def request(self, cmd: str, **args) -> dict:
        self.sock.sendall((json.dumps({"version": 1, "cmd": cmd, **args}) + "\n").encode())
        return self.receive()

    def receive(self) -> dict:
        line = self.file.readline()
        if not line:
            raise ConnectionError("closed")
        return json.loads(line)

    def close(self) -> None:
        self.file.close()
        self.sock.close()


class NotifyListener:
    """A datagram socket standing in for systemd: records (monotonic time, message)."""

    def __init__(self, path: str):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, key: str) -> list[float]:
        return [t for t, m in self.messages if key in m.split("\n")]

    def has(self, prefix: str, wait_s: float = 2.0) -> bool:
        """Whether a message line starts with ``prefix``, waiting up to ``wait_s`` for it: the
        listener thread may not have taken in a datagram the daemon has already sent."""
        deadline = time.monotonic() + wait_s
        while True:
            if any(line.startswith(prefix) for _, m in self.messages for line in m.split("\n")):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def close(self) -> None:
        self._stop = True
        self._thread.join(1.0)
        self.sock.close()


class Daemon:
    def __init__(self, tmp: Path, config: Path | None = None, env: dict | None = None,
                 socket_path: Path | None = None, new_session: bool = False):
        """``config`` defaults to sim-xy at :data:`TEST_RATE_HZ`. ``new_session``: the daemon leads
        a process group of its own (with its recorder), for tests that kill the whole group."""
        self.tmp = tmp
        if config is None:
            config = tmp / "sim-xy-test.yaml"
            config.write_text(SIM_XY_TEXT, encoding="utf-8")
        self.socket = str(socket_path or (tmp / "vcmd.sock"))
        self.log_path = tmp / "serve.log"
        full_env = {**os.environ, "VCMD_LOG_PRIORITY": "1", **(env or {})}
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "vcmd.cli.main", "serve", str(config), "--socket", self.socket,
             "--recordings", str(tmp)],
            cwd=ROOT, env=full_env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=new_session)
        try:
            self._wait_socket()
        except BaseException:
            self.kill()              # one that did not come up is not left running, at SCHED_FIFO
            raise

    def _wait_socket(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"vcmd serve exited {self.proc.returncode}: {self.log_text()}")
            try:
                c = Conn(self.socket, timeout=2.0)
                reply = c.request("status")
                c.close()
                if reply.get("state") == "running":
                    return
            except OSError:
                pass
            time.sleep(0.05)
        raise RuntimeError(f"vcmd serve did not come up: {self.log_text()}")

    def conn(self) -> Conn:
        return Conn(self.socket)

    def request(self, cmd: str, **args) -> dict:
        c = self.conn()
        try:
            return c.request(cmd, **args)
        finally:
            c.close()

    def vcmctl(self, *args: str, timeout: float = 30.0, **kw) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "vcmd.cli.vcmctl", "--socket", self.socket, *args],
                              cwd=ROOT, capture_output=True, text=True, timeout=timeout, **kw)

    def vcmctl_json(self, *args: str) -> dict:
        out = self.vcmctl("--json", *args)
        assert out.returncode == 0, (out.returncode, out.stdout, out.stderr)
        return json.loads(out.stdout)

    def terminate(self, timeout: float = 10.0) -> tuple[int, float]:
        """SIGTERM; return (exit code, seconds until it exited)."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        code = self.proc.wait(timeout)
        return code, time.monotonic() - t0

    def log_text(self) -> str:
        self.log.flush()
        return self.log_path.read_text()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.log.close()
