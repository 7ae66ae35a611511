"""A (H, W) bool filled-crossing mask -> crossing outlines as px polygons.

Vertices are in the tile's *halo* pixel frame ``px`` of :mod:`pipeline.core.tiles` (row down).
Crossings are outer contours of the filled regions, inset by the rasteriser's outline half-width
and snapped to a rotated rectangle when they are rectangular enough; with
``crossing_leg_probe_m`` a region made of overlapping strips is split into them first. With one
class per pixel and ``crossing_to_edge_lines``, an edge that ends on a line (a crossing from curb
to curb) is moved out under the line (:func:`extend_to_edge_lines`).
"""

from __future__ import annotations

import cv2
import numpy as np
import shapely

from pipeline.core.elements import FloatArray
from pipeline.core.geometry import is_ccw, oriented_ring, rectangle_of_area
from pipeline.vectorize.config import VectorizeConfig
from pipeline.vectorize.crossing_legs import split_legs
from pipeline.vectorize.masks import BoolArray, clean_mask


def crossing_polygons(
    mask: BoolArray,
    config: VectorizeConfig | None = None,
    resolution_m: float = 0.2,
    edge_lines: BoolArray | None = None,
) -> list[FloatArray]:
    """Outlines of a (H, W) bool filled-crossing mask as (K, 2) px polygons (no repeated vertex).

    Outer contours only (holes are ignored), inset by ``crossing_inset_px``, snapped to the minimum
    rotated rectangle when rectangular enough, else simplified; valid, K >= 3, counter-clockwise
    in the CRS (clockwise on screen, since rows point down). ``edge_lines``: the (H, W) line
    pixels of a one-class-per-pixel decoding, whose edges a crossing is extended to.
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
            rings = (oriented_ring(np.asarray(g.exterior.coords, dtype=np.float64)[:-1], ccw=False) for g in legs)
            out.extend(_extended(ring, edge_lines, config) for ring in rings)
            continue
        rect = shapely.oriented_envelope(poly)
        if rect.area > 0 and poly.area >= config.crossing_rect_fill * rect.area:
            poly = rectangle_of_area(rect, poly.area)
        else:
            poly = _largest_polygon(poly.simplify(config.crossing_epsilon_m / resolution_m))
        if poly is None or poly.area < min_area_px:
            continue
        # counter-clockwise in the CRS is clockwise in px, where rows point down
        ring = oriented_ring(np.asarray(poly.exterior.coords, dtype=np.float64)[:-1], ccw=False)
        out.append(_extended(ring, edge_lines, config))
    return out


def _extended(ring_px: FloatArray, edge_lines: BoolArray | None, config: VectorizeConfig) -> FloatArray:
    if edge_lines is None or not config.crossing_to_edge_lines or config.crossing_slit_px <= 0:
        return ring_px
    # the traced ring runs crossing_inset_px inside the mask's edge pixels' centres: a line that
    # touches the mask begins half a pixel beyond them
    return extend_to_edge_lines(ring_px, edge_lines, config.crossing_slit_px, config.crossing_inset_px + 1.5)


#: An edge ends on a line where the line lies just outside it along at least this share of it.
EDGE_LINE_SHARE = 0.8
#: Only this middle share of an edge is probed: its ends touch the neighbouring edges' lines.
_EDGE_PROBE_SPAN = (0.1, 0.9)
#: Edges shorter than this (px) are not moved: too few probes to tell a line from a corner.
_MIN_EDGE_PX = 5.0


def extend_to_edge_lines(ring_px: FloatArray, lines: BoolArray, width_px: int, touch_px: float = 2.5) -> FloatArray:
    """A crossing's (K, 2) px ring with each end that touches a line moved out under the line.

    One class per pixel (the neural model's softmax, trained on class maps where a line, drawn
    ``width_px`` wide about its centre, wins over crossing fill) gives a curb's pixels to the
    boundary, so a crossing decoded next to a curb stops where the curb's pixels begin, half a
    width short of its centre, and its outline, inset as for a tour's raster, a further pixel
    short. Where the true crossing ends is not in the output: every end from the curb's inner
    edge to its centre gives the same class map (maps differ: Lanelet2's Karlsruhe crossings end
    at the curb, the procedural cities' 0.25 m short of it). The edge goes to the middle of that
    range, a quarter width past where the curb begins, at most ``width_px / 4`` (0.15 m) from any
    end in it; the traced outline was up to 0.5 m short, at the metric's tolerance.

    Each edge is probed outwards, every pixel along its middle, for ``lines`` pixels within
    ``touch_px`` (the crossing's pixels touch the line's); where they lie beside at least
    :data:`EDGE_LINE_SHARE` of the probes, the edge moves out to where the line begins (the
    median over the probes) plus a quarter width. Only a crossing's ends move, not its sides
    (:data:`_SIDE_COS`). A crossing that stops short of a curb, with road between them, stays as
    it is. A line that crosses an edge at an angle, or runs on past a corner, lies beside only a
    few probes and moves nothing; lines inside the crossing are
    :func:`~pipeline.vectorize.masks.bridge_crossing_slits`' job. The moved edges' lines meet at
    the new vertices (:func:`_offset_edges`), so a rectangle stays one.
    """
    ring = np.asarray(ring_px, dtype=np.float64)
    k = len(ring)
    if k < 3 or not lines.any():
        return ring
    # outward normal of edge d: (d_y, -d_x) for a ring counter-clockwise in its own coordinates
    sign = 1.0 if is_ccw(ring) else -1.0
    h, w = lines.shape
    steps = np.arange(0.25, touch_px + 1e-9, 0.5)
    shifts = np.zeros(k)
    along = _long_axis(ring)
    for i in range(k):
        a, b = ring[i], ring[(i + 1) % k]
        d = b - a
        length = float(np.hypot(*d))
        if length < _MIN_EDGE_PX or (along is not None and abs(float(np.dot(d, along))) > _SIDE_COS * length):
            continue
        normal = sign * np.array([d[1], -d[0]]) / length
        t = np.linspace(*_EDGE_PROBE_SPAN, max(2, int(length * (_EDGE_PROBE_SPAN[1] - _EDGE_PROBE_SPAN[0]))))
        probes = a + t[:, None] * d  # (P, 2)
        at = probes[:, None, :] + steps[None, :, None] * normal  # (P, S, 2)
        col, row = np.floor(at[..., 0]).astype(np.intp), np.floor(at[..., 1]).astype(np.intp)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        hit = np.zeros(inside.shape, dtype=bool)
        hit[inside] = lines[row[inside], col[inside]]
        found = hit.any(axis=1)
        if found.mean() < EDGE_LINE_SHARE:
            continue
        # where the line begins is where the crossing's pixels end (the run's far end is no
        # guide: near a corner the line's pixels meet another line's); see the docstring for the
        # quarter width
        begins = steps[hit[found].argmax(axis=1)] - 0.25
        shifts[i] = float(np.median(begins)) + width_px / 4.0
    if not shifts.any():
        return ring
    return _offset_edges(ring, shifts, sign)


#: A crossing spans the road: its ends lie on the curbs, its sides face the traffic. An edge within
#: 45 degrees of an elongated crossing's long axis is a side and never moves: on the procedural
#: cities a crossing lies 0.5 m from the junction it leads into, sides that touched the lines there
#: moved onto them, and keeping sides in place raised the test city's crossing AP 76.2 -> 77.7.
_SIDE_COS = float(np.cos(np.pi / 4))
#: Crossings less elongated than this (long side / short side) have no sides: any edge may end on a curb.
_MIN_ELONGATION = 1.25


def _long_axis(ring: FloatArray) -> FloatArray | None:
    """Unit vector along the long side of the ring's minimum rotated rectangle, or None when
    the crossing is not elongated enough to tell its ends from its sides."""
    rect = np.asarray(shapely.oriented_envelope(shapely.Polygon(ring)).exterior.coords, dtype=np.float64)
    if len(rect) < 4:
        return None
    e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
    l1, l2 = float(np.hypot(*e1)), float(np.hypot(*e2))
    if min(l1, l2) <= 0 or max(l1, l2) < _MIN_ELONGATION * min(l1, l2):
        return None
    return e1 / l1 if l1 >= l2 else e2 / l2


#: Adjacent edges nearer parallel than this (|sin| of their angle) share a vertex that is moved
#: by their mean shift instead of to their offset lines' crossing, which runs off to infinity.
_PARALLEL_SIN = 0.2


def _offset_edges(ring: FloatArray, shifts: FloatArray, sign: float) -> FloatArray:
    """The (K, 2) ring with edge i (vertex i to i + 1) moved ``shifts[i]`` px along its outward
    normal, each vertex put where its two edges' moved lines meet: moving both of an edge's
    vertices by its shift would move a vertex it shares with another moved edge twice (on a traced,
    not snapped, outline whose end is two edges at a shallow angle: 0.8 m past the true end, seen
    on the procedural test city), and would bend an unmoved neighbour."""
    k = len(ring)
    d = np.roll(ring, -1, axis=0) - ring  # edge i's direction
    normal = sign * np.stack([d[:, 1], -d[:, 0]], axis=1) / np.hypot(d[:, 0], d[:, 1])[:, None]
    out = ring.copy()
    for i in range(k):
        j = (i - 1) % k  # the edge that ends at vertex i
        if not (shifts[i] or shifts[j]):
            continue
        sin = float(normal[j, 0] * normal[i, 1] - normal[j, 1] * normal[i, 0])
        if abs(sin) < _PARALLEL_SIN:
            out[i] = ring[i] + 0.5 * (shifts[i] * normal[i] + shifts[j] * normal[j])
            continue
        # n_j . p = n_j . v + s_j and n_i . p = n_i . v + s_i, for p = v + x
        x = np.linalg.solve(np.stack([normal[j], normal[i]]), np.array([shifts[j], shifts[i]]))
        out[i] = ring[i] + x
    return out


def _largest_polygon(geom: shapely.Geometry) -> shapely.Polygon | None:
    """The largest non-empty polygon part of a geometry, or None."""
    polys = [g for g in shapely.get_parts(geom) if isinstance(g, shapely.Polygon) and not g.is_empty]
    if not polys:
        return None
    best = max(polys, key=lambda g: g.area)
    return best if best.area > 0 else None
