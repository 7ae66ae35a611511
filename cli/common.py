"""What the ``gnmap`` command groups share: arguments, engines, the flow server and exit statuses."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

#: Exit status of ``gnmap ingest`` when it finished but rejected some inputs (the others went in);
#: 1 is a failed command, 2 a usage or configuration error (docs/service.md, "Exit status").
EXIT_REJECTED = 3


def method_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--method",
        default=None,
        choices=["gnmap", "gmm", "vote"],
        help="default: gnmap, the shipped model (a missing model is an error, never a fallback)",
    )


def set_arg(p: argparse.ArgumentParser, metavar: str, helptext: str) -> None:
    """A repeatable ``--set NAME=VALUE`` override (parsed by the command)."""
    p.add_argument("--set", action="append", default=[], metavar=metavar, help=helptext)


#: Largest row id either backend stores (BIGINT / SQLite INTEGER: signed 64 bits).
MAX_ROW_ID = 2**63 - 1


def positive_int(text: str) -> int:
    value = int(text)
    if not 1 <= value <= MAX_ROW_ID:
        raise argparse.ArgumentTypeError(f"must be 1 to {MAX_ROW_ID}, got {value}")
    return value


def row_id(text: str) -> int:
    """An id of a stored row (a release, a change): 1 to :data:`MAX_ROW_ID` (a larger number could
    not be a row and overflowed the database driver)."""
    return positive_int(text)


def port_number(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0 to 65535 (0: any free port), got {value}")
    return value


def model_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help="run this ONNX model (with its card) instead of the shipped one; it must be approved"
        " (gnmap models approve PATH) unless the package pins it",
    )


def resolved_method(args: argparse.Namespace, engine: Any) -> str:
    """The method spec to run: the model, if any, checked against the package's pins and the
    database's approved models (pipeline.fusion.registry)."""
    from db.session import session_factory
    from pipeline.fusion.registry import resolve_method
    from service.models import approved_models

    return resolve_method(args.method, getattr(args, "model", None), approved_models(session_factory(engine)))


class FlowFailedError(RuntimeError):
    """A flow run failed after it started work: exit 1, even for a ``ValueError`` raised inside
    it (exit 2 is for what is wrong before any work: docs/service.md, "Exit status")."""


def run_flow(flow: Any, *args: Any, **kwargs: Any) -> Any:
    from pipeline.fusion.model_card import ModelIntegrityError

    try:
        return flow(*args, **kwargs)
    except (ValueError, ModelIntegrityError) as exc:  # FileNotFoundError is an OSError: exit 1 already
        raise FlowFailedError(f"{type(exc).__name__}: {exc}") from exc


def flow_server() -> Any:
    """Where this command's flow runs report: the Prefect server at ``PREFECT_API_URL``, or one
    started for the command on loopback, in its own process group led by a guard that stops it
    when the command dies, SIGKILL included (Prefect's own temporary server outlived a killed
    command). Local Dask workers report to it as well. Its database is the command's own, in a
    temporary folder: two commands at once would otherwise run two servers on one SQLite file.
    Runs that should stay visible go to a configured server (``gnmap serve``'s, or compose's)."""
    import tempfile
    from contextlib import contextmanager

    from runtime.prefect_server import configured_or_local_server

    @contextmanager
    def server() -> Any:
        with tempfile.TemporaryDirectory(prefix="gnmap-prefect-") as home, configured_or_local_server(Path(home)) as s:
            yield s

    return server()


def db_arg(p: argparse.ArgumentParser, *, sub: bool = False) -> None:
    # a sub-command's default must not overwrite a --db given before the sub-command's name
    p.add_argument(
        "--db",
        default=argparse.SUPPRESS if sub else None,
        help="database URL (default: GNMAP_DB_URL or data/gnmap.sqlite)",
    )


def region_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--region", default=None, metavar="NAME", help=f"{what} (default: every region)")


def write_engine(args: argparse.Namespace, migrate: bool = True) -> Any:
    from db.migrate import upgrade
    from db.session import database_url, make_engine

    engine = make_engine(database_url(args.db))
    if migrate:
        upgrade(engine)
    return engine


def read_engine(args: argparse.Namespace) -> Any:
    """An engine for the commands that only read: opened read-only, never migrated (a read-only
    database file works), and refused unless the schema is the newest."""
    from db.migrate import require_head
    from db.session import database_url, make_engine

    engine = make_engine(database_url(args.db), read_only=True)
    require_head(engine)
    return engine


def flow_db_url(engine: Any) -> str:
    """The database as flow runs receive it: no password in their parameters (db.session)."""
    from db.session import url_without_password

    return url_without_password(engine.url.render_as_string(hide_password=False))


def tile_workers_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--dask-address",
        default=None,
        metavar="tcp://HOST:PORT",
        help="run tile tasks on this Dask scheduler (default: GNMAP_DASK_ADDRESS; needs PREFECT_API_URL)",
    )
    g.add_argument("--workers", type=int, default=None, help="start a local Dask cluster of N worker processes")


def tile_workers(args: argparse.Namespace) -> tuple[str | None, int | None]:
    import os

    address = args.dask_address or (None if args.workers else os.environ.get("GNMAP_DASK_ADDRESS") or None)
    if address and not os.environ.get("PREFECT_API_URL"):
        # The server a command starts for itself listens on this host's loopback, which the
        # cluster's workers cannot reach: each would start a temporary server of its own.
        raise ValueError(
            f"--dask-address {address}: the cluster's workers and this command must report to one Prefect"
            " server: set PREFECT_API_URL (to the server the workers have)"
        )
    return address, args.workers
