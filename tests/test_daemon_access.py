"""Who may talk to the daemon, and how it refuses to start.

The socket's file mode (0660) and group are the access control: a client outside
the group is refused by the kernel before the daemon sees a byte. Shown by a client
running as the unprivileged user 'nobody' (os.setuid in a forked child), once
without the socket's group and once with it, which shows it is the mode that
refuses and not, say, the directory.
"""

from __future__ import annotations

import grp
import json
import os
import pwd
import socket
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from tests.daemon_rig import ROOT, SIM_XY, SIM_XY_TEXT, Daemon

GROUP = "nogroup"


def _connect_as_nobody(path: str, gid: int) -> int:
    """Fork; in the child become nobody (no supplementary groups, primary group ``gid``) and
    ask for status over the socket. 0: answered; 13: refused with EACCES; else another failure.

    A fork rather than running vcmctl as nobody: nobody may not execute this checkout's
    interpreter (it lives under /root), and the kernel's check is the same for any client.
    """
    pid = os.fork()
    if pid == 0:
        code = 2
        try:
            os.setgroups([])
            os.setgid(gid)
            os.setuid(pwd.getpwnam("nobody").pw_uid)
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(10)
            s.connect(path)
            s.sendall(b'{"version": 1, "cmd": "status"}\n')
            reply = json.loads(s.makefile("rb").readline())
            code = 0 if reply.get("ok") and reply.get("state") == "running" else 1
        except PermissionError:
            code = 13
        except BaseException:
            code = 3
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a client as another user (os.setuid)")
def test_socket_mode_and_group_refuse_other_users(tmp_path):
    try:
        sock_gid = grp.getgrnam(GROUP).gr_gid
        other_gid = grp.getgrnam("daemon").gr_gid
        pwd.getpwnam("nobody")
    except KeyError:
        pytest.skip("needs the Debian users/groups nobody, nogroup and daemon")
    config = tmp_path / "cfg.yaml"
    config.write_text(SIM_XY_TEXT + f"\ndaemon: {{socket_mode: 0660, socket_group: {GROUP}}}\n")
    # a directory anyone may traverse (pytest's tmp_path is 0700): only the socket's mode decides
    sock_dir = Path(tempfile.mkdtemp(prefix="vcmd-perm-"))
    sock_dir.chmod(0o755)
    d = Daemon(tmp_path, config=config, socket_path=sock_dir / "vcmd.sock")
    try:
        st = os.stat(d.socket)
        assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o660 and st.st_gid == sock_gid
        assert _connect_as_nobody(d.socket, other_gid) == 13       # refused by the file mode
        assert _connect_as_nobody(d.socket, sock_gid) == 0         # the socket's group may
        assert d.request("status")["ok"]
    finally:
        d.kill()
        for p in sock_dir.iterdir():
            p.unlink()
        sock_dir.rmdir()


def _serve(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vcmd.cli.main", "serve", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


def test_bad_config_refuses_to_start_with_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(SIM_XY.read_text().replace("resistance_ohm: 9.1", "resistance_ohm: -9.1", 1))
    out = _serve(str(bad), "--socket", str(tmp_path / "s.sock"))
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "axes.x.coil.resistance_ohm" in lines[0] and "Traceback" not in out.stderr
    assert not (tmp_path / "s.sock").exists()
    bad.write_text(SIM_XY.read_text() + "\ndaemon: {socket_mod: 0660}\n")
    out = _serve(str(bad), "--socket", str(tmp_path / "s.sock"))
    assert out.returncode == 1 and "daemon.socket_mod" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_refuses_a_socket_another_daemon_answers_on(tmp_path):
    d = Daemon(tmp_path)
    try:
        out = _serve(str(SIM_XY), "--socket", d.socket)
        assert out.returncode == 1 and "another vcmd serve" in out.stderr and "Traceback" not in out.stderr
        assert d.request("status")["ok"]              # the first one is untouched
    finally:
        d.kill()


def _vcmctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vcmd.cli.vcmctl", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=30)


def test_vcmctl_exit_codes_without_a_daemon(tmp_path):
    out = _vcmctl("--socket", str(tmp_path / "none.sock"), "status")
    assert out.returncode == 4 and "no daemon socket" in out.stderr
    out = _vcmctl("--socket", str(tmp_path / "none.sock"), "move", "x")      # usage: before connecting
    assert out.returncode == 2 and "AXIS=POSITION" in out.stderr and "Traceback" not in out.stderr
    assert _vcmctl("frobnicate").returncode == 2


def test_missing_socket_directory_is_one_line(tmp_path):
    out = _serve(str(SIM_XY), "--socket", str(tmp_path / "no" / "such" / "v.sock"))
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "socket directory" in lines[0], out.stderr
