"""What every ``vcmd`` subcommand shares: its exit codes, the early check of an output path, and
how a job that drives the stage is stopped by a signal."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
from typing import Callable, Iterator

from ..errors import VcmdError

#: 0 done, 1 bad input (one line on stderr), 2 usage (argparse: an unknown option, a missing
#: argument; one line too), 3 a fault latched, 130 interrupted (Ctrl-C, SIGTERM)
EXIT_OK, EXIT_INPUT, EXIT_USAGE, EXIT_FAULT, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line, as every other error of vcmd's is:
    ``vcmd run: error: argument --scan: expected one argument (see vcmd run --help)``, exit 2
    (the usage-error convention), instead of a usage block. Subcommands' parsers are made of the
    same class (argparse's add_subparsers takes the parent's)."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def parse_args(self, args=None, namespace=None):
        # argparse finds unknown options at the top level; the command they follow names them
        args, extras = self.parse_known_args(args, namespace)
        if extras:
            self._command_parser(args).error(f"unrecognized arguments: {' '.join(extras)}")
        return args

    def _command_parser(self, args) -> argparse.ArgumentParser:
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                chosen = action.choices.get(getattr(args, action.dest, None))
                if chosen is not None:
                    return chosen
        return self


def check_writable(path: str | None, what: str) -> None:
    """Fail before the work, not after it: ``path`` must be a file we can write (or None).
    A file the check had to create is removed again, so a job that ends early leaves no empty
    result behind."""
    if not path:
        return
    existed = os.path.lexists(path)
    try:
        with open(path, "a", encoding="utf-8"):
            pass
    except OSError as err:
        raise VcmdError(f"cannot write {what} {path}: {err.strerror}") from None
    if not existed:
        os.unlink(path)


def parse_seconds(text: str | float | None, name: str) -> float | None:
    """A time option from the command line, in seconds: a bare number is seconds, or one with a
    unit (``2s``, ``500ms``, ``1min``), as in a scan spec. ``None`` (not given) and a default
    that is already a number pass through; a bad value is one line naming ``name``."""
    from ..units import parse_quantity

    if text is None or isinstance(text, (int, float)):
        return text
    return parse_quantity(text, "time", name=name)


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def signals_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP end a job the way Ctrl-C does: the job's ``finally`` zeroes the
    outputs and flushes the recording. Without it, a ``kill`` or a closed terminal ends the
    process there and then, and only the hardware's own watchdogs are left to stop the coils.
    Every command that drives the stage (``vcmd run``, ``vcmd run --identify``) runs in it."""
    previous = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def announce_on_stderr(message: str) -> None:
    """Say that a first run compiles, on stderr (stdout stays the result, --json's too), on a
    terminal or not: a CI log or a file would otherwise show seconds of silence."""
    print(message, file=sys.stderr, flush=True)


def prepare_kernel(announce: Callable[[str], None] | None = None):
    """Compile (first run) or load the control kernel before anything opens a device.

    A first run prints one line on stderr while it compiles (or tells ``announce``), and later
    runs print nothing: the cache is kept (vcmd.kernel.compile). Returns the :class:`WarmUp`
    figures.
    """
    from ..kernel.compile import warm_up

    return warm_up(announce or announce_on_stderr)
