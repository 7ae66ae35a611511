"""Overlapping ground-truth crossings, and what they cost a vectorizer of connected regions
(``gnmap bench crossing-groups``).

Argoverse 2 labels each leg of an intersection's crosswalk as its own quadrilateral, and the legs
overlap at the corners. Every fusion method here draws crossings as filled regions and traces
the outer contour of each connected region (:mod:`pipeline.vectorize.crossings`), so a group of
overlapping legs comes out as one L- or U-shaped polygon. MapTR's one-to-one Chamfer rule matches
that polygon to one leg at most, and only if it lies close enough to it.

This diagnostic counts those groups per map. It also scores the best that such a vectorizer can
do: the ground truth with each group unioned, against the ground truth, on every tile that the
ground truth touches. Nothing is fused, so it runs in seconds.

With ``--fuse`` it also fuses each map (the quality table's tours and scoring) with the leg split
of :mod:`pipeline.vectorize.crossing_legs` off and on (``VectorizeConfig.crossing_leg_probe_m``),
for ``vote`` and the shipped model.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from bench.quality import MethodRow, Scenario, run_scenario
from pipeline.core.elements import Category, MapElement, VectorMap
from pipeline.core.geometry import ccw_exterior
from pipeline.core.tiles import TileGrid
from pipeline.eval.evaluate import EvaluationResult, evaluate_maps, percent_cell
from pipeline.eval.metric import f1_score
from pipeline.release.stitch import StitchConfig
from pipeline.vectorize.config import CROSSING_LEG_PROBE_M, VectorizeConfig

#: Two crossings overlap when they share more than this area (square metres): more than touching
#: or a rounding sliver.
MIN_OVERLAP_M2 = 0.05


@dataclass(frozen=True, slots=True)
class CrossingGroups:
    """One map's overlapping crossings and the ceiling they set.

    Attributes:
        scenario: the map's name.
        n_crossings: ground-truth crossings.
        n_overlapping: crossings that overlap at least one other.
        n_groups: groups of two or more crossings linked by overlaps.
        ceiling_crossing_ap: crossing Chamfer AP (mean over the thresholds) of the ground truth
            with each group unioned, against the ground truth.
        ceiling_chamfer_map: the same map's Chamfer mAP over the three classes.
    """

    scenario: str
    n_crossings: int
    n_overlapping: int
    n_groups: int
    ceiling_crossing_ap: float
    ceiling_chamfer_map: float


def overlap_groups(polygons: Sequence[shapely.Polygon], min_overlap_m2: float = MIN_OVERLAP_M2) -> list[list[int]]:
    """Indices of ``polygons`` grouped by overlap, transitively; every polygon is in one group
    (alone when it overlaps none). Groups are sorted by their first index."""
    n = len(polygons)
    if n == 0:
        return []
    geoms = np.array(polygons, dtype=object)
    i, j = shapely.STRtree(geoms).query(geoms, predicate="intersects")
    keep = (i < j) & (shapely.area(shapely.intersection(geoms[i], geoms[j])) > min_overlap_m2)
    graph = coo_matrix((np.ones(int(keep.sum())), (i[keep], j[keep])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    groups: dict[int, list[int]] = {}
    for index, label in enumerate(labels):
        groups.setdefault(int(label), []).append(index)
    return sorted(groups.values())


def union_overlapping_crossings(gt: VectorMap) -> VectorMap:
    """``gt`` with each group of overlapping crossings replaced by one polygon, its union."""
    crossings = [e for e in gt.elements if e.category is Category.PED_CROSSING]
    others = [e for e in gt.elements if e.category is not Category.PED_CROSSING]
    polygons = [shapely.Polygon(e.xy_m) for e in crossings]
    merged: list[MapElement] = []
    for group in overlap_groups(polygons):
        union = shapely.union_all([polygons[k] for k in group])
        for part in shapely.get_parts(union):
            merged.append(MapElement(Category.PED_CROSSING, ccw_exterior(shapely.Polygon(part.exterior))))
    return VectorMap(gt.crs, others + merged, gt.name)


def measure(name: str, gt: VectorMap, grid: TileGrid | None = None) -> CrossingGroups:
    """The groups of ``gt``'s crossings and the ceiling they set (:class:`CrossingGroups`)."""
    crossings = [shapely.Polygon(e.xy_m) for e in gt.elements if e.category is Category.PED_CROSSING]
    groups = [g for g in overlap_groups(crossings) if len(g) > 1]
    result = evaluate_maps(union_overlapping_crossings(gt), gt, grid or TileGrid(gt.crs))
    return CrossingGroups(
        scenario=name,
        n_crossings=len(crossings),
        n_overlapping=sum(len(g) for g in groups),
        n_groups=len(groups),
        ceiling_crossing_ap=result.chamfer.AP_mean[Category.PED_CROSSING],
        ceiling_chamfer_map=result.chamfer.mAP,
    )


def crossing_groups_markdown(rows: Sequence[CrossingGroups]) -> str:
    lines = [
        "| map | crossings | overlapping another | groups | ceiling: crossing Chamfer AP | ceiling: Chamfer mAP |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.scenario} | {r.n_crossings} | {r.n_overlapping} | {r.n_groups} | "
            f"{percent_cell(r.ceiling_crossing_ap)} | {percent_cell(r.ceiling_chamfer_map)} |"
        )
    return "\n".join(lines) + "\n"


def write_crossing_groups(
    rows: Sequence[CrossingGroups], out_dir: Path, fused: Sequence[LegSplitRow] = ()
) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / "crossing_groups.json", out_dir / "crossing_groups.md"
    data = {"ground_truth": [asdict(r) for r in rows], "fused": [asdict(r) for r in fused]}
    json_path.write_text(json.dumps(data, indent=2) + "\n")
    text = crossing_groups_markdown(rows)
    if fused:
        text += f"\nFused, published maps, leg split off and on (probe {LEG_PROBE_M:g} m):\n\n"
        text += leg_split_markdown(fused)
    md_path.write_text(text)
    return json_path, md_path


#: The leg split's probe in the ``--fuse`` comparison, metres (``VectorizeConfig.crossing_leg_probe_m``).
LEG_PROBE_M = CROSSING_LEG_PROBE_M


@dataclass(frozen=True, slots=True)
class LegSplitRow:
    """One (map, method, split) row of the ``--fuse`` comparison: the published map's crossings."""

    scenario: str
    method: str
    split: bool
    n_crossings: int
    crossing_chamfer_ap: float
    chamfer_map: float
    crossing_f1: float
    f1: float


def leg_split_rows(scenario: Scenario, methods: Sequence[MethodRow], probe_m: float = LEG_PROBE_M) -> list[LegSplitRow]:
    """Fuse ``scenario`` with every method, with the leg split off and on, and score each."""
    rows = []
    for split in (False, True):
        probe = probe_m if split else 0.0
        result = run_scenario(
            scenario,
            methods,
            with_single=False,
            vectorize_config=VectorizeConfig(crossing_leg_probe_m=probe),
            stitch_config=StitchConfig(crossing_leg_probe_m=probe),  # stitching splits merged legs again
            log=lambda _: None,
        )
        for spec in methods:
            rows.append(_leg_row(scenario.name, spec.row, split, result.results[spec.row]))
    return rows


def _leg_row(scenario: str, method: str, split: bool, r: EvaluationResult) -> LegSplitRow:
    c = Category.PED_CROSSING
    return LegSplitRow(
        scenario,
        method,
        split,
        r.chamfer.n_pred[c],
        r.chamfer.AP_mean[c],
        r.chamfer.mAP,
        f1_score(r.pixel.AP[c], r.pixel.AR[c]),
        r.pixel.F1,
    )


def leg_split_markdown(rows: Sequence[LegSplitRow]) -> str:
    lines = [
        "| map | method | leg split | crossings (tile parts) | crossing Chamfer AP | Chamfer mAP | crossing F1 | F1 |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.scenario} | {r.method} | {'on' if r.split else 'off'} | {r.n_crossings} | "
            f"{percent_cell(r.crossing_chamfer_ap)} | {percent_cell(r.chamfer_map)} | "
            f"{percent_cell(r.crossing_f1)} | {percent_cell(r.f1)} |"
        )
    return "\n".join(lines) + "\n"
