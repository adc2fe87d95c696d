"""Shared fixtures. Everything here runs in virtual time: no test sleeps, except in the modules
marked ``realtime`` (their own docstrings say why and how wide their bounds are)."""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"


@pytest.fixture
def write_config(tmp_path):
    """Write YAML text to a file and return its path."""
    def write(text: str, name: str = "cfg.yaml") -> Path:
        path = tmp_path / name
        path.write_text(text, encoding="utf-8")
        return path
    return write


def run_cli(*args: str, cwd: Path = ROOT, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the real ``vcmd`` entry point in a subprocess, as a user would."""
    env = dict(os.environ)
    return subprocess.run([sys.executable, "-m", "vcmd.cli.main", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def run_cli_here(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    """The same ``vcmd`` command in this process: its ``main()`` with stdout and stderr captured,
    an argparse exit as its return code, Python's default warning filters printing to that
    stderr as they would in the process. For offline commands (``identify``, ``estimate``,
    ``plot``, ``check``) whose tests are about their answers and messages: a subprocess costs 2-3 s
    of imports each, and test_identify.py made 17. An exception that escapes ``main()``
    propagates and fails the test, where the subprocess would have printed a traceback.
    ``run_cli`` stays the test of the real entry point, and of anything that could hang."""
    import contextlib
    import io
    import warnings

    from vcmd.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
            warnings.resetwarnings()                  # as a fresh interpreter has them
            warnings.simplefilter("default")
            for quiet in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                warnings.filterwarnings("ignore", category=quiet)
            warnings.showwarning = warnings._showwarning_orig     # (not pytest's recorder)
            try:
                code = main(list(args))
            except SystemExit as stop:            # argparse: usage errors, --help
                code = stop.code if isinstance(stop.code, int) else 1
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess(["vcmd", *args], code, out.getvalue(), err.getvalue())


SMALL_XY = (CONFIG / "sim-xy.yaml").read_text(encoding="utf-8")


def assert_outputs_zero_from(fault_tick: int, rec, summary: dict) -> None:
    """The fault promise on a recording: every tick recorded and none cut, ``u`` and ``enabled``
    exactly zero on every axis from the fault tick on, and the rows past the fault there too."""
    import numpy as np

    assert len(rec.data) == summary["ticks"] == summary["recorded_rows"]
    assert not rec.dropped_partial_line
    t = rec.find("t", None)
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert len(t) > fault_tick
    for axis in rec.axes():
        assert np.all(rec.find("u", axis)[fault_tick:] == 0.0), axis
        assert np.all(rec.find("enabled", axis)[fault_tick:] == 0.0), axis


def pytest_sessionstart(session):
    """Compile the control kernel once, before any test (vcmd.kernel.compile). The tests that
    start vcmd as a process read its output line by line; what they test is not a first run's
    compile (tests/test_kernel_cache.py is about that). The offline smoother likewise: a first
    compile says so on stderr, which tests of ``vcmd estimate``'s stderr would read."""
    from vcmd.estimators.smoother import warm_up as warm_up_smoother
    from vcmd.kernel.compile import warm_up

    warm_up()
    warm_up_smoother()


#: Where the workers of one ``pytest -n N`` run keep the lock that runs the realtime tests alone
#: (set by the controlling process, inherited by its workers; absent in a plain ``pytest``)
_LOCK_DIR_ENV = "VCMD_TESTS_LOCK_DIR"


def pytest_configure(config):
    """Register the ``realtime`` mark; under pytest-xdist, make the lock its workers share."""
    config.addinivalue_line(
        "markers", "realtime: the verdict depends on a process keeping time against the wall clock "
        "(an emulated board or drive, a watchdog); under pytest -n these run alone")
    distributed = getattr(config.option, "numprocesses", None) and not hasattr(config, "workerinput")
    if distributed:
        config._vcmd_lock_dir = tempfile.mkdtemp(prefix="vcmd-tests-lock-")
        os.environ[_LOCK_DIR_ENV] = config._vcmd_lock_dir


def pytest_unconfigure(config):
    lock_dir = getattr(config, "_vcmd_lock_dir", None)
    if lock_dir is not None:
        os.environ.pop(_LOCK_DIR_ENV, None)
        shutil.rmtree(lock_dir, ignore_errors=True)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """Under ``pytest -n N``, hand out whole modules (pytest-xdist's ``loadfile``) where it would
    hand out single tests (its default, ``load``): a module's module-scoped rigs then start once,
    on one worker, and a ``realtime`` module's lock spans them. Here rather than ``--dist
    loadfile`` in addopts, so that a plain ``pytest`` without pytest-xdist still runs. Any
    ``--dist`` but ``load`` (``loadscope``, ``each``, ...) is left to pytest-xdist."""
    if config.getvalue("dist") != "load":
        return None
    from xdist.scheduler import LoadFileScheduling

    return LoadFileScheduling(config, log)


@pytest.fixture(scope="module", autouse=True)
def _wall_clock_alone(request):
    """Under ``pytest -n N``, a module marked ``realtime`` runs while no other test does.

    A worker's simulations take a whole core, and a test that holds an emulated CAN drive's
    SYNC or a serial board's sample period in real time missed it beside one (a following
    error of 510 um against 500 on a corrupted serial link, a SYNC timeout on a CAN drive),
    where it holds with a margin alone. The lock is a readers-writer lock on a file: every
    other module holds it shared, a realtime one holds it alone, and a gate taken first keeps
    a waiting realtime module from being starved by the shared holders. Module-scoped, so it is
    taken before a module's own rigs start and released after they stop (a module stays on one
    worker: :func:`pytest_xdist_make_scheduler`). Without pytest-xdist there is one process and
    nothing to lock."""
    lock_dir = os.environ.get(_LOCK_DIR_ENV)
    if lock_dir is None:
        yield
        return
    alone = request.node.get_closest_marker("realtime") is not None
    with open(Path(lock_dir) / "gate", "a") as gate, open(Path(lock_dir) / "shared", "a") as shared:
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(shared, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        if not alone:
            fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(shared, fcntl.LOCK_UN)
            if alone:
                fcntl.flock(gate, fcntl.LOCK_UN)
