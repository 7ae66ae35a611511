"""``gnmap`` commands: regions (cities): list, configure, auto-creation, age rule."""

from __future__ import annotations

import argparse
import json

from cli.common import (
    db_arg,
    read_engine,
    set_arg,
    write_engine,
)


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register this group's commands."""
    _add_regions(sub)


def _add_regions(sub: argparse._SubParsersAction) -> None:
    reg = sub.add_parser("regions", help="list the regions (cities); configure one; auto-created regions on/off")
    db_arg(reg)
    reg.set_defaults(func=_cmd_regions)
    rsub = reg.add_subparsers(dest="regions_command")
    add = rsub.add_parser("add", help="configure a city: a region with an explicit lon/lat box")
    add.add_argument("name", help="the region's name (e.g. the city)")
    add.add_argument(
        "--bbox",
        type=float,
        nargs=4,
        required=True,
        metavar=("LON_MIN", "LAT_MIN", "LON_MAX", "LAT_MAX"),
        help="the city's box, WGS84 degrees",
    )
    add.add_argument("--crs", default=None, help="its metric CRS (default: the UTM zone of the box centre)")
    db_arg(add, sub=True)
    add.set_defaults(func=_cmd_regions_add)
    auto = rsub.add_parser("auto-create", help="create a region for a tour in none (on, the default) or reject it")
    auto.add_argument("state", choices=["on", "off"], help="on: a tour in no region creates one; off: it is rejected")
    db_arg(auto, sub=True)
    auto.set_defaults(func=_cmd_regions_auto)
    fr = rsub.add_parser("freshness", help="show or set a region's age rule: window, change test (docs/freshness.md)")
    fr.add_argument("name", help="the region")
    set_arg(
        fr,
        "NAME=VALUE",
        "a FreshnessConfig field, value as JSON, e.g. window_days=90, detect=false, false_changes_per_10km2_night=0.5",
    )
    fr.add_argument("--reset", action="store_true", help="back to the defaults")
    db_arg(fr, sub=True)
    fr.set_defaults(func=_cmd_regions_freshness)


def _cmd_regions(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.regions import auto_create_regions, region_summaries

    sessions = session_factory(read_engine(args))
    auto = auto_create_regions(sessions)
    print("| name | kind | CRS | lon min | lat min | lon max | lat max | tours | releases |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for r in region_summaries(sessions):
        kind = "auto (UTM zone)" if r.auto_created else "configured"
        box = " | ".join(f"{v:.4f}" for v in r.lonlat_bounds_deg)
        print(f"| {r.name} | {kind} | {r.crs} | {box} | {r.n_tours} | {r.n_releases} |")
    fate = "gets a region for its UTM zone" if auto else "is rejected"
    print(f"auto-created regions: {'on' if auto else 'off'} (a tour in no region {fate})")
    return 0


def _cmd_regions_add(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.regions import (
        add_region,
    )

    region = add_region(session_factory(write_engine(args)), args.name, tuple(args.bbox), args.crs)
    lo_lon, lo_lat, hi_lon, hi_lat = args.bbox
    print(f"region {region.name!r} configured: {region.crs}, lon {lo_lon}..{hi_lon}, lat {lo_lat}..{hi_lat}")
    return 0


def _cmd_regions_auto(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.regions import (
        set_auto_create_regions,
    )

    set_auto_create_regions(session_factory(write_engine(args)), args.state == "on")
    print(f"auto-created regions: {args.state}")
    return 0


def _cmd_regions_freshness(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.regions import (
        set_region_freshness,
    )

    sessions = session_factory(write_engine(args))
    config = set_region_freshness(sessions, args.name, args.set, reset=args.reset)
    print(f"region {args.name!r}: {json.dumps(config.to_json())}")
    return 0
