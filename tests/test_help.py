"""Every ``--help`` is plain text for a terminal: no reStructuredText left over from a docstring; and a
usage error is one line that points to it."""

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


@pytest.mark.parametrize("module, argv, line", [
    (main, ["run", "cfg.yaml", "--duration"],
     "vcmd run: error: argument --duration: expected one argument (see vcmd run --help)"),
    (main, ["run", "cfg.yaml", "--bogus"], "vcmd run: error: unrecognized arguments: --bogus (see vcmd run --help)"),
    (main, ["identify", "cfg.yaml", "rec.csv", "--test", "foo", "-o", "o.yaml"],
     "vcmd identify: error: argument --test: invalid choice: 'foo' (choose from 'electrical', 'step', 'sweep', "
     "'nonlinear') (see vcmd identify --help)"),
    (main, ["frobnicate"], "vcmd: error: argument COMMAND: invalid choice: 'frobnicate'"),
    (main, [], "vcmd: error: the following arguments are required: COMMAND (see vcmd --help)"),
    (vcmctl, ["move"], "vcmctl move: error: the following arguments are required: AXIS=POS (see vcmctl move --help)"),
    (vcmctl, ["--timeout", "5x", "status"], "vcmctl: error: argument --timeout: '5x': unknown unit 'x'"),
])
def test_a_usage_error_is_one_line_and_exit_2(module, argv, line, capsys):
    """As every other error of vcmd's: one line, no usage block; exit 2, the usage-error code."""
    with pytest.raises(SystemExit) as err:
        module.main(argv)
    assert err.value.code == 2
    out, stderr = capsys.readouterr()
    assert out == "" and stderr.count("\n") == 1 and stderr.startswith(line), stderr


def test_run_help_says_what_the_tables_columns_and_the_settle_time_are():
    text = main._parser()._subparsers._group_actions[0].choices["run"].format_help()
    table = main.format_summary({
        "scan": "hold", "config": "c.yaml", "sim_time_s": 1.0, "ticks": 1, "rate_hz": 1.0, "wall_time_s": 1.0,
        "axes": {}, "virtual_time": True, "recording": None, "faults": [], "interrupted": False})
    explained = text[text.index("the result table"):text.index("settle time:")]
    for column in ("est rms", "est max", "track rms", "track max", "accuracy", "R est"):
        assert column in table.splitlines()[1]                      # the table's own heading ...
        assert column in explained, column                           # ... is explained in the help
    assert "|xhat - x|" in text and "|r - x|" in text
    assert "100 (1 - track max / amplitude), the amplitude half the span of r" in text
    assert "settle time: before it enables" in text and "loop.settle_s" in text


@pytest.mark.parametrize("command", ["estimate", "check"])
def test_every_argument_of_estimate_and_check_says_what_it_is(command):
    parser = main._parser()._subparsers._group_actions[0].choices[command]
    bare = [a.dest for a in parser._actions if not a.help]
    assert not bare, bare
