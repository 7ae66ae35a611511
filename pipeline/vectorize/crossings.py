"""A (H, W) bool filled-crossing mask -> crossing outlines as px polygons.

Vertices are in the tile's *halo* pixel frame ``px`` of :mod:`pipeline.core.tiles` (row down).
Crossings are outer contours of the filled regions, inset by the rasteriser's outline half-width
and snapped to a rotated rectangle when they are rectangular enough; with
``crossing_leg_probe_m`` a region made of overlapping strips is split into them first.
"""

from __future__ import annotations

import cv2
import numpy as np
import shapely

from pipeline.core.elements import FloatArray
from pipeline.core.geometry import oriented_ring, rectangle_of_area
from pipeline.vectorize.config import VectorizeConfig
from pipeline.vectorize.crossing_legs import split_legs
from pipeline.vectorize.masks import BoolArray, clean_mask


def crossing_polygons(
    mask: BoolArray, config: VectorizeConfig | None = None, resolution_m: float = 0.2
) -> list[FloatArray]:
    """Outlines of a (H, W) bool filled-crossing mask as (K, 2) px polygons (no repeated vertex).

    Outer contours only (holes are ignored), inset by ``crossing_inset_px``, snapped to the minimum
    rotated rectangle when rectangular enough, else simplified; valid, K >= 3, counter-clockwise
    in the CRS (clockwise on screen, since rows point down).
    """
    config = config or VectorizeConfig()
    px2 = resolution_m * resolution_m
    mask = clean_mask(mask, config.min_component_area_m2 / px2, 0.0)
    if not mask.any():
        return []
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    min_area_px = config.min_crossing_area_m2 / px2
    raster_edge = shapely.box(0, 0, mask.shape[1], mask.shape[0]).boundary
    out: list[FloatArray] = []
    for contour in contours:
        pts = contour.reshape(-1, 2).astype(np.float64) + 0.5
        # the inset only shrinks it: a contour already below the minimum area cannot pass
        if len(pts) < 3 or cv2.contourArea(contour) < min_area_px:
            continue
        poly = shapely.Polygon(pts)
        poly = _largest_polygon(poly if poly.is_valid else shapely.make_valid(poly))
        if poly is None:
            continue
        if config.crossing_inset_px > 0:
            poly = _largest_polygon(poly.buffer(-config.crossing_inset_px, join_style="mitre"))
            if poly is None:
                continue
        legs = split_legs(
            poly,
            config.crossing_leg_probe_m / resolution_m,
            1.0,
            config.crossing_rect_fill,
            min_area_px,
            config.crossing_epsilon_m / resolution_m,
            raster_edge,
        )
        if len(legs) > 1:  # already snapped or simplified as below
            out.extend(oriented_ring(np.asarray(g.exterior.coords, dtype=np.float64)[:-1], ccw=False) for g in legs)
            continue
        rect = shapely.oriented_envelope(poly)
        if rect.area > 0 and poly.area >= config.crossing_rect_fill * rect.area:
            poly = rectangle_of_area(rect, poly.area)
        else:
            poly = _largest_polygon(poly.simplify(config.crossing_epsilon_m / resolution_m))
        if poly is None or poly.area < min_area_px:
            continue
        # counter-clockwise in the CRS is clockwise in px, where rows point down
        out.append(oriented_ring(np.asarray(poly.exterior.coords, dtype=np.float64)[:-1], ccw=False))
    return out


def _largest_polygon(geom: shapely.Geometry) -> shapely.Polygon | None:
    """The largest non-empty polygon part of a geometry, or None."""
    polys = [g for g in shapely.get_parts(geom) if isinstance(g, shapely.Polygon) and not g.is_empty]
    if not polys:
        return None
    best = max(polys, key=lambda g: g.area)
    return best if best.area > 0 else None
