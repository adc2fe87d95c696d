"""Shared fixtures. Everything here runs in virtual time: no test sleeps."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"


@pytest.fixture
def write_config(tmp_path):
    """Write YAML text to a file and return its path."""
    def write(text: str, name: str = "cfg.yaml") -> Path:
        path = tmp_path / name
        path.write_text(text, encoding="utf-8")
        return path
    return write


def run_cli(*args: str, cwd: Path = ROOT, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the real ``vcmd`` entry point in a subprocess, as a user would."""
    env = dict(os.environ)
    return subprocess.run([sys.executable, "-m", "vcmd.cli.main", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


SMALL_XY = (CONFIG / "sim-xy.yaml").read_text(encoding="utf-8")


def assert_outputs_zero_from(fault_tick: int, rec, summary: dict) -> None:
    """The fault promise on a recording: every tick recorded and none cut, ``u`` and ``enabled``
    exactly zero on every axis from the fault tick on, and the rows past the fault there too."""
    import numpy as np

    assert len(rec.data) == summary["ticks"] == summary["recorded_rows"]
    assert not rec.dropped_partial_line
    t = rec.find("t", None)
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert len(t) > fault_tick
    for axis in rec.axes():
        assert np.all(rec.find("u", axis)[fault_tick:] == 0.0), axis
        assert np.all(rec.find("enabled", axis)[fault_tick:] == 0.0), axis


def pytest_sessionstart(session):
    """Compile the control kernel once, before any test (vcmd.kernel.compile). The tests that
    start vcmd as a process read its output line by line; what they test is not a first run's
    compile (tests/test_kernel_cache.py is about that)."""
    from vcmd.kernel.compile import warm_up

    warm_up()
