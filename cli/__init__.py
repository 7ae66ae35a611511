"""The ``gnmap`` command line: one module per command group (``service``, ``server``, ``releases``,
``changes``, ``regions``, ``models``, ``bench``, ``tools``), each registering its parsers and handlers; shared
arguments and engines in ``common``. Read-only commands never import Prefect; imports are lazy.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import pipeline  # noqa: F401  (privacy defaults before anything else is imported)
from cli import bench, changes, completion, models, regions, releases, server, service, tools
from cli.common import EXIT_REJECTED, quiet_prefect_console

__all__ = ["EXIT_REJECTED", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import PackageNotFoundError, version

    parser = argparse.ArgumentParser(
        prog="gnmap",
        usage="gnmap [-h] [--version] COMMAND ...",
        description="GNMap: fuse vehicle tours into a global HD map",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    try:
        installed = version("gnmap")
    except PackageNotFoundError:  # run from a checkout that was never installed
        installed = "unknown (not installed)"
    parser.add_argument("--version", action="version", version=f"gnmap {installed}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", help=argparse.SUPPRESS)
    for group in (service, server, releases, changes, regions, models, bench, tools, completion):
        group.add_parsers(sub)
    parser.epilog = _grouped_commands(sub) + "\n`gnmap COMMAND --help` tells more; docs/service.md has the exit status."
    return parser


#: The commands as ``gnmap --help`` lists them: by what an operator or mapper does with them.
COMMAND_GROUPS: dict[str, tuple[str, ...]] = {
    "the service: tours in, releases out": ("ingest", "rebuild", "refuse", "rejections", "serve", "server", "db"),
    "releases: read, export, review": ("releases", "export", "diff", "view", "changes"),
    "configuration": ("regions", "models"),
    "tools": ("demo", "simulate", "evaluate", "train", "bench", "completion"),
}


def _grouped_commands(sub: argparse._SubParsersAction) -> str:  # type: ignore[type-arg]
    """The subcommands under :data:`COMMAND_GROUPS`, each with its one-line help (aliases beside
    it). ``RuntimeError`` when a command is in no group, so that none is left out of the help."""
    import shutil
    import textwrap

    helps = {a.dest: (a.metavar or a.dest, a.help or "") for a in sub._choices_actions}  # metavar: with aliases
    grouped = [name for names in COMMAND_GROUPS.values() for name in names]
    if stray := sorted(set(helps) - set(grouped)) + sorted(set(grouped) - set(helps)):
        raise RuntimeError(f"gnmap commands outside COMMAND_GROUPS, or grouped but absent: {stray}")
    width = max(60, min(shutil.get_terminal_size((100, 24)).columns, 100))
    column = 2 + max(len(label) for label, _ in helps.values()) + 2
    lines = []
    for title, names in COMMAND_GROUPS.items():
        lines.append(f"{title}:")
        for name in names:
            label, text = helps[name]
            wrapped = textwrap.wrap(text, width - column) or [""]
            lines.append(f"  {label:<{column - 4}}  {wrapped[0]}")
            lines += [" " * column + more for more in wrapped[1:]]
        lines.append("")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; its exit status is in docs/service.md ("Exit status"). Errors are one
    line, ``gnmap: error: ...``; ``GNMAP_DEBUG=1`` shows the traceback instead."""
    import os

    from sqlalchemy.exc import SQLAlchemyError

    from pipeline.fusion.model_card import ModelIntegrityError

    args = build_parser().parse_args(argv)
    quiet_prefect_console(args)
    try:
        return int(args.func(args))
    except (FileNotFoundError, ValueError, ModelIntegrityError) as exc:  # usage or configuration
        if os.environ.get("GNMAP_DEBUG"):
            raise
        print(f"gnmap: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, RuntimeError, SQLAlchemyError) as exc:  # the command failed
        if os.environ.get("GNMAP_DEBUG"):
            raise
        reason = getattr(exc, "orig", None) or exc  # a database error: the driver's message, not the SQL
        print(f"gnmap: error: {type(exc).__name__}: {str(reason).strip()}", file=sys.stderr)
        return 1
