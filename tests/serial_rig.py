"""The serial_adc board emulator as a subprocess on a pty of its own, and the host as ``vcmd run``.

Shared by the serial tests and the driver-fault tests. Times in the emulator's
JSON-line events are CLOCK_MONOTONIC, which every process on the machine shares.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

from .event_process import EventProcess

ROOT = Path(__file__).resolve().parents[1]
#: The emulator on a CPU of its own when there are two, as config/serial-emulated.yaml pins the loop
#: to CPU 0 (and the README starts the emulator with --cpu 1)
EMULATOR_CPU = ["--cpu", "1"] if {0, 1} <= os.sched_getaffinity(0) else []
CONFIG = ROOT / "config" / "serial-emulated.yaml"
RUN = [sys.executable, "-m", "vcmd.cli.main", "run"]


class Emulator(EventProcess):
    """The board emulator (``python -m vcmd.hal.emulators.serial_board``) on ``link``."""

    def __init__(self, link: Path, *args: str):
        self.link = link
        super().__init__(["-m", "vcmd.hal.emulators.serial_board", "--link", str(link), *EMULATOR_CPU, *args])


def board_factory(tmp_path):
    """``start(*args)`` starts an emulator on a link in ``tmp_path``; ``start.started`` lists them."""
    started = []

    def start(*args: str) -> Emulator:
        emu = Emulator(tmp_path / "board0", *args)
        started.append(emu)
        return emu

    start.started = started
    return start


def make_config(tmp_path: Path, link: Path, rate_hz: float | None = None, axes: dict | None = None,
                **board_options) -> Path:
    """config/serial-emulated.yaml pointed at ``link``, with some keys changed."""
    cfg = yaml.safe_load(CONFIG.read_text())
    cfg["devices"]["board"]["url"] = str(link)
    cfg["devices"]["board"].update(board_options)
    if rate_hz is not None:
        cfg["loop"]["rate_hz"] = rate_hz
    for axis in cfg["axes"].values():
        for section, keys in (axes or {}).items():
            axis[section].update(keys)
    path = tmp_path / "serial.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def run_host(config: Path, scan: str, duration: float, timeout: float = 60,
             record: Path | None = None) -> tuple[int, dict | None, str]:
    """``vcmd run CONFIG --json`` as a user runs it: (exit code, the summary, stderr)."""
    extra = ["--record", str(record)] if record is not None else []
    out = subprocess.run(RUN + [str(config), "--scan", scan, "--duration", str(duration), "--json", *extra],
                         cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    summary = json.loads(out.stdout) if out.stdout.strip() else None
    return out.returncode, summary, out.stderr


def report(name: str, **figures) -> None:
    """Print the measured figures (pytest -s shows them; -rA keeps them in the summary)."""
    print(f"\n[{name}] " + ", ".join(f"{k}={v}" for k, v in figures.items()))
