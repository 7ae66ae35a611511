"""Map-level evaluation: a predicted :class:`VectorMap` against ground truth, tile by tile.

Both metrics are computed on the tiles of a :class:`TileGrid` (the tile proper, no halo), in the
region's metric CRS (metres):

* the GNMap pixel metric (:mod:`pipeline.eval.metric`): each tile rasterised with 1-pixel lines,
  crossings by outline, at ``grid.resolution_m`` (0.2 m/px in the paper); an optional scope is a
  per-tile pixel mask (a pixel is in scope when its centre is in the scope or on its boundary);
* MapTR's Chamfer AP (:mod:`pipeline.eval.chamfer`): each tile is one sample; elements are clipped to
  the tile box intersected with the scope; line parts shorter than ``min_part_length_m`` and
  crossing parts smaller than ``min_part_area_m2`` are dropped; a clipped crossing is evaluated
  by the exterior ring of each remaining polygon part. Elements entirely inside the region are
  used unchanged.

Tiles: the ``tiles`` given, else every tile that a ground-truth or predicted element touches
(:meth:`TileGrid.keys_covering`, one pixel of margin); with a scope, only tiles whose interior meets
the scope are kept in either case.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry.base import BaseGeometry

from pipeline.core.elements import CATEGORIES, Category, MapElement, VectorMap, element_geometry
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.eval.chamfer import CHAMFER_THRESHOLDS_M, ChamferAP, ChamferReport
from pipeline.eval.metric import DEFAULT_TOLERANCE_M, MetricReport, PixelMetric, TileScore, tile_scores
from pipeline.raster.draw import rasterize_tile

#: Shortest clipped line part kept for the Chamfer AP, metres.
MIN_PART_LENGTH_M = 1.0
#: Smallest clipped crossing part kept for the Chamfer AP, square metres.
MIN_PART_AREA_M2 = 1.0

GeometryArray = npt.NDArray[np.object_]
#: Shapely types that hold several parts.
_MULTI_TYPE_IDS = (
    shapely.GeometryType.MULTIPOINT,
    shapely.GeometryType.MULTILINESTRING,
    shapely.GeometryType.MULTIPOLYGON,
    shapely.GeometryType.GEOMETRYCOLLECTION,
)


@dataclass(frozen=True, slots=True)
class EvaluationResult:
    """Both metrics of one predicted map.

    Attributes:
        pixel: the GNMap pixel metric.
        chamfer: MapTR's Chamfer AP, one sample per tile.
        tiles: the tiles evaluated, sorted.
        tile_scores: the pixel metric's per-tile scores in evaluation order; for
            :func:`evaluate_maps` one per entry of ``tiles``, for :func:`evaluate_pooled` one per
            (map, tile) pair.
        score_tiles: the tile of each entry of ``tile_scores`` (for :func:`evaluate_pooled` a
            tile appears once per map that was scored on it).
    """

    pixel: MetricReport
    chamfer: ChamferReport
    tiles: tuple[TileKey, ...]
    tile_scores: tuple[Mapping[Category, TileScore], ...] = ()
    score_tiles: tuple[TileKey, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: ``AP``, ``AR`` (per category), ``mAP``, ``mAR``, ``F1``, ``n_tiles``, ``chamfer``."""
        return {**self.pixel.as_dict(), "chamfer": self.chamfer.as_dict()}

    def pixel_totals(self, category: Category) -> TileScore:
        """One category's pixel counts summed over the tiles, whose precision and recall weigh
        each pixel the same. The paper's AP and AR weigh each tile the same: a tile that the end
        of a crossing reaches with two pixels, none of them matched (its ground truth ends in the
        neighbouring tile, within the tolerance), counts as much as one the crossing fills."""
        scores = [s[category] for s in self.tile_scores if category in s]
        return TileScore(sum(s.tp for s in scores), sum(s.n_pred for s in scores), sum(s.n_gt for s in scores))


def element_geometries(elements: Sequence[MapElement]) -> GeometryArray:
    """Shapely geometry per element (CRS metres): LineString, or a valid (Multi)Polygon for crossings."""
    geoms = np.empty(len(elements), dtype=object)
    for i, e in enumerate(elements):
        geoms[i] = element_geometry(e)
    if len(geoms):
        invalid = ~shapely.is_valid(geoms)
        geoms[invalid] = shapely.make_valid(geoms[invalid])
    return geoms


def _flat_parts(geoms: GeometryArray) -> tuple[GeometryArray, npt.NDArray[np.intp]]:
    """Single-part geometries of ``geoms`` (multi-parts and collections unnested) and their source index."""
    parts, index = shapely.get_parts(geoms, return_index=True)
    for _ in range(4):  # collections may hold multi-parts
        multi = np.isin(shapely.get_type_id(parts), _MULTI_TYPE_IDS)
        if not multi.any():
            break
        sub, sub_index = shapely.get_parts(parts[multi], return_index=True)
        parts = np.concatenate([parts[~multi], sub])
        index = np.concatenate([index[~multi], index[multi][sub_index]])
    order = np.argsort(index, kind="stable")
    return parts[order], index[order]


def _part_elements(
    elements: Sequence[MapElement], parts: GeometryArray, index: npt.NDArray[np.intp]
) -> list[MapElement]:
    """MapElements (CRS metres) from single-part geometries, inheriting category, score and support."""
    out: list[MapElement] = []
    for part, i in zip(parts, index, strict=True):
        src = elements[int(i)]
        if src.category.is_polygon:
            ring = shapely.get_coordinates(shapely.get_exterior_ring(part))
            out.append(src.transformed(ring[:-1]))
        else:
            out.append(src.transformed(shapely.get_coordinates(part)))
    return out


def clip_elements(
    elements: Sequence[MapElement],
    geoms: GeometryArray,
    region: BaseGeometry,
    min_part_length_m: float = MIN_PART_LENGTH_M,
    min_part_area_m2: float = MIN_PART_AREA_M2,
) -> list[MapElement]:
    """Parts of ``elements`` (with their ``geoms``) inside ``region`` (CRS metres), for the Chamfer AP.

    Elements covered by the region keep their vertices; the others are intersected with it. Kept
    are line parts (contiguous pieces merged) of at least ``min_part_length_m`` and crossing parts
    (polygons, returned by their exterior ring without the repeated vertex) of at least
    ``min_part_area_m2``; invalid crossings were made valid by :func:`element_geometries` (a
    bow-tie becomes two parts). Parts inherit category and score; output follows input order.
    """
    if not elements:
        return []
    is_poly = np.array([e.category.is_polygon for e in elements])
    inside = shapely.covered_by(geoms, region)
    clipped = geoms.copy()
    if (~inside).any():
        clipped[~inside] = shapely.intersection(geoms[~inside], region)
        multiline = shapely.get_type_id(clipped) == shapely.GeometryType.MULTILINESTRING
        clipped[multiline] = shapely.line_merge(clipped[multiline])
    parts, index = _flat_parts(clipped)
    type_id = shapely.get_type_id(parts)
    src_poly = is_poly[index]
    keep = np.where(
        src_poly,
        (type_id == shapely.GeometryType.POLYGON) & (shapely.area(parts) >= min_part_area_m2),
        (type_id == shapely.GeometryType.LINESTRING) & (shapely.length(parts) >= min_part_length_m),
    )
    return _part_elements(elements, parts[keep], index[keep])


def _tiles_to_evaluate(
    pred: VectorMap, gt: VectorMap, grid: TileGrid, scope: BaseGeometry | None, tiles: Iterable[TileKey] | None
) -> list[TileKey]:
    if tiles is None:
        # one pixel of margin, as the rasterisation below: a line just outside still lights a pixel
        keys = grid.keys_covering([*gt.elements, *pred.elements], margin_m=grid.resolution_m)
    else:
        keys = set(tiles)
        wrong = sorted({k.crs for k in keys} - {grid.crs})
        if wrong:
            raise ValueError(f"tiles in CRS {wrong} do not belong to the grid's CRS {grid.crs}")
    ordered = sorted(keys)
    if scope is None or not ordered:
        return ordered
    boxes = shapely.box(*np.array([grid.bounds_xy_m(k) for k in ordered]).T)
    meets = shapely.intersects(scope, boxes) & ~shapely.touches(scope, boxes)
    return [k for k, m in zip(ordered, meets, strict=True) if m]


def _scope_mask(region: BaseGeometry, grid: TileGrid, key: TileKey) -> npt.NDArray[np.bool_]:
    """(H, W) tile pixels (no halo) whose centre is in ``region`` or on its boundary."""
    x0, _, _, y1 = grid.bounds_xy_m(key)
    centres = (np.arange(grid.tile_size_px) + 0.5) * grid.resolution_m
    xx, yy = np.meshgrid(x0 + centres, y1 - centres)
    shapely.prepare(region)
    return shapely.intersects_xy(region, xx.ravel(), yy.ravel()).reshape(xx.shape)


def _candidates(tree: shapely.STRtree, box: BaseGeometry) -> npt.NDArray[np.intp]:
    return np.sort(tree.query(box, predicate="intersects"))


def evaluate_maps(
    pred: VectorMap,
    gt: VectorMap,
    grid: TileGrid,
    scope: BaseGeometry | None = None,
    tiles: Iterable[TileKey] | None = None,
    *,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    chamfer_thresholds_m: Sequence[float] = CHAMFER_THRESHOLDS_M,
    min_part_length_m: float = MIN_PART_LENGTH_M,
    min_part_area_m2: float = MIN_PART_AREA_M2,
) -> EvaluationResult:
    """Evaluate ``pred`` against ``gt`` on the grid's tiles (see the module docstring).

    Args:
        pred: predicted map (scores rank the Chamfer AP; the pixel metric ignores them).
        gt: ground-truth map, same CRS.
        grid: the tiles and raster resolution; same CRS.
        scope: optional (Multi)Polygon in the CRS, metres; only what lies in it is evaluated.
        tiles: tiles to evaluate instead of those touched by elements.
        tolerance_m: pixel-metric matching distance, metres.
        chamfer_thresholds_m: Chamfer AP thresholds, metres.
        min_part_length_m: shortest clipped line part kept for the Chamfer AP, metres.
        min_part_area_m2: smallest clipped crossing part kept for the Chamfer AP, square metres.

    Raises ``ValueError`` when the CRSs differ or the scope is not areal.
    """
    if not (pred.crs == gt.crs == grid.crs):
        raise ValueError(f"CRS mismatch: pred {pred.crs!r}, gt {gt.crs!r}, grid {grid.crs!r}")
    if scope is not None:
        if not scope.is_valid:
            scope = shapely.make_valid(scope)
        if shapely.area(scope) <= 0.0:
            raise ValueError("scope must be a polygonal geometry with positive area")
        shapely.prepare(scope)
    pixel = PixelMetric()
    chamfer = ChamferAP(chamfer_thresholds_m)
    keys = _accumulate(pred, gt, grid, scope, tiles, pixel, chamfer, tolerance_m, min_part_length_m, min_part_area_m2)
    return EvaluationResult(pixel.report(), chamfer.report(), tuple(keys), tuple(pixel.tile_scores), tuple(keys))


def labelled_elements(
    pred: VectorMap,
    gt: VectorMap,
    grid: TileGrid,
    scope: BaseGeometry | None = None,
    tiles: Iterable[TileKey] | None = None,
    *,
    threshold_m: float = 1.0,
) -> tuple[list[MapElement], npt.NDArray[np.bool_]]:
    """The predicted elements as the Chamfer AP of :func:`evaluate_maps` scores them (clipped per
    tile) and whether each is *real*: matched by MapTR's rule within ``threshold_m`` (one of the
    Chamfer thresholds). The data a confidence model is fitted on (:mod:`pipeline.fusion.confidence`)."""
    scope = _checked_scope(scope) if scope is not None else None
    chamfer = ChamferAP(keep_predictions=True)
    _accumulate(pred, gt, grid, scope, tiles, None, chamfer, DEFAULT_TOLERANCE_M, MIN_PART_LENGTH_M, MIN_PART_AREA_M2)
    return chamfer.labelled_predictions(threshold_m)


def evaluate_pooled(
    predictions: Sequence[tuple[VectorMap, BaseGeometry | None]],
    gt: VectorMap,
    grid: TileGrid,
    *,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    chamfer_thresholds_m: Sequence[float] = CHAMFER_THRESHOLDS_M,
    min_part_length_m: float = MIN_PART_LENGTH_M,
    min_part_area_m2: float = MIN_PART_AREA_M2,
) -> EvaluationResult:
    """Several predicted maps, each with its own scope, pooled into one report.

    The 'single' baseline: every tour's own map is scored on the area that tour sensed, and the
    tile means run over all (tour, tile) pairs, as the paper averages over vehicle tiles.
    """
    pixel = PixelMetric()
    chamfer = ChamferAP(chamfer_thresholds_m)
    keys: list[TileKey] = []
    for pred, scope in predictions:
        if not (pred.crs == gt.crs == grid.crs):
            raise ValueError(f"CRS mismatch: pred {pred.crs!r}, gt {gt.crs!r}, grid {grid.crs!r}")
        if scope is not None:
            scope = _checked_scope(scope)
            if scope.is_empty:
                continue
        keys.extend(
            _accumulate(pred, gt, grid, scope, None, pixel, chamfer, tolerance_m, min_part_length_m, min_part_area_m2)
        )
    return EvaluationResult(
        pixel.report(), chamfer.report(), tuple(sorted(set(keys))), tuple(pixel.tile_scores), tuple(keys)
    )


def _checked_scope(scope: BaseGeometry) -> BaseGeometry:
    if not scope.is_valid:
        scope = shapely.make_valid(scope)
    if shapely.area(scope) <= 0.0 and not scope.is_empty:
        raise ValueError("scope must be a polygonal geometry with positive area")
    shapely.prepare(scope)
    return scope


def _accumulate(
    pred: VectorMap,
    gt: VectorMap,
    grid: TileGrid,
    scope: BaseGeometry | None,
    tiles: Iterable[TileKey] | None,
    pixel: PixelMetric | None,
    chamfer: ChamferAP,
    tolerance_m: float,
    min_part_length_m: float,
    min_part_area_m2: float,
) -> list[TileKey]:
    """Add every evaluated tile of ``pred`` to the accumulators (``pixel`` None: the Chamfer AP
    only, without rasterising the tiles); returns the tiles."""
    keys = _tiles_to_evaluate(pred, gt, grid, scope, tiles)

    pred_geoms = element_geometries(pred.elements)
    gt_geoms = element_geometries(gt.elements)
    pred_tree = shapely.STRtree(pred_geoms)
    gt_tree = shapely.STRtree(gt_geoms)
    res = grid.resolution_m
    for key in keys:
        xmin, ymin, xmax, ymax = grid.bounds_xy_m(key)
        box = shapely.box(xmin, ymin, xmax, ymax)
        # One pixel of margin: a line just outside the box may still light a border pixel.
        raster_box = shapely.box(xmin - res, ymin - res, xmax + res, ymax + res)
        region: BaseGeometry = box
        clipped = scope is not None and not scope.covers(box)
        if clipped:
            region = shapely.intersection(box, scope)
        pi = _candidates(pred_tree, raster_box)
        gi = _candidates(gt_tree, raster_box)
        pred_elems = [pred.elements[i] for i in pi]
        gt_elems = [gt.elements[i] for i in gi]
        if pixel is not None:
            mask = _scope_mask(region, grid, key) if clipped else None
            pred_r = rasterize_tile(pred_elems, grid, key, line_width_px=1, filled_crossings=False, with_halo=False)
            gt_r = rasterize_tile(gt_elems, grid, key, line_width_px=1, filled_crossings=False, with_halo=False)
            pixel.add(tile_scores(pred_r, gt_r, res, tolerance_m, mask))
        chamfer.add(
            clip_elements(pred_elems, pred_geoms[pi], region, min_part_length_m, min_part_area_m2),
            clip_elements(gt_elems, gt_geoms[gi], region, min_part_length_m, min_part_area_m2),
        )
    return list(keys)


def percent_cell(value: float) -> str:
    """A fraction as a table cell: percent to one decimal, ``n/a`` where undefined."""
    return "n/a" if math.isnan(value) else f"{100.0 * value:.1f}"


def format_report_table(results: Mapping[str, EvaluationResult]) -> str:
    """Markdown table, one row per method: AP, AR per category, mAP, mAR, F1, Chamfer mAP, in %.

    Undefined values (``NaN``) print as ``n/a``; ``|`` in method names is escaped.
    """
    cats: tuple[Category, ...] = CATEGORIES
    header = (
        ["Method"]
        + [f"AP {c.value}" for c in cats]
        + [f"AR {c.value}" for c in cats]
        + ["mAP", "mAR", "F1", "Chamfer mAP"]
    )
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" + "---:|" * (len(header) - 1)]
    for name, r in results.items():
        p = r.pixel
        values = [p.AP[c] for c in cats] + [p.AR[c] for c in cats] + [p.mAP, p.mAR, p.F1, r.chamfer.mAP]
        lines.append("| " + " | ".join([name.replace("|", "\\|"), *map(percent_cell, values)]) + " |")
    return "\n".join(lines) + "\n"
