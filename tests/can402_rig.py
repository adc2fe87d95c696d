"""A test rig for ``can402``: config/can-emulated.yaml on a private virtual bus, ticked by hand.

Every rig gets its own virtual channel, so tests cannot hear each other's
frames. The control loop is the real :class:`~vcmd.controller.Controller`,
so a fault is latched, zeroed and disabled exactly as ``vcmd run`` does it.
"""

from __future__ import annotations

import gc
import os
import time
import uuid
from pathlib import Path

import yaml

from vcmd.config import loads
from vcmd.controller import Controller, build_devices
from vcmd.telemetry import Telemetry
from vcmd.trajectory import parse_scan

from .event_process import EventProcess

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "can-emulated.yaml"

#: wall-clock limits for the tests: short enough to keep the real-time faults quick, long enough
#: that a loaded CI machine stalling the loop for tens of milliseconds trips nothing by itself
FAST = {"tpdo_timeout_s": 0.05, "heartbeat_timeout_s": 0.1, "drive_heartbeat_period_s": 0.005,
        "sync_timeout_s": 0.1, "drive_heartbeat_consumer_s": 0.15}
#: the loop rate of udp_config()
UDP_RATE_HZ = 50.0


def config_text(**amps) -> str:
    data = yaml.safe_load(CONFIG.read_text(encoding="utf-8"))
    data["devices"]["amps"]["channel"] = f"vcmd-test-{uuid.uuid4().hex[:12]}"
    data["devices"]["amps"].update(amps)
    return yaml.safe_dump(data, sort_keys=False)


class Rig:
    def __init__(self, **amps):
        self.config = loads(config_text(**{**FAST, **amps}))
        self.devices = build_devices(self.config)
        self.drv = self.devices["amps"]
        self.telemetry = Telemetry(list(self.config.axes), 1024, lossless=False)
        self.ctl = Controller(self.config, self.devices, self.telemetry)
        self.settle = int(round(self.config.loop.settle_s / self.config.dt))

    def __enter__(self) -> "Rig":
        # The drives' heartbeats and watchdogs run on the wall clock in this process. A full
        # collection of pytest's heap in a full run holds the interpreter for up to
        # 184 ms (measured), past the 100 ms heartbeat limit, and no heartbeat is sent meanwhile:
        # a "link lost" the loop would never see in vcmd run's small heap. So the heap the
        # suite built is out of the collector's sight while the rig runs, as vcmd serve does
        # with its own (gc.freeze); given back on exit.
        gc.freeze()
        self.drv.open()
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.ctl.disable()
            self.drv.close()
        finally:
            gc.unfreeze()

    def drive(self, channel: str):
        return self.drv.rack.by_node(self.drv.options.nodes[channel])

    def node(self, channel: str):
        return next(n for n in self.drv._nodes if n.channel == channel)

    def run(self, ticks: int) -> None:
        for _ in range(ticks):
            self.ctl.tick()

    def start(self, ticks: int = 200) -> None:
        """Settle, enable, start the circle and run until both coils carry current."""
        self.run(self.settle)
        # a fault while settling is the machine's, not the test's: name it whole
        assert not self.ctl.faults, [(f.axis, f.cause, f.detail, f.tick) for f in self.ctl.faults]
        self.ctl.enable()
        self.ctl.start_scan(parse_scan("circle:diameter=2mm,frequency=0.15Hz", list(self.config.axes)))
        self.run(ticks)

    def ticks_to_fault(self, limit: int = 1000) -> int:
        """Tick until a fault latches; return how many reads it took (1 = the very next one)."""
        for k in range(1, limit + 1):
            self.ctl.tick()
            if self.ctl.faults:
                return k
        raise AssertionError(f"no fault within {limit} ticks")


def udp_config(tmp_path: Path) -> Path:
    """config/can-emulated.yaml on python-can's udp_multicast bus, so the drives can live in a
    process of their own, at 50 Hz. A Python drive emulator in another process answered 250 Hz
    over UDP on an idle 2-CPU machine; at 100 Hz, with two CPU hogs beside the suite, its answers
    came 8-18 ms late for 20 SYNCs in a row although it ran at SCHED_FIFO (loopback UDP is partly
    delivered by the kernel's softirq thread, at normal priority: the likely cause)."""
    cfg = yaml.safe_load(CONFIG.read_text())
    cfg["loop"].update(clock="real", rate_hz=UDP_RATE_HZ)
    group = f"239.74.{os.getpid() % 250 + 1}.{int(time.time()) % 250 + 1}"   # runs at once do not meet
    # Two CI runs latched a fault during the daemon's start-up: a driver error (watchdogs then at
    # 0.2 s) and "no TPDO for 4 SYNCs in a row (3 arrived late)" (max_missed_tpdo then 3). The
    # cause, found with timestamps in both processes: the drives' process, then at SCHED_OTHER,
    # went unscheduled for up to 49 ms while the daemon started at SCHED_FIFO. can402_drive now
    # runs at SCHED_FIFO 90 as firmware would (docs/faults.md). The margins stay wide, as a
    # Python drive is still no drive: watchdogs at 0.5 s, an 18 ms TPDO window, and a TPDO may be
    # held 10 cycles (0.2 s).
    cfg["devices"]["amps"].update(interface="udp_multicast", channel=group, emulate=False,
                                  tpdo_timeout_s=0.018, max_missed_tpdo=10,
                                  sync_timeout_s=0.5, drive_heartbeat_consumer_s=0.5, heartbeat_timeout_s=0.5)
    for axis in cfg["axes"].values():
        # 50 Hz is not what the 10 kHz gains and the model check were designed for: feedforward
        # moves the stage (the point here is what happens to a driven coil when the host dies)
        axis["pid"].update(kp=0.0, ki=0.0, kd=0.0)
        axis["limits"]["following_error_m"] = 0.005
        axis["protection"] = {"unsafe_disable_model_check": True}
    path = tmp_path / "can-udp.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


class DriveRackProcess(EventProcess):
    """The emulated drives of ``config``'s can402 device as ``python -m vcmd.hal.emulators.can402_drive``."""

    def __init__(self, config: Path):
        super().__init__(["-m", "vcmd.hal.emulators.can402_drive", "--config", str(config)])
