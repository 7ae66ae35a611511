"""``gnmap`` commands: the service: ingest, rebuild, refuse, serve, the demo, rejected inputs, database migrations."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from cli.common import (
    EXIT_REJECTED,
    db_arg,
    flow_db_url,
    flow_server,
    input_files,
    method_arg,
    model_arg,
    port_number,
    positive_int,
    read_engine,
    region_arg,
    release_engine,
    resolved_method,
    run_flow,
    tile_workers,
    tile_workers_args,
    verbose_arg,
    write_engine,
)
from cli.summary import ingest_lines, release_lines


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register this group's commands."""
    _add_ingest(sub)
    _add_rebuild_refuse(sub)
    _add_serve(sub)
    _add_demo(sub)
    _add_rejections(sub)
    _add_db(sub)


def _add_ingest(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ingest", help="validate and store tour files (JSON, JSON Lines, GeoJSON)")
    p.add_argument("paths", nargs="+", type=Path, help="tour files (gnmap-tour/1 JSON or JSON Lines, GeoJSON)")
    p.add_argument("--replace", action="store_true", help="supersede tours whose content changed")
    p.add_argument("--crs", default=None, help="the CRS of a region this ingest creates (default: the tour's UTM zone)")
    p.add_argument(
        "--limit",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="change a plausibility limit for this ingest, e.g. max_line_extent_m=2000 (docs/tour-format.md)",
    )
    db_arg(p)
    verbose_arg(p)
    p.set_defaults(func=_cmd_ingest)


def _add_rebuild_refuse(sub: argparse._SubParsersAction) -> None:
    for name, helptext in (
        ("rebuild", "nightly full rebuild -> a new full release per region"),
        ("refuse", "incremental re-fusion, a release per region with new tours"),
    ):
        # ``refuse`` is the operators' verb (re-fuse); ``update`` says the same
        r = sub.add_parser(name, help=helptext, aliases=["update"] if name == "refuse" else [])
        method_arg(r)
        model_arg(r)
        r.add_argument("--no-align", action="store_true", help="skip the tour alignment stage")
        if name == "rebuild":
            r.add_argument("--cold-start", action="store_true", help="align from zero, not from the stored corrections")
        region_arg(r, f"{name} this region only")
        db_arg(r)
        tile_workers_args(r)
        verbose_arg(r)
        r.add_argument("--json", action="store_true", help="print the full report per region as JSON")
        r.set_defaults(func=_cmd_release, incremental=name == "refuse")


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve", help="serve the deployments (nightly rebuild, refuse on ingest, train) on a Prefect server"
    )
    db_arg(p)
    method_arg(p)
    p.add_argument("--cron", default="0 2 * * *", help="the nightly rebuild's schedule (default 02:00)")
    p.add_argument("--timezone", default=None, help="IANA zone of the schedule (default: this machine's)")
    p.add_argument("--train-out", default="data/models", help="where on-demand training writes its model")
    p.add_argument(
        "--port",
        type=port_number,
        default=None,
        help="port of the background Prefect server, if this command starts it (PREFECT_API_URL unset;"
        " default 4200 or, taken, any free port; 0: any free port)",
    )
    region_arg(p, "serve this region only (nightly rebuild and ingest trigger)")
    model_arg(p)
    tile_workers_args(p)
    p.set_defaults(func=_cmd_serve)


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the main job on the embedded default (procedural city)")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="fresh database, exports, preview")
    p.add_argument("--city-size-m", type=float, default=400.0, help="edge length of the procedural city, metres")
    p.add_argument("--seed", type=int, default=7, help="seed of the city and its tours")
    method_arg(p)
    verbose_arg(p)
    p.set_defaults(func=_cmd_demo)


def _add_rejections(sub: argparse._SubParsersAction) -> None:
    rj = sub.add_parser("rejections", help="list the most recent rejected inputs and why")
    rj.add_argument("--last", type=positive_int, default=50, help="how many, newest last (default 50)")
    db_arg(rj)
    rj.set_defaults(func=_cmd_rejections)


def _add_db(sub: argparse._SubParsersAction) -> None:
    dbp = sub.add_parser("db", help="database administration")
    dbsub = dbp.add_subparsers(dest="db_command", required=True)
    up = dbsub.add_parser("upgrade", help="migrate the database to the newest schema")
    db_arg(up)
    up.set_defaults(func=_cmd_db_upgrade)


def _cmd_ingest(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from pipeline.ingest.errors import escaped_text
    from pipeline.ingest.limits import DEFAULT_LIMITS
    from pipeline.ingest.regions import check_crs
    from service.ingest import reject_file

    DEFAULT_LIMITS.with_overrides(args.limit)  # usage errors (exit 2) before the flow starts
    if args.crs is not None:
        check_crs(args.crs)
    paths = [str(p) for p in args.paths]
    readable = [p for p in paths if _utf8(p)]
    input_files([Path(p) for p in readable])
    engine = write_engine(args)
    for p in paths:
        if p not in readable:  # a flow run's parameters are JSON: such a name cannot reach it
            reject_file(session_factory(engine), p, "the file name is not UTF-8: rename the file and ingest it again")
            print(f"gnmap: {escaped_text(p, 200)}: file name is not UTF-8, not ingested", file=sys.stderr)
    rows = []
    if readable:
        from flows.service import ingest_flow  # Prefect: after the checks, so that they answer at once

        with flow_server():
            rows = run_flow(ingest_flow, readable, flow_db_url(engine), args.replace, args.crs, args.limit)
        print("\n".join(ingest_lines(rows)))
    rejected = sum(r.rejected for r in rows) + len(paths) - len(readable)
    if rejected:
        print(f"gnmap: {rejected} input(s) rejected; `gnmap rejections` lists why", file=sys.stderr)
        return EXIT_REJECTED
    return 0


def _utf8(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:  # a name that is not UTF-8 decodes to lone surrogates
        return False
    return True


def _cmd_release(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.regions import region_names

    address, workers = tile_workers(args)  # the arguments first, then the database
    engine = release_engine(args)
    method = resolved_method(args, engine)
    url = flow_db_url(engine)
    region_names(session_factory(engine), args.region)  # an unknown --region: a clear error, no flow run
    from flows.service import RegionsFailedError, rebuild_flow, update_flow  # Prefect: after the checks

    with flow_server():
        try:
            if args.incremental:
                stats = run_flow(
                    update_flow,
                    url,
                    method,
                    dask_address=address,
                    workers=workers,
                    align=not args.no_align,
                    region=args.region,
                )
            else:
                stats = run_flow(
                    rebuild_flow,
                    url,
                    method,
                    align=not args.no_align,
                    dask_address=address,
                    workers=workers,
                    warm_start=not args.cold_start,
                    region=args.region,
                )
        except RegionsFailedError as exc:  # the other regions were published
            _print_releases(exc.published, args.json)
            print(f"error: {exc}", file=sys.stderr)
            return 1
    _print_releases(stats, args.json)
    return 0


def _print_releases(stats: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps({name: r.report() for name, r in stats.items()}, indent=2))
    else:
        print("\n".join(release_lines(stats)) or "no region")


def _cmd_serve(args: argparse.Namespace) -> int:
    from flows.serve import ServeConfig, local_timezone_name, serve_forever

    engine = write_engine(args)
    address, workers = tile_workers(args)
    config = ServeConfig(
        db_url=flow_db_url(engine),
        method=resolved_method(args, engine),
        cron=args.cron,
        timezone=args.timezone or local_timezone_name(),
        dask_address=address,
        workers=workers,
        train_out=args.train_out,
        region=args.region,
    )
    with flow_server(args.port) as dashboard:
        if dashboard is not None:
            print(f"serving on the Prefect server {dashboard} (dashboard)")
        serve_forever(config)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from flows.demo import demo_flow

    with flow_server():
        summary = run_flow(demo_flow, args.out, city_size_m=args.city_size_m, city_seed=args.seed, method=args.method)
    print("\n".join(summary["lines"]))
    return 0


def _cmd_rejections(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.ingest import recent_rejections

    rows = recent_rejections(session_factory(read_engine(args)), args.last)
    print("| id | when | file | tour | frame | element | reason |\n|---:|---|---|---|---:|---:|---|")
    for r in rows:
        cells = [r.source_file, r.tour_id or "", r.reason]
        file, tour, reason = (c.replace("|", "\\|") for c in cells)
        frame = "" if r.frame_index is None else r.frame_index
        element = "" if r.element_index is None else r.element_index
        print(f"| {r.id} | {r.created_at:%Y-%m-%d %H:%M:%S} | {file} | {tour} | {frame} | {element} | {reason} |")
    return 0


def _cmd_db_upgrade(args: argparse.Namespace) -> int:
    engine = write_engine(args)
    print(f"database {engine.url.render_as_string(hide_password=True)} is at the head revision")
    return 0
