"""Split a crossing region into the legs it is made of.

Where a labelling convention draws each leg of an intersection's crosswalk as its own strip, and
the strips overlap at the corners (Argoverse 2's convention), a filled crossing raster holds one
L-, T- or U-shaped region per intersection, and its outline is one polygon. This module recovers
the strips by morphological opening with a line: the opening along a strip's direction keeps the
strip whole, its shared corner included, and removes every strip across it that is narrower than
the line. A region is split only when the openings explain it: at least two legs, each a strip,
together covering nearly all of it, none a copy of another. Argoverse 2's legs are quadrilaterals
whose ends follow the kerb, so a leg is a rectangle only where it is nearly one. Anything else (one
strip, a parallelogram, a wide square, an island-split crossing) is returned unchanged.

Units are the polygon's (pixels in the tile vectorizer, metres in stitching); ``cell`` is the
raster step of the opening in the same unit.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import shapely

from pipeline.core.geometry import rectangle_of_area

#: A split must cover at least this fraction of the region.
MIN_COVER = 0.9
#: Two legs overlapping by more than this IoU are one strip seen twice: the region is not split.
MAX_LEG_IOU = 0.5
#: A leg must fill this fraction of its minimum rotated rectangle to be a strip: a
#: parallelogram of 3 x 18 m skewed by 45 degrees fills 0.86.
MIN_LEG_FILL = 0.7
#: Edge directions within this many degrees are one candidate direction. The legs of an
#: intersection meet at 45 degrees or more; the irregular outline of a single crossing has long
#: edges 15-20 degrees apart (Karlsruhe's), which must not count as two legs.
DIRECTION_TOLERANCE_DEG = 25.0


def split_legs(
    region: shapely.Polygon,
    probe: float,
    cell: float,
    rect_fill: float,
    min_area: float,
    epsilon: float,
    cut: shapely.Geometry | None = None,
) -> list[shapely.Polygon]:
    """The legs of ``region``, or ``[region]`` when it is not made of legs.

    Args:
        region: a crossing outline (no holes are considered).
        probe: length of the opening line; longer than a leg is wide, shorter than it is long.
        cell: raster step of the opening.
        rect_fill: a leg filling this fraction of its minimum rotated rectangle becomes that
            rectangle (scaled to its area); another leg is its traced outline, simplified.
        min_area: legs smaller than this are ignored.
        epsilon: simplification tolerance of a traced leg outline.
        cut: where the region may have been cut (the raster's edge): its edges there are no leg
            directions. A diagonal crossing cut by a tile's edge has a long axis-parallel edge.
    """
    if probe <= 0 or region.is_empty:
        return [region]
    envelope = shapely.oriented_envelope(region)
    if envelope.area <= 0 or region.area >= rect_fill * envelope.area:
        return [region]
    directions = _edge_directions_deg(region, probe, cut, 2 * cell)
    if len(directions) < 2:
        return [region]
    mask, origin = _rasterize(region, cell, pad=2)
    legs: list[np.ndarray] = []
    for angle in directions:
        opened = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _line_kernel(angle, probe / cell))
        n, labels = cv2.connectedComponents(opened, connectivity=8)
        legs.extend(labels == k for k in range(1, n) if (labels == k).sum() * cell * cell >= min_area)
    if len(legs) < 2 or np.logical_or.reduce(legs).sum() < MIN_COVER * mask.sum():
        return [region]
    for a in range(len(legs)):
        for b in range(a + 1, len(legs)):
            if np.logical_and(legs[a], legs[b]).sum() > MAX_LEG_IOU * np.logical_or(legs[a], legs[b]).sum():
                return [region]
    out = [_leg_polygon(leg, cell, origin, rect_fill, epsilon) for leg in legs]
    if any(g is None for g in out):
        return [region]
    return [g for g in out if g is not None]


def _edge_directions_deg(
    region: shapely.Polygon, min_length: float, cut: shapely.Geometry | None, cut_distance: float
) -> list[float]:
    """Directions (degrees in [0, 180)) of the outline's edges at least ``min_length`` long and
    not along ``cut`` (midpoint within ``cut_distance``), those within
    :data:`DIRECTION_TOLERANCE_DEG` merged (length-weighted)."""
    xy = np.asarray(shapely.simplify(region, min_length / 20).exterior.coords, dtype=np.float64)
    d = np.diff(xy, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    keep = length >= min_length
    if cut is not None:
        mid = (xy[:-1] + xy[1:]) / 2
        keep &= shapely.distance(shapely.points(mid), cut) > cut_distance
    angles = np.degrees(np.arctan2(d[keep, 1], d[keep, 0])) % 180.0
    clusters: list[tuple[float, float]] = []  # (length-weighted mean angle, total length)
    for angle, w in sorted(zip(angles.tolist(), length[keep].tolist(), strict=True), key=lambda t: -t[1]):
        for i, (mean, total) in enumerate(clusters):
            delta = (angle - mean + 90.0) % 180.0 - 90.0
            if abs(delta) <= DIRECTION_TOLERANCE_DEG:
                clusters[i] = ((mean + delta * w / (total + w)) % 180.0, total + w)
                break
        else:
            clusters.append((angle, w))
    return [mean for mean, _ in clusters]


def _rasterize(region: shapely.Polygon, cell: float, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """A uint8 mask of the cells whose centres lie in ``region`` (rows along y, no flip) and the
    mask's origin (the corner of cell (0, 0))."""
    x0, y0, x1, y1 = region.bounds
    w, h = math.ceil((x1 - x0) / cell) + 2 * pad, math.ceil((y1 - y0) / cell) + 2 * pad
    origin = np.array([x0 - pad * cell, y0 - pad * cell])
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    inside = shapely.contains_xy(region, origin[0] + (cols + 0.5) * cell, origin[1] + (rows + 0.5) * cell)
    return inside.astype(np.uint8), origin


def _line_kernel(angle_deg: float, length_cells: float) -> np.ndarray:
    """A centred line of ``length_cells`` at ``angle_deg`` (x along columns, y along rows)."""
    half = max(1, math.ceil(length_cells / 2))
    kernel = np.zeros((2 * half + 1, 2 * half + 1), dtype=np.uint8)
    dx, dy = math.cos(math.radians(angle_deg)) * half, math.sin(math.radians(angle_deg)) * half
    cv2.line(kernel, (round(half - dx), round(half - dy)), (round(half + dx), round(half + dy)), 1)
    return kernel


def _leg_polygon(
    leg: np.ndarray, cell: float, origin: np.ndarray, rect_fill: float, epsilon: float
) -> shapely.Polygon | None:
    """A leg's cells as a polygon: their minimum rotated rectangle scaled to the cells' area when
    they fill at least ``rect_fill`` of it, else their traced outline simplified by ``epsilon``;
    None when the leg is not a strip (it fills less than :data:`MIN_LEG_FILL` of its rectangle)."""
    contours, _ = cv2.findContours(leg.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    contour = max(contours, key=cv2.contourArea)
    if len(contour) < 3:
        return None
    # the contour runs through the boundary cells' centres: grow it by half a cell to their edges
    traced = shapely.Polygon((contour.reshape(-1, 2) + 0.5) * cell + origin[:2]).buffer(cell / 2, join_style="mitre")
    traced = max(shapely.get_parts(shapely.make_valid(traced)), key=lambda g: g.area)
    rect = shapely.oriented_envelope(traced)
    area = float(leg.sum()) * cell * cell
    if rect.area <= 0 or area < MIN_LEG_FILL * rect.area:
        return None
    if area >= rect_fill * rect.area:
        return rectangle_of_area(rect, min(area, rect.area))
    simple = shapely.simplify(traced, epsilon)
    return simple if isinstance(simple, shapely.Polygon) and simple.area > 0 else None
