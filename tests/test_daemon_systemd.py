"""The systemd unit and its sysusers/tmpfiles snippets, checked by systemd's own tools.

``systemd-analyze verify`` needs the ExecStart= binary to exist, and the unit names
the packaged path /usr/bin/vcmd; the test verifies a copy whose ExecStart points at
this checkout's ``vcmd`` and changes nothing else. verify does not check that
User=vcmd exists (sysusers creates it at install); the sysusers snippet itself is
checked with ``systemd-sysusers --dry-run``, which writes nothing.
"""

from __future__ import annotations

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
                 "DeviceAllow=char-ttyUSB rw", "RestrictAddressFamilies=AF_UNIX AF_CAN AF_NETLINK"):
        assert "\n" + line in text, line


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="systemd-sysusers is not installed")
def test_sysusers_snippet_parses():
    out = subprocess.run(["systemd-sysusers", "--dry-run", str(ROOT / "systemd" / "vcmd.sysusers")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "Failed" not in out.stderr and "ignoring" not in out.stderr, out.stderr
