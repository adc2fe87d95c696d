"""Where a client may have the daemon write a recording: inside the recordings directory, nowhere else.

Anyone in the socket's group can start a recording, and the daemon writes it with its own rights.
So a recording name is a *name*, not a path the client chooses freely:

* :func:`check_name` (the server thread, no file operation at all) refuses what can never name a
  file under the recordings dir: absolute paths, ``..``, NUL and control characters, names that
  are not UTF-8 (a lone surrogate sent as a JSON escape, which would otherwise reach the writer
  process and kill it with a UnicodeEncodeError), and names too long for the file system;
* :func:`open_in_dir` (the writer process: it may block on a stalled disk, the server thread must
  not) walks the name component by component from a directory fd of the recordings dir with
  ``O_NOFOLLOW``, so no symlink anywhere under the dir is followed, and creates the file with
  ``O_EXCL`` (or, given ``overwrite``, reopens only an existing regular file with one link).
  ``O_NONBLOCK`` keeps a FIFO or a device from ever blocking the open, and ``fstat`` after the
  open refuses anything that is not the regular file that was checked.

Every refusal is one line naming the recording as the client gave it, never the daemon's paths
beyond the recordings dir.
"""

from __future__ import annotations

import errno
import os
import stat

from .errors import RecordingError

#: longest recording name accepted (bytes): far beyond any sensible name, far below PATH_MAX
MAX_NAME_BYTES = 1024
#: longest path component (bytes): NAME_MAX of every Linux file system the daemon will meet
MAX_COMPONENT_BYTES = 255
#: a new recording's mode: the operators (group vcmd) may read it, nobody else. Set explicitly,
#: so it does not depend on the unit's UMask=0077, which is for everything else the daemon creates
FILE_MODE = 0o640


class BadName(ValueError):
    """A recording name refused before any file is touched; ``code`` is the protocol's error code."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


def _show(name: str) -> str:
    text = ascii(name)                        # one line, whatever the name holds
    return text if len(text) <= 60 else text[:57] + "..."


def check_name(name: object) -> str:
    """The recording name, normalised to ``a/b.csv``; :class:`BadName` if it can never be one.

    Pure string work: it runs on the server thread, which must never touch a file.
    """
    if not isinstance(name, str) or not name:
        raise BadName("invalid", "record: 'path' must be a non-empty file name")
    if "\0" in name:
        raise BadName("invalid", f"record: the name {_show(name)} holds a NUL byte")
    try:
        encoded = name.encode("utf-8")
    except UnicodeEncodeError:
        raise BadName("invalid", f"record: the name {_show(name)} is not encodable as UTF-8 "
                                    "(a lone surrogate?)") from None
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        raise BadName("invalid", f"record: the name {_show(name)} holds a control character")
    if len(encoded) > MAX_NAME_BYTES:
        raise BadName("invalid", f"record: the name is longer than {MAX_NAME_BYTES} bytes")
    if name.startswith("/"):
        raise BadName("refused", f"record: {_show(name)} is an absolute path; give a name relative to "
                                    "the recordings dir (recordings go there only)")
    parts = [p for p in name.split("/") if p not in ("", ".")]
    if ".." in parts:
        raise BadName("refused", f"record: {_show(name)} climbs out of the recordings dir ('..')")
    if not parts or name.endswith("/") or name.endswith("/."):
        raise BadName("invalid", f"record: {_show(name)} names a directory, not a file")
    if any(len(p.encode("utf-8")) > MAX_COMPONENT_BYTES for p in parts):
        raise BadName("invalid", f"record: a part of {_show(name)} is longer than {MAX_COMPONENT_BYTES} bytes")
    return "/".join(parts)


def open_in_dir(directory: str, name: str, overwrite: bool) -> int:
    """Open recording ``name`` (checked by :func:`check_name`) under ``directory``: a writable fd.

    Runs in the writer process. Raises :class:`~vcmd.errors.RecordingError` with one line.
    The recordings dir itself is the administrator's choice and may be a symlink; nothing the
    client names under it may be.
    """
    name = check_name(name)                   # again: the writer trusts no request
    shown = _show(name)
    *dirs, leaf = name.split("/")
    try:
        dfd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError as err:
        raise RecordingError(f"record: the recordings dir {directory}: {err.strerror}") from None
    try:
        for part in dirs:
            try:
                nfd = os.open(part, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC, dir_fd=dfd)
            except OSError as err:
                if err.errno in (errno.ELOOP, errno.ENOTDIR):
                    why = "is a symlink or not a directory (no symlink is followed under the recordings dir)"
                elif err.errno == errno.ENOENT:
                    why = "does not exist (create the directory first)"
                else:
                    why = err.strerror
                raise RecordingError(f"record: {shown}: {_show(part)} {why}") from None
            os.close(dfd)
            dfd = nfd
        return _open_leaf(dfd, leaf, shown, overwrite)
    finally:
        os.close(dfd)


def _open_leaf(dfd: int, leaf: str, shown: str, overwrite: bool) -> int:
    flags = os.O_WRONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC
    try:
        fd = os.open(leaf, flags | os.O_CREAT | os.O_EXCL, FILE_MODE, dir_fd=dfd)
    except FileExistsError:
        pass
    except OSError as err:
        raise RecordingError(f"record: cannot create {shown}: {err.strerror}") from None
    else:
        try:
            os.fchmod(fd, FILE_MODE)          # the umask may have narrowed it
            os.set_blocking(fd, True)
        except OSError:
            pass
        return fd
    # it exists: only a regular file, with overwrite, and never a symlink, FIFO or device
    try:
        before = os.stat(leaf, dir_fd=dfd, follow_symlinks=False)
    except OSError as err:
        raise RecordingError(f"record: {shown}: {err.strerror}") from None
    if stat.S_ISLNK(before.st_mode):
        raise RecordingError(f"record: {shown} is a symlink; refusing to write through it")
    if not stat.S_ISREG(before.st_mode):
        raise RecordingError(f"record: {shown} exists and is not a regular file; refusing to write to it")
    if not overwrite:
        raise RecordingError(f"record: {shown} exists (give overwrite to replace it)")
    if before.st_nlink != 1:
        raise RecordingError(f"record: {shown} has other hard links (it may be a file outside the "
                             "recordings dir); refusing to overwrite it")
    try:
        fd = os.open(leaf, flags, dir_fd=dfd)
    except OSError as err:
        raise RecordingError(f"record: cannot open {shown}: {err.strerror}") from None
    try:
        after = os.fstat(fd)
        if (after.st_dev, after.st_ino) != (before.st_dev, before.st_ino) or not stat.S_ISREG(after.st_mode) \
                or after.st_nlink != 1:
            raise RecordingError(f"record: {shown} changed while it was being opened; refusing it")
        os.ftruncate(fd, 0)
        os.set_blocking(fd, True)
    except OSError as err:
        os.close(fd)
        raise RecordingError(f"record: cannot overwrite {shown}: {err.strerror}") from None
    except RecordingError:
        os.close(fd)
        raise
    return fd
