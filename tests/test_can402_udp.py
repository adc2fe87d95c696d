"""can402 on a bus with a real socket under it: udp_multicast, the drives in a process of their own.

python-can's ``virtual`` bus (tests/can402_rig.py's Rig) queues without limit; a socket does not.
Frames that come in while the host does not read - the drives' heartbeats from open() to the
loop's first tick, which took over 1.3 s in ``vcmd serve`` on a loaded 2-CPU machine - fill its
receive buffer (Linux's default 212992 bytes holds 256 of them), and what arrives then is dropped.
"""

from __future__ import annotations

import pytest
import yaml

from vcmd import config
from vcmd.controller import build_devices

from .can402_rig import DriveRackProcess, udp_config

#: frames the host and the drives ignore (no CANopen object of theirs on this id): the backlog
IGNORED_COB = 0x050
#: many times what the socket's receive buffer holds
BACKLOG = 2000


def test_a_backlog_from_a_pause_in_reading_does_not_cost_the_next_syncs_answers(tmp_path):
    """The backlog is made at once (no waiting): frames nobody reads, sent to the bus's group by a
    third socket, before the first SYNC. Every SYNC after must be answered in its window: before
    the fix the answers to the first were dropped, and every later TPDO then counted as answering
    an older SYNC, until the drives were reported silent ("no TPDO for 11 SYNCs in a row (limit
    10, 10 arrived late)"), though they had answered every one."""
    can = pytest.importorskip("can")
    pytest.importorskip("msgpack", reason="python-can's udp_multicast bus needs msgpack")
    path = udp_config(tmp_path)
    group = yaml.safe_load(path.read_text())["devices"]["amps"]["channel"]
    drives = DriveRackProcess(path)
    try:
        drv = build_devices(config.load(path))["amps"]
        drv.open()
        try:
            filler = can.Bus(interface="udp_multicast", channel=group)
            try:
                for _ in range(BACKLOG):
                    filler.send(can.Message(arbitration_id=IGNORED_COB, data=bytes(8), is_extended_id=False))
            finally:
                filler.shutdown()
            for _ in range(5):
                drv.read()                          # raises DaqTimeout if the drives look silent
                drv.write([0.0, 0.0])
            assert drv.counters["late_tpdo"] == 0
            assert all(node.outstanding == 0 and node.missed == 0 for node in drv._nodes)
        finally:
            drv.close()
    finally:
        drives.stop()
