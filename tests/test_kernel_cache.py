"""The compiled kernel's cache, as a user meets it: compiled once, said once, then invisible.

Each test points ``NUMBA_CACHE_DIR`` at an empty directory, so it sees a first run whatever the
developer's own cache holds. A first compile takes seconds (tens on a slow machine): the two
first runs go side by side, so the suite pays for about one.
"""

from __future__ import annotations

import json
import os
import pty
import select
import subprocess
import sys
import threading
import time

import pytest

from vcmd.kernel.compile import COMPILING_MESSAGE

from .conftest import CONFIG, ROOT
from .daemon_rig import Conn, NotifyListener

#: a first compile on a slow machine, with margin (about 17 s on the 2-CPU development VM, loaded)
COMPILE_TIMEOUT_S = 300


def _run_on_a_terminal(cache_dir, *args) -> str:
    """``vcmd run`` with stderr on a pseudo-terminal (what a person at a shell sees); returns
    everything written to it."""
    master, slave = pty.openpty()
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir)}
    proc = subprocess.Popen([sys.executable, "-m", "vcmd.cli.main", "run", *args], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=slave, stdin=subprocess.DEVNULL)
    os.close(slave)
    out = b""
    deadline = time.monotonic() + COMPILE_TIMEOUT_S
    while time.monotonic() < deadline:
        ready, _, _ = select.select([master], [], [], 0.5)
        if ready:
            try:
                chunk = os.read(master, 4096)
            except OSError:                    # the child closed its end
                break
            if not chunk:
                break
            out += chunk
        elif proc.poll() is not None:
            break
    proc.wait(10)
    os.close(master)
    assert proc.returncode == 0, out.decode(errors="replace")
    return out.decode(errors="replace")


def test_first_runs_of_run_and_serve_compile_once_and_later_runs_say_nothing(tmp_path):
    """Both first runs at once, each on an empty cache of its own (a first compile is tens of
    seconds on a slow machine: side by side, the test pays for one). ``vcmd run`` on a terminal
    says it compiles, once, and a second run on the same cache says nothing; ``vcmd serve`` is
    ready only once compiled (_serve_is_ready_only_once_the_kernel_is_compiled)."""
    cache = tmp_path / "numba-cache-run"
    args = (str(CONFIG / "sim-dpf.yaml"), "--duration", "0.05")
    first: list = []

    def run_first() -> None:
        try:
            first.append(_run_on_a_terminal(cache, *args))
        except BaseException as err:           # (an assertion in the thread: re-raised below)
            first.append(err)

    runner = threading.Thread(target=run_first, daemon=True)
    runner.start()
    try:
        _serve_is_ready_only_once_the_kernel_is_compiled(tmp_path)
    finally:
        runner.join(COMPILE_TIMEOUT_S)
    assert first, "vcmd run did not finish"
    if isinstance(first[0], BaseException):
        raise first[0]
    assert first[0].count(COMPILING_MESSAGE) == 1, first[0]
    assert any(cache.rglob("*.nbi")), "nothing was cached"
    again = _run_on_a_terminal(cache, *args)
    assert COMPILING_MESSAGE not in again, again


def _serve_is_ready_only_once_the_kernel_is_compiled(tmp_path):
    """READY=1 comes after the compile: the journal line that the compile is done is written
    before it, and the loop ticks at once (no first tick waiting seconds for numba)."""
    cache = tmp_path / "numba-cache"
    listener = NotifyListener(str(tmp_path / "notify.sock"))
    config = tmp_path / "sim-dpf.yaml"
    config.write_text((CONFIG / "sim-dpf.yaml").read_text().replace("rate_hz: 10000", "rate_hz: 2000"))
    log = open(tmp_path / "serve.log", "w")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "NOTIFY_SOCKET": listener.path, "VCMD_LOG_PRIORITY": "1"}
    sock = str(tmp_path / "vcmd.sock")
    proc = subprocess.Popen([sys.executable, "-m", "vcmd.cli.main", "serve", str(config), "--socket", sock,
                             "--recordings", str(tmp_path)], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        assert listener.has("READY=1", wait_s=COMPILE_TIMEOUT_S), (tmp_path / "serve.log").read_text()
        text = (tmp_path / "serve.log").read_text()
        assert COMPILING_MESSAGE in text and "control kernel compiled in" in text, text
        # the compile asked systemd for more time than TimeoutStartSec, before READY=1
        order = [m for _, m in listener.messages if "EXTEND_TIMEOUT_USEC=" in m or "READY=1" in m]
        assert "EXTEND_TIMEOUT_USEC=300000000" in order[0] and "READY=1" in order[-1], order
        c = Conn(sock)
        try:
            status = c.request("status")
        finally:
            c.close()
        assert status["state"] == "running"
        # a compile inside the loop would have made a tick seconds late
        assert status["loop"]["worst_lateness_s"] < 0.5, status["loop"]
    finally:
        proc.terminate()
        proc.wait(30)
        log.close()
        listener.close()


def test_the_unit_keeps_the_cache_where_protectsystem_strict_lets_it_write():
    unit = (ROOT / "systemd" / "vcmd.service").read_text()
    assert "CacheDirectory=vcmd" in unit
    assert "Environment=NUMBA_CACHE_DIR=/var/cache/vcmd" in unit
    assert "ProtectSystem=strict" in unit


# -- the first run's line, with stderr not a terminal (a pipe, a file, a CI log) ----------------

def _fake_first_compile(monkeypatch, module: str, message: str) -> list:
    """Make ``module.warm_up`` a first run: it announces, then does the real (cached) work."""
    import importlib

    mod = importlib.import_module(module)
    real, calls = mod.warm_up, []

    def first_run(announce=None):
        calls.append(announce)
        if announce is not None:
            announce(message)
        return real()
    monkeypatch.setattr(mod, "warm_up", first_run)
    return calls


@pytest.mark.parametrize("command", [
    ("run", str(CONFIG / "sim-dpf.yaml"), "--duration", "0.05", "--json"),
    ("run", str(CONFIG / "sim-dpf.yaml"), "--identify", "electrical", "--axis", "x", "-o", "{tmp}/el.yaml"),
    ("bench", str(CONFIG / "sim-dpf.yaml"), "--ticks", "100", "--realtime-seconds", "0", "--json"),
])
def test_a_first_compile_is_said_on_stderr_when_it_is_not_a_terminal(monkeypatch, capsys, tmp_path, command):
    """capsys's stderr is no terminal: the line is there all the same, and stdout is only the result."""
    from vcmd.cli.main import main

    calls = _fake_first_compile(monkeypatch, "vcmd.kernel.compile", COMPILING_MESSAGE)
    assert main([arg.format(tmp=tmp_path) for arg in command]) == 0
    out, err = capsys.readouterr()
    assert calls and err.count(COMPILING_MESSAGE) == 1, err
    assert COMPILING_MESSAGE not in out
    if "--json" in command:
        json.loads(out)                                  # stdout stays one JSON object


def test_estimates_first_compile_of_the_smoother_is_said_on_stderr_too(monkeypatch, capsys, tmp_path):
    from vcmd.cli.main import main
    from vcmd.estimators.smoother import COMPILING_MESSAGE as SMOOTHER_MESSAGE

    rec = tmp_path / "rec.csv"
    rec.write_text("t,v,i\n0,0,0\n0.0001,0.01,0.001\n0.0002,0.02,0.002\n")
    calls = _fake_first_compile(monkeypatch, "vcmd.estimators.smoother", SMOOTHER_MESSAGE)
    assert main(["estimate", str(CONFIG / "sim-dpf.yaml"), str(rec), "-o", str(tmp_path / "o.csv")]) == 0
    out, err = capsys.readouterr()
    assert calls and err.count(SMOOTHER_MESSAGE) == 1, err
    assert out.startswith("wrote ")
