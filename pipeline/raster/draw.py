"""Rasterize vector elements into per-tile, per-category rasters (opencv, vectorised).

Conventions:
    * one channel per category in :data:`pipeline.core.elements.CATEGORIES` order;
    * pixel ``(col, row)`` covers ``[col, col + 1) x [row, row + 1)``: its centre is at half-integers;
    * dividers and boundaries are drawn as anti-alias-free lines ``line_width_px`` wide (1, 3 or 5 px
      are exact);
    * crossings are drawn *filled* (the outline polygon's interior plus its outline), which makes
      them robust to vectorise; the metric rasterises them by outline only (``filled=False``);
    * vertices are handed to opencv in 1/16 px fixed point (``shift``), but only lines 3 px or
      wider use the sub-pixel position: for fills and 1-px lines opencv (``LINE_8``) rounds each
      vertex to a whole pixel first, so they equal drawings from the vertices' pixels (each vertex
      rounded to 1/16 px, then to the nearest pixel; ``tests/pipeline/raster/test_draw.py`` checks this
      bit for bit on random lines and polygons).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from pipeline.core.elements import CATEGORIES, CLASS_INDEX, Category, FloatArray, MapElement, element_polyline
from pipeline.core.tiles import TileGrid, TileKey

_SHIFT_BITS = 4
_SCALE = 1 << _SHIFT_BITS
UInt8Array = npt.NDArray[np.uint8]

#: When two categories claim the same pixel in a class map, the later one wins (thin lines on
#: top of filled crossings).
CLASS_PRIORITY: tuple[Category, ...] = (Category.PED_CROSSING, Category.DIVIDER, Category.BOUNDARY)


def _to_fixed(px: FloatArray) -> npt.NDArray[np.int32]:
    """(K, 2) pixel coordinates -> opencv's fixed point (``_SHIFT_BITS`` fractional bits).

    opencv's pixel centres are at integers, ours at half-integers.
    """
    return np.round((px - 0.5) * _SCALE).astype(np.int32)


def draw_polylines(
    canvas: UInt8Array,
    polylines_px: Sequence[FloatArray],
    width_px: int,
    closed: bool = False,
    filled: bool = False,
    value: int = 1,
) -> None:
    """Draw (K, 2) (col, row) pixel polylines into a 2-D ``uint8`` canvas in place."""
    if not polylines_px:
        return
    pts = [_to_fixed(p).reshape(-1, 1, 2) for p in polylines_px if len(p) >= 2]
    if not pts:
        return
    if filled:
        # One call per polygon: a single fillPoly over several polygons fills by the even-odd rule,
        # which would punch holes where two crossings overlap.
        for p in pts:
            cv2.fillPoly(canvas, [p], value, lineType=cv2.LINE_8, shift=_SHIFT_BITS)
    cv2.polylines(canvas, pts, closed, value, thickness=_cv_thickness(width_px), lineType=cv2.LINE_8, shift=_SHIFT_BITS)


def _cv_thickness(width_px: int) -> int:
    """opencv's ``thickness`` that draws lines ``width_px`` wide (odd widths are exact).

    opencv draws a thick line as a band of half-width ``thickness`` around the centre line, so
    ``thickness = t`` gives ``2t - 1`` pixels across (t >= 2) and 1 pixel for t = 1.
    """
    return max(1, (width_px + 1) // 2)


def rasterize_tile(
    elements: Sequence[MapElement],
    grid: TileGrid,
    key: TileKey,
    line_width_px: int = 3,
    filled_crossings: bool = True,
    with_halo: bool = True,
) -> UInt8Array:
    """(3, H, W) ``uint8`` {0, 1} raster of elements (CRS metres) on one tile.

    ``H = W = grid.raster_size_px`` with the halo, ``grid.tile_size_px`` without.
    """
    size = grid.raster_size_px if with_halo else grid.tile_size_px
    offset = 0 if with_halo else grid.halo_px
    out = np.zeros((len(CATEGORIES), size, size), dtype=np.uint8)
    for ch, cat in enumerate(CATEGORIES):
        lines = [grid.px_from_xy_m(key, element_polyline(e)) - offset for e in elements if e.category is cat]
        draw_polylines(out[ch], lines, line_width_px, closed=False, filled=cat.is_polygon and filled_crossings)
    return out


def rasterize_footprint(
    polygons_xy_m: Sequence[FloatArray], grid: TileGrid, key: TileKey, with_halo: bool = True
) -> UInt8Array:
    """(H, W) ``uint8`` {0, 1}: pixels inside any of the (K, 2) polygons (a tour's sensed area)."""
    size = grid.raster_size_px if with_halo else grid.tile_size_px
    offset = 0 if with_halo else grid.halo_px
    out = np.zeros((size, size), dtype=np.uint8)
    pts = [_to_fixed(grid.px_from_xy_m(key, p) - offset).reshape(-1, 1, 2) for p in polygons_xy_m if len(p) >= 3]
    for p in pts:  # one call per polygon: overlapping frame boxes must not cancel (even-odd rule)
        cv2.fillPoly(out, [p], 1, lineType=cv2.LINE_8, shift=_SHIFT_BITS)
    return out


def class_map(raster: UInt8Array) -> npt.NDArray[np.int64]:
    """(3, H, W) category raster -> (H, W) class indices (0 background), by :data:`CLASS_PRIORITY`."""
    out = np.zeros(raster.shape[1:], dtype=np.int64)
    for cat in CLASS_PRIORITY:
        out[raster[CATEGORIES.index(cat)] > 0] = CLASS_INDEX[cat]
    return out


def crop_halo(raster: npt.NDArray[np.generic], grid: TileGrid) -> npt.NDArray[np.generic]:
    """Drop the halo from the last two axes."""
    h = grid.halo_px
    if h == 0:
        return raster
    return raster[..., h:-h, h:-h]
