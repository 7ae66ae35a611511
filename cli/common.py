"""What the ``gnmap`` command groups share: arguments, engines, the flow server and exit statuses."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

#: Exit status of ``gnmap ingest`` when it finished but rejected some inputs (the others went in);
#: 1 is a failed command, 2 a usage or configuration error (docs/service.md, "Exit status").
EXIT_REJECTED = 3


#: A flow run's page on the dashboard, under the UI's base. Prefect 3.9 serves two UIs: paths
#: under ``/`` are the old one, which carries a "V1 UI will be removed" banner; ``/v2/`` is the
#: current one (the dashboard's root already redirects there).
RUN_PAGE = "/v2/runs/flow-run/{run_id}"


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
    """Run ``flow`` with the stages' progress in the terminal; say where its run is on the
    dashboard, whether it succeeded or failed."""
    from cli.progress import terminal_progress
    from pipeline.fusion.model_card import ModelIntegrityError

    with terminal_progress():
        state = flow(*args, return_state=True, **kwargs)
    _print_run_link(state)
    try:
        return state.result()
    except (ValueError, ModelIntegrityError) as exc:  # FileNotFoundError is an OSError: exit 1 already
        raise FlowFailedError(f"{type(exc).__name__}: {exc}") from exc


def _print_run_link(state: Any) -> None:
    """The run's dashboard page, unless the server is this command's own (temporary): that link
    would be dead once the command ends."""
    api = os.environ.get("PREFECT_API_URL", "")
    run_id = getattr(getattr(state, "state_details", None), "flow_run_id", None)
    if api and run_id is not None and not _temporary_server:
        from prefect.settings import get_current_settings

        ui = get_current_settings().ui_url or api.rstrip("/").removesuffix("/api")
        print(f"gnmap: the run on the dashboard: {ui}{RUN_PAGE.format(run_id=run_id)}", file=sys.stderr)


def verbose_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--verbose",
        action="store_true",
        help="also show the flow's task-level log lines here (they are on the dashboard)",
    )


def quiet_prefect_console(args: argparse.Namespace) -> None:
    """Keep Prefect's task-level INFO lines off the terminal of a flow command run without
    ``--verbose`` (the dashboard keeps them all: only the console handler's level changes). Set
    before Prefect is imported, which configures its logging then; an operator's own setting wins."""
    if hasattr(args, "verbose") and not args.verbose:
        os.environ.setdefault("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "WARNING")


#: Whether this command's flows report to a server of its own, gone when it ends (no run links).
_temporary_server = False

#: ``GNMAP_PREFECT_SERVER``: where a command's flow runs report when ``PREFECT_API_URL`` is unset.
SERVER_MODES = ("background", "temporary")


def server_home() -> Path:
    """The background Prefect server's home: its database and log, under the data directory."""
    from db.session import data_dir

    return data_dir() / "prefect"


def server_mode() -> str:
    mode = os.environ.get("GNMAP_PREFECT_SERVER", "background")
    if mode not in SERVER_MODES:
        raise ValueError(f"GNMAP_PREFECT_SERVER must be one of {', '.join(SERVER_MODES)}, got {mode!r}")
    return mode


def announce_started(record: Any) -> None:
    print(
        f"gnmap: started a Prefect server in the background: {record.url} (dashboard), PID {record.pid};"
        " later commands reuse it, `gnmap server stop` stops it",
        file=sys.stderr,
    )


@contextmanager
def flow_server(port: int | None = None) -> Iterator[str | None]:
    """Where this command's flow runs report, for the ``with`` block (yields the server's
    dashboard address, or ``None`` for a configured one):

    * the Prefect server at ``PREFECT_API_URL`` when one is configured;
    * else the data directory's background server (``runtime.prefect_server``), started (on
      ``port``) if none runs: it outlives the command, so its dashboard link works afterwards and
      the run history stays;
    * with ``GNMAP_PREFECT_SERVER=temporary``, a server for this command only, in a temporary
      folder, stopped with the command (SIGKILL included) by the guard that leads its group.

    Local Dask workers report to the same server."""
    import tempfile

    global _temporary_server

    from runtime.prefect_server import ensure_background_server, local_prefect_server, pointed_at

    if os.environ.get("PREFECT_API_URL"):
        yield None
    elif server_mode() == "temporary":
        with tempfile.TemporaryDirectory(prefix="gnmap-prefect-") as home, local_prefect_server(Path(home), port) as s:
            _temporary_server = True
            try:
                yield s.url
            finally:
                _temporary_server = False
    else:
        record, started = ensure_background_server(server_home(), port)
        if started:
            announce_started(record)
        with pointed_at(record.api_url):
            yield record.url


def db_arg(p: argparse.ArgumentParser, *, sub: bool = False) -> None:
    # a sub-command's default must not overwrite a --db given before the sub-command's name
    p.add_argument(
        "--db",
        default=argparse.SUPPRESS if sub else None,
        help="database URL or SQLite file (default: GNMAP_DB_URL or data/gnmap.sqlite)",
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


def release_engine(args: argparse.Namespace) -> Any:
    """A migrated engine for the commands that fuse stored tours (``rebuild``, ``refuse``):
    refused before any server starts when the database does not exist (it is not created) or
    holds no tours."""
    from db.session import database_url, session_factory, sqlite_file
    from service.ingest import stored_tours

    url = database_url(args.db)
    if (path := sqlite_file(url)) is not None and not path.is_file():
        raise ValueError(f"no database at {path}: ingest tours first (gnmap ingest FILES)")
    engine = write_engine(args)
    if stored_tours(session_factory(engine)) == 0:
        raise ValueError(f"the database {flow_db_url(engine)} holds no tours: ingest some first (gnmap ingest FILES)")
    return engine


def input_files(paths: list[Path]) -> None:
    """Refuse, in one line, inputs that are not readable files (a usage error: nothing is ingested
    and no server starts)."""
    problems = []
    for path in paths:
        if not path.exists():
            problems.append(f"{path}: no such file")
        elif path.is_dir():
            problems.append(f"{path}: is a directory")
        elif not os.access(path, os.R_OK):
            problems.append(f"{path}: not readable")
    if problems:
        raise ValueError("; ".join(problems))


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
