"""``gnmap`` commands: reading releases: list, export, diff, review page."""

from __future__ import annotations

import argparse
from pathlib import Path

from cli.common import (
    db_arg,
    port_number,
    read_engine,
    region_arg,
    row_id,
)


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register this group's commands."""
    _add_releases(sub)
    _add_export(sub)
    _add_diff(sub)
    _add_view(sub)


def _add_releases(sub: argparse._SubParsersAction) -> None:
    rel = sub.add_parser("releases", help="list map releases")
    region_arg(rel, "this region's releases only")
    db_arg(rel)
    rel.set_defaults(func=_cmd_releases)


def _add_export(sub: argparse._SubParsersAction) -> None:
    ex = sub.add_parser("export", help="export a release as GeoJSON or GeoPackage")
    ex.add_argument("--format", choices=["geojson", "gpkg"], default="geojson", help="file format (default geojson)")
    ex.add_argument("--release", type=row_id, default=None, help="default: the latest published release per region")
    region_arg(ex, "the latest release of this region; several regions: one file each, OUT.<region>.<ext>")
    ex.add_argument("--out", type=Path, required=True, help="the map's file; its other layers are written beside it")
    db_arg(ex)
    ex.set_defaults(func=_cmd_export)


def _add_diff(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser(
        "diff", help="features added, removed and moved between two releases (default: each region's latest vs parent)"
    )
    d.add_argument("release_a", type=row_id, nargs="?", help="the older release (default: the parent of the latest)")
    d.add_argument("release_b", type=row_id, nargs="?", help="the newer release (default: each region's latest)")
    region_arg(d, "releases of this region")
    db_arg(d)
    d.set_defaults(func=_cmd_diff)


def _add_view(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="review a release on an interactive web map, served on 127.0.0.1 only")
    p.add_argument("--release", type=row_id, default=None, help="default: the latest published release")
    region_arg(p, "the latest release of this region")
    p.add_argument("--port", type=port_number, default=8765, help="port on 127.0.0.1 (default 8765; 0: any free port)")
    p.add_argument("--screenshot", type=Path, default=None, metavar="PNG", help="render the page headless to PNG, exit")
    db_arg(p)
    p.set_defaults(func=_cmd_view)


def _cmd_releases(args: argparse.Namespace) -> int:
    from service.reading import release_listing

    print(
        "| id | region | kind | status | method | model sha256 | parent | features | provisional | created |"
        "\n|---:|---|---|---|---|---|---:|---:|---:|---|"
    )
    for r in release_listing(read_engine(args), args.region):
        sha = f"{r.model[0][:12]} ({r.model[1]})" if r.model is not None else ""
        print(
            f"| {r.id} | {r.region} | {r.kind} | {r.status} | {r.method} | {sha} |"
            f" {r.parent_id or ''} | {r.n_features} | {r.n_provisional} | {r.created_at:%Y-%m-%d %H:%M:%S} |"
        )
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from service.reading import export_releases

    for region, e in export_releases(read_engine(args), args.release, args.format, args.out, args.region):
        print(f"wrote {e.count} features of region {region} to {e.path}")
        print(f"wrote {e.provisional_count} provisional features (below the publish threshold) to {e.provisional_path}")
        where = f"the {e.path.name} layer 'changes'" if e.changes_path == e.path else str(e.changes_path)
        print(f"wrote {e.changes_count} changes of the world the release detected to {where}")
        print(f"wrote a picture of the map to {e.preview_path}")
    return 0


def _cmd_diff(args: argparse.Namespace) -> int:
    from service.reading import diff_latest, diff_release_ids

    if (args.release_a is None) != (args.release_b is None):
        raise ValueError("diff takes two release ids, or none (each region's latest release against its parent)")
    if args.release_a is None:
        print(diff_latest(read_engine(args), args.region))
    else:
        print(diff_release_ids(read_engine(args), args.release_a, args.release_b, args.region))
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from review.server import screenshot_view, serve_view, static_dir
    from service.reading import resolve_release

    static_dir()  # the page is built (else: the command that builds it)
    engine = read_engine(args)
    release_id = resolve_release(engine, args.release, args.region, published_only=True)
    if args.screenshot is None:
        from db.session import database_url, make_engine

        # decisions on changes are written; the layers are read through the read-only engine
        serve_view(engine, release_id, args.port, make_engine(database_url(args.db)))
        return 0
    counts = screenshot_view(engine, release_id, args.screenshot, 0)["counts"]
    print(f"wrote {args.screenshot}: release {release_id}, " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0
