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

    parser = argparse.ArgumentParser(prog="gnmap", description="GNMap: fuse vehicle tours into a global HD map")
    try:
        installed = version("gnmap")
    except PackageNotFoundError:  # run from a checkout that was never installed
        installed = "unknown (not installed)"
    parser.add_argument("--version", action="version", version=f"gnmap {installed}")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (service, server, releases, changes, regions, models, bench, tools, completion):
        group.add_parsers(sub)
    return parser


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
