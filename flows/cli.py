"""The ``gnmap`` command line. Read-only commands never import Prefect; imports are lazy."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pipeline  # noqa: F401  (privacy defaults before anything else is imported)

#: Exit status of ``gnmap ingest`` when it finished but rejected some inputs (the others went in);
#: 1 is a failed command, 2 a usage or configuration error (docs/service.md, "Exit status").
EXIT_REJECTED = 3


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate gnmap-tour/1 records on a ground-truth map")
    p.add_argument("--map", default="procedural", help="'procedural' or a Lanelet2 .osm file")
    p.add_argument("--city-size-m", type=float, default=600.0, help="procedural city edge length, metres")
    p.add_argument("--city-seed", type=int, default=7)
    p.add_argument("--tours", type=int, default=None, help="number of tours (default: ~5 per tile)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-scale", type=float, default=1.0)
    p.add_argument("--out", type=Path, required=True, help="JSON Lines output file")
    p.add_argument("--gt-out", type=Path, default=None, help="also write the ground truth as GeoJSON")
    p.set_defaults(func=_cmd_simulate)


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


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="score a predicted map (GeoJSON) against ground truth")
    p.add_argument("--pred", type=Path, required=True, help="GeoJSON FeatureCollection with 'category'")
    p.add_argument("--gt", type=Path, required=True, help="Lanelet2 .osm map or GeoJSON")
    p.add_argument("--region", type=Path, default=None, help="GeoJSON polygon (lon/lat) limiting the scope")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_evaluate)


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


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks")
    bsub = p.add_subparsers(dest="bench", required=True)
    q = bsub.add_parser("quality", help="the paper's quality table on held-out maps")
    q.add_argument("--out", type=Path, default=Path("docs/results"), help="directory for quality.json/.md")
    q.add_argument("--quick", action="store_true", help="smaller maps, fewer methods (a smoke run)")
    q.add_argument("--no-sweep", action="store_true", help="skip the tours/noise robustness sweep")
    q.set_defaults(func=_cmd_bench_quality)
    fa = bsub.add_parser("families", help="vote vs the model under each noise family at its held-out setting")
    fa.add_argument("--out", type=Path, default=Path("docs/results"), help="directory for families.json/.md")
    fa.add_argument(
        "--models",
        type=Path,
        default=None,
        help="directory of gnmap-heldout-FAMILY.onnx models trained with the family left out (default: shipped model)",
    )
    fa.add_argument(
        "--model",
        type=Path,
        default=None,
        help="ONNX model for the families without a held-out model (default: the shipped default)",
    )
    fa.add_argument("--family", action="append", default=None, help="only this family (repeatable; 'default' too)")
    fa.add_argument(
        "--update",
        action="store_true",
        help="keep the other families' rows of OUT/families.json (score each held-out model as it is trained)",
    )
    fa.add_argument("--quick", action="store_true", help="smaller maps (a smoke run)")
    fa.set_defaults(func=_cmd_bench_families)
    cg = bsub.add_parser("crossing-groups", help="overlapping ground-truth crossings and the Chamfer ceiling they set")
    cg.add_argument("--out", type=Path, default=Path("docs/results"), help="directory for crossing_groups.json/.md")
    cg.add_argument("--fuse", action="store_true", help="also fuse each map with the leg split off and on")
    cg.add_argument("--quick", action="store_true", help="smaller maps (a smoke run)")
    cg.set_defaults(func=_cmd_bench_crossing_groups)
    fr = bsub.add_parser("freshness", help="change detection recall and latency, false changes, the map after a change")
    fr.add_argument("--out", type=Path, default=Path("docs/results"), help="directory for freshness.json/.md")
    fr.add_argument("--method", default="gnmap", help="the fusion method of the map rows (gnmap, vote, gmm)")
    _set_arg(fr, "NAME=VALUE", "an age-rule field (JSON value)")
    fr.add_argument("--nights", type=int, default=6, help="nights of new tours on the unchanged city")
    fr.add_argument("--quick", action="store_true", help="one small city (a smoke run)")
    fr.set_defaults(func=_cmd_bench_freshness)
    r = bsub.add_parser("reproduce", help="does a retrained model reproduce the shipped one's quality?")
    r.add_argument("--model", type=Path, required=True, help="the retrained ONNX model (with its card)")
    r.add_argument("--reference", type=Path, default=None, help="default: the shipped default model")
    r.add_argument("--out", type=Path, default=Path("docs/results"), help="directory for reproduce.json/.md")
    r.add_argument("--margin-f1", type=float, default=2.0, help="equivalence margin, F1 points (default 2)")
    r.add_argument("--quick", action="store_true", help="smaller maps (a smoke run)")
    r.add_argument(
        "--split",
        choices=["test", "validation"],
        default="test",
        help="test: the quality table's scenarios; validation: the cities for choosing a recipe",
    )
    r.set_defaults(func=_cmd_bench_reproduce)
    m = bsub.add_parser("model-speed", help="ONNX Runtime vs PyTorch eager tiles/s, FLOPs and the FLOP floor")
    m.add_argument("--model", type=Path, default=None, help="ONNX model (default: the shipped default model)")
    m.add_argument("--out", type=Path, default=Path("docs/results"))
    m.add_argument("--batch-size", type=int, default=4)
    m.add_argument("--tours", type=int, default=5)
    m.add_argument("--ops", action="store_true", help="also profile kernel time per operator (batch 8 x 12 tours)")
    m.add_argument(
        "--baseline", type=Path, default=None, help="another ONNX file of the network to time in the same rounds"
    )
    m.add_argument("--rounds", type=int, default=5, help="interleaved rounds; the median is reported")
    m.set_defaults(func=_cmd_bench_model_speed)
    pf = bsub.add_parser("perf", help="ingest, rebuild, stages, memory, incremental cost, Dask speed-up")
    pf.add_argument("--sizes-km2", type=float, nargs="+", default=[1.0, 4.0, 16.0], help="procedural city sizes")
    pf.add_argument("--backends", nargs="+", default=["sqlite", "postgresql"], choices=["sqlite", "postgresql"])
    pf.add_argument("--dask-size-km2", type=float, default=1.0, help="city for the 1 vs 2 Dask workers run")
    pf.add_argument("--no-dask", action="store_true", help="skip the Dask comparison")
    pf.add_argument("--seed", type=int, default=21)
    pf.add_argument("--out", type=Path, default=Path("docs/results"), help="directory for perf.json/.md/.png")
    pf.add_argument("--render-only", action="store_true", help="re-render perf.md/.png from OUT/perf.json")
    pf.add_argument(
        "--cluster",
        action="store_true",
        help="the rebuild on a local Dask cluster (1 and 2 workers): time per tile and VmHWM of every process",
    )
    pf.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="with --cluster: worker counts")
    pf.add_argument(
        "--merge",
        action="store_true",
        help="with --cluster: keep the runs of the existing report that this call does not measure again",
    )
    pf.set_defaults(func=_cmd_bench_perf)


def _cmd_bench_quality(args: argparse.Namespace) -> int:
    from bench.suite import run_quality_suite

    run_quality_suite(args.out, quick=args.quick, sweep=not args.no_sweep)
    return 0


def _cmd_bench_families(args: argparse.Namespace) -> int:
    from bench.families import (
        DEFAULT,
        families_markdown,
        families_summary_markdown,
        merge_rows,
        read_families,
        run_families,
        shipped_or_held_out,
        write_families,
    )
    from bench.suite import scenarios
    from pipeline.sim.families import FAMILIES

    unknown = sorted(set(args.family or ()) - {DEFAULT, *FAMILIES})
    if unknown:
        raise ValueError(f"unknown family {unknown[0]!r}; expected one of {DEFAULT}, {', '.join(FAMILIES)}")
    rows = run_families(scenarios(args.quick), shipped_or_held_out(args.models, args.model), args.family)
    previous = args.out / "families.json"
    if args.update and previous.is_file():
        rows = merge_rows(read_families(previous), rows)
    json_path, md_path = write_families(rows, args.out)
    print(families_summary_markdown(rows))
    print(families_markdown(rows))
    print(f"wrote {json_path} and {md_path}")
    return 0


def _cmd_bench_crossing_groups(args: argparse.Namespace) -> int:
    from bench.crossing_groups import (
        crossing_groups_markdown,
        leg_split_markdown,
        leg_split_rows,
        measure,
        write_crossing_groups,
    )
    from bench.suite import scenarios

    maps = scenarios(args.quick)
    rows = [measure(s.name, s.road_map.elements) for s in maps]
    fused = []
    if args.fuse:
        from bench.quality import MethodSpec
        from pipeline.fusion.neural import OnnxFusion, default_model_path
        from pipeline.fusion.registry import classic_method

        methods = [MethodSpec("vote", classic_method("vote"))]
        if (model := default_model_path()) is not None:
            methods.append(MethodSpec("gnmap w/ pretraining", OnnxFusion(model)))
        fused = [row for s in maps for row in leg_split_rows(s, methods)]
    json_path, md_path = write_crossing_groups(rows, args.out, fused)
    print(crossing_groups_markdown(rows))
    if fused:
        print(leg_split_markdown(fused))
    print(f"wrote {json_path} and {md_path}")
    return 0


def _cmd_bench_freshness(args: argparse.Namespace) -> int:
    from bench.freshness import freshness_scenarios, markdown_report, run_freshness, write_freshness
    from pipeline.change.config import FreshnessConfig
    from pipeline.fusion.registry import cached_method

    config = FreshnessConfig().with_overrides(args.set)
    method = cached_method(args.method).method
    results = run_freshness(freshness_scenarios(args.quick), method, config, false_nights=args.nights)
    json_path, md_path = write_freshness(results, config, args.out)
    print(markdown_report(results))
    print(f"wrote {json_path} and {md_path}")
    return 0


def _cmd_bench_reproduce(args: argparse.Namespace) -> int:
    from bench.reproduce import compare_models, write_reproduction
    from bench.suite import scenarios, validation_scenarios
    from pipeline.fusion.neural import default_model_path

    reference = args.reference or default_model_path()
    if reference is None:
        raise FileNotFoundError("no --reference given and no model shipped in models/shipped/")
    chosen = validation_scenarios(args.quick) if args.split == "validation" else scenarios(args.quick)
    report = compare_models(reference, args.model, chosen, margin_f1=args.margin_f1 / 100.0)
    suffix = "" if args.split == "test" else f"-{args.split}"
    json_path, md_path = write_reproduction(report, args.out, suffix)
    print(report.markdown())
    print(f"wrote {json_path} and {md_path}")
    return 0 if report.reproduced else 1


def _cmd_bench_model_speed(args: argparse.Namespace) -> int:
    from bench.model_speed import run_speed, write_speed
    from pipeline.fusion.neural import default_model_path

    path = args.model or default_model_path()
    if path is None:
        raise FileNotFoundError("no model given and none shipped in models/shipped/ (run `gnmap train` first)")
    report = run_speed(path, batch_size=args.batch_size, n_tours=args.tours, rounds=args.rounds, baseline=args.baseline)
    write_speed(report, args.out)
    print(report.markdown())
    if args.ops:
        from bench.model_speed import op_profile, op_profile_markdown

        text = op_profile_markdown(op_profile(path, 8, 12), 8, 12)
        (args.out / "model_ops.md").write_text(text)
        print(text)
    return 0


def _cmd_bench_perf(args: argparse.Namespace) -> int:
    from bench.perf import markdown, run_perf, write_perf

    if args.cluster:
        from bench import perf_cluster

        if args.render_only:
            cluster_report = json.loads((args.out / "perf_cluster.json").read_text())
            perf_cluster.write_cluster_perf(cluster_report, args.out)
            print(perf_cluster.markdown(cluster_report))
            return 0
        earlier = json.loads((args.out / "perf_cluster.json").read_text())["runs"] if args.merge else []
        cluster_report = perf_cluster.run_cluster_perf(
            tuple(args.sizes_km2), tuple(args.workers), seed=args.seed, out_dir=args.out, earlier_runs=tuple(earlier)
        )
        perf_cluster.write_cluster_perf(cluster_report, args.out)
        print(perf_cluster.markdown(cluster_report))
        return 0
    if args.render_only:
        report = json.loads((args.out / "perf.json").read_text())
        write_perf(report, args.out)
        print(markdown(report))
        return 0
    report = run_perf(
        tuple(args.sizes_km2),
        tuple(args.backends),
        None if args.no_dask else args.dask_size_km2,
        seed=args.seed,
    )
    write_perf(report, args.out)
    print(markdown(report))
    return 0


def _method_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--method",
        default=None,
        choices=["gnmap", "gmm", "vote"],
        help="default: gnmap, the shipped model (a missing model is an error, never a fallback)",
    )


def _set_arg(p: argparse.ArgumentParser, metavar: str, helptext: str) -> None:
    """A repeatable ``--set NAME=VALUE`` override (parsed by the command)."""
    p.add_argument("--set", action="append", default=[], metavar=metavar, help=helptext)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _model_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help="run this ONNX model (with its card) instead of the shipped one; it must be approved"
        " (gnmap models approve PATH) unless the package pins it",
    )


def _resolved_method(args: argparse.Namespace, engine: Any) -> str:
    """The method spec to run: the model, if any, checked against the package's pins and the
    database's approved models (pipeline.fusion.registry)."""
    from db import queries as q
    from db.session import session_factory
    from pipeline.fusion.registry import resolve_method

    model = getattr(args, "model", None)
    with session_factory(engine)() as session:
        approved = q.approved_model_hashes(session)
    return resolve_method(args.method, model, approved)


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the main job on the embedded default (procedural city)")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="fresh database, exports, preview")
    p.add_argument("--city-size-m", type=float, default=400.0)
    p.add_argument("--seed", type=int, default=7)
    _method_arg(p)
    p.set_defaults(func=_cmd_demo)


class FlowFailedError(RuntimeError):
    """A flow run failed after it started work: exit 1, even for a ``ValueError`` raised inside
    it (exit 2 is for what is wrong before any work: docs/service.md, "Exit status")."""


def _run_flow(flow: Any, *args: Any, **kwargs: Any) -> Any:
    from pipeline.fusion.model_card import ModelIntegrityError

    try:
        return flow(*args, **kwargs)
    except (ValueError, ModelIntegrityError) as exc:  # FileNotFoundError is an OSError: exit 1 already
        raise FlowFailedError(f"{type(exc).__name__}: {exc}") from exc


def _flow_server() -> Any:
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


def _cmd_demo(args: argparse.Namespace) -> int:
    from flows.demo import demo_flow

    with _flow_server():
        _run_flow(demo_flow, args.out, city_size_m=args.city_size_m, city_seed=args.seed, method=args.method)
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the fusion model (pretraining, finetuning, ONNX export, card)")
    p.add_argument("--preset", default="default", help="tiny | small | default")
    p.add_argument("--out", type=Path, default=Path("models/shipped"), help="where the .onnx and card go")
    p.add_argument("--work-dir", type=Path, default=None, help="checkpoints (resumable); default data/train/<name>")
    p.add_argument("--no-pretraining", action="store_true", help="the paper's 'w/o pretraining' ablation")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", default=None, help="model file stem (default gnmap-<preset>[-nopretrain])")
    p.add_argument("--procedural-only", action="store_true", help="do not use the Karlsruhe training patches")
    _set_arg(
        p,
        "FIELD=VALUE",
        "override a GNMapConfig field of the preset (VALUE as JSON, else a string), e.g. finetune_steps=300",
    )
    p.add_argument("--no-prefect", action="store_true", help="run the recipe directly, without a Prefect flow")
    p.set_defaults(func=_cmd_train)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["finetune_steps=300", "pretrain_input=patch_embed"]`` -> ``{"finetune_steps": 300, ...}``.

    Values are JSON where they parse (numbers, lists, booleans), else strings; unknown fields are
    refused when the config is built.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        out[key.strip()] = tuple(parsed) if isinstance(parsed, list) else parsed
    return out


def _cmd_train(args: argparse.Namespace) -> int:
    from models.config import model_name

    name = args.name or model_name(args.preset, not args.no_pretraining)
    work_dir = args.work_dir or Path("data/train") / name
    kwargs = dict(
        work_dir=work_dir,
        pretraining=not args.no_pretraining,
        seed=args.seed,
        model_name=name,
        use_real_maps=not args.procedural_only,
        overrides=parse_overrides(args.set),
    )
    if args.no_prefect:
        from models.recipe import train_model

        result = train_model(args.preset, args.out, **kwargs)
    else:
        from flows.train import train_flow

        with _flow_server():
            result = _run_flow(train_flow, args.preset, args.out, **kwargs)
    print(f"model {result.onnx_path} (card {result.card_path}), ONNX parity {result.parity_max_abs:.1e}")
    return 0


def _db_arg(p: argparse.ArgumentParser, *, sub: bool = False) -> None:
    # a sub-command's default must not overwrite a --db given before the sub-command's name
    p.add_argument(
        "--db",
        default=argparse.SUPPRESS if sub else None,
        help="database URL (default: GNMAP_DB_URL or data/gnmap.sqlite)",
    )


def _region_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--region", default=None, metavar="NAME", help=f"{what} (default: every region)")


def _engine(args: argparse.Namespace, migrate: bool = True) -> Any:
    from db.migrate import upgrade
    from db.session import database_url, make_engine

    engine = make_engine(database_url(args.db))
    if migrate:
        upgrade(engine)
    return engine


def _read_engine(args: argparse.Namespace) -> Any:
    """An engine for the commands that only read: opened read-only, never migrated (a read-only
    database file works), and refused unless the schema is the newest."""
    from db.migrate import require_head
    from db.session import database_url, make_engine

    engine = make_engine(database_url(args.db), read_only=True)
    require_head(engine)
    return engine


def _flow_db_url(engine: Any) -> str:
    """The database as flow runs receive it: no password in their parameters (db.session)."""
    from db.session import url_without_password

    return url_without_password(engine.url.render_as_string(hide_password=False))


def _add_service(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ingest", help="validate and store tour files (JSON, JSON Lines, GeoJSON)")
    p.add_argument("paths", nargs="+", type=Path)
    p.add_argument("--replace", action="store_true", help="supersede tours whose content changed")
    p.add_argument("--crs", default=None, help="the CRS of a region this ingest creates (default: the tour's UTM zone)")
    p.add_argument(
        "--limit",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="change a plausibility limit for this ingest, e.g. max_line_extent_m=2000 (docs/tour-format.md)",
    )
    _db_arg(p)
    p.set_defaults(func=_cmd_ingest)
    reg = sub.add_parser("regions", help="list the regions (cities); configure one; auto-created regions on/off")
    _db_arg(reg)
    reg.set_defaults(func=_cmd_regions)
    rsub = reg.add_subparsers(dest="regions_command")
    add = rsub.add_parser("add", help="configure a city: a region with an explicit lon/lat box")
    add.add_argument("name")
    add.add_argument(
        "--bbox",
        type=float,
        nargs=4,
        required=True,
        metavar=("LON_MIN", "LAT_MIN", "LON_MAX", "LAT_MAX"),
        help="the city's box, WGS84 degrees",
    )
    add.add_argument("--crs", default=None, help="its metric CRS (default: the UTM zone of the box centre)")
    _db_arg(add, sub=True)
    add.set_defaults(func=_cmd_regions_add)
    auto = rsub.add_parser("auto-create", help="create a region for a tour in none (on, the default) or reject it")
    auto.add_argument("state", choices=["on", "off"])
    _db_arg(auto, sub=True)
    auto.set_defaults(func=_cmd_regions_auto)
    fr = rsub.add_parser("freshness", help="show or set a region's age rule: window, change test (docs/freshness.md)")
    fr.add_argument("name")
    _set_arg(
        fr, "NAME=VALUE", "a FreshnessConfig field, value as JSON, e.g. window_days=90, detect=false, min_evidence=6"
    )
    fr.add_argument("--reset", action="store_true", help="back to the defaults")
    _db_arg(fr, sub=True)
    fr.set_defaults(func=_cmd_regions_freshness)
    for name, helptext in (
        ("rebuild", "nightly full rebuild -> a new full release per region"),
        ("refuse", "incremental re-fusion, a release per region with new tours"),
    ):
        r = sub.add_parser(name, help=helptext)
        _method_arg(r)
        _model_arg(r)
        r.add_argument("--no-align", action="store_true", help="skip the tour alignment stage")
        if name == "rebuild":
            r.add_argument("--cold-start", action="store_true", help="align from zero, not from the stored corrections")
        _region_arg(r, f"{name} this region only")
        _db_arg(r)
        _tile_workers_args(r)
        r.set_defaults(func=_cmd_release, incremental=name == "refuse")
    mo = sub.add_parser("models", help="the models allowed to run: pinned in the package, or approved here")
    _db_arg(mo)
    mo.set_defaults(func=_cmd_models)
    msub = mo.add_subparsers(dest="models_command")
    ap = msub.add_parser("approve", help="trust this model (ONNX file with its card) to run in this database")
    ap.add_argument("path", type=Path)
    _db_arg(ap, sub=True)
    ap.set_defaults(func=_cmd_models_approve)
    ca = msub.add_parser(
        "calibrate",
        help="fit a model's confidence and publish thresholds (validation cities, Karlsruhe training patches)",
    )
    ca.add_argument("path", type=Path, nargs="?", help="ONNX model with its card (default: the shipped default)")
    ca.add_argument(
        "--method",
        choices=["gnmap", "vote", "gmm"],
        default="gnmap",
        help="calibrate a classic method instead (writes models/shipped/METHOD.confidence.json)",
    )
    ca.add_argument("--quick", action="store_true", help="smaller validation cities (a smoke test, not for shipping)")
    ca.set_defaults(func=_cmd_models_calibrate)
    rx = msub.add_parser(
        "reexport",
        help="export a model again with the current, faster graph from its own weights (parity checked)",
    )
    rx.add_argument("paths", type=Path, nargs="*", help="ONNX models with their cards (default: every shipped one)")
    rx.add_argument("--tolerance", type=float, default=1e-5, help="largest probability change allowed")
    rx.set_defaults(func=_cmd_models_reexport)
    rj = sub.add_parser("rejections", help="list the most recent rejected inputs and why")
    rj.add_argument("--last", type=_positive_int, default=50, help="how many, newest last (default 50)")
    _db_arg(rj)
    rj.set_defaults(func=_cmd_rejections)
    rel = sub.add_parser("releases", help="list map releases")
    _region_arg(rel, "this region's releases only")
    _db_arg(rel)
    rel.set_defaults(func=_cmd_releases)
    ex = sub.add_parser("export", help="export a release as GeoJSON or GeoPackage")
    ex.add_argument("--format", choices=["geojson", "gpkg"], default="geojson")
    ex.add_argument("--release", type=int, default=None, help="default: the latest published release per region")
    _region_arg(ex, "the latest release of this region; several regions: one file each, OUT.<region>.<ext>")
    ex.add_argument("--out", type=Path, required=True)
    _db_arg(ex)
    ex.set_defaults(func=_cmd_export)
    d = sub.add_parser(
        "diff", help="features added, removed and moved between two releases (default: each region's latest vs parent)"
    )
    d.add_argument("release_a", type=int, nargs="?")
    d.add_argument("release_b", type=int, nargs="?")
    _region_arg(d, "releases of this region")
    _db_arg(d)
    d.set_defaults(func=_cmd_diff)
    dbp = sub.add_parser("db", help="database administration")
    dbsub = dbp.add_subparsers(dest="db_command", required=True)
    up = dbsub.add_parser("upgrade", help="migrate the database to the newest schema")
    _db_arg(up)
    up.set_defaults(func=_cmd_db_upgrade)


def _tile_workers_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--dask-address",
        default=None,
        metavar="tcp://HOST:PORT",
        help="run tile tasks on this Dask scheduler (default: GNMAP_DASK_ADDRESS; needs PREFECT_API_URL)",
    )
    g.add_argument("--workers", type=int, default=None, help="start a local Dask cluster of N worker processes")


def _tile_workers(args: argparse.Namespace) -> tuple[str | None, int | None]:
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


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve", help="serve the deployments (nightly rebuild, refuse on ingest, train) on a Prefect server"
    )
    _db_arg(p)
    _method_arg(p)
    p.add_argument("--cron", default="0 2 * * *", help="the nightly rebuild's schedule (default 02:00)")
    p.add_argument("--timezone", default=None, help="IANA zone of the schedule (default: this machine's)")
    p.add_argument("--train-out", default="data/models", help="where on-demand training writes its model")
    p.add_argument(
        "--port", type=int, default=4200, help="port of the local Prefect server started when PREFECT_API_URL is unset"
    )
    _region_arg(p, "serve this region only (nightly rebuild and ingest trigger)")
    _model_arg(p)
    _tile_workers_args(p)
    p.set_defaults(func=_cmd_serve)


def _cmd_serve(args: argparse.Namespace) -> int:
    from db.session import data_dir
    from flows.serve import ServeConfig, local_timezone_name, serve_forever
    from runtime.prefect_server import configured_or_local_server

    engine = _engine(args)
    address, workers = _tile_workers(args)
    config = ServeConfig(
        db_url=_flow_db_url(engine),
        method=_resolved_method(args, engine),
        cron=args.cron,
        timezone=args.timezone or local_timezone_name(),
        dask_address=address,
        workers=workers,
        train_out=args.train_out,
        region=args.region,
    )
    with configured_or_local_server(data_dir() / "prefect", args.port) as started:
        if started is not None:
            print(f"started a local Prefect server: {started.url} (UI), PID {started.process.pid}")
        serve_forever(config)
    return 0


def _add_view(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="review a release on an interactive web map, served on 127.0.0.1 only")
    p.add_argument("--release", type=int, default=None, help="default: the latest published release")
    _region_arg(p, "the latest release of this region")
    p.add_argument("--port", type=int, default=8765, help="port on 127.0.0.1 (default 8765; 0: any free port)")
    p.add_argument("--screenshot", type=Path, default=None, metavar="PNG", help="render the page headless to PNG, exit")
    _db_arg(p)
    p.set_defaults(func=_cmd_view)


def _cmd_view(args: argparse.Namespace) -> int:
    from review.server import screenshot_view, serve_view, static_dir
    from service.reading import resolve_release

    static_dir()  # the page is built (else: the command that builds it)
    engine = _read_engine(args)
    release_id = resolve_release(engine, args.release, args.region, published_only=True)
    if args.screenshot is None:
        serve_view(engine, release_id, args.port)
        return 0
    counts = screenshot_view(engine, release_id, args.screenshot, 0)["counts"]
    print(f"wrote {args.screenshot}: release {release_id}, " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0


def _cmd_db_upgrade(args: argparse.Namespace) -> int:
    engine = _engine(args)
    print(f"database {engine.url.render_as_string(hide_password=True)} is at the head revision")
    return 0


def _cmd_ingest(args: argparse.Namespace) -> int:
    from flows.service import ingest_flow
    from pipeline.ingest.limits import DEFAULT_LIMITS
    from pipeline.ingest.regions import check_crs

    DEFAULT_LIMITS.with_overrides(args.limit)  # usage errors (exit 2) before the flow starts
    if args.crs is not None:
        check_crs(args.crs)
    engine = _engine(args)
    with _flow_server():
        rows = _run_flow(
            ingest_flow, [str(p) for p in args.paths], _flow_db_url(engine), args.replace, args.crs, args.limit
        )
    rejected = sum(r["rejected"] for r in rows)
    if rejected:
        print(f"gnmap: {rejected} input(s) rejected; `gnmap rejections` lists why", file=sys.stderr)
        return EXIT_REJECTED
    return 0


def _cmd_release(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from flows.service import RegionsFailedError, rebuild_flow, refuse_flow
    from service.regions import (
        region_names,
    )

    engine = _engine(args)
    method = _resolved_method(args, engine)
    url = _flow_db_url(engine)
    address, workers = _tile_workers(args)
    region_names(session_factory(engine), args.region)  # an unknown --region: a clear error, no flow run
    with _flow_server():
        try:
            if args.incremental:
                stats = _run_flow(
                    refuse_flow,
                    url,
                    method,
                    dask_address=address,
                    workers=workers,
                    align=not args.no_align,
                    region=args.region,
                )
            else:
                stats = _run_flow(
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
            print(json.dumps(exc.published, indent=2))
            print(f"error: {exc}", file=sys.stderr)
            return 1
    print(json.dumps(stats, indent=2))
    return 0


def _cmd_regions(args: argparse.Namespace) -> int:
    from db import queries as q
    from db.session import session_factory
    from service.regions import (
        auto_create_regions,
    )

    sessions = session_factory(_read_engine(args))
    auto = auto_create_regions(sessions)
    with sessions() as session:
        print("| name | kind | CRS | lon min | lat min | lon max | lat max | tours | releases |")
        print("|---|---|---|---:|---:|---:|---:|---:|---:|")
        for r in q.list_regions(session):
            kind = "auto (UTM zone)" if r.auto_created else "configured"
            print(
                f"| {r.name} | {kind} | {r.crs} | {r.lon_min_deg:.4f} | {r.lat_min_deg:.4f} | {r.lon_max_deg:.4f} |"
                f" {r.lat_max_deg:.4f} | {q.count_tours(session, r.id)} | {len(q.list_releases(session, r.id))} |"
            )
    fate = "gets a region for its UTM zone" if auto else "is rejected"
    print(f"auto-created regions: {'on' if auto else 'off'} (a tour in no region {fate})")
    return 0


def _cmd_regions_add(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.regions import (
        add_region,
    )

    region = add_region(session_factory(_engine(args)), args.name, tuple(args.bbox), args.crs)
    lo_lon, lo_lat, hi_lon, hi_lat = args.bbox
    print(f"region {region.name!r} configured: {region.crs}, lon {lo_lon}..{hi_lon}, lat {lo_lat}..{hi_lat}")
    return 0


def _cmd_regions_auto(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.regions import (
        set_auto_create_regions,
    )

    set_auto_create_regions(session_factory(_engine(args)), args.state == "on")
    print(f"auto-created regions: {args.state}")
    return 0


def _cmd_regions_freshness(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.regions import (
        set_region_freshness,
    )

    sessions = session_factory(_engine(args))
    config = set_region_freshness(sessions, args.name, args.set, reset=args.reset)
    print(f"region {args.name!r}: {json.dumps(config.to_json())}")
    return 0


def _cmd_releases(args: argparse.Namespace) -> int:
    from db import queries as q
    from db.session import session_factory

    with session_factory(_read_engine(args))() as session:
        names = {r.id: r.name for r in q.list_regions(session)}
        region_id = next((i for i, n in names.items() if n == args.region), None)
        if args.region is not None and region_id is None:
            raise ValueError(f"no region {args.region!r} (regions: {', '.join(names.values()) or 'none yet'})")
        models = {m.id: m for m in q.list_model_versions(session)}
        print(
            "| id | region | kind | status | method | model sha256 | parent | features | provisional | created |"
            "\n|---:|---|---|---|---|---|---:|---:|---:|---|"
        )
        for r in q.list_releases(session, region_id):
            n = sum(q.feature_counts(session, r.id).values())
            n_provisional = sum(q.feature_counts(session, r.id, provisional=True).values())
            model = models.get(r.model_version_id) if r.model_version_id is not None else None
            sha = f"{model.sha256[:12]} ({model.name})" if model is not None else ""
            print(
                f"| {r.id} | {names.get(r.region_id, '')} | {r.kind.value} | {r.status.value} | {r.method} | {sha} |"
                f" {r.parent_id or ''} | {n} | {n_provisional} | {r.created_at:%Y-%m-%d %H:%M:%S} |"
            )
    return 0


def _cmd_models(args: argparse.Namespace) -> int:
    from db import queries as q
    from db.session import session_factory
    from pipeline.fusion.registry import PINNED_MODEL_SHA256

    print("| sha256 | name | trusted |\n|---|---|---|")
    for name, sha in PINNED_MODEL_SHA256.items():
        print(f"| {sha} | {name} | pinned in the package |")
    with session_factory(_read_engine(args))() as session:
        for row in q.list_model_versions(session):
            if row.sha256 in PINNED_MODEL_SHA256.values():
                continue
            trusted = f"approved {row.approved_at:%Y-%m-%d %H:%M:%S}" if row.approved_at else "not approved"
            print(f"| {row.sha256} | {row.name} | {trusted} |")
    return 0


def _cmd_models_approve(args: argparse.Namespace) -> int:
    import json as _json

    from db import queries as q
    from db.session import session_factory
    from pipeline.fusion.model_card import load_verified_model

    _, card = load_verified_model(args.path)  # the card must match the file being approved
    with session_factory(_engine(args)).begin() as session:
        q.approve_model_version(session, card.sha256, args.path.stem[:200], _json.loads(card.to_json()))
    print(f"approved {args.path} (sha256 {card.sha256}): `--model {args.path}` may run it")
    return 0


def _cmd_models_reexport(args: argparse.Namespace) -> int:
    from models.reexport import replace_with_reexport
    from pipeline.fusion.neural import shipped_models

    for path in args.paths or list(shipped_models().values()):
        report = replace_with_reexport(path, args.tolerance)
        print(f"{path}: opset {report.opset}, max |dp| {report.parity_max_abs:.1e} against the old file")
    print("pin the new sha256 in pipeline/fusion/registry.py (PINNED_MODEL_SHA256) for shipped models")
    return 0


def _cmd_models_calibrate(args: argparse.Namespace) -> int:
    from bench.calibrate import calibration_scenarios, fit_confidence
    from bench.suite import real_calibration_scenarios, validation_scenarios
    from pipeline.fusion.confidence import classic_confidence_path, confidence_path
    from pipeline.fusion.neural import OnnxFusion, default_model_path
    from pipeline.fusion.registry import classic_calibration_key, classic_method

    command = "gnmap models calibrate" + (f" {args.path}" if args.path else "") + (" --quick" if args.quick else "")
    scenarios = calibration_scenarios(
        validation_scenarios(args.quick) + ([] if args.quick else real_calibration_scenarios())
    )
    if args.method != "gnmap":
        if args.path is not None:
            raise ValueError("a model path goes with --method gnmap only")
        classic = classic_method(args.method, calibrated=False)
        command += f" --method {args.method}"
        model = fit_confidence(classic, classic_calibration_key(args.method), scenarios, command=command)
        out = classic_confidence_path(args.method)
    else:
        path = args.path or default_model_path()
        if path is None:
            raise FileNotFoundError("no model given and none shipped in models/shipped/")
        fusion = OnnxFusion(path, calibrated=False)
        model = fit_confidence(fusion, fusion.calibration_key, scenarios, command=command)
        out = confidence_path(path)
    out.write_text(model.to_json() + "\n")
    fitted = model.fitted_on
    print(f"wrote {out}: ECE on the validation elements {fitted['ece_raw']:.3f} raw -> {fitted['ece_fitted']:.3f}")
    return 0


def _cmd_rejections(args: argparse.Namespace) -> int:
    from db import queries as q
    from db.session import session_factory

    with session_factory(_read_engine(args))() as session:
        rows = q.rejections(session, last=args.last)
    print("| id | when | file | tour | frame | element | reason |\n|---:|---|---|---|---:|---:|---|")
    for r in rows:
        cells = [r.source_file, r.tour_id or "", r.reason]
        file, tour, reason = (c.replace("|", "\\|") for c in cells)
        frame = "" if r.frame_index is None else r.frame_index
        element = "" if r.element_index is None else r.element_index
        print(f"| {r.id} | {r.created_at:%Y-%m-%d %H:%M:%S} | {file} | {tour} | {frame} | {element} | {reason} |")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from service.reading import export_releases

    for region, e in export_releases(_read_engine(args), args.release, args.format, args.out, args.region):
        print(f"wrote {e.count} features of region {region} to {e.path}")
        print(f"wrote {e.provisional_count} provisional features (below the publish threshold) to {e.provisional_path}")
        print(f"wrote {e.changes_count} changes of the world the release detected to {e.changes_path}")
    return 0


def _cmd_diff(args: argparse.Namespace) -> int:
    from service.reading import diff_latest, diff_release_ids

    if (args.release_a is None) != (args.release_b is None):
        raise ValueError("diff takes two release ids, or none (each region's latest release against its parent)")
    if args.release_a is None:
        print(diff_latest(_read_engine(args), args.region))
    else:
        print(diff_release_ids(_read_engine(args), args.release_a, args.release_b, args.region))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gnmap", description="GNMap: fuse vehicle tours into a global HD map")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_simulate, _add_evaluate, _add_bench, _add_demo, _add_train, _add_service, _add_serve, _add_view):
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; its exit status is in docs/service.md ("Exit status"). Errors are one
    line, ``gnmap: error: ...``; ``GNMAP_DEBUG=1`` shows the traceback instead."""
    import os

    from sqlalchemy.exc import SQLAlchemyError

    from pipeline.fusion.model_card import ModelIntegrityError

    args = build_parser().parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
