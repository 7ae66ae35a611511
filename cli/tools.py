"""``gnmap`` commands: simulate tours, evaluate a map."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register this group's commands."""
    _add_simulate(sub)
    _add_evaluate(sub)


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate gnmap-tour/1 records on a ground-truth map")
    p.add_argument(
        "--map",
        default="procedural",
        help="'procedural', 'karlsruhe-A' to '-D' (Lanelet2 Karlsruhe), a Lanelet2 .osm file, or av2:FILE"
        " (an Argoverse 2 map archive)",
    )
    p.add_argument("--city-size-m", type=float, default=600.0, help="procedural city edge length, metres")
    p.add_argument("--city-seed", type=int, default=7, help="seed of the procedural city")
    p.add_argument("--tours", type=int, default=None, help="number of tours (default: ~5 per tile)")
    p.add_argument("--seed", type=int, default=0, help="seed of the tours (routes, noise)")
    p.add_argument(
        "--noise-scale", type=float, default=1.0, help="multiplies every noise of the simulator (0: noise-free tours)"
    )
    p.add_argument("--out", type=Path, required=True, help="JSON Lines output file")
    p.add_argument("--gt-out", type=Path, default=None, help="also write the ground truth as GeoJSON")
    p.set_defaults(func=_cmd_simulate)


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="score a predicted map (GeoJSON) against ground truth")
    p.add_argument("--pred", type=Path, required=True, help="GeoJSON FeatureCollection with 'category'")
    p.add_argument("--gt", type=Path, required=True, help="Lanelet2 .osm map or GeoJSON")
    p.add_argument("--region", type=Path, default=None, help="GeoJSON polygon (lon/lat) limiting the scope")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_evaluate)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from pipeline.core.projection import Projector
    from pipeline.ingest.geojson_maps import vector_map_to_geojson
    from pipeline.ingest.gnmap_tour import write_tours_jsonl
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.loading import load_road_map
    from pipeline.sim.routes import routes_covering
    from pipeline.sim.simulate import simulate_tours

    road_map = load_road_map(args.map, city_size_m=args.city_size_m, city_seed=args.city_seed)
    config = replace(SimulatorConfig(), noise_scale=args.noise_scale)
    n = args.tours if args.tours is not None else routes_covering(road_map, 5.0, config)
    count = write_tours_jsonl(simulate_tours(road_map, config, n, args.seed), args.out)
    print(f"wrote {count} tours to {args.out}")
    if args.gt_out:
        geo = vector_map_to_geojson(road_map.elements, Projector(road_map.crs))
        args.gt_out.write_text(json.dumps(geo))
        print(f"wrote ground truth ({len(road_map.elements.elements)} elements) to {args.gt_out}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from pipeline.core.tiles import TileGrid
    from pipeline.eval.evaluate import evaluate_maps, format_report_table
    from pipeline.ingest.geojson_maps import read_region_geojson, vector_map_from_geojson
    from pipeline.sim.maps.loading import load_ground_truth

    gt, projector = load_ground_truth(args.gt)
    pred = vector_map_from_geojson(args.pred, projector)
    scope = read_region_geojson(args.region, projector) if args.region else None
    result = evaluate_maps(pred, gt, TileGrid(projector.crs), scope=scope)
    if args.json:
        print(json.dumps(result.as_dict()))
    else:
        print(format_report_table({args.pred.name: result}))
    return 0
