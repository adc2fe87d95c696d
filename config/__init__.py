"""The example configs, installed as ``vcmd.examples``.

This directory is both the ``config/`` that the README, the docs and the tests
cite (``config/sim-xy.yaml``) and, through pyproject's ``package-dir``, the
package that carries the same files into the wheel, so that a ``pip install
vcmd`` without a checkout still has them: ``vcmd example`` lists and prints
them. There is one copy of each file, here.

Each file's first line is a comment that says what it is; ``vcmd example``
shows it as the file's description, so keep it one whole sentence.

The files are read through :mod:`importlib.resources`, so they are found
wherever the package is installed (a wheel, an editable install, a zip).
"""

from __future__ import annotations

from importlib.resources import files

SUFFIX = ".yaml"


def names() -> list[str]:
    """The examples' names, sorted: the file names without ``.yaml`` (``sim-xy``)."""
    return sorted(entry.name[:-len(SUFFIX)] for entry in files(__name__).iterdir()
                  if entry.name.endswith(SUFFIX) and entry.is_file())


def name_of(text: str) -> str | None:
    """The example ``text`` names (``sim-xy`` or ``sim-xy.yaml``), or None if there is none."""
    name = text[:-len(SUFFIX)] if text.endswith(SUFFIX) else text
    return name if name in names() else None


def read(name: str) -> str:
    """The text of example ``name`` (one of :func:`names`), exactly as it is in the file."""
    return files(__name__).joinpath(name + SUFFIX).read_text(encoding="utf-8")


def description(text: str) -> str:
    """An example's first comment line, without its ``#``: what the file is, in one line."""
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("#"):
            return line.lstrip("#").strip()
        if line:
            break
    return ""
