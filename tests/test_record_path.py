"""vcmd.record_path on its own: what the recorder opens for a client, and what it refuses.

The daemon-level cases (tests/test_daemon_hostile.py) show the refusals through the socket;
these show what the open itself guarantees: the mode of a new file whatever the umask, no
blocking on a FIFO that has a reader, and no write through a symlink placed anywhere.
"""

from __future__ import annotations

import os
import stat

import pytest

from vcmd.errors import RecordingError
from vcmd.record_path import FILE_MODE, BadName, check_name, open_in_dir


@pytest.mark.parametrize("name, normal", [("a.csv", "a.csv"), ("./runs//a.csv", "runs/a.csv"),
                                          ("r\u00e9sum\u00e9.csv", "r\u00e9sum\u00e9.csv")])
def test_names_under_the_dir_are_normalised(name, normal):
    assert check_name(name) == normal


@pytest.mark.parametrize("name, words", [
    ("/etc/passwd", "absolute"), ("../x", ".."), ("a/../../x", ".."), ("\ud800.csv", "not encodable"),
    ("\udc80.csv", "not encodable"), ("a\0b", "NUL"), ("a\nb", "control"), ("", "non-empty"),
    ("runs/", "directory"), (".", "directory"), ("x" * 256, "longer than"), (7, "non-empty")])
def test_names_that_can_never_be_a_file_under_the_dir_are_refused(name, words):
    with pytest.raises(BadName) as err:
        check_name(name)
    assert words in err.value.message and "\n" not in err.value.message


def test_a_new_recording_is_0640_whatever_the_umask(tmp_path):
    old = os.umask(0o077)                 # the unit's UMask=
    try:
        fd = open_in_dir(str(tmp_path), "new.csv", False)
    finally:
        os.umask(old)
    os.close(fd)
    assert stat.S_IMODE(os.stat(tmp_path / "new.csv").st_mode) == FILE_MODE == 0o640


def test_overwrite_truncates_an_own_regular_file_only(tmp_path):
    (tmp_path / "old.csv").write_text("old rows\n")
    with pytest.raises(RecordingError, match="exists"):
        open_in_dir(str(tmp_path), "old.csv", False)
    assert (tmp_path / "old.csv").read_text() == "old rows\n"
    os.close(open_in_dir(str(tmp_path), "old.csv", True))
    assert (tmp_path / "old.csv").read_text() == ""


def test_a_fifo_with_a_reader_is_refused_and_not_written(tmp_path):
    """A FIFO someone reads would open fine for writing: it is refused before the open.

    The reader's end is opened here, non-blocking, so it is there before the first attempt (a
    reader thread blocked in open() was, on a loaded machine, sometimes not there yet, and the
    test's own write-open to release it then failed with ENXIO)."""
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        for overwrite in (False, True):
            with pytest.raises(RecordingError, match="not a regular file"):
                open_in_dir(str(tmp_path), "pipe.csv", overwrite)
        assert os.read(reader, 4096) == b""                  # nothing was written to it
    finally:
        os.close(reader)


def test_no_symlink_is_followed_anywhere_under_the_dir(tmp_path):
    outside = tmp_path / "outside"
    (outside / "deep").mkdir(parents=True)
    recs = tmp_path / "recs"
    (recs / "runs").mkdir(parents=True)
    (recs / "runs" / "up").symlink_to(outside, target_is_directory=True)
    (recs / "null.csv").symlink_to("/dev/null")
    (recs / "dangling.csv").symlink_to(outside / "missing.csv")
    for name, overwrite in (("runs/up/deep/x.csv", False), ("null.csv", True), ("dangling.csv", True),
                            ("dangling.csv", False)):
        with pytest.raises(RecordingError, match="symlink"):
            open_in_dir(str(recs), name, overwrite)
    assert not (outside / "missing.csv").exists() and not list((outside / "deep").iterdir())


def test_the_recordings_dir_itself_may_be_a_symlink(tmp_path):
    """The administrator's choice (daemon.recordings_dir), not a client's."""
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real", target_is_directory=True)
    os.close(open_in_dir(str(tmp_path / "link"), "a.csv", False))
    assert (tmp_path / "real" / "a.csv").exists()
