"""The README is a reference: every environment variable the code reads is in its configuration
table, every command it names exists, and it stays short (the results live in docs/results/)."""

from __future__ import annotations

import argparse
import re

from cli import build_parser
from tests.conftest import REPO_ROOT

README = (REPO_ROOT / "README.md").read_text()
CODE = ("pipeline", "service", "db", "flows", "bench", "review", "runtime", "models", "tests")


def test_every_environment_variable_the_code_reads_is_documented() -> None:
    read = set()
    for folder in CODE:
        for path in (REPO_ROOT / folder).rglob("*.py"):
            read |= set(re.findall(r"\"(GNMAP_[A-Z_]+)\"", path.read_text()))
    assert len(read) >= 10  # the scan finds them (13 when this was written)
    table = README[README.index("## Configuration") :]
    table = table[: table.index("\n## ", 1)]
    missing = sorted(v for v in read if f"`{v}`" not in table)
    assert not missing, f"README's configuration table lacks {missing}"


def test_the_commands_it_names_exist() -> None:
    commands = set(build_parser()._subparsers._group_actions[0].choices)  # type: ignore[union-attr]
    named = set(re.findall(r"`gnmap ([a-z][a-z-]*)", README))
    assert named and named <= commands, sorted(named - commands)


def test_it_is_a_reference_of_at_most_250_lines() -> None:
    assert len(README.splitlines()) <= 250


def _subparser(parser: argparse.ArgumentParser, words: list[str]) -> tuple[argparse.ArgumentParser, list[str]]:
    """The deepest sub-command parser the leading words name, and the words it took."""
    taken = []
    for word in words:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or word not in subs[0].choices:
            break
        parser = subs[0].choices[word]
        taken.append(word)
    return parser, taken


def test_every_option_of_a_documented_command_line_exists() -> None:
    """Each `gnmap ...` span of the README names a command that exists, with options it has
    (`rebuild\\|refuse ...`: each alternative)."""
    checked = 0
    for span in re.findall(r"`(gnmap [^`]+)`", README):
        words = span.replace("\\|", "|").split()[1:]
        heads = []
        for w in words:
            if not re.fullmatch(r"[a-z][a-z|-]*", w):
                break
            heads.append(w)
        flags = set(re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", span))
        for first in heads[0].split("|") if heads else []:
            rest = [first, *(h.split("|")[0] for h in heads[1:])]
            parser, taken = _subparser(build_parser(), rest)
            assert taken, f"{span!r}: no command {first}"
            options = {o for action in parser._actions for o in action.option_strings}
            missing = flags - options
            assert not missing, f"{span!r}: `gnmap {' '.join(taken)}` has no option {sorted(missing)}"
            checked += 1
    assert checked >= 30
