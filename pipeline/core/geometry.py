"""Polyline and ring geometry, and 2-D affine transforms: the one home for both.

Every function works in whatever metric frame its input is in (CRS metres, ego metres or
pixels); names say metres because that is the usual case. Arrays are (N, 2) vertices. A *ring*
here is an outline given without its repeated first vertex unless a docstring says otherwise.

Batched ("grouped") variants process many polylines at once: their vertices are concatenated
and ``group`` (sorted, contiguous ids) says which polyline each vertex belongs to; segments
between two groups do not count.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
import shapely
import shapely.affinity
from scipy.spatial import cKDTree

from pipeline.core.elements import FloatArray

IntArray = npt.NDArray[np.int64]

# --------------------------------------------------------------------------------------------
# Arc length
# --------------------------------------------------------------------------------------------


def cumulative_length(xy_m: FloatArray) -> FloatArray:
    """(N,) arc length of each vertex from the first one (0 for the first; empty for no vertex)."""
    seg = np.diff(xy_m, axis=0)
    out = np.zeros(len(xy_m))
    np.cumsum(np.hypot(seg[:, 0], seg[:, 1]), out=out[1:])
    return out


def polyline_length(xy_m: FloatArray) -> float:
    """Total length of a polyline (sum of its segment lengths); 0 below two vertices."""
    if len(xy_m) < 2:
        return 0.0
    return float(np.hypot(*np.diff(xy_m, axis=0).T).sum())


def grouped_cumulative_length(xy_m: FloatArray, group: IntArray) -> FloatArray:
    """Cumulative length over all vertices of many polylines, not counting the jumps between groups."""
    if len(xy_m) < 2:
        return np.zeros(len(xy_m))
    seg = np.hypot(*np.diff(xy_m, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(np.where(group[1:] == group[:-1], seg, 0.0))])


def grouped_arc_length(xy_m: FloatArray, group: IntArray) -> FloatArray:
    """Arc length of each vertex from the first vertex of its group (sorted ``group`` ids)."""
    cum = grouped_cumulative_length(xy_m, group)
    return cum - cum[np.searchsorted(group, group)]


def points_at(xy_m: FloatArray, at_m: FloatArray, cum_m: FloatArray | None = None) -> FloatArray:
    """(K, 2) points at arc lengths ``at_m`` (clamped to the line) along a polyline.

    ``cum_m`` is :func:`cumulative_length` of ``xy_m`` when the caller already has it.
    """
    cum = cumulative_length(xy_m) if cum_m is None else cum_m
    return np.column_stack([np.interp(at_m, cum, xy_m[:, 0]), np.interp(at_m, cum, xy_m[:, 1])])


def cut_polyline(xy_m: FloatArray, start_m: float, end_m: float, min_gap_m: float = 0.0) -> FloatArray:
    """The part of a polyline between arc lengths ``start_m`` and ``end_m`` (clamped to the line).

    The ends are interpolated; the vertices strictly between them are kept, except those within
    ``min_gap_m`` of a cut (which would make a tiny end segment). At least two vertices
    (both the same point when the cut is empty).
    """
    cum = cumulative_length(xy_m)
    start = min(max(start_m, 0.0), float(cum[-1]))
    end = min(max(end_m, start), float(cum[-1]))
    inner = xy_m[(cum > start + min_gap_m) & (cum < end - min_gap_m)]
    ends = points_at(xy_m, np.array([start, end]), cum)
    return np.concatenate([ends[:1], inner, ends[1:]], axis=0)


# --------------------------------------------------------------------------------------------
# Vertices: repeated vertices, densify, resample
# --------------------------------------------------------------------------------------------


def drop_repeated(xy_m: FloatArray, tol_m: float = 0.0) -> FloatArray:
    """Drop every vertex within ``tol_m`` of its predecessor (``tol_m = 0``: exact repeats only)."""
    if len(xy_m) < 2:
        return xy_m
    seg = np.hypot(*np.diff(xy_m, axis=0).T)
    return xy_m[np.concatenate([[True], seg > tol_m])]


def _densify_plan(seg: FloatArray, same: npt.NDArray[np.bool_], max_step_m: float) -> tuple[IntArray, FloatArray]:
    """Per output vertex (but the last), the segment it lies on and its fraction along it: each
    segment of length L is cut into ``ceil(L / max_step_m)`` equal steps (one step for segments
    that join two groups, ``same`` False)."""
    n = np.where(same, np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / max_step_m)), 1).astype(np.int64)
    idx = np.repeat(np.arange(len(seg)), n)
    frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    return idx, np.where(same[idx], frac, 0.0)


def densify(xy_m: FloatArray, max_step_m: float) -> FloatArray:
    """Insert vertices so that no segment is longer than ``max_step_m``; the input vertices stay
    (an input with fewer than two vertices is returned as is)."""
    if len(xy_m) < 2:
        return xy_m
    seg = np.diff(xy_m, axis=0)
    idx, frac = _densify_plan(seg, np.ones(len(seg), dtype=bool), max_step_m)
    return np.concatenate([xy_m[idx] + seg[idx] * frac[:, None], xy_m[-1:]], axis=0)


def grouped_densify(xy_m: FloatArray, group: IntArray, max_step_m: float) -> tuple[FloatArray, IntArray]:
    """:func:`densify` for many polylines at once; returns the vertices and their group ids."""
    if len(xy_m) < 2:
        return xy_m, group
    seg = np.diff(xy_m, axis=0)
    idx, frac = _densify_plan(seg, group[1:] == group[:-1], max_step_m)
    out = np.concatenate([xy_m[idx] + seg[idx] * frac[:, None], xy_m[-1:]], axis=0)
    return out, np.concatenate([group[idx], group[-1:]])


def densify_with_tangents(
    polylines: Sequence[FloatArray], max_step_m: float, tol_m: float = 1e-9
) -> tuple[FloatArray, FloatArray, IntArray]:
    """:func:`densify` many polylines, with the unit direction of the segment under each vertex.

    Segments not longer than ``tol_m`` are dropped first, so a polyline without a longer segment
    contributes no vertex. Returns (N, 2) vertices, (N, 2) unit tangents (a polyline's last
    vertex takes its last segment's) and (N,) index of the polyline each vertex belongs to.
    """
    if not polylines:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    counts = np.array([len(p) for p in polylines], dtype=np.int64)
    verts = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines])
    owner = np.repeat(np.arange(len(polylines)), counts)
    seg = np.diff(verts, axis=0)
    same = owner[1:] == owner[:-1]
    keep = np.concatenate([[True], ~same | (np.hypot(seg[:, 0], seg[:, 1]) > tol_m)])
    verts, owner = verts[keep], owner[keep]
    # polylines left with a single vertex contribute nothing
    sizes = np.bincount(owner, minlength=len(polylines))
    keep = sizes[owner] >= 2
    verts, owner = verts[keep], owner[keep]
    if len(verts) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    seg = np.diff(verts, axis=0)
    same = owner[1:] == owner[:-1]
    idx, frac = _densify_plan(seg, same, max_step_m)
    xy = np.concatenate([verts[idx] + seg[idx] * frac[:, None], verts[-1:]])
    # the vertex at a group change (and the very last) closes its polyline: its last segment
    on_seg = np.where(same, np.arange(len(seg)), np.arange(len(seg)) - 1)
    tangent_seg = np.concatenate([on_seg[idx], [len(seg) - 1]])
    direction = seg / np.hypot(seg[:, 0], seg[:, 1])[:, None].clip(min=np.finfo(float).tiny)
    return xy, direction[tangent_seg], np.concatenate([owner[idx], owner[-1:]])


def resample_polyline(xy_m: FloatArray, n_points: int, closed: bool = False) -> FloatArray:
    """(N, 2) vertices -> (n_points, 2) points evenly spaced by arc length.

    An open polyline keeps both end points; a ``closed`` ring (given without its repeated first
    vertex) is sampled at ``k * L / n_points`` from its first vertex, so no point is doubled.
    A zero-length input yields ``n_points`` copies of its first vertex. Raises ``ValueError`` on
    no vertices or ``n_points < 2``.
    """
    pts = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        raise ValueError("cannot resample an empty polyline")
    if n_points < 2:
        raise ValueError(f"n_points must be >= 2, got {n_points}")
    if closed:
        pts = np.concatenate([pts, pts[:1]], axis=0)
    cum = cumulative_length(pts)
    total = float(cum[-1])
    if total <= 0.0:
        return np.repeat(pts[:1], n_points, axis=0)
    return points_at(pts, np.linspace(0.0, total, n_points, endpoint=not closed), cum)


def resample_by_step(xy_m: FloatArray, max_step_m: float) -> FloatArray:
    """The fewest points evenly spaced by arc length with steps of at most ``max_step_m``, both
    ends kept (at least two points; a zero-length input gives two copies of its first vertex)."""
    cum = cumulative_length(xy_m)
    total = float(cum[-1])
    n = max(1, math.ceil(total / max_step_m))
    return points_at(xy_m, np.linspace(0.0, total, n + 1), cum)


def project_onto_polyline(xy_m: FloatArray, points_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Orthogonal projections (N, 2) of points onto a polyline of at least one vertex, and their
    arc lengths (N,).

    Looks at the nearest vertex and its two adjacent segments only (exact unless the line comes
    back close to itself); a one-vertex line projects everything onto that vertex.
    """
    n = len(points_m)
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0)
    if len(xy_m) == 1:
        return np.tile(xy_m[0], (n, 1)), np.zeros(n)
    s_path = cumulative_length(xy_m)
    _, v = cKDTree(xy_m).query(points_m)
    best_xy = xy_m[v].copy()
    best_s = s_path[v].copy()
    best_d = np.hypot(*(points_m - best_xy).T)
    for seg_start in (v - 1, v):
        ok = (seg_start >= 0) & (seg_start < len(xy_m) - 1)
        i0 = np.clip(seg_start, 0, len(xy_m) - 2)
        a, b = xy_m[i0], xy_m[i0 + 1]
        ab = b - a
        len2 = np.maximum((ab**2).sum(axis=1), 1e-12)
        t = np.clip(((points_m - a) * ab).sum(axis=1) / len2, 0.0, 1.0)
        proj = a + ab * t[:, None]
        d = np.hypot(*(points_m - proj).T)
        better = ok & (d < best_d)
        best_xy[better] = proj[better]
        best_s[better] = s_path[i0[better]] + t[better] * np.sqrt(len2[better])
        best_d[better] = d[better]
    return best_xy, best_s


def grouped_resample(
    coords: FloatArray,
    group: IntArray,
    n_groups: int,
    closed: bool,
    cut: FloatArray,
    n_points: IntArray | None,
) -> tuple[FloatArray, IntArray]:
    """Truncate and resample many polylines (or closed rings) in one pass.

    Args:
        coords: (V, 2) vertices of all parts, grouped by the sorted ids ``group`` in
            ``[0, n_groups)``, every group non-empty; rings repeat their first vertex.
        closed: rings: no truncation, output without the repeated vertex.
        cut: (n_groups, 2) fraction of each polyline's length removed at its start and end.
        n_points: (n_groups,) output vertex counts (evenly spaced by arc length, polyline ends
            kept, rings starting at their first vertex), or ``None`` to keep the vertices
            (polylines: interpolated new ends plus the vertices between them).

    Returns:
        ``(points, counts)``: (P, 2) output vertices of all parts in group order and (n_groups,)
        vertices per part.
    """
    ids = np.arange(n_groups)
    # one monotonic coordinate over all parts: arc length, parts separated by 1 m gaps
    g = grouped_cumulative_length(coords, group) + group
    first = np.searchsorted(group, ids)
    last = np.searchsorted(group, ids, side="right") - 1
    g0, length = g[first], g[last] - g[first]
    if closed and n_points is None:
        keep = np.ones(len(coords), dtype=bool)
        keep[last] = False
        return coords[keep], last - first
    start = np.zeros(n_groups) if closed else cut[:, 0] * length
    end = length if closed else (1.0 - cut[:, 1]) * length
    if n_points is not None:
        part = np.repeat(ids, n_points)
        j = np.arange(n_points.sum()) - np.repeat(np.cumsum(n_points) - n_points, n_points)
        denom = n_points if closed else np.maximum(n_points - 1, 1)
        at = g0[part] + start[part] + (end - start)[part] * j / denom[part]
        counts = n_points
    else:
        inner = (g > (g0 + start)[group]) & (g < (g0 + end)[group])
        at = np.concatenate([g0 + start, g[inner], g0 + end])
        part = np.concatenate([ids, group[inner], ids])
        order = np.argsort(at, kind="stable")
        at, part = at[order], part[order]
        counts = np.bincount(part, minlength=n_groups)
    return points_at(coords, at, g), counts


# --------------------------------------------------------------------------------------------
# Directions
# --------------------------------------------------------------------------------------------


def unit(v: FloatArray) -> FloatArray:
    """Unit vectors along the last axis; a zero vector stays zero."""
    norm = np.hypot(v[..., 0], v[..., 1])[..., None]
    return np.divide(v, norm, out=np.zeros_like(v, dtype=np.float64), where=norm > 0)


def angle_between_deg(u: FloatArray, v: FloatArray) -> float:
    """Angle between two unit vectors, degrees in [0, 180]; 0 when either is zero."""
    if not (u.any() and v.any()):
        return 0.0
    return math.degrees(math.acos(float(np.clip(np.dot(u, v), -1.0, 1.0))))


def wrap_360(deg: FloatArray) -> FloatArray:
    """Degrees into [0, 360) (``np.mod`` alone can return 360.0 for tiny negatives)."""
    wrapped = np.mod(deg, 360.0)
    return np.where(wrapped >= 360.0, 0.0, wrapped)


def cross_2d(u: FloatArray, v: FloatArray) -> FloatArray:
    """z component of the cross product of (..., 2) vectors."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def end_direction(
    xy_m: FloatArray, reach_m: float, at_end: bool = False, short_line: Literal["farthest", "end"] = "farthest"
) -> FloatArray:
    """Unit direction into a polyline from its start (or, ``at_end``, from its end) over a reach.

    The chord from the end vertex to the first vertex at least ``reach_m`` away from it, pointing
    into the line. When no vertex is that far: to the farthest vertex (``short_line="farthest"``)
    or to the other end (``"end"``: the direction of the whole line). Zero for a line of one point.
    """
    pts = xy_m[::-1] if at_end else xy_m
    d = np.hypot(*(pts - pts[0]).T)
    far = d >= reach_m
    fallback = int(np.argmax(d)) if short_line == "farthest" else len(pts) - 1
    k = int(np.argmax(far)) if far.any() else fallback
    return unit(pts[k] - pts[0])


# --------------------------------------------------------------------------------------------
# Rings
# --------------------------------------------------------------------------------------------


def is_closed_loop(xy_m: FloatArray) -> bool:
    """Whether a vertex sequence is a closed loop: at least 4 vertices, the last equal to the first."""
    return len(xy_m) >= 4 and bool(np.array_equal(xy_m[0], xy_m[-1]))


def is_ccw(ring_xy: FloatArray) -> bool:
    """Whether a ring (with or without its repeated first vertex) runs counter-clockwise
    (x right, y up); ``False`` for a flat ring. GEOS ``isCCW``, valid rings only."""
    return bool(shapely.is_ccw(shapely.linearrings(ring_xy)))


def oriented_ring(ring_xy: FloatArray, ccw: bool = True) -> FloatArray:
    """A ring without its repeated first vertex, counter-clockwise (or clockwise, ``ccw=False``)
    with y up; reversed as ``ring[::-1]`` when it runs the other way."""
    return ring_xy if is_ccw(ring_xy) == ccw else ring_xy[::-1].copy()


def ccw_exterior(polygon: shapely.Polygon) -> FloatArray:
    """The exterior vertices of a polygon, counter-clockwise (:func:`shapely.orient_polygons`),
    without the repeated first vertex."""
    return np.asarray(shapely.orient_polygons(polygon).exterior.coords, dtype=np.float64)[:-1]


def rectangle_of_area(rect: shapely.Polygon, area: float) -> shapely.Polygon:
    """``rect`` (a minimum rotated rectangle, ``rect.area > 0``) scaled about its centre to
    ``area``, with the same orientation and aspect ratio. Crossings are snapped to it: the
    envelope of a traced outline hugs the outermost pixel corners of its slanted edges."""
    f = math.sqrt(area / rect.area)
    return shapely.affinity.scale(rect, f, f, origin=rect.centroid)


def hole_free_pieces(polygon: shapely.Polygon) -> list[shapely.Polygon]:
    """Cut a polygon with holes into hole-free polygons of the same union (same frame).

    Each hole is split by a vertical line through an interior point of it; the polygon is
    intersected with the strips between those lines. A polygon without holes is returned as is.
    """
    if not polygon.interiors:
        return [polygon]
    xmin, ymin, xmax, ymax = polygon.bounds
    cuts = sorted({shapely.Polygon(ring).representative_point().x for ring in polygon.interiors})
    edges = np.array([xmin - 1.0, *cuts, xmax + 1.0])
    strips = shapely.box(edges[:-1], ymin - 1.0, edges[1:], ymax + 1.0)
    pieces = shapely.get_parts(shapely.intersection(polygon, strips))
    return [p for p in pieces if isinstance(p, shapely.Polygon) and not p.is_empty and p.area > 0.0]


# --------------------------------------------------------------------------------------------
# Affine transforms
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Affine2D:
    """2-D affine maps ``y = linear @ x + translation``, one or a batch of them.

    Attributes:
        linear: (..., 2, 2) linear parts.
        translation: (..., 2) translations, same batch shape.

    Name an instance after what it maps, ``target_from_source`` (``world_from_ego``).
    """

    linear: FloatArray
    translation: FloatArray

    def __post_init__(self) -> None:
        if self.linear.shape[-2:] != (2, 2) or self.translation.shape != self.linear.shape[:-1]:
            raise ValueError(
                f"linear (..., 2, 2) and translation (..., 2) must share a batch shape, got "
                f"{self.linear.shape} and {self.translation.shape}"
            )

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.linear.shape[:-2])

    def __len__(self) -> int:
        if not self.batch_shape:
            raise TypeError("a single Affine2D has no length")
        return self.batch_shape[0]

    def __getitem__(self, index: int | slice | npt.NDArray[np.integer] | npt.NDArray[np.bool_]) -> Affine2D:
        """The transforms at ``index`` of the (first) batch axis."""
        return Affine2D(self.linear[index], self.translation[index])

    def apply(self, points: FloatArray) -> FloatArray:
        """Map points.

        One transform: (..., 2) points of any shape. A batch of shape (B...): each transform maps
        its own (K, 2) point set, ``points`` (B..., K, 2) or broadcastable to it (one (K, 2)
        set for all); returns (B..., K, 2).
        """
        if not self.batch_shape:
            return points @ self.linear.T + self.translation
        return np.einsum("...ij,...kj->...ki", self.linear, points) + self.translation[..., None, :]

    def inverse(self) -> Affine2D:
        """The inverse maps (``source_from_target``)."""
        linear = np.linalg.inv(self.linear)
        return Affine2D(linear, -np.einsum("...ij,...j->...i", linear, self.translation))

    def __matmul__(self, other: Affine2D) -> Affine2D:
        """Composition: ``(a @ b).apply(x) == a.apply(b.apply(x))`` (``a`` after ``b``)."""
        return Affine2D(
            self.linear @ other.linear,
            np.einsum("...ij,...j->...i", self.linear, other.translation) + self.translation,
        )
