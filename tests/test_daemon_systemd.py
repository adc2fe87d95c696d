"""The systemd unit and its sysusers/tmpfiles snippets, checked by systemd's own tools.

``systemd-analyze verify`` needs the ExecStart= binary to exist, and the unit names
the packaged path /usr/bin/vcmd; the test verifies a copy whose ExecStart points at
this checkout's ``vcmd`` and changes nothing else. verify does not check that
User=vcmd exists (sysusers creates it at install); the sysusers snippet itself is
checked with ``systemd-sysusers --dry-run``, which writes nothing.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "systemd" / "vcmd.service"


def _vcmd_binary() -> str:
    found = shutil.which("vcmd") or str(Path(sys.executable).with_name("vcmd"))
    if not Path(found).exists():
        pytest.skip("no installed vcmd entry point to put in ExecStart=")
    return found


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze is not installed (Debian: apt-get install systemd)")
def test_unit_passes_systemd_analyze_verify(tmp_path):
    text = UNIT.read_text()
    assert "ExecStart=/usr/bin/vcmd serve " in text
    copy = tmp_path / "vcmd.service"
    copy.write_text(text.replace("ExecStart=/usr/bin/vcmd ", f"ExecStart={_vcmd_binary()} "))
    out = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "vcmd.service" not in out.stderr, out.stderr        # no warnings about our unit either


def test_unit_has_the_required_settings():
    text = UNIT.read_text()
    for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "User=vcmd", "SupplementaryGroups=dialout",
                 "RuntimeDirectory=vcmd", "StateDirectory=vcmd", "CPUSchedulingPolicy=fifo", "LimitRTPRIO=",
                 "LimitMEMLOCK=", "NoNewPrivileges=yes", "ProtectSystem=strict", "DevicePolicy=closed",
                 "DeviceAllow=char-ttyUSB rw", "RestrictAddressFamilies=AF_UNIX AF_CAN AF_NETLINK",
                 # issue 12: nothing of the daemon outlives it in /dev/shm; the hardening of docs/daemon.md
                 "RemoveIPC=yes", "PrivateIPC=yes", "PrivateMounts=yes", "ProtectProc=invisible", "ProcSubset=pid",
                 "SystemCallFilter=@system-service", "SystemCallErrorNumber=EPERM", "IPAddressDeny=any",
                 "UMask=0077"):
        assert "\n" + line in text, line


def test_unit_forbids_nothing_the_loop_and_the_devices_need():
    """The options left out on purpose (docs/daemon.md, "Hardening"): SCHED_FIFO, the serial
    devices, the CAN interfaces and ctypes' executable pages must stay reachable."""
    text = UNIT.read_text()
    for line in ("RestrictRealtime=yes", "PrivateDevices=yes", "PrivateNetwork=yes", "MemoryDenyWriteExecute=yes",
                 "PrivateUsers=yes"):
        assert "\n" + line not in text, line
    assert "\nLimitRTPRIO=90" in text and "\nLimitMEMLOCK=infinity" in text


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze is not installed (Debian: apt-get install systemd)")
def test_unit_exposure_stays_low(tmp_path):
    """`systemd-analyze security`: 3.5 before issue 12's hardening, 1.6 after (systemd 252). The
    bound leaves room for another systemd's scoring, not for an option dropped by mistake."""
    copy = tmp_path / "vcmd.service"
    copy.write_text(UNIT.read_text().replace("ExecStart=/usr/bin/vcmd ", f"ExecStart={_vcmd_binary()} "))
    out = subprocess.run(["systemd-analyze", "security", "--offline=yes", "--no-pager", str(copy)],
                         capture_output=True, text=True, timeout=60)
    if "--offline" in out.stderr and out.returncode != 0:
        pytest.skip("this systemd-analyze has no --offline")
    found = re.search(r"Overall exposure level for vcmd\.service: (\d+(?:\.\d+)?)", out.stdout)
    assert found, out.stdout[-2000:] + out.stderr
    assert float(found.group(1)) <= 2.0, out.stdout


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="systemd-sysusers is not installed")
def test_sysusers_snippet_parses():
    out = subprocess.run(["systemd-sysusers", "--dry-run", str(ROOT / "systemd" / "vcmd.sysusers")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "Failed" not in out.stderr and "ignoring" not in out.stderr, out.stderr
