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


@pytest.mark.parametrize("prog,verb,module", VERBS, ids=[f"{p} {v}" for p, v, _ in VERBS])
def test_every_option_says_what_it_does(prog, verb, module):
    parser = argparse.ArgumentParser(prog=f"{prog} {verb}")
    importlib.import_module(module).add_arguments(parser)
    bare = [a.option_strings or [a.dest] for a in _actions(parser) if not a.help]
    assert not bare, f"{prog} {verb}: options without a help text: {bare}"
    quoting = [(a.option_strings or [a.dest], a.help) for a in _actions(parser)
               if a.help is not argparse.SUPPRESS and HISTORY.search(str(a.help))]
    assert not quoting, f"{prog} {verb}: help texts that quote results or history: {quoting}"


def test_the_checks_catch_a_bare_option_and_a_figure():
    parser = argparse.ArgumentParser()
    parser.add_argument("--bare")
    parser.add_argument("--quoting", help="faster: 93.1 % R_0 in the README")
    assert [a.option_strings for a in _actions(parser) if not a.help] == [["--bare"]]
    assert [a.option_strings for a in _actions(parser) if a.help and HISTORY.search(a.help)] == [["--quoting"]]
