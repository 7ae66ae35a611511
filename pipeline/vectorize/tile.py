"""Per-pixel class probabilities (or one tour's raster) of a tile -> vector map elements.

Every fusion method's output and every single tour's raster goes through this module, so the
metric compares like with like.

Frames and units:
    * rasters and masks live in the tile's *halo* pixel frame ``px`` of :mod:`pipeline.core.tiles`:
      (col, row), column right (+x), row down (-y), pixel ``[r, c]`` has its centre at
      ``(c + 0.5, r + 0.5)``;
    * :func:`~pipeline.vectorize.skeleton.trace_skeleton` and
      :func:`~pipeline.vectorize.crossings.crossing_polygons` return vertices in that ``px`` frame;
    * :func:`vectorize_tile` and :func:`vectorize_raster` return :class:`MapElement` in the
      region's CRS metres (``xy_m``).

Probabilities become masks (:mod:`pipeline.vectorize.masks`), line masks centre lines
(:mod:`pipeline.vectorize.skeleton`), crossing masks outlines (:mod:`pipeline.vectorize.crossings`);
this module converts them to metres, clips them to the tile and scores them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import shapely

from pipeline.core.elements import CATEGORIES, Category, FloatArray, MapElement
from pipeline.core.geometry import ccw_exterior, densify, polyline_length
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.raster.draw import draw_polylines
from pipeline.vectorize.config import VectorizeConfig
from pipeline.vectorize.crossings import crossing_polygons
from pipeline.vectorize.masks import BoolArray, bridge_crossing_slits, masks_from_probs
from pipeline.vectorize.skeleton import trace_skeleton

#: Channels of the category masks: the crossing, and the line categories.
_CROSSING_CHANNEL = CATEGORIES.index(Category.PED_CROSSING)
_LINE_CHANNELS = [i for i, c in enumerate(CATEGORIES) if not c.is_polygon]


def vectorize_tile(
    probs: npt.NDArray[np.floating],
    grid: TileGrid,
    key: TileKey,
    config: VectorizeConfig | None = None,
    clip_to_tile: bool = True,
    exclusive_classes: bool = False,
) -> list[MapElement]:
    """(4, H, W) halo-raster probabilities over (background, *CATEGORIES*) -> elements, CRS metres.

    ``exclusive_classes``: the probabilities put one class per pixel (a softmax; see
    :attr:`pipeline.fusion.base.FusionMethod.exclusive_classes`), so lines have cut slits into crossings
    that :func:`bridge_crossing_slits` closes before the crossings are traced, and taken the edge a
    crossing ends on (a curb), which :func:`~pipeline.vectorize.crossings.extend_to_edge_lines`
    gives back to the traced outline (``config.crossing_to_edge_lines``).

    ``score`` is the mean category probability along a polyline (over the interior of a crossing).
    With ``clip_to_tile`` every element is clipped to the tile proper (no halo), so neighbouring
    tiles' outputs can be concatenated.
    """
    config = config or VectorizeConfig()
    masks = masks_from_probs(probs, config)
    edge_lines = None
    if exclusive_classes:
        lines = masks[_LINE_CHANNELS].any(axis=0)
        masks[_CROSSING_CHANNEL] = bridge_crossing_slits(masks[_CROSSING_CHANNEL], lines, config.crossing_slit_px)
        edge_lines = lines if config.crossing_to_edge_lines else None
    weights = np.asarray(probs[1:], dtype=np.float32)
    return _vectorize_masks(masks, weights, grid, key, config, clip_to_tile, edge_lines=edge_lines)


def vectorize_raster(
    raster: npt.NDArray[np.generic],
    grid: TileGrid,
    key: TileKey,
    config: VectorizeConfig | None = None,
    clip_to_tile: bool = True,
) -> list[MapElement]:
    """One tour's (3, H, W) (or (4, H, W) with footprint, ignored) {0, 1} raster -> elements, CRS m.

    The 'single' baseline; the same tracing as :func:`vectorize_tile` with the raster as masks
    (scores are about 1).
    """
    config = config or VectorizeConfig()
    n = len(CATEGORIES)
    if raster.ndim != 3 or raster.shape[0] not in (n, n + 1):
        raise ValueError(f"raster must be (3, H, W) or (4, H, W), got {raster.shape}")
    masks = np.asarray(raster[:n]) > 0
    return _vectorize_masks(masks, masks.astype(np.float32), grid, key, config, clip_to_tile)


def _vectorize_masks(
    masks: BoolArray,
    weights: npt.NDArray[np.float32],
    grid: TileGrid,
    key: TileKey,
    config: VectorizeConfig,
    clip_to_tile: bool,
    edge_lines: BoolArray | None = None,
) -> list[MapElement]:
    """Shared back end: (3, H, W) masks and per-category weights (probabilities) -> elements;
    ``edge_lines``: the line pixels crossings are extended to (``crossing_to_edge_lines``)."""
    res = grid.resolution_m
    box = grid.bounds_xy_m(key)
    elements: list[MapElement] = []
    for ch, cat in enumerate(CATEGORIES):
        if not masks[ch].any():
            continue
        if cat.is_polygon:
            for poly_px in crossing_polygons(masks[ch], config, res, edge_lines):
                elements.extend(
                    _crossing_elements(
                        poly_px,
                        weights[ch],
                        grid,
                        key,
                        box,
                        config,
                        clip_to_tile,
                        masks[ch] if edge_lines is not None else None,
                    )
                )
        else:
            for line_px in trace_skeleton(masks[ch], config, res, weights[ch]):
                elements.extend(_line_elements(cat, line_px, weights[ch], grid, key, box, config, clip_to_tile))
    return elements


def _line_elements(
    cat: Category,
    line_px: FloatArray,
    weight: npt.NDArray[np.float32],
    grid: TileGrid,
    key: TileKey,
    box: tuple[float, float, float, float],
    config: VectorizeConfig,
    clip_to_tile: bool,
) -> list[MapElement]:
    xy_m = grid.xy_m_from_px(key, line_px)
    pieces: Sequence[FloatArray] = [xy_m]
    if clip_to_tile:
        clipped = shapely.line_merge(shapely.clip_by_rect(shapely.linestrings(xy_m), *box))
        pieces = [
            np.asarray(shapely.get_coordinates(g), dtype=np.float64)
            for g in shapely.get_parts(clipped)
            if isinstance(g, shapely.LineString) and not g.is_empty
        ]
    out = []
    for piece in pieces:
        if len(piece) < 2 or polyline_length(piece) < config.min_polyline_length_m:
            continue
        samples = grid.px_from_xy_m(key, densify(piece, grid.resolution_m))
        out.append(MapElement(cat, piece, _sample_mean(weight, samples)))
    return out


def _crossing_elements(
    poly_px: FloatArray,
    weight: npt.NDArray[np.float32],
    grid: TileGrid,
    key: TileKey,
    box: tuple[float, float, float, float],
    config: VectorizeConfig,
    clip_to_tile: bool,
    mask: BoolArray | None = None,
) -> list[MapElement]:
    """A crossing's px polygon -> its elements (clipped to the tile), each scored by the mean
    crossing probability over its interior pixels that are in the crossing ``mask``. An outline
    moved out to a curb (:func:`~pipeline.vectorize.crossings.extend_to_edge_lines`) covers the
    curb's pixels, whose crossing probability is low; counting them lowered the true crossings'
    scores (measured on the procedural test city: mean 0.85 -> 0.80, the ranking of true over
    false crossings AUC 0.78 -> 0.71), so the score stays that of the pixels decoded as crossing."""
    poly = shapely.Polygon(grid.xy_m_from_px(key, poly_px))
    parts = [poly]
    if clip_to_tile:
        inter = shapely.intersection(shapely.make_valid(poly), shapely.box(*box))
        parts = [g for g in shapely.get_parts(inter) if isinstance(g, shapely.Polygon) and not g.is_empty]
    out = []
    for part in parts:
        if part.area < config.min_crossing_area_m2:
            continue
        xy_m = ccw_exterior(part)
        if len(xy_m) < 3:
            continue
        canvas = np.zeros(weight.shape, dtype=np.uint8)
        draw_polylines(canvas, [grid.px_from_xy_m(key, np.concatenate([xy_m, xy_m[:1]]))], 1, filled=True)
        inside = canvas > 0
        if mask is not None and (inside & mask).any():
            inside &= mask
        score = float(weight[inside].mean()) if inside.any() else 0.0
        out.append(MapElement(Category.PED_CROSSING, xy_m, score))
    return out


def _sample_mean(weight: npt.NDArray[np.float32], px: FloatArray) -> float:
    """Mean of a (H, W) raster at the pixels containing the (N, 2) px points (outside -> 0)."""
    if len(px) == 0:
        return 0.0
    h, w = weight.shape
    col = np.floor(px[:, 0]).astype(np.int64)
    row = np.floor(px[:, 1]).astype(np.int64)
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    vals = np.zeros(len(px), dtype=np.float64)
    vals[ok] = weight[row[ok], col[ok]]
    return float(vals.mean())
