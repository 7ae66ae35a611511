"""The README is a reference: every environment variable the code reads is in its configuration
table, every command it names exists, and it stays short (the results live in docs/results/)."""

from __future__ import annotations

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
