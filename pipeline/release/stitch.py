"""Per-tile vector output -> one seamless global layer (region CRS metres).

Every tile is vectorized on its own halo raster, so an element crossing a tile border comes out as
one piece per tile, and the halo parts of neighbouring tiles overlap. Stitching makes each border
crossing one continuous element again:

1. **Ownership.** Every tile owns its tile proper, half-open like :class:`pipeline.core.tiles.TileGrid`
   (``[x0, x1) x [y0, y1)``): each element of a tile is intersected with its tile box and the
   segments lying exactly on the box's max-x or max-y edge are dropped (they belong to the
   neighbour). Input may be the unclipped halo elements (``vectorize_tile(..., clip_to_tile=False)``,
   what the service stores before stitching) or clipped ones; halo input is preferred because the
   vectorizer drops clipped pieces shorter than its minimum length, which opens gaps where a line
   cuts a tile corner, while here tiny pieces survive until after joining.
2. **Border duplicates.** A line running along a border can be traced on both sides of it by the
   two tiles. A piece lying entirely within ``snap_distance_m`` of one edge of its tile whose length
   is at least ``dedupe_cover_fraction`` covered by another tile's same-category pieces (inside its
   flat-capped ``snap_distance_m`` buffer, so pieces merely continuing it are not counted) is
   dropped; shorter pieces first.
3. **Joining lines.** Piece ends of the same category from *different* tiles closer than
   ``snap_distance_m`` (or up to ``max_end_gap_m`` apart when each lies within ``lateral_snap_m``
   of the other's line: shallow crossings) whose outward directions are opposite within
   ``max_join_angle_deg`` are joined greedily, closest pair first (one partner per end; a join may
   close a loop). Joined ends are replaced by their midpoint (no jump); vertices overshooting it
   are trimmed (no spike); the line within ``joint_window_m`` of the joint is re-simplified with
   Douglas-Peucker at ``joint_tolerance_m`` (no kink from the half-pixel jitter of two independent
   traces). Pieces of one element that the cut split where the element crosses itself (and, in
   :func:`stitch_incremental`, pieces of one previous feature) are re-joined first, exactly and
   unsmoothed. Chains shorter than ``min_length_m`` are dropped.
4. **Crossings.** Polygon parts of different tiles closer than ``polygon_snap_m`` are grouped
   (transitively) and unioned with a morphological closing of radius ``polygon_snap_m`` (mitre
   joins keep corners); a union that fills at least ``crossing_rect_fill`` of its minimum rotated
   rectangle becomes that rectangle scaled to its area (as in :mod:`pipeline.vectorize.crossings`).

The result is deterministic and independent of the order of the mapping and of each tile's list:
pieces are sorted canonically before anything else. :func:`stitch_incremental` re-stitches only
around re-fused tiles (rule in its docstring). Tolerances are explained in ``docs/stitching.md``.

About 660 lines: the four steps of one algorithm over one piece representation (``_Piece``);
each step is a function, and none is used on its own.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import shapely
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from pipeline.core.elements import CATEGORIES, Category, FloatArray, MapElement, element_geometry
from pipeline.core.geometry import (
    ccw_exterior,
    cross_2d,
    cumulative_length,
    end_direction,
    is_closed_loop,
    polyline_length,
    rectangle_of_area,
)
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.vectorize.config import CROSSING_LEG_PROBE_M
from pipeline.vectorize.crossing_legs import split_legs

#: Raster step (metres) of the leg split on stitched crossings: half the tiles' 0.2 m pixel.
LEG_CELL_M = 0.1

IntArray = npt.NDArray[np.int64]
#: Ends of two pieces of one element closer than this are the same point (where it was cut).
_EXACT_M = 1e-6
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class StitchConfig:
    """How per-tile pieces are stitched. All lengths in metres of the region CRS.

    Attributes:
        snap_distance_m: two piece ends closer than this may be joined; also the width of the
            border band in which duplicate traces are looked for. 0.6 m = 3 px at 0.2 m/px: two
            independent traces of one line differ by a pixel or so, two parallel lines (markings
            of adjacent lanes, a double divider) are >= 1 m apart and must never be joined.
        max_end_gap_m: ends up to this far apart are also joined when each lies within
            ``lateral_snap_m`` of the other's line (its end direction): where a line crosses a
            border at a shallow angle ``a``, a lateral difference ``d`` of the two traces moves
            the crossing points ``d / sin(a)`` apart along the border (0.05 m at 5 deg: 0.6 m).
            2 m covers crossings down to ~2-3 deg; parallel lines 1 m apart stay > 0.3 m lateral.
        lateral_snap_m: see ``max_end_gap_m``.
        max_join_angle_deg: joined ends must continue each other within this angle (30 deg: a
            line crossing a border does not turn; a T-junction's stem does, by ~90 deg).
        direction_reach_m: an end's direction is measured to the first vertex at least this far
            back along the piece (the whole piece when shorter).
        joint_window_m: the line within this arc length of a joint on each side is re-simplified.
        joint_tolerance_m: Douglas-Peucker tolerance of that re-simplification (0.1 m = half a
            pixel, the vectorizer's own tolerance: removes the joint's jitter, not real shape).
        min_length_m: stitched lines shorter than this are dropped (the vectorizer's minimum).
        dedupe_cover_fraction: a border-band piece this much covered by another tile's piece is a
            duplicate trace.
        polygon_snap_m: crossing parts of different tiles closer than this are one crossing; also
            the closing radius of their union (fills the seam of two independently inset parts).
        crossing_rect_fill: a unioned crossing filling at least this fraction of its minimum rotated
            rectangle is replaced by that rectangle, scaled to its area; > 1 disables it.
        crossing_epsilon_m: simplification tolerance of other unioned crossings (drops the
            collinear vertices left at the cut).
        min_crossing_area_m2: stitched crossings smaller than this are dropped (the vectorizer's
            minimum).
        crossing_leg_probe_m: > 0: a union of crossing parts that is made of overlapping strips
            is split into them again, as the vectorizer's option of the same name splits a tile's
            region (:mod:`pipeline.vectorize.crossing_legs`, on a :data:`LEG_CELL_M` raster);
            the vectorizer's default probe (5 m); 0 keeps the union.
    """

    snap_distance_m: float = 0.6
    max_end_gap_m: float = 2.0
    lateral_snap_m: float = 0.3
    max_join_angle_deg: float = 30.0
    direction_reach_m: float = 1.0
    joint_window_m: float = 2.0
    joint_tolerance_m: float = 0.1
    min_length_m: float = 1.0
    dedupe_cover_fraction: float = 0.8
    polygon_snap_m: float = 0.3
    crossing_rect_fill: float = 0.85
    crossing_epsilon_m: float = 0.05
    min_crossing_area_m2: float = 2.0
    crossing_leg_probe_m: float = CROSSING_LEG_PROBE_M

    def __post_init__(self) -> None:
        sizes = (
            self.snap_distance_m,
            self.max_end_gap_m,
            self.lateral_snap_m,
            self.direction_reach_m,
            self.joint_window_m,
            self.joint_tolerance_m,
            self.min_length_m,
            self.polygon_snap_m,
            self.crossing_epsilon_m,
            self.min_crossing_area_m2,
            self.crossing_leg_probe_m,
        )
        if min(sizes) < 0 or not all(math.isfinite(s) for s in sizes):
            raise ValueError("stitch distances and areas must be finite and >= 0")
        if not 0.0 <= self.max_join_angle_deg <= 180.0:
            raise ValueError("max_join_angle_deg must be in [0, 180]")
        if not 0.0 < self.dedupe_cover_fraction <= 1.0:
            raise ValueError("dedupe_cover_fraction must be in (0, 1]")
        if self.crossing_rect_fill <= 0.0:
            raise ValueError("crossing_rect_fill must be > 0")


@dataclass(frozen=True, slots=True)
class StitchedFeature:
    """One element of the stitched global layer.

    Attributes:
        element: the geometry in region CRS metres. Lines are open polylines; a closed loop repeats
            its first vertex at the end (like :func:`pipeline.vectorize.skeleton.trace_skeleton`). Crossings
            are counter-clockwise outlines without the repeated vertex.
        tiles: the tiles whose pieces make it up (the tiles it spans).
        n_pieces: how many per-tile pieces were merged into it.
    """

    element: MapElement
    tiles: frozenset[TileKey]
    n_pieces: int


@dataclass(slots=True)
class _Piece:
    """A part of one tile's element inside that tile (CRS metres)."""

    category: Category
    xy_m: FloatArray  # (K, 2); a closed loop repeats its first vertex
    tile: TileKey
    score: float
    closed: bool
    origin: int  # id of the element (or previous feature) it was cut from
    n_tours: int = 0
    n_sensed: int = 0


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def stitch_tiles(
    per_tile: Mapping[TileKey, Sequence[MapElement]],
    grid: TileGrid,
    config: StitchConfig | None = None,
) -> list[StitchedFeature]:
    """Stitch every tile's vectorized elements (CRS metres, halo or clipped) into one layer.

    Each tile's elements are cut to the tile proper (half-open), border pieces are joined into
    continuous lines and crossing parts are unioned (module docstring). Output sorted by category
    (:data:`CATEGORIES` order), then by position; independent of mapping and list order.
    """
    config = config or StitchConfig()
    lines: list[_Piece] = []
    polys: list[_Piece] = []
    n = 0
    for key in sorted(per_tile):
        elements = per_tile[key]
        _cut_to_tile(elements, key, grid, lines, polys, range(n, n + len(elements)))
        n += len(elements)
    return _stitch_pieces(lines, polys, grid, config)


def stitch_incremental(
    previous: Sequence[StitchedFeature],
    new_tiles: Mapping[TileKey, Sequence[MapElement]],
    grid: TileGrid,
    config: StitchConfig | None = None,
) -> list[StitchedFeature]:
    """Re-stitch after re-fusing some tiles: ``new_tiles`` replaces those tiles' outputs.

    Rule: let ``R`` be the re-fused tiles (the keys of ``new_tiles``; an empty list means the tile
    now has nothing). A previous feature is *kept* — the very same object — when it spans no tile
    of ``R`` and its geometry stays farther than ``snap_distance_m`` from every tile of ``R``
    (so it cannot connect to anything new). Every other previous feature is *affected*: its parts
    inside tiles of ``R`` are discarded, its parts in the other tiles are cut per tile and stitched
    again together with the new outputs (so a line whose middle tile was re-fused is rebuilt in one
    piece, and two features a previously empty tile separated are joined). Output sorted as in
    :func:`stitch_tiles`.
    """
    config = config or StitchConfig()
    updated = set(new_tiles)
    if not updated:
        return list(previous)
    boxes = shapely.union_all([shapely.box(*grid.owned_bounds_xy_m(k)) for k in sorted(updated)])
    kept: list[StitchedFeature] = []
    affected: list[StitchedFeature] = []
    geoms = [element_geometry(f.element) for f in previous]
    near = (
        shapely.dwithin(np.array(geoms, dtype=object), boxes, config.snap_distance_m)
        if geoms
        else np.zeros(0, dtype=bool)
    )
    for feature, is_near in zip(previous, near.tolist(), strict=True):
        (affected if is_near or feature.tiles & updated else kept).append(feature)

    lines: list[_Piece] = []
    polys: list[_Piece] = []
    old_parts: dict[TileKey, list[tuple[MapElement, int]]] = {}
    for n, feature in enumerate(affected):
        for key in grid.keys_near_elements([feature.element], grid.tile_size_m / 8) - updated:
            old_parts.setdefault(key, []).append((feature.element, n))
    for key in sorted(old_parts):
        elements, origins = zip(*old_parts[key], strict=True)
        _cut_to_tile(elements, key, grid, lines, polys, origins)
    n = len(affected)
    for key in sorted(updated):
        elements = new_tiles[key]
        _cut_to_tile(elements, key, grid, lines, polys, range(n, n + len(elements)))
        n += len(elements)
    rebuilt = _stitch_pieces(lines, polys, grid, config)
    return sorted(kept + rebuilt, key=_feature_sort_key)


# --------------------------------------------------------------------------------------------
# Cutting to tiles
# --------------------------------------------------------------------------------------------


def _cut_to_tile(
    elements: Iterable[MapElement],
    key: TileKey,
    grid: TileGrid,
    lines: list[_Piece],
    polys: list[_Piece],
    origins: Sequence[int],
) -> None:
    """Append the parts of a tile's elements inside the tile proper (half-open) to the lists;
    ``origins`` (one id per element) tags the pieces with the element they were cut from."""
    x0, y0, x1, y1 = grid.owned_bounds_xy_m(key)
    box = shapely.box(x0, y0, x1, y1)
    for e, origin in zip(elements, origins, strict=True):
        if e.category.is_polygon:
            if len(e.xy_m) < 3:
                continue
            poly = shapely.make_valid(shapely.Polygon(e.xy_m))
            for part in shapely.get_parts(shapely.intersection(poly, box)):
                if isinstance(part, shapely.Polygon) and part.area > 0:
                    polys.append(
                        _Piece(e.category, ccw_exterior(part), key, e.score, False, origin, e.n_tours, e.n_sensed)
                    )
            continue
        if len(e.xy_m) < 2:
            continue
        line = shapely.LineString(e.xy_m)
        if line.length <= 0:
            continue
        loop = is_closed_loop(e.xy_m)
        if loop and shapely.contains_properly(box, line):
            lines.append(
                _Piece(
                    e.category, np.asarray(e.xy_m, dtype=np.float64), key, e.score, True, origin, e.n_tours, e.n_sensed
                )
            )
            continue
        merged = shapely.line_merge(shapely.intersection(line, box), directed=True)
        for part in shapely.get_parts(merged):
            if not isinstance(part, shapely.LineString) or part.length <= 0:
                continue
            # a piece ending where it starts is a loop only when it is the whole looped element;
            # otherwise the intersection noded the line where it crosses itself
            whole = loop and abs(part.length - line.length) <= _EXACT_M
            for xy in _drop_max_edge_segments(np.asarray(part.coords, dtype=np.float64), x1, y1):
                lines.append(
                    _Piece(e.category, xy, key, e.score, whole and is_closed_loop(xy), origin, e.n_tours, e.n_sensed)
                )


def _drop_max_edge_segments(xy: FloatArray, x1: float, y1: float) -> list[FloatArray]:
    """Split a polyline where its segments lie exactly on the max-x / max-y tile edge, which the
    neighbour owns (half-open tiles); the remaining runs of >= 1 segment."""
    on_edge = ((xy[:-1, 0] == x1) & (xy[1:, 0] == x1)) | ((xy[:-1, 1] == y1) & (xy[1:, 1] == y1))
    if not on_edge.any():
        return [xy]
    keep = np.flatnonzero(~on_edge)
    if keep.size == 0:
        return []
    runs = np.split(keep, np.flatnonzero(np.diff(keep) != 1) + 1)
    return [xy[r[0] : r[-1] + 2] for r in runs]


# --------------------------------------------------------------------------------------------
# Stitching
# --------------------------------------------------------------------------------------------


def _piece_sort_key(p: _Piece) -> tuple[object, ...]:
    first, last = p.xy_m[0], p.xy_m[-1]
    return (
        CATEGORIES.index(p.category),
        p.tile,
        float(first[0]),
        float(first[1]),
        float(last[0]),
        float(last[1]),
        len(p.xy_m),
        p.score,
    )


def _feature_sort_key(f: StitchedFeature) -> tuple[object, ...]:
    xy = f.element.xy_m
    return (
        CATEGORIES.index(f.element.category),
        min(f.tiles) if f.tiles else TileKey("", 0, 0),
        float(xy[:, 0].min()),
        float(xy[:, 1].min()),
        float(xy[:, 0].max()),
        float(xy[:, 1].max()),
        len(xy),
    )


def _stitch_pieces(
    lines: list[_Piece], polys: list[_Piece], grid: TileGrid, config: StitchConfig
) -> list[StitchedFeature]:
    lines = sorted(lines, key=_piece_sort_key)
    polys = sorted(polys, key=_piece_sort_key)
    out: list[StitchedFeature] = []
    for cat in CATEGORIES:
        if cat.is_polygon:
            out.extend(_union_crossings([p for p in polys if p.category is cat], config))
        else:
            pieces = _drop_border_duplicates([p for p in lines if p.category is cat], grid, config)
            out.extend(_join_lines(pieces, config))
    return sorted(out, key=_feature_sort_key)


def _drop_border_duplicates(pieces: list[_Piece], grid: TileGrid, config: StitchConfig) -> list[_Piece]:
    """Drop pieces that lie in a border band and repeat another tile's piece (one category)."""
    snap = config.snap_distance_m
    if len(pieces) < 2 or snap <= 0:
        return pieces
    band = []
    for i, p in enumerate(pieces):
        x0, y0, x1, y1 = grid.owned_bounds_xy_m(p.tile)
        x, y = p.xy_m[:, 0], p.xy_m[:, 1]
        if min((x - x0).max(), (x1 - x).max(), (y - y0).max(), (y1 - y).max()) <= snap:
            band.append(i)
    if not band:
        return pieces
    geoms = np.array([shapely.LineString(p.xy_m) for p in pieces], dtype=object)
    tree = shapely.STRtree(geoms)
    dropped = np.zeros(len(pieces), dtype=bool)
    for i in sorted(band, key=lambda j: (float(geoms[j].length), j)):
        others = [
            j
            for j in tree.query(geoms[i], predicate="dwithin", distance=snap).tolist()
            if j != i and not dropped[j] and pieces[j].tile != pieces[i].tile and pieces[j].origin != pieces[i].origin
        ]
        if not others:
            continue
        # Flat caps: a piece merely continuing this one past its ends does not cover it.
        zone = shapely.buffer(geoms[i], snap, cap_style="flat")
        covered = shapely.union_all(shapely.intersection(geoms[others], zone)).length
        if covered >= config.dedupe_cover_fraction * geoms[i].length:
            dropped[i] = True
    return [p for p, d in zip(pieces, dropped.tolist(), strict=True) if not d]


def _end_directions(pieces: list[_Piece], reach_m: float) -> FloatArray:
    """(2P, 2) outward unit directions at each piece's start (row 2i) and end (row 2i+1)."""
    out = np.zeros((2 * len(pieces), 2))
    for i, p in enumerate(pieces):
        out[2 * i] = -end_direction(p.xy_m, reach_m)
        out[2 * i + 1] = -end_direction(p.xy_m, reach_m, at_end=True)
    return out


def _join_partners(pieces: list[_Piece], config: StitchConfig) -> tuple[IntArray, BoolArray]:
    """(2P,) the end each piece end (2i start, 2i+1 end) is joined to, or -1; (2P,) whether that
    join re-joins two pieces cut from the same element or previous feature at their shared point
    (an *exact* joint: joined whatever the angle and tile, first, straightest first; not smoothed).
    Other joins need ends of different tiles (module docstring, step 3)."""
    partner = np.full(2 * len(pieces), -1, dtype=np.int64)
    exact = np.zeros(2 * len(pieces), dtype=bool)
    open_idx = [i for i, p in enumerate(pieces) if not p.closed]
    if len(open_idx) < 2:
        return partner, exact
    ends = np.array([2 * i + s for i in open_idx for s in (0, 1)], dtype=np.int64)
    xy = np.array([pieces[e // 2].xy_m[0 if e % 2 == 0 else -1] for e in ends])
    radius = max(config.snap_distance_m, config.max_end_gap_m)
    pairs = cKDTree(xy).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return partner, exact
    a, b = ends[pairs[:, 0]], ends[pairs[:, 1]]
    tiles = np.array([pieces[e // 2].tile for e in ends], dtype=object)
    origin = np.array([pieces[e // 2].origin for e in ends], dtype=np.int64)
    dist = np.hypot(*(xy[pairs[:, 0]] - xy[pairs[:, 1]]).T)
    same = (origin[pairs[:, 0]] == origin[pairs[:, 1]]) & (dist <= _EXACT_M)
    dirs = _end_directions(pieces, config.direction_reach_m)
    cos = -(dirs[a] * dirs[b]).sum(axis=1)
    ok = cos >= math.cos(math.radians(config.max_join_angle_deg)) - 1e-12
    # beyond the snap distance, only ends that continue each other's line (shallow crossings)
    gap = xy[pairs[:, 1]] - xy[pairs[:, 0]]
    lateral = np.maximum(np.abs(cross_2d(dirs[a], gap)), np.abs(cross_2d(dirs[b], gap)))
    ok &= (dist <= config.snap_distance_m) | ((dist <= config.max_end_gap_m) & (lateral <= config.lateral_snap_m))
    ok = same | (ok & (tiles[pairs[:, 0]] != tiles[pairs[:, 1]]))
    a, b, dist, same, cos = a[ok], b[ok], dist[ok], same[ok], cos[ok]
    # exact joints first (straightest first: a line crossing itself), then by distance
    order = np.lexsort((b, a, np.where(same, -cos, dist), ~same))
    for k in order.tolist():  # sequential: each join uses up two ends
        ea, eb = int(a[k]), int(b[k])
        if partner[ea] < 0 and partner[eb] < 0:
            partner[ea], partner[eb] = eb, ea
            exact[ea] = exact[eb] = bool(same[k])
    return partner, exact


def _join_lines(pieces: list[_Piece], config: StitchConfig) -> list[StitchedFeature]:
    """Join the pieces of one line category into chains -> features."""
    if not pieces:
        return []
    partner, exact = _join_partners(pieces, config)
    visited = np.zeros(len(pieces), dtype=bool)
    out: list[StitchedFeature] = []
    # Open chains from their free ends first, then the cycles left over (order = piece order).
    starts = [
        (i, 0 if partner[2 * i] < 0 else 1)
        for i, p in enumerate(pieces)
        if not p.closed and (partner[2 * i] < 0 or partner[2 * i + 1] < 0)
    ]
    starts += [(i, 0) for i in range(len(pieces))]
    for i, side in starts:
        if visited[i]:
            continue
        if pieces[i].closed:
            visited[i] = True
            members, xy, joints, closed = [pieces[i]], pieces[i].xy_m, [], True
        else:
            chain = _walk_chain(pieces, partner, exact, visited, (i, side), config.direction_reach_m)
            members, xy, joints, closed = chain
        feature = _chain_feature(members, xy, joints, closed, config)
        if feature is not None:
            out.append(feature)
    return out


def _walk_chain(
    pieces: list[_Piece],
    partner: IntArray,
    exact: BoolArray,
    visited: BoolArray,
    start: tuple[int, int],
    reach_m: float,
) -> tuple[list[_Piece], FloatArray, list[FloatArray], bool]:
    """Follow joins from ``start = (piece, side)`` (side 0: its start, 1: its end): members, coordinates
    (joined ends replaced by their midpoint), the joints to smooth and whether the chain closed."""
    members: list[_Piece] = []
    joints: list[FloatArray] = []
    xy = np.zeros((0, 2))
    i, entry = start[0], 2 * start[0] + start[1]
    while True:
        visited[i] = True
        members.append(pieces[i])
        pts = pieces[i].xy_m if entry % 2 == 0 else pieces[i].xy_m[::-1]
        if len(xy) == 0:
            xy = pts.copy()
        elif exact[entry]:
            xy = np.concatenate([xy[:-1], pts])
        else:
            xy, m = _splice(xy, pts, reach_m)
            joints.append(m)
        nxt = int(partner[entry ^ 1])
        if nxt < 0:
            return members, xy, joints, False
        if visited[nxt // 2]:
            # Every end has at most one partner, so a visited partner is the chain's entry end:
            # the loop closes at the midpoint of the chain's two ends.
            m = 0.5 * (xy[0] + xy[-1])
            ring = np.concatenate([[m], xy[1:-1], [m]])
            if not exact[nxt]:
                ring = _trim_overshoot(_trim_overshoot(ring, reach_m)[::-1], reach_m)[::-1]
                joints.append(m)
            return members, ring, joints, True
        i, entry = nxt // 2, nxt


def _splice(head: FloatArray, tail: FloatArray, reach_m: float) -> tuple[FloatArray, FloatArray]:
    """``head`` then ``tail``, their joined ends replaced by the midpoint ``m``; returns (xy, m)."""
    m = 0.5 * (head[-1] + tail[0])
    a = _trim_overshoot(np.concatenate([head[:-1], [m]]), reach_m)
    b = _trim_overshoot(np.concatenate([tail[:0:-1], [m]]), reach_m)
    return np.concatenate([a, b[-2::-1]]), m


def _trim_overshoot(xy: FloatArray, reach_m: float) -> FloatArray:
    """Drop the vertices just before the last one (the joint) that lie beyond it along the line's
    direction there (overlapping ends would otherwise run past the joint and back)."""
    if len(xy) < 3:
        return xy
    m = xy[-1]
    back = xy[-2::-1]  # earlier vertices, nearest to the joint first
    d = np.hypot(*(back - m).T)
    far = d >= reach_m
    k = int(np.argmax(far)) if far.any() else len(back) - 1
    u = m - back[k]
    beyond = (back[:k] - m) @ u > 0  # back[k] itself is never beyond
    n_trim = int(np.argmin(beyond)) if not beyond.all() else k
    return np.concatenate([xy[: len(xy) - 1 - n_trim], xy[-1:]]) if n_trim else xy


def _chain_feature(
    members: list[_Piece], xy: FloatArray, joints: list[FloatArray], closed: bool, config: StitchConfig
) -> StitchedFeature | None:
    for m in joints:
        xy = _smooth_joint(xy, m, closed, config)
    length = polyline_length(xy)
    if len(xy) < 2 or length < config.min_length_m or (closed and len(xy) < 4):
        return None
    lengths = np.array([polyline_length(p.xy_m) for p in members])
    scores = np.array([p.score for p in members])
    score = float((lengths * scores).sum() / lengths.sum()) if lengths.sum() > 0 else float(scores.mean())
    element = MapElement(members[0].category, xy, score, *_support(members))
    return StitchedFeature(element, frozenset(p.tile for p in members), len(members))


def _support(members: Sequence[_Piece]) -> tuple[int, int]:
    """A stitched feature's (n_tours, n_sensed): the most of any of its pieces (tours are not
    identified across tiles, so a sum would count one tour once per tile)."""
    return max(p.n_tours for p in members), max(p.n_sensed for p in members)


def _smooth_joint(xy: FloatArray, m: FloatArray, closed: bool, config: StitchConfig) -> FloatArray:
    """Douglas-Peucker the vertices within ``joint_window_m`` of the vertex nearest to the joint
    ``m`` (at ``joint_tolerance_m``); the window's end vertices stay. A closed loop (last vertex =
    first) is rotated first so that the joint is in its middle."""
    if len(xy) < 3 or config.joint_tolerance_m <= 0:
        return xy
    pts = xy
    if closed:
        ring = xy[:-1]
        shift = len(ring) // 2 - int(np.argmin(np.hypot(*(ring - m).T)))
        ring = np.roll(ring, shift, axis=0)
        pts = np.concatenate([ring, ring[:1]])
    j = int(np.argmin(np.hypot(*(pts - m).T)))
    s = cumulative_length(pts)
    before = np.flatnonzero(s[: j + 1] <= s[j] - config.joint_window_m)
    after = np.flatnonzero(s[j:] >= s[j] + config.joint_window_m)
    i0 = int(before[-1]) if before.size else 0
    i1 = j + int(after[0]) if after.size else len(pts) - 1
    if i1 - i0 < 2:
        return pts
    window = shapely.simplify(shapely.LineString(pts[i0 : i1 + 1]), config.joint_tolerance_m)
    sub = np.asarray(shapely.get_coordinates(window), dtype=np.float64)
    if len(sub) < 2:
        return pts
    return np.concatenate([pts[:i0], sub, pts[i1 + 1 :]])


def _union_crossings(parts: list[_Piece], config: StitchConfig) -> list[StitchedFeature]:
    """Group crossing parts of different tiles closer than ``polygon_snap_m`` and union them."""
    if not parts:
        return []
    geoms = np.array([shapely.Polygon(p.xy_m) for p in parts], dtype=object)
    tree = shapely.STRtree(geoms)
    i, j = tree.query(geoms, predicate="dwithin", distance=config.polygon_snap_m)
    tiles = np.array([p.tile for p in parts], dtype=object)
    ok = (i < j) & (tiles[i] != tiles[j])
    n = len(parts)
    adj = sparse.coo_matrix((np.ones(int(ok.sum())), (i[ok], j[ok])), shape=(n, n))
    _, labels = csgraph.connected_components(adj, directed=False)
    out: list[StitchedFeature] = []
    for label in np.unique(labels).tolist():  # labels follow the (canonical) part order
        idx = np.flatnonzero(labels == label)
        group = [parts[k] for k in idx.tolist()]
        if len(idx) == 1:
            poly: shapely.Geometry = geoms[idx[0]]
        else:
            poly = _closed_union(geoms[idx], config)
        for piece in shapely.get_parts(poly):
            if not isinstance(piece, shapely.Polygon) or piece.area < config.min_crossing_area_m2:
                continue
            xy = ccw_exterior(piece)
            if len(xy) < 3:
                continue
            areas = np.array([g.area for g in geoms[idx]])
            score = float((areas * np.array([p.score for p in group])).sum() / areas.sum())
            out.append(
                StitchedFeature(
                    MapElement(Category.PED_CROSSING, xy, score, *_support(group)),
                    frozenset(p.tile for p in group),
                    len(group),
                )
            )
    return out


def _closed_union(geoms: np.ndarray, config: StitchConfig) -> shapely.Geometry:
    """Union with a morphological closing of radius ``polygon_snap_m``, then rectangle snapping or
    light simplification."""
    r = config.polygon_snap_m
    grown = shapely.union_all(shapely.buffer(geoms, r, join_style="mitre"))
    poly = shapely.make_valid(shapely.buffer(grown, -r, join_style="mitre")) if r > 0 else grown
    out = []
    for part in shapely.get_parts(poly):
        if not isinstance(part, shapely.Polygon) or part.is_empty:
            continue
        part = shapely.Polygon(part.exterior)  # crossings have no holes
        legs = split_legs(
            part,
            config.crossing_leg_probe_m,
            LEG_CELL_M,
            config.crossing_rect_fill,
            config.min_crossing_area_m2,
            config.crossing_epsilon_m,
        )
        if len(legs) > 1:
            out.extend(legs)
            continue
        rect = shapely.oriented_envelope(part)
        if rect.area > 0 and part.area >= config.crossing_rect_fill * rect.area:
            part = rectangle_of_area(rect, part.area)
        else:
            part = shapely.simplify(part, config.crossing_epsilon_m)
        out.append(part)
    return shapely.GeometryCollection(out) if out else shapely.GeometryCollection()
