"""What a process group leaves in ``/dev/shm``, told apart from what other processes hold there.

Other jobs on the machine (other test runs, other daemons) create and remove entries in
``/dev/shm`` at the same time, so "the listing before equals the listing after" would blame
them on us. An entry left by a killed process group is one that appeared meanwhile and that no
live process maps or holds open: that is what :func:`leftovers` reports.
"""

from __future__ import annotations

import os
from pathlib import Path

SHM = Path("/dev/shm")


def shm_names() -> set[str]:
    try:
        return set(os.listdir(SHM))
    except FileNotFoundError:
        return set()


def _maps(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return ""


def _open_files(pid: int) -> list[str]:
    out = []
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return out
    for fd in fds:
        try:
            out.append(os.readlink(f"/proc/{pid}/fd/{fd}"))
        except OSError:
            pass
    return out


def named_shm(pid: int) -> set[str]:
    """Paths under /dev/shm that ``pid`` maps or holds open."""
    found = {line.split(None, 5)[5].strip() for line in _maps(pid).splitlines()
             if len(line.split(None, 5)) == 6 and line.split(None, 5)[5].startswith(str(SHM) + "/")}
    found |= {f for f in _open_files(pid) if f.startswith(str(SHM) + "/")}
    return found


def maps_memfd(pid: int, name: str) -> bool:
    """Whether ``pid`` maps the anonymous memory file ``name`` (memfd_create's name)."""
    return f"/memfd:{name}" in _maps(pid)


def _live_pids() -> list[int]:
    return [int(p) for p in os.listdir("/proc") if p.isdigit()]


def leftovers(before: set[str]) -> set[str]:
    """Entries that appeared since ``before`` and that no live process maps or holds open."""
    new = shm_names() - before
    if not new:
        return set()
    held: set[str] = set()
    for pid in _live_pids():
        held |= {Path(p).name for p in named_shm(pid)}
    return {n for n in new if n not in held}


def session_pids(sid: int) -> list[int]:
    """The live processes of session ``sid`` (zombies are not live)."""
    out = []
    for pid in _live_pids():
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if fields[0] != "Z" and int(fields[3]) == sid:
            out.append(pid)
    return out


def gone(pid: int) -> bool:
    """No such process any more, or only its zombie (which maps nothing)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return True
