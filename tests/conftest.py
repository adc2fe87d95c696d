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
