"""The quality benchmark: the paper's table for every fusion method on held-out maps.

Rows are methods (``single``, ``vote``, ``gmm``, the neural model with and without
pretraining, with and without tour alignment); columns AP/AR per category, mAP, mAR, F1 and
MapTR's Chamfer mAP. Every scenario is seeded: rerunning the command reproduces the table.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import shapely

from bench.bootstrap import F1Difference, paired_f1_difference
from bench.coverage import CoverageRow, by_coverage, coverage_markdown, percent
from pipeline.align.correction import apply_corrections
from pipeline.align.estimator import align_tours
from pipeline.change.config import FreshnessConfig
from pipeline.core.elements import Category, VectorMap
from pipeline.core.projection import Projector, project_to_world
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.tours import WorldTour
from pipeline.eval.evaluate import EvaluationResult, evaluate_maps, evaluate_pooled, format_report_table
from pipeline.eval.metric import nan_to_none
from pipeline.fusion.base import FusionMethod
from pipeline.fusion.driver import fuse_tiles
from pipeline.ingest.gnmap_tour import parse_tour, tour_to_json
from pipeline.raster.observations import tours_by_tile
from pipeline.release.builder import build_full_release, tile_inputs
from pipeline.release.stitch import StitchConfig
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.road_map import RoadMap
from pipeline.sim.routes import routes_covering
from pipeline.sim.simulate import simulate_tours
from pipeline.vectorize.config import VectorizeConfig


@dataclass(frozen=True, slots=True)
class MethodRow:
    """One row of the table: a fusion method, applied to aligned or raw tours."""

    row: str
    method: FusionMethod
    aligned: bool = False


@dataclass(frozen=True, slots=True)
class Scenario:
    """A held-out map with simulated tours.

    Attributes:
        name: label (e.g. ``"karlsruhe-A"``).
        road_map: ground truth (never seen in training).
        tours_per_tile: target mean number of tours per tile.
        seed: simulator seed.
        simulator: simulator settings (``noise_scale`` etc.).
    """

    name: str
    road_map: RoadMap
    tours_per_tile: float = 5.0
    seed: int = 2026
    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)


#: Row pairs (a, b) whose F1 difference the report tests with a paired bootstrap over tiles.
COMPARISONS: tuple[tuple[str, str], ...] = (
    ("gnmap w/ pretraining", "gnmap w/o pretraining"),
    ("gnmap w/ pretraining", "vote"),
    ("gnmap w/ pretraining", "gmm"),
    ("gnmap w/ pretraining + alignment", "gnmap w/ pretraining"),
    ("gnmap lean", "gnmap w/ pretraining"),
    ("gnmap lean + alignment", "gnmap w/ pretraining + alignment"),
)


@dataclass(slots=True)
class ScenarioResult:
    name: str
    results: dict[str, EvaluationResult]
    n_tours: int
    n_tiles: int
    mean_tours_per_tile: float
    seconds: dict[str, float]
    #: tours touching each tile (the coverage buckets of :mod:`bench.coverage`)
    coverage: dict[TileKey, int] = field(default_factory=dict)
    _differences: dict[tuple[str, str], F1Difference] = field(default_factory=dict, init=False, repr=False)

    def comparisons(self, pairs: Sequence[tuple[str, str]] = COMPARISONS) -> list[tuple[str, str, F1Difference]]:
        """:func:`paired_f1_difference` of each pair whose two rows are both in the results
        (each pair bootstrapped once; the JSON and the Markdown report share the result)."""
        out = []
        for a, b in pairs:
            if a in self.results and b in self.results:
                if (a, b) not in self._differences:
                    self._differences[(a, b)] = paired_f1_difference(self.results[a], self.results[b])
                out.append((a, b, self._differences[(a, b)]))
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.name,
            "n_tours": self.n_tours,
            "n_tiles": self.n_tiles,
            "mean_tours_per_tile": round(self.mean_tours_per_tile, 2),
            "seconds": {k: round(v, 2) for k, v in self.seconds.items()},
            "methods": {row: r.as_dict() for row, r in self.results.items()},
            "comparisons": [{"a": a, "b": b, **d.as_dict()} for a, b, d in self.comparisons()],
            "by_coverage": [
                {
                    "method": r.method,
                    "tours_per_tile": r.label,
                    "n_tiles": r.n_tiles,
                    "AP": {c.value: nan_to_none(v) for c, v in r.AP.items()},
                    "AR": {c.value: nan_to_none(v) for c, v in r.AR.items()},
                }
                for r in self.coverage_rows()
            ],
        }

    def coverage_rows(self) -> list[CoverageRow]:
        """:func:`bench.coverage.by_coverage` of every row (empty without coverage)."""
        if not self.coverage:
            return []
        return [row for name, r in self.results.items() for row in by_coverage(name, r, self.coverage)]


def comparisons_markdown(result: ScenarioResult) -> str:
    """The bootstrap lines under a scenario's table ('' when no pair is present)."""
    lines = [
        f"- {a} vs {b}: {100 * d.diff:+.1f} F1, {100 * d.confidence:.0f} % interval "
        f"[{100 * d.low:+.1f}, {100 * d.high:+.1f}] (paired bootstrap over {d.n_blocks} blocks of 2 x 2 tiles)"
        + ("" if d.excludes_zero else " (includes 0: not distinguishable on these tiles)")
        for a, b, d in result.comparisons()
    ]
    return "\n".join(lines) + "\n" if lines else ""


def footprint_union(tours: Iterable[WorldTour]) -> shapely.Geometry:
    """The area sensed by any of the tours (CRS metres): the scope a map is scored in."""
    polys = [shapely.Polygon(p) for t in tours for p in t.footprints_xy_m if len(p) >= 3]
    return shapely.union_all(polys) if polys else shapely.Polygon()


def simulate_world_tours(scenario: Scenario, n_tours: int | None = None) -> tuple[list[WorldTour], Projector]:
    """Simulate the scenario's tours, pass them through the public record format, project them.

    Without ``n_tours``, the tour count is adjusted until the *measured* mean number of tours per
    observed tile is within -10 %/+15 % of ``scenario.tours_per_tile`` (random walks cover a lane
    graph unevenly, so the a-priori estimate of :func:`routes_covering` is only the start).
    """
    projector = Projector(scenario.road_map.crs)
    grid = TileGrid(scenario.road_map.crs)
    n = (
        n_tours
        if n_tours is not None
        else routes_covering(scenario.road_map, scenario.tours_per_tile, scenario.simulator)
    )
    for _ in range(8):
        tours = simulate_tours(scenario.road_map, scenario.simulator, n, scenario.seed)
        records = [parse_tour(tour_to_json(t), file=f"<{scenario.name}>") for t in tours]
        world = [project_to_world(t, projector) for t in records]
        if n_tours is not None:
            break
        index = tours_by_tile(world, grid)
        mean = sum(len(v) for v in index.values()) / max(1, len(index))
        if 0.9 * scenario.tours_per_tile <= mean <= 1.15 * scenario.tours_per_tile:
            break
        # tour i depends only on (seed, i): growing or shrinking n keeps the first tours
        n = max(1, round(n * scenario.tours_per_tile / max(mean, 0.5)))
    return world, projector


def run_scenario(
    scenario: Scenario,
    methods: Sequence[MethodRow],
    *,
    with_single: bool = True,
    n_tours: int | None = None,
    vectorize_config: VectorizeConfig | None = None,
    stitch_config: StitchConfig | None = None,
    freshness: FreshnessConfig | None = None,
    log: Callable[[str], None] = print,
) -> ScenarioResult:
    """Simulate, (align,) build each method's release as the service publishes it
    (:func:`pipeline.release.builder.build_full_release`: the region's default age rule unless
    ``freshness``), and score its map (not its provisional layer) against the scenario's ground truth."""
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    world, _ = simulate_world_tours(scenario, n_tours)
    seconds["simulate"] = time.perf_counter() - t0
    grid = TileGrid(scenario.road_map.crs)
    index = tours_by_tile(world, grid)
    mean_tpt = sum(len(v) for v in index.values()) / max(1, len(index))
    log(f"[{scenario.name}] {len(world)} tours, {len(index)} tiles, {mean_tpt:.1f} tours/tile")
    results: dict[str, EvaluationResult] = {}
    gt = scenario.road_map.elements
    scope = footprint_union(world)
    groups: dict[bool, list[MethodRow]] = {False: [], True: []}
    for spec in methods:
        groups[spec.aligned].append(spec)
    maps: dict[str, VectorMap] = {}
    for aligned, specs in groups.items():
        if not specs and not (with_single and not aligned):
            continue
        tours = world
        if aligned:
            t0 = time.perf_counter()
            tours = apply_corrections(world, align_tours(world))
            seconds["align"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        inputs = tile_inputs(tours, grid)
        for spec in specs:
            release = build_full_release(
                inputs,
                grid,
                spec.method,
                freshness=freshness or FreshnessConfig(),
                vectorize_config=vectorize_config,
                stitch_config=stitch_config,
            )
            maps[spec.row] = release.map(spec.row)
        seconds["fuse" + ("_aligned" if aligned else "")] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if with_single and not aligned:
            single = fuse_tiles(tours, grid, {}, with_single=True, vectorize_config=vectorize_config).single
            by_id = {t.tour_id: t for t in tours}
            pairs = [(m, footprint_union([by_id[tid]])) for tid, m in single.items()]
            results["single"] = evaluate_pooled(pairs, gt, grid)
        seconds["evaluate"] = seconds.get("evaluate", 0.0) + time.perf_counter() - t0
    # Every map is scored on the same tiles (those any of them or the ground truth touches), so
    # that rows compare recall over the same ground truth and pair up tile by tile.
    t0 = time.perf_counter()
    elements = [e for m in [gt, *maps.values()] for e in m.elements]
    common = grid.keys_covering(elements, margin_m=grid.resolution_m)
    for spec in methods:
        results[spec.row] = evaluate_maps(maps[spec.row], gt, grid, scope=scope, tiles=common)
    seconds["evaluate"] = seconds.get("evaluate", 0.0) + time.perf_counter() - t0
    order = (["single"] if "single" in results else []) + [s.row for s in methods]
    coverage = {key: len(tours) for key, tours in index.items()}
    return ScenarioResult(
        scenario.name, {r: results[r] for r in order}, len(world), len(index), mean_tpt, seconds, coverage
    )


def write_results(results: Sequence[ScenarioResult], out_dir: Path) -> tuple[Path, Path]:
    """``quality.json``, ``quality.md``, ``coverage.md`` and ``reliability.png`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / "quality.json"
    md_path = out_dir / "quality.md"
    json_path.write_text(json.dumps([r.as_dict() for r in results], indent=2) + "\n")
    md_path.write_text(markdown_report(results))
    (out_dir / "coverage.md").write_text(coverage_report(results))
    plot_reliability(results, out_dir / "reliability.png")
    return json_path, md_path


#: Rows drawn in the reliability plot (when present).
RELIABILITY_ROWS: tuple[str, ...] = ("vote", "gnmap w/ pretraining", "gnmap w/ pretraining + alignment")


def plot_reliability(results: Sequence[ScenarioResult], path: Path) -> None:
    """One reliability diagram per scenario: fraction real against mean confidence per bin, for
    :data:`RELIABILITY_ROWS`; the diagonal is perfect calibration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, max(1, len(results)), figsize=(4.2 * max(1, len(results)), 4.4), squeeze=False)
    for ax, r in zip(axes[0], results, strict=False):
        ax.plot([0, 1], [0, 1], color="0.7", lw=1, ls="--")
        for row in RELIABILITY_ROWS:
            if row not in r.results:
                continue
            rep = r.results[row].chamfer
            bins = [b for b in rep.reliability if b.n]
            ax.plot(
                [b.mean_score for b in bins],
                [b.fraction_real for b in bins],
                marker="o",
                label=f"{row} (ECE {rep.ece:.3f})",
            )
        ax.set(title=r.name, xlim=(0, 1), ylim=(0, 1), xlabel="confidence (bin mean)", ylabel="fraction real")
        ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def coverage_report(results: Sequence[ScenarioResult]) -> str:
    """Per scenario, the pixel metric per class by tours per tile (:mod:`bench.coverage`)."""
    return "\n".join(f"### {r.name}\n\n" + coverage_markdown(r.coverage_rows()) for r in results if r.coverage)


def markdown_report(results: Sequence[ScenarioResult]) -> str:
    parts = []
    for r in results:
        parts.append(
            f"### {r.name}: {r.n_tours} tours, {r.n_tiles} tiles, {r.mean_tours_per_tile:.1f} tours per tile\n\n"
            + format_report_table(r.results)
            + "\n"
            + comparisons_markdown(r)
            + pooled_crossings_markdown(r)
            + calibration_markdown(r)
        )
    return "\n".join(parts)


def pooled_crossings_markdown(result: ScenarioResult) -> str:
    """One line: each row's crossing AP / AR with the pixels pooled over the tiles
    (:meth:`~pipeline.eval.evaluate.EvaluationResult.pixel_totals`), beside the table's tile means,
    which a crossing's end reaching into a tile with a pixel or two can move by several points."""
    cells = []
    for row, r in result.results.items():
        totals = r.pixel_totals(Category.PED_CROSSING)
        if totals.n_pred or totals.n_gt:
            cells.append(f"{row} {percent(totals.precision)} / {percent(totals.recall)}")
    return ("\nCrossings, pixels pooled over the tiles, AP / AR: " + "; ".join(cells) + "\n") if cells else ""


def calibration_markdown(result: ScenarioResult) -> str:
    """One line: each row's expected calibration error of the confidence of its map's elements, an
    element being real when the Chamfer AP matches it within 1.0 m, with the floor a perfectly
    calibrated map of as many elements would show by chance (:mod:`pipeline.eval.calibration`)."""
    cells = [
        f"{row} {r.chamfer.ece:.3f} (floor {r.chamfer.ece_floor:.3f})"
        for row, r in result.results.items()
        if not math.isnan(r.chamfer.ece)
    ]
    return (
        (
            "\nCalibration error (ECE) of the map's confidence, real = Chamfer match within 1.0 m: "
            + "; ".join(cells)
            + "\n"
        )
        if cells
        else ""
    )
