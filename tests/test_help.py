"""``--help``: every option of every verb says what it does; none quotes measurements or history."""
from __future__ import annotations

import argparse
import importlib
import re

import pytest

from groundret.cli import VERBS as GROUNDRET_VERBS
from groundviz.cli import VERBS as GROUNDVIZ_VERBS

VERBS = [("groundret", v, m) for v, (m, _) in GROUNDRET_VERBS.items()] + \
        [("groundviz", v, m) for v, (m, _) in GROUNDVIZ_VERBS.items()]
# what a help text must not carry: results, the README, the project's history
HISTORY = re.compile(r"measured|README|\bwas\b|\bwere\b|before the option|\d+(\.\d+)? ?%", re.IGNORECASE)


def _actions(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]


def _bare(parser: argparse.ArgumentParser) -> list[list[str]]:
    """The options (or positionals) without a help text."""
    return [a.option_strings or [a.dest] for a in _actions(parser) if not a.help]


def _quoting(parser: argparse.ArgumentParser) -> list[list[str]]:
    """The options whose help text quotes results, the README or history."""
    return [a.option_strings or [a.dest] for a in _actions(parser)
            if a.help and a.help is not argparse.SUPPRESS and HISTORY.search(str(a.help))]


@pytest.mark.parametrize("prog,verb,module", VERBS, ids=[f"{p} {v}" for p, v, _ in VERBS])
def test_every_option_says_what_it_does(prog, verb, module):
    parser = argparse.ArgumentParser(prog=f"{prog} {verb}")
    importlib.import_module(module).add_arguments(parser)
    assert not _bare(parser), f"{prog} {verb}: options without a help text: {_bare(parser)}"
    assert not _quoting(parser), f"{prog} {verb}: help texts that quote results or history: {_quoting(parser)}"


def test_the_checks_catch_a_bare_option_and_a_figure():
    parser = argparse.ArgumentParser()
    parser.add_argument("--bare")
    parser.add_argument("--quoting", help="faster: 93.1 % R_0 in the README")
    parser.add_argument("--fine", help="the seed of the draw (default 0)")
    assert _bare(parser) == [["--bare"]]
    assert _quoting(parser) == [["--quoting"]]
