"""An emulator in a process of its own, reporting what it does as JSON lines on stdout.

The serial board emulator and the CAN drive rack both work this way; times in their
events are CLOCK_MONOTONIC, which every process on the machine shares.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


class EventProcess:
    """An emulator as a subprocess printing JSON-line events, collected by a reader thread."""

    def __init__(self, argv: list[str]):
        self.events: list[dict] = []
        self._new: queue.Queue = queue.Queue()
        # stderr to a file nobody has to drain (a pipe left unread can block a chatty child)
        self._stderr = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen([sys.executable, *argv], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=self._stderr, text=True)
        threading.Thread(target=self._read, daemon=True).start()
        try:
            self.wait_for("ready", timeout=20)
        except BaseException:
            self.stop()
            raise

    def _read(self) -> None:
        for line in self.proc.stdout:
            ev = json.loads(line)
            self.events.append(ev)
            self._new.put(ev)

    def wait_for(self, name: str, timeout: float, where=lambda ev: True) -> dict:
        for ev in self.events:
            if ev["event"] == name and where(ev):
                return ev
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {name!r} event from the emulator within {timeout} s; "
                                     f"events: {[e['event'] for e in self.events]}; "
                                     f"stderr: {self.stderr_text()}")
            try:
                ev = self._new.get(timeout=left)
            except queue.Empty:
                continue
            if ev["event"] == name and where(ev):
                return ev

    def stderr_text(self) -> str:
        self._stderr.seek(0)
        return self._stderr.read()

    def find(self, name: str) -> list[dict]:
        return [e for e in self.events if e["event"] == name]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
