"""The control kernel: the per-tick numerics, compiled with numba, over explicit state.

What is here and what is not (docs/architecture.md, "The tick"):

* here: the simulator's plant step and converters (:mod:`.plant`), the estimators
  (:mod:`.estimator`), trajectory evaluation (:mod:`.trajectory`), PID and feedforward
  (:mod:`.pid`), the protection checks and the telemetry row (:mod:`.tick`), and a block of
  virtual-time ticks in one call (:mod:`.block`);
* not here: everything with a side effect. Driver I/O, commands, state transitions, fault
  latching and their messages, and the writer stay in Python. The kernel *finds* a fault and
  zeroes the outputs in the same tick; Python latches it, names it and reports it.

Every function is ``@kernel``: numba's ``njit`` with ``nogil`` (the telemetry writer thread
runs while a block of ticks does; the two called once per tick are ``@tick_kernel`` and keep the
lock) and ``cache`` (compiled once per machine and kept, see
:mod:`.compile`). ``NUMBA_DISABLE_JIT=1`` runs the same source as plain Python, for a
debugger and for coverage; the tests hold the two together.

State is flat float64 arrays with the named offsets of :mod:`.layout`, so no tick allocates.
Importing this package compiles nothing: the first call does, or :func:`.compile.warm_up`.
"""

from __future__ import annotations

from numba import njit


def kernel(fn):
    """Compile ``fn`` for the tick: no interpreter lock, cached on disk, no exceptions, no
    allocation.

    ``error_model="numpy"``: a float division by zero gives inf or NaN, as the tick's own
    checks expect (a NaN command is caught and zeroed), instead of a Python exception in the
    middle of a tick.

    Without numba's reference-counted runtime (``_nrt=False``): a tick allocates nothing, so it
    needs none, and without it each array argument is taken from Python as a plain view instead
    of a new reference-counted wrapper (malloc and free per array per call: 0.17 us of a two-array
    call; benchmarks/README.md, stop 23). A function that allocates does not compile
    this way, so none can slip into the tick; the offline tools that do allocate use
    :func:`allocating_kernel`.
    """
    return njit(cache=True, nogil=True, error_model="numpy", _nrt=False)(fn)


def tick_kernel(fn):
    """:func:`kernel` for what Python calls once per tick (the tick itself, the simulator's read),
    which keeps the interpreter lock through its microsecond or two. Releasing it and taking it
    back costs 0.12 us a call, and a thread that was waiting for it (the daemon's server, a
    writer thread) would take it at the release and keep the loop waiting for it, up to a
    switch interval, in the middle of a tick. The long calls (a block of virtual-time ticks,
    the smoother) release it."""
    return njit(cache=True, nogil=False, error_model="numpy", _nrt=False)(fn)


def allocating_kernel(fn):
    """:func:`kernel` for offline work that makes its own scratch arrays (the smoother): with
    numba's runtime, never called from the tick."""
    return njit(cache=True, nogil=True, error_model="numpy")(fn)
