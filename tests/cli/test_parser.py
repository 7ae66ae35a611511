"""The command line explains itself: every command has a description, every argument its help,
and ``--version`` answers."""

from __future__ import annotations

import argparse
from collections.abc import Iterator

import pytest

from cli import build_parser, main


def _commands(parser: argparse.ArgumentParser, prefix: str) -> Iterator[tuple[str, argparse.ArgumentParser, str]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {choice.dest: choice.help for choice in action._choices_actions}
            for name, sub in action.choices.items():
                if name in helps:  # an alias (refuse's `update`) has no entry of its own
                    yield f"{prefix} {name}", sub, helps[name] or ""
                    yield from _commands(sub, f"{prefix} {name}")


def test_every_command_has_a_description_and_every_argument_a_help() -> None:
    missing = []
    for name, parser, helptext in _commands(build_parser(), "gnmap"):
        if not helptext.strip():
            missing.append(name)
        for action in parser._actions:
            if action.dest != "help" and not isinstance(action, argparse._SubParsersAction) and not action.help:
                missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, missing


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.strip() == f"gnmap {version('gnmap')}"


def test_simulate_lists_the_maps_it_drives_on(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "karlsruhe-A" in text and "av2:FILE" in text


def test_the_help_lists_every_command_once_under_its_group(capsys: pytest.CaptureFixture[str]) -> None:
    from cli import COMMAND_GROUPS

    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    text = capsys.readouterr().out
    assert text.startswith("usage: gnmap [-h] [--version] COMMAND ...")
    sections = text.split("\n\n")
    for title, names in COMMAND_GROUPS.items():
        (section,) = [s for s in sections if s.startswith(f"{title}:")]
        listed = [line.split()[0] for line in section.splitlines()[1:] if line.startswith("  ") and line[2] != " "]
        assert listed == list(names)
    assert "refuse (update)" in text  # an alias beside its command
