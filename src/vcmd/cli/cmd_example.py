"""``vcmd example``: the example configs that ship inside the package.

A user who installed vcmd with pip has no checkout, so no ``config/`` to point
``vcmd run`` at; this lists the examples and prints one, to be redirected into
a file of one's own and edited. It imports nothing heavy: it runs on every
``vcmd`` parser build only as far as ``add_parser``.
"""

from __future__ import annotations

import argparse
import sys

from ..errors import VcmdError
from .common import EXIT_OK

EPILOG = """\
examples:
  vcmd example                        the examples, one line each
  vcmd example sim-xy > my.yaml       a copy to edit (sim-xy.yaml works too)
  vcmd run my.yaml --scan circle:diameter=2mm,frequency=0.15Hz"""


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "example", help="list the example configs, or print one: vcmd example sim-xy > my.yaml",
        description="Without NAME, list the example configs that ship with vcmd, each with what it is. "
                    "With NAME, print that config as it is, to redirect into a file and edit.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("name", nargs="?", metavar="NAME", help="an example's name, for example sim-xy")
    p.set_defaults(func=cmd_example)


def cmd_example(args) -> int:
    from .. import examples

    if args.name is None:
        available = examples.names()
        width = max(map(len, available))
        for name in available:
            print(f"{name:{width}s}  {examples.description(examples.read(name))}")
        return EXIT_OK
    name = examples.name_of(args.name)
    if name is None:
        raise VcmdError(f"no example config named {args.name!r}; the examples are: "
                        f"{', '.join(examples.names())}")
    sys.stdout.write(examples.read(name))
    return EXIT_OK
