"""Every ``--help`` is plain text for a terminal: no reStructuredText left over from a docstring."""

from __future__ import annotations

import argparse
import re

import pytest

from vcmd.cli import main, vcmctl

#: what a docstring's markup looks like when it leaks into help: ``literal``, :func:`name` and kin
MARKUP = re.compile(r"``|:(?:func|class|mod|meth|attr|data|exc|ref|obj|py:\w+):`")


def _helps(parser: argparse.ArgumentParser, prog: str):
    yield prog, parser.format_help()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _helps(sub, f"{prog} {name}")


@pytest.mark.parametrize("parser, prog", [(main._parser(), "vcmd"), (vcmctl._parser(), "vcmctl")])
def test_no_help_text_shows_markup(parser, prog):
    helps = dict(_helps(parser, prog))
    assert len(helps) > 5                     # the commands were found, not just the top level
    leaks = {p: MARKUP.findall(text) for p, text in helps.items() if MARKUP.search(text)}
    assert not leaks, leaks
