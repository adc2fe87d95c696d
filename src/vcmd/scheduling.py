"""What the kernel grants a control loop: CPUs, SCHED_FIFO, locked memory, a small timer slack.

:func:`apply_realtime` asks for it and reports what it got, so a run on an unprivileged laptop
says so instead of silently jittering; :func:`release_realtime` gives it back. Both act on the
calling thread (and ``mlockall`` on the process). :class:`vcmd.realtime.RealtimeSession` is
what the loops use; the rate check (:mod:`vcmd.preflight`) and the emulators call these
directly.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from dataclasses import dataclass, field

from .config import RealtimeConfig


@dataclass
class SchedulingReport:
    """What the kernel granted. ``notes`` says, in words, what was refused and why."""

    policy: str = "SCHED_OTHER"
    priority: int = 0
    memory_locked: bool = False
    timer_slack_ns: int | None = None
    cpus: list[int] | None = None            # the loop thread's CPUs, when the config pinned it
    notes: list[str] = field(default_factory=list)
    previous_cpus: set[int] | None = field(default=None, repr=False)   # to restore on release
    previous_timer_slack_ns: int | None = field(default=None, repr=False)

    def as_dict(self) -> dict:
        return {"policy": self.policy, "priority": self.priority, "memory_locked": self.memory_locked,
                "timer_slack_ns": self.timer_slack_ns, "cpus": self.cpus, "notes": list(self.notes)}

    @property
    def other_cpus(self) -> list[int] | None:
        """The CPUs the process had that the loop was not pinned to (for its helpers), or None."""
        if self.cpus is None or self.previous_cpus is None:
            return None
        return sorted(self.previous_cpus - set(self.cpus)) or None


_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def _libc():
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name, use_errno=True) if name else None


def apply_realtime(rt: RealtimeConfig) -> SchedulingReport:
    """Ask for the CPUs, SCHED_FIFO, mlockall and a small timer slack, for the calling thread.

    Never raises: each refusal becomes a note in the report.
    """
    report = SchedulingReport()
    libc = _libc()
    if rt.cpus:
        # Pinned first, so that a refused pin is not left running at SCHED_FIFO on a busy CPU.
        try:
            previous = os.sched_getaffinity(0)
            os.sched_setaffinity(0, set(rt.cpus))
            report.previous_cpus = previous
            report.cpus = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError) as err:
            report.notes.append(f"CPU affinity {list(rt.cpus)} refused ({getattr(err, 'strerror', None) or err}); "
                                f"this machine offers CPUs {sorted(os.sched_getaffinity(0))}")
    if rt.priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.priority))
            report.policy, report.priority = "SCHED_FIFO", rt.priority
        except (PermissionError, OSError, AttributeError) as err:
            report.notes.append(f"SCHED_FIFO {rt.priority} refused ({getattr(err, 'strerror', err)}); "
                                "give the user LimitRTPRIO or CAP_SYS_NICE")
    if rt.lock_memory:
        if libc is not None and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            report.memory_locked = True
        else:
            err = ctypes.get_errno() if libc is not None else 0
            report.notes.append(f"mlockall refused ({os.strerror(err) if err else 'no libc'}); "
                                "raise LimitMEMLOCK")
    if libc is not None:
        previous_slack = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
        if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(rt.timer_slack_ns), 0, 0, 0) == 0:
            report.timer_slack_ns = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
            report.previous_timer_slack_ns = previous_slack
        else:
            report.notes.append("timer slack could not be set")
    return report


def release_realtime(report: SchedulingReport) -> None:
    """Undo :func:`apply_realtime` for the calling thread (for tools that run once and go on)."""
    if report.policy == "SCHED_FIFO":
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    libc = _libc()
    if report.memory_locked and libc is not None:
        libc.munlockall()
    if report.previous_timer_slack_ns is not None and libc is not None:
        libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(report.previous_timer_slack_ns), 0, 0, 0)
    if report.previous_cpus is not None:
        try:
            os.sched_setaffinity(0, report.previous_cpus)
        except OSError:
            pass
