"""What every ``vcmd`` subcommand shares: its exit codes and the early check of an output path."""

from __future__ import annotations

from ..errors import VcmdError

#: 0 done, 1 bad input (one line on stderr), 3 a fault latched, 130 interrupted (Ctrl-C, SIGTERM)
EXIT_OK, EXIT_INPUT, EXIT_FAULT, EXIT_INTERRUPTED = 0, 1, 3, 130


def check_writable(path: str | None, what: str) -> None:
    """Fail before the work, not after it: ``path`` must be a file we can write (or None)."""
    if not path:
        return
    try:
        with open(path, "a", encoding="utf-8"):
            pass
    except OSError as err:
        raise VcmdError(f"cannot write {what} {path}: {err.strerror}") from None
