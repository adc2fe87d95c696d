"""vcmd: sensorless position control of voice-coil flexure stages.

It estimates where the stage is from the coil's voltage and current (a Kalman
observer on the flexure model, or the paper's back-EMF integrator) and closes
a PID loop with model feedforward on that estimate. The commands are ``vcmd``
(:mod:`vcmd.cli.main`) and ``vcmctl`` (:mod:`vcmd.cli.vcmctl`); the drivers are
:mod:`vcmd.hal`, the example configs :mod:`vcmd.examples`.

Importing this package does nothing else: every ``vcmd`` command and the
daemon import it first, so it imports no numpy, no driver, and looks up
``__version__`` only when it is asked for.
"""

from __future__ import annotations

#: the version in pyproject.toml's [project] table, for a checkout run without installing it
#: (tests/test_packaging.py keeps the two equal)
_SOURCE_VERSION = "0.1.0"


def _installed_version() -> str:
    """The installed distribution's version, which is what pip and ``vcmd --version`` agree on."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vcmd")
    except PackageNotFoundError:
        return _SOURCE_VERSION


def __getattr__(name: str) -> str:
    # PEP 562: importlib.metadata is read on the first ``vcmd.__version__``, not on every import
    if name == "__version__":
        value = _installed_version()
        globals()["__version__"] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["__version__"]
