"""``gnmap`` commands: the benchmarks (bench/): each writes docs/results/."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cli.common import (
    set_arg,
)


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register this group's commands."""
    _add_bench(sub)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks")
    bsub = p.add_subparsers(dest="bench", required=True)
    q = bsub.add_parser("quality", help="the paper's quality table on held-out maps")
    q.add_argument("--out", type=Path, default=Path("docs/results"), help="directory for quality.json/.md")
    q.add_argument("--quick", action="store_true", help="smaller maps, fewer methods (a smoke run)")
    q.add_argument("--no-sweep", action="store_true", help="skip the tours/noise robustness sweep")
    q.set_defaults(func=_cmd_bench_quality)
    ia = bsub.add_parser("incremental-alignment", help="refuse's alignment of new tours against the nightly one")
    ia.add_argument("--quick", action="store_true", help="the quick suite's smaller maps")
    ia.add_argument(
        "--out", type=Path, default=Path("docs/results"), help="directory for incremental_alignment.json/.md"
    )
    ia.set_defaults(func=_cmd_bench_incremental_alignment)
    ab = bsub.add_parser("alignment-blocks", help="the alignment by spatial blocks against the joint estimate")
    ab.add_argument("--sizes-km2", type=float, nargs="+", default=[1.0, 4.0], help="city sizes, km^2")
    ab.add_argument("--block-size-m", type=float, default=256.0, help="block edge of the partitioned run, m")
    ab.add_argument("--seed", type=int, default=0, help="seed of the simulated tours")
    ab.set_defaults(func=_cmd_bench_alignment_blocks)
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
    set_arg(fr, "NAME=VALUE", "an age-rule field (JSON value)")
    fr.add_argument("--nights", type=int, default=6, help="nights of new tours on the unchanged city")
    fr.add_argument("--quick", action="store_true", help="one small city (a smoke run)")
    fr.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="SPEC",
        help="a map instead of the procedural cities (karlsruhe-A, av2:FILE, a Lanelet2 .osm; repeatable)",
    )
    fr.add_argument(
        "--family",
        action="append",
        default=[],
        metavar="NAME",
        help="a noise family's held-out setting instead of the default noise (repeatable; one run per family)",
    )
    fr.add_argument(
        "--no-maps", action="store_true", help="detection and false changes only (skip the maps and the stability)"
    )
    fr.add_argument(
        "--after-factor",
        type=float,
        default=2.0,
        help="tours after the change per tour before it (default 2; more where routes pass each place rarely)",
    )
    fr.add_argument(
        "--tours-per-tile", type=float, default=15.0, help="tours per tile before the change, a mean (default 15)"
    )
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
    m.add_argument("--out", type=Path, default=Path("docs/results"), help="directory for model_speed.json/.md")
    m.add_argument("--batch-size", type=int, default=4, help="tiles per model call")
    m.add_argument("--tours", type=int, default=5, help="tours per tile")
    m.add_argument("--ops", action="store_true", help="also profile kernel time per operator (batch 8 x 12 tours)")
    m.add_argument(
        "--baseline", type=Path, default=None, help="another ONNX file of the network to time in the same rounds"
    )
    m.add_argument("--rounds", type=int, default=5, help="interleaved rounds; the median is reported")
    m.set_defaults(func=_cmd_bench_model_speed)
    ll = bsub.add_parser(
        "length-loss", help="where noise-free tours lose ground-truth length: per class and stage, and why"
    )
    ll.add_argument(
        "--map",
        action="append",
        default=None,
        metavar="SPEC",
        help="this map instead of the held-out ones ('procedural', 'karlsruhe-A', a .osm file, av2:FILE; repeatable)",
    )
    ll.add_argument("--method", default="gnmap", help="the method spec (default: the shipped model)")
    ll.add_argument("--tours", type=int, default=None, help="tours per map (default: about 5 per tile)")
    ll.add_argument(
        "--route-length-m", type=float, nargs=2, default=None, metavar=("MIN", "MAX"), help="the tours' length range"
    )
    ll.add_argument(
        "--out", type=Path, default=Path("docs/results/length_loss"), help="directory for length_loss.json/.md/PNGs"
    )
    ll.set_defaults(func=_cmd_bench_length_loss)
    ov = bsub.add_parser(
        "overhead", help="a flow command's cost before its work: the background server against one per command"
    )
    ov.add_argument("--tours", type=int, default=12, help="tours to ingest (default 12)")
    ov.add_argument("--repeats", type=int, default=3, help="runs of the no-work command; the median is reported")
    ov.add_argument("--out", type=Path, default=Path("docs/results"), help="directory for command_overhead.json/.md")
    ov.set_defaults(func=_cmd_bench_overhead)
    vw = bsub.add_parser(
        "view", help="the review page at city scale: first view, features drawn, tiles fetched (headless Chromium)"
    )
    vw.add_argument("--sizes-km2", type=float, nargs="+", default=[1.0, 16.0], help="procedural city sizes")
    vw.add_argument(
        "--out", type=Path, default=Path("docs/results"), help="directory for view_scale.json/.md and view_city.png"
    )
    vw.set_defaults(func=_cmd_bench_view)
    pf = bsub.add_parser("perf", help="ingest, rebuild, stages, memory, incremental cost, Dask speed-up")
    pf.add_argument("--sizes-km2", type=float, nargs="+", default=[1.0, 4.0, 16.0], help="procedural city sizes")
    pf.add_argument(
        "--backends",
        nargs="+",
        default=["sqlite", "postgresql"],
        choices=["sqlite", "postgresql"],
        help="the databases to run on",
    )
    pf.add_argument("--dask-size-km2", type=float, default=1.0, help="city for the 1 vs 2 Dask workers run")
    pf.add_argument("--no-dask", action="store_true", help="skip the Dask comparison")
    pf.add_argument("--seed", type=int, default=21, help="seed of the cities and tours")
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
        from bench.quality import MethodRow
        from pipeline.fusion.neural import OnnxFusion, default_model_path
        from pipeline.fusion.registry import classic_method

        methods = [MethodRow("vote", classic_method("vote"))]
        if (model := default_model_path()) is not None:
            methods.append(MethodRow("gnmap w/ pretraining", OnnxFusion(model)))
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
    scenarios = freshness_scenarios(args.quick, args.map, args.family, args.after_factor, args.tours_per_tile)
    results = run_freshness(scenarios, method, config, false_nights=args.nights, with_maps=not args.no_maps)
    command = " ".join(
        [
            "gnmap bench freshness",
            *(["--quick"] if args.quick else []),
            *(f"--map {m}" for m in args.map),
            *(f"--family {f}" for f in args.family),
            *(["--no-maps"] if args.no_maps else []),
            *([f"--after-factor {args.after_factor:g}"] if args.after_factor != 2.0 else []),
            *([f"--tours-per-tile {args.tours_per_tile:g}"] if args.tours_per_tile != 15.0 else []),
            *(f"--set {x}" for x in args.set),
        ]
    )
    json_path, md_path = write_freshness(results, config, args.out, command)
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


def _cmd_bench_length_loss(args: argparse.Namespace) -> int:
    from bench.length_loss import run_length_loss, write_length_loss
    from bench.suite import scenarios
    from pipeline.sim.maps.loading import load_road_map

    if args.map:
        maps = [(spec, load_road_map(spec)) for spec in args.map]
    else:  # the quality table's held-out maps
        maps = [(s.name, s.road_map) for s in scenarios()]
    reports = []
    for i, (name, road_map) in enumerate(maps):
        picture = args.out / f"length_loss_{i}.png"
        reports.append(
            run_length_loss(
                name,
                road_map,
                method_spec=args.method,
                n_tours=args.tours,
                route_length_m=tuple(args.route_length_m) if args.route_length_m else None,
                picture=picture,
            )
        )
        print(f"{name}: done ({picture})")
    write_length_loss(reports, args.out)
    print((args.out / "length_loss.md").read_text())
    return 0


def _cmd_bench_overhead(args: argparse.Namespace) -> int:
    from bench.command_overhead import run_overhead, write_overhead

    report = run_overhead(tours=args.tours, repeats=args.repeats)
    write_overhead(report, args.out)
    print(report.markdown())
    return 0


def _cmd_bench_view(args: argparse.Namespace) -> int:
    from bench.view_scale import markdown, run

    print(markdown(run(args.sizes_km2, args.out)))
    return 0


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


def _cmd_bench_incremental_alignment(args: argparse.Namespace) -> int:
    from bench.incremental_alignment import markdown, run, write_report
    from bench.suite import scenarios

    results = [run(s) for s in scenarios(args.quick)]
    write_report(results, args.out)
    print(markdown(results))
    return 0


def _cmd_bench_alignment_blocks(args: argparse.Namespace) -> int:
    from bench.alignment_blocks import run_comparison

    run_comparison(args.sizes_km2, args.block_size_m, args.seed)
    return 0
