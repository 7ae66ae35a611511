"""``gnmap server``: the background Prefect server the flow commands report to (start, status, stop)."""

from __future__ import annotations

import argparse
import os

from cli.common import announce_started, port_number, server_home


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register this group's commands."""
    p = sub.add_parser(
        "server",
        help="the background Prefect server (dashboard, run history) that flow commands start and reuse",
        description="Flow commands report to PREFECT_API_URL when it is set, else to one Prefect server per"
        " data directory ($GNMAP_DATA_DIR/prefect), which the first of them starts on 127.0.0.1 and later"
        " ones reuse. GNMAP_PREFECT_SERVER=temporary gives a command a server of its own instead.",
    )
    server_sub = p.add_subparsers(dest="server_command", required=True)
    start = server_sub.add_parser("start", help="start it unless it runs (and wait until it answers)")
    start.add_argument(
        "--port", type=port_number, default=None, help="port to start it on (default 4200 or, taken, any free port)"
    )
    start.set_defaults(func=_cmd_start)
    status = server_sub.add_parser("status", help="where it listens, its PID, since when; exit 1 if it does not run")
    status.set_defaults(func=_cmd_status)
    stop = server_sub.add_parser("stop", help="stop it (by its PID); the run history stays in its database")
    stop.set_defaults(func=_cmd_stop)


def _cmd_start(args: argparse.Namespace) -> int:
    from runtime.prefect_server import ensure_background_server

    record, started = ensure_background_server(server_home(), args.port)
    if started:
        announce_started(record)
    else:
        print(f"running: {record.url} (dashboard), PID {record.pid}, since {record.started_utc}")
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    from runtime.prefect_server import api_healthy, running_server

    if configured := os.environ.get("PREFECT_API_URL"):
        state = "answers" if api_healthy(configured) else "does not answer"
        print(f"PREFECT_API_URL is set: flow commands report to {configured}, which {state}")
    home = server_home()
    record = running_server(home)
    if record is None:
        print(f"no background server runs for {home}")
        return 1
    print(f"running: {record.url} (dashboard), PID {record.pid}, since {record.started_utc}, home {record.home}")
    return 0


def _cmd_stop(args: argparse.Namespace) -> int:
    from runtime.prefect_server import stop_background_server

    home = server_home()
    record = stop_background_server(home)
    if record is None:
        print(f"no background server ran for {home}")
    else:
        print(f"stopped the server {record.url} (PID {record.pid}); its run history stays in {home}")
    return 0
