"""Read a Lanelet2 OSM map (WGS84 lat/lon XML) into a ground-truth :class:`RoadMap`.

Only ``xml.etree`` and pyproj are needed (no Lanelet2 C++ library). Frames: node ``lat``/``lon``
are WGS84 degrees; everything returned is in the metric CRS of the :class:`Projector` (UTM by
default), metres. The class extraction rule is explicit and configurable
(:class:`Lanelet2ClassRule`); ``docs/ground-truth.md`` documents the default and its counts on
the Karlsruhe example map.

Lanelet2 conventions honoured here (``lanelet2_core/doc``):

* A lanelet relation has exactly one ``left`` and one ``right`` way. The ways may be stored in
  either direction; like Lanelet2's ``geometry::align`` we invert them so that the left bound lies
  on the left of the driving direction and both bounds run along it.
* ``one_way`` (``yes``/``no``, also ``true``/``false``) defaults to ``yes``
  (:attr:`Lanelet2ClassRule.one_way_default`).

Lane ids encode their source: ``lane_id = 2 * lanelet_id`` for the lanelet's own direction and
``2 * lanelet_id + 1`` for the reverse lane of a ``one_way=no`` lanelet, so
``lanelet_id = lane_id // 2`` (unique for any OSM id, negative JOSM ids included).

About 730 lines: the reader, the class rule and each of Lanelet2's conventions above (one function
each) belong together; a reader of one convention needs the others' outputs.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from shapely.geometry import LineString, MultiPoint, Polygon

from pipeline.core.elements import Category, FloatArray, MapElement, VectorMap
from pipeline.core.geometry import ccw_exterior, cumulative_length, drop_repeated, points_at
from pipeline.core.projection import Projector
from pipeline.sim.maps.road_map import Lane, RoadMap

log = logging.getLogger(__name__)

IntArray = npt.NDArray[np.int64]

_TRUE = frozenset({"yes", "true", "1"})
_FALSE = frozenset({"no", "false", "0"})


@dataclass(frozen=True, slots=True)
class Lanelet2ClassRule:
    """Which Lanelet2 primitives become which :class:`Category`, and how lanes are built.

    A way "bounds" a lanelet when it is that lanelet's ``left`` or ``right`` member. A lanelet is
    *drivable* when its ``subtype`` is in :attr:`drivable_subtypes` and it is not a crossing
    lanelet (both bounds are crossing markings).

    Attributes:
        drivable_subtypes: lanelet subtypes that count as road surface for dividers/boundaries.
        lane_subtypes: lanelet subtypes that become simulator :class:`Lane` s (cars only).
        divider_types: way ``type`` s that are painted lane lines (any ``subtype``).
        divider_min_drivable_bounds: a divider way must bound at least this many drivable
            lanelets: 1 keeps edge lines (a painted line next to a curb or parking is as visible
            to the onboard model as a lane divider), 2 keeps only the lines between two lanes.
            Free-standing lines (0 bounds) are dividers only in lanelet-free areas (below);
            ``virtual`` ways never are.
        boundary_types: way ``type`` s that are physical road edges.
        boundary_min_drivable_bounds: a boundary way must bound at least this many drivable
            lanelets (curbs of walkways, parking and islands that no lanelet uses are left out).
        uncovered_types: way types that are also kept when they bound no lanelet but lie in a part
            of the map that has no lanelets at all (see ``uncovered_margin_m``). Mappers leave a
            line or curb unreferenced on purpose only where they mapped lanelets; elsewhere (the
            Karlsruhe patch C, the east of patch B) only linestrings were drawn. Barriers (walls,
            fences) are not in the default: away from lanelets they are mostly buildings.
        uncovered_margin_m: a way is "in a part without lanelets" when every point of it is
            farther than this from every lanelet bound. ``None`` disables the fallback.
        merge_chains: join ways of one category end to end where exactly two of them meet at a
            shared end node (a curb split into many ways becomes one polyline).
        crossing_marking_types: way types that paint a crossing's edges.
        crosswalk_subtype: lanelet subtype of crosswalk lanelets.
        crosswalk_requires_marking: keep a crosswalk lanelet only if one of its bounds is a
            crossing marking, or it touches such a crosswalk lanelet (the unmarked piece on a
            traffic island is merged into its neighbours). Unmarked crosswalk lanelets bounded
            by curbs and walls are footpaths beside the road, not painted crossings.
        crosswalk_merge_gap_m: crosswalk lanelet pieces closer than this are merged.
        pair_marking_type: free-standing marking lines that are paired into crossings.
        pair_max_angle_deg: two lines pair only if their directions differ by less than this.
        pair_min_separation_m, pair_max_separation_m: allowed perpendicular distance of the two
            lines of a pair (a crossing's width; the minimum rejects collinear pieces).
        pair_min_overlap: the lines' extents along their direction must overlap by at least
            this fraction of the shorter line (rejects lines that are merely near each other).
        dedupe_iou: a lower-priority crossing is dropped when its IoU with a kept one exceeds
            this...
        dedupe_containment: ... or when this fraction of the smaller of the two is covered.
        min_crossing_area_m2: smaller crossing polygons are dropped as degenerate.
        one_way_default: ``one_way`` value for lanelets without the tag.
        successor_tolerance_m: lane B follows lane A when A's end points (left and right bound)
            are each within this distance of B's start points.
    """

    drivable_subtypes: frozenset[str] = frozenset({"road", "highway", "bicycle_lane"})
    lane_subtypes: frozenset[str] = frozenset({"road", "highway"})
    divider_types: frozenset[str] = frozenset({"line_thin", "line_thick"})
    divider_min_drivable_bounds: int = 1
    boundary_types: frozenset[str] = frozenset({"curbstone", "road_border", "guard_rail", "wall", "fence"})
    boundary_min_drivable_bounds: int = 1
    uncovered_types: frozenset[str] = frozenset({"line_thin", "line_thick", "curbstone", "road_border"})
    uncovered_margin_m: float | None = 50.0
    merge_chains: bool = True
    crossing_marking_types: frozenset[str] = frozenset({"pedestrian_marking", "zebra_marking"})
    crosswalk_subtype: str = "crosswalk"
    crosswalk_requires_marking: bool = True
    crosswalk_merge_gap_m: float = 0.1
    pair_marking_type: str = "pedestrian_marking"
    pair_max_angle_deg: float = 15.0
    pair_min_separation_m: float = 1.5
    pair_max_separation_m: float = 8.0
    pair_min_overlap: float = 0.3
    dedupe_iou: float = 0.3
    dedupe_containment: float = 0.8
    min_crossing_area_m2: float = 0.5
    one_way_default: bool = True
    successor_tolerance_m: float = 0.5


DEFAULT_RULE = Lanelet2ClassRule()


# ----------------------------------------------------------------------------------------------
# OSM parsing (WGS84) and projection
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Way:
    way_id: int
    node_ids: tuple[int, ...]
    tags: Mapping[str, str]

    @property
    def type(self) -> str:
        return self.tags.get("type", "")


@dataclass(frozen=True, slots=True)
class _Lanelet:
    lanelet_id: int
    left_id: int
    right_id: int
    tags: Mapping[str, str]

    @property
    def subtype(self) -> str:
        return self.tags.get("subtype", "road")


@dataclass(slots=True)
class _OsmMap:
    """The parsed file: node positions, ways, lanelets. Node positions in WGS84 degrees."""

    node_ids: IntArray
    lonlat_deg: FloatArray
    ways: dict[int, _Way] = field(default_factory=dict)
    lanelets: dict[int, _Lanelet] = field(default_factory=dict)


def _tags(elem: ET.Element) -> dict[str, str]:
    return {t.get("k", ""): t.get("v", "") for t in elem.iterfind("tag")}


def _parse_osm(root: ET.Element) -> _OsmMap:
    """Validate and collect nodes, ways and lanelet relations; skips ``action='delete'``."""
    if root.tag != "osm":
        raise ValueError(f"not an OSM document: root element is <{root.tag}>")
    ids: list[int] = []
    lonlat: list[tuple[float, float]] = []
    for n in root.iterfind("node"):
        if n.get("action") == "delete":
            continue
        try:
            ids.append(int(n.get("id", "")))
            lonlat.append((float(n.get("lon", "")), float(n.get("lat", ""))))
        except ValueError as exc:
            raise ValueError(f"node {n.get('id')!r} has no valid id/lat/lon") from exc
    known = set(ids)
    if len(known) != len(ids):
        raise ValueError("duplicate node ids")
    osm = _OsmMap(np.array(ids, dtype=np.int64), np.array(lonlat, dtype=np.float64).reshape(-1, 2))
    for w in root.iterfind("way"):
        if w.get("action") == "delete":
            continue
        way_id = int(w.get("id", ""))
        node_ids = tuple(int(nd.get("ref", "")) for nd in w.iterfind("nd"))
        missing = [i for i in node_ids if i not in known]
        if missing:
            log.warning("way %d references %d missing node(s); skipped", way_id, len(missing))
            continue
        osm.ways[way_id] = _Way(way_id, node_ids, _tags(w))
    for r in root.iterfind("relation"):
        if r.get("action") == "delete":
            continue
        tags = _tags(r)
        if tags.get("type") != "lanelet":
            continue
        rel_id = int(r.get("id", ""))
        bounds: dict[str, list[int]] = defaultdict(list)
        for m in r.iterfind("member"):
            if m.get("type") == "way" and m.get("role") in ("left", "right"):
                bounds[m.get("role", "")].append(int(m.get("ref", "")))
        if len(bounds["left"]) != 1 or len(bounds["right"]) != 1:
            log.warning("lanelet %d has not exactly one left and one right bound; skipped", rel_id)
            continue
        left_id, right_id = bounds["left"][0], bounds["right"][0]
        if left_id not in osm.ways or right_id not in osm.ways:
            log.warning("lanelet %d references a missing way; skipped", rel_id)
            continue
        osm.lanelets[rel_id] = _Lanelet(rel_id, left_id, right_id, tags)
    return osm


class _Geometry:
    """Projected way geometry: ``xy_m`` per way, in the projector's CRS."""

    def __init__(self, osm: _OsmMap, projector: Projector) -> None:
        self.osm = osm
        self._node_xy_m = projector.xy_m_from_lonlat(osm.lonlat_deg)
        self._index = {int(i): k for k, i in enumerate(osm.node_ids)}
        self.way_xy_m: dict[int, FloatArray] = {
            way_id: self.nodes_xy_m(way.node_ids) for way_id, way in osm.ways.items()
        }

    def nodes_xy_m(self, node_ids: Sequence[int]) -> FloatArray:
        """(N, 2) metres of a node sequence, consecutive duplicates removed."""
        return drop_repeated(self._node_xy_m[[self._index[n] for n in node_ids]].reshape(-1, 2))


# ----------------------------------------------------------------------------------------------
# Geometry helpers (CRS metres)
# ----------------------------------------------------------------------------------------------


def _is_left_of(line_xy_m: FloatArray, point_xy_m: FloatArray) -> bool:
    """Whether a point lies left of a polyline, judged on the polyline's nearest segment."""
    a, b = line_xy_m[:-1], line_xy_m[1:]
    d = b - a
    seg_len2 = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", point_xy_m - a, d) / np.where(seg_len2 > 0, seg_len2, 1.0), 0.0, 1.0)
    dist2 = np.sum((a + t[:, None] * d - point_xy_m) ** 2, axis=1)
    k = int(np.argmin(dist2))
    cross = d[k, 0] * (point_xy_m[1] - a[k, 1]) - d[k, 1] * (point_xy_m[0] - a[k, 0])
    return bool(cross > 0)


def _midpoint(line_xy_m: FloatArray) -> FloatArray:
    """The point halfway along a polyline's arc length."""
    s = cumulative_length(line_xy_m)
    return points_at(line_xy_m, np.array([s[-1] / 2.0]), s)[0]


def align_bounds(left_xy_m: FloatArray, right_xy_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Orient a lanelet's bounds like Lanelet2's ``geometry::align``.

    The left bound is inverted unless the right bound's midpoint lies on its right, and the right
    bound is inverted unless the left bound's midpoint lies on its left; afterwards both run in
    the driving direction with the left bound on the left. Inputs (N, 2), (M, 2) with N, M >= 2.
    """
    if _is_left_of(left_xy_m, _midpoint(right_xy_m)):
        left_xy_m = left_xy_m[::-1]
    if not _is_left_of(right_xy_m, _midpoint(left_xy_m)):
        right_xy_m = right_xy_m[::-1]
    return left_xy_m, right_xy_m


def centerline_from_bounds(left_xy_m: FloatArray, right_xy_m: FloatArray) -> FloatArray:
    """Average of two aligned bounds sampled at the same normalised arc length.

    Samples at the union of both bounds' vertex parameters, so the result is the exact mean of
    the two piecewise-linear curves. Returns (K, 2) metres, K >= 2.
    """
    t_left, t_right = _unit_param(left_xy_m), _unit_param(right_xy_m)
    t = np.union1d(t_left, t_right)
    left = np.column_stack([np.interp(t, t_left, left_xy_m[:, 0]), np.interp(t, t_left, left_xy_m[:, 1])])
    right = np.column_stack([np.interp(t, t_right, right_xy_m[:, 0]), np.interp(t, t_right, right_xy_m[:, 1])])
    return drop_repeated(0.5 * (left + right))


def _unit_param(line_xy_m: FloatArray) -> FloatArray:
    s = cumulative_length(line_xy_m)
    if s[-1] <= 0.0:
        return np.linspace(0.0, 1.0, len(line_xy_m))
    return s / s[-1]


def _clean_polygon(poly: shapely.Geometry, min_area_m2: float) -> FloatArray | None:
    """A valid, counter-clockwise outline (N, 2) without repeated vertex, or ``None``.

    Invalid input (e.g. a bow tie) is repaired with ``make_valid`` and its largest polygon kept;
    holes are dropped (a crossing is one outline).
    """
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    parts = [g for g in shapely.get_parts(poly) if isinstance(g, Polygon) and not g.is_empty]
    if not parts:
        return None
    best = max(parts, key=lambda g: g.area)
    if best.area < min_area_m2:
        return None
    xy = ccw_exterior(shapely.remove_repeated_points(Polygon(best.exterior)))
    if len(xy) < 3 or not Polygon(xy).is_valid:
        return None
    return xy


# ----------------------------------------------------------------------------------------------
# Class extraction
# ----------------------------------------------------------------------------------------------


def _parse_one_way(tags: Mapping[str, str], default: bool) -> bool:
    value = tags.get("one_way", "").strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    return default


def _is_crossing_lanelet(ll: _Lanelet, ways: Mapping[int, _Way], rule: Lanelet2ClassRule) -> bool:
    """Both bounds are crossing markings (zebra or pedestrian lines), whatever the subtype."""
    return (
        ways[ll.left_id].type in rule.crossing_marking_types and ways[ll.right_id].type in rule.crossing_marking_types
    )


def _drivable_bound_counts(osm: _OsmMap, rule: Lanelet2ClassRule) -> dict[int, int]:
    """way id -> number of drivable lanelets it bounds."""
    counts: dict[int, int] = defaultdict(int)
    for ll in osm.lanelets.values():
        if ll.subtype in rule.drivable_subtypes and not _is_crossing_lanelet(ll, osm.ways, rule):
            counts[ll.left_id] += 1
            if ll.right_id != ll.left_id:
                counts[ll.right_id] += 1
    return counts


def chain_node_sequences(seqs: Sequence[Sequence[int]]) -> list[list[int]]:
    """Join node-id sequences end to end where exactly two sequences meet at an end node.

    A node shared by three or more ends (a T junction) is not joined across. Closed loops come
    back with equal first and last id. Output order follows the first sequence of each chain.
    """
    ends: dict[int, list[int]] = defaultdict(list)
    for i, s in enumerate(seqs):
        ends[s[0]].append(i)
        ends[s[-1]].append(i)
    used = [False] * len(seqs)
    chains: list[list[int]] = []

    def next_at(node: int) -> int | None:
        members = ends[node]
        if len(members) != 2:
            return None
        free = [j for j in members if not used[j]]
        return free[0] if len(free) == 1 else None

    for i, s in enumerate(seqs):
        if used[i]:
            continue
        used[i] = True
        chain = list(s)
        for forward in (True, False):
            while True:
                node = chain[-1] if forward else chain[0]
                if chain[0] == chain[-1] and len(chain) > 1:
                    break  # closed loop
                j = next_at(node)
                if j is None:
                    break
                used[j] = True
                nxt = list(seqs[j]) if seqs[j][0] == node else list(seqs[j])[::-1]
                if forward:
                    chain.extend(nxt[1:])
                else:
                    chain[:0] = nxt[::-1][:-1]
        chains.append(chain)
    return chains


def _line_elements(way_ids: Iterable[int], geom: _Geometry, category: Category, merge: bool) -> list[MapElement]:
    ids = sorted(way_ids)
    if merge:
        lines = [geom.nodes_xy_m(c) for c in chain_node_sequences([geom.osm.ways[w].node_ids for w in ids])]
    else:
        lines = [geom.way_xy_m[w] for w in ids]
    return [MapElement(category, xy) for xy in lines if len(xy) >= 2]


def _lanelet_polygon(ll: _Lanelet, geom: _Geometry, rule: Lanelet2ClassRule) -> FloatArray | None:
    left, right = geom.way_xy_m[ll.left_id], geom.way_xy_m[ll.right_id]
    if len(left) < 2 or len(right) < 2:
        return None
    left, right = align_bounds(left, right)
    return _clean_polygon(Polygon(np.concatenate([left, right[::-1]])), rule.min_crossing_area_m2)


def _crosswalk_polygons(osm: _OsmMap, geom: _Geometry, rule: Lanelet2ClassRule) -> list[FloatArray]:
    """Crosswalk lanelets; touching pieces (split by an island) merged into one polygon."""
    pieces: list[tuple[Polygon, bool]] = []
    for ll in sorted(osm.lanelets.values(), key=lambda x: x.lanelet_id):
        if ll.subtype != rule.crosswalk_subtype:
            continue
        xy = _lanelet_polygon(ll, geom, rule)
        if xy is None:
            continue
        marked = (
            osm.ways[ll.left_id].type in rule.crossing_marking_types
            or osm.ways[ll.right_id].type in rule.crossing_marking_types
        )
        pieces.append((Polygon(xy), marked))
    if not pieces:
        return []
    polys = [p for p, _ in pieces]
    groups = _touch_groups(polys, rule.crosswalk_merge_gap_m)
    out: list[FloatArray] = []
    for members in groups:
        if rule.crosswalk_requires_marking and not any(pieces[k][1] for k in members):
            continue
        union = shapely.union_all(
            [polys[k].buffer(rule.crosswalk_merge_gap_m / 2, join_style="mitre") for k in members]
        )
        union = union.buffer(-rule.crosswalk_merge_gap_m / 2, join_style="mitre")
        candidates = [union] if isinstance(union, Polygon) else [polys[k] for k in members]
        for c in candidates:
            xy = _clean_polygon(c, rule.min_crossing_area_m2)
            if xy is not None:
                out.append(xy)
    return out


def _touch_groups(polys: Sequence[shapely.Geometry], gap_m: float) -> list[list[int]]:
    """Connected components of "within ``gap_m``" among geometries, each sorted."""
    n = len(polys)
    if n == 0:
        return []
    tree = shapely.STRtree(list(polys))
    pairs = tree.query(list(polys), predicate="dwithin", distance=gap_m)
    graph = coo_matrix((np.ones(pairs.shape[1]), (pairs[0], pairs[1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    groups: dict[int, list[int]] = defaultdict(list)
    for k, lab in enumerate(labels):
        groups[int(lab)].append(k)
    return sorted(groups.values())


def _marking_lanelet_polygons(osm: _OsmMap, geom: _Geometry, rule: Lanelet2ClassRule) -> list[FloatArray]:
    """Non-crosswalk lanelets bounded by crossing markings on both sides (zebras, signalised)."""
    out = []
    for ll in sorted(osm.lanelets.values(), key=lambda x: x.lanelet_id):
        if ll.subtype == rule.crosswalk_subtype or not _is_crossing_lanelet(ll, osm.ways, rule):
            continue
        xy = _lanelet_polygon(ll, geom, rule)
        if xy is not None:
            out.append(xy)
    return out


def pair_marking_lines(lines_xy_m: Sequence[FloatArray], rule: Lanelet2ClassRule = DEFAULT_RULE) -> list[list[int]]:
    """Group free-standing crossing edge lines into crossings.

    Two lines are partners when their directions differ by less than ``pair_max_angle_deg``,
    their perpendicular separation is within [``pair_min_separation_m``, ``pair_max_separation_m``]
    and their extents along the direction overlap by ``pair_min_overlap`` of the shorter one.
    Connected components of the partner graph are returned (index lists, sorted), which also
    covers an edge painted as two collinear pieces facing one long line. Lines without any
    partner are left out. Lines are (N, 2) metres, N >= 2.
    """
    n = len(lines_xy_m)
    if n < 2:
        return []
    first = np.array([ln[0] for ln in lines_xy_m])
    last = np.array([ln[-1] for ln in lines_xy_m])
    chord = last - first
    length = np.linalg.norm(chord, axis=1)
    valid = length > 1e-6
    unit = chord / np.where(valid, length, 1.0)[:, None]
    centre = np.array([ln.mean(axis=0) for ln in lines_xy_m])
    # candidate pairs: lines within the maximum separation of each other (spatial index)
    lines = [LineString(ln) for ln in lines_xy_m]
    i, j = shapely.STRtree(lines).query(lines, predicate="dwithin", distance=rule.pair_max_separation_m)
    upper = i < j
    i, j = i[upper], j[upper]
    ok = valid[i] & valid[j]
    cos_angle = np.abs(np.einsum("kd,kd->k", unit[i], unit[j]))
    ok &= cos_angle >= math.cos(math.radians(rule.pair_max_angle_deg))
    normal = np.column_stack([-unit[i, 1], unit[i, 0]])
    sep = np.abs(np.einsum("kd,kd->k", centre[j] - centre[i], normal))
    ok &= (sep >= rule.pair_min_separation_m) & (sep <= rule.pair_max_separation_m)
    # overlap of the two lines' extents along line i's direction (a few candidates per line)
    overlap = np.zeros(len(i))
    for k in np.flatnonzero(ok):
        a, b = i[k], j[k]
        sa = (lines_xy_m[a] - centre[a]) @ unit[a]
        sb = (lines_xy_m[b] - centre[a]) @ unit[a]
        overlap[k] = min(sa.max(), sb.max()) - max(sa.min(), sb.min())
    ok &= overlap >= rule.pair_min_overlap * np.minimum(length[i], length[j])
    if not ok.any():
        return []
    graph = coo_matrix((np.ones(int(ok.sum())), (i[ok], j[ok])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    groups: dict[int, list[int]] = defaultdict(list)
    for k, lab in enumerate(labels):
        groups[int(lab)].append(k)
    return sorted(g for g in groups.values() if len(g) >= 2)


def _paired_marking_polygons(osm: _OsmMap, geom: _Geometry, rule: Lanelet2ClassRule) -> list[FloatArray]:
    """Convex hulls of paired free-standing marking lines (ways that bound no lanelet)."""
    bounds = {w for ll in osm.lanelets.values() for w in (ll.left_id, ll.right_id)}
    free = [
        w
        for w in sorted(osm.ways)
        if osm.ways[w].type == rule.pair_marking_type and w not in bounds and len(geom.way_xy_m[w]) >= 2
    ]
    lines = [geom.way_xy_m[w] for w in free]
    groups = pair_marking_lines(lines, rule)
    out = []
    for group in groups:
        hull = MultiPoint(np.concatenate([lines[k] for k in group])).convex_hull
        xy = _clean_polygon(hull, rule.min_crossing_area_m2) if isinstance(hull, Polygon) else None
        if xy is not None:
            out.append(xy)
    n_paired = sum(len(g) for g in groups)
    if n_paired < len(lines):
        log.info("%d of %d free %s lines found no partner", len(lines) - n_paired, len(lines), rule.pair_marking_type)
    return out


def dedupe_polygons(
    ordered_xy_m: Sequence[FloatArray],
    iou: float = DEFAULT_RULE.dedupe_iou,
    containment: float = DEFAULT_RULE.dedupe_containment,
) -> list[FloatArray]:
    """Keep polygons in priority order, dropping one that duplicates an already kept polygon.

    A duplicate has IoU > ``iou`` with a kept polygon, or more than ``containment`` of the smaller
    of the two lies inside the other. Inputs are valid outlines (N, 2) in metres.
    """
    kept: list[FloatArray] = []
    kept_polys: list[Polygon] = []
    for xy in ordered_xy_m:
        p = Polygon(xy)
        duplicate = False
        for q in kept_polys:
            inter = p.intersection(q).area
            if inter <= 0.0:
                continue
            union = p.area + q.area - inter
            if inter / union > iou or inter / min(p.area, q.area) > containment:
                duplicate = True
                break
        if not duplicate:
            kept.append(xy)
            kept_polys.append(p)
    return kept


def _crossing_elements(osm: _OsmMap, geom: _Geometry, rule: Lanelet2ClassRule) -> list[MapElement]:
    ordered = (
        _crosswalk_polygons(osm, geom, rule)
        + _marking_lanelet_polygons(osm, geom, rule)
        + _paired_marking_polygons(osm, geom, rule)
    )
    kept = dedupe_polygons(ordered, rule.dedupe_iou, rule.dedupe_containment)
    return [MapElement(Category.PED_CROSSING, xy) for xy in kept]


# ----------------------------------------------------------------------------------------------
# Lanes
# ----------------------------------------------------------------------------------------------


def _lanes(osm: _OsmMap, geom: _Geometry, rule: Lanelet2ClassRule) -> list[Lane]:
    """Directed lanes of the car lanelets, with successors by matching end and start points."""
    ids: list[int] = []
    centres: list[FloatArray] = []
    starts: list[FloatArray] = []  # (2, 2): left, right start points
    ends: list[FloatArray] = []
    for ll in sorted(osm.lanelets.values(), key=lambda x: x.lanelet_id):
        if ll.subtype not in rule.lane_subtypes or _is_crossing_lanelet(ll, osm.ways, rule):
            continue
        left, right = geom.way_xy_m[ll.left_id], geom.way_xy_m[ll.right_id]
        if len(left) < 2 or len(right) < 2:
            log.warning("lanelet %d has a degenerate bound; no lane", ll.lanelet_id)
            continue
        left, right = align_bounds(left, right)
        centre = centerline_from_bounds(left, right)
        if len(centre) < 2:
            continue
        ids.append(2 * ll.lanelet_id)
        centres.append(centre)
        starts.append(np.stack([left[0], right[0]]))
        ends.append(np.stack([left[-1], right[-1]]))
        if not _parse_one_way(ll.tags, rule.one_way_default):
            # Reverse direction: the right bound (inverted) becomes the left one.
            ids.append(2 * ll.lanelet_id + 1)
            centres.append(centre[::-1].copy())
            starts.append(np.stack([right[-1], left[-1]]))
            ends.append(np.stack([right[0], left[0]]))
    if not ids:
        return []
    start = np.array(starts)  # (L, 2, 2)
    end = np.array(ends)
    tol = rule.successor_tolerance_m
    tree = cKDTree(start[:, 0])
    candidates = tree.query_ball_point(end[:, 0], r=tol)
    lanes = []
    for a, cand in enumerate(candidates):
        cand_arr = np.asarray(sorted(cand), dtype=np.int64)
        if len(cand_arr):
            right_ok = np.linalg.norm(start[cand_arr, 1] - end[a, 1], axis=1) <= tol
            cand_arr = cand_arr[right_ok & (cand_arr != a)]
        lanes.append(Lane(ids[a], centres[a], tuple(ids[b] for b in cand_arr)))
    return lanes


# ----------------------------------------------------------------------------------------------
# Public readers
# ----------------------------------------------------------------------------------------------


def road_map_from_osm_xml(
    xml: str | bytes,
    projector: Projector | None = None,
    rule: Lanelet2ClassRule = DEFAULT_RULE,
    name: str = "lanelet2",
) -> RoadMap:
    """Build a :class:`RoadMap` from Lanelet2 OSM XML text (see :func:`read_lanelet2_osm`)."""
    return _road_map(ET.fromstring(xml), projector, rule, name)


def read_lanelet2_osm(
    path: str | Path,
    projector: Projector | None = None,
    rule: Lanelet2ClassRule = DEFAULT_RULE,
    name: str | None = None,
) -> RoadMap:
    """Read a Lanelet2 OSM file into a ground-truth :class:`RoadMap`.

    Args:
        path: the ``.osm`` file (WGS84 ``lat``/``lon`` nodes).
        projector: the region's projection; default ``Projector.for_lonlat`` at the centre of the
            nodes' bounding box (UTM 32N, ``EPSG:32632``, for Karlsruhe).
        rule: the class extraction rule.
        name: the map's label (default: the file stem).

    Returns:
        A map in ``projector.crs`` metres: dividers, boundaries and crossings as
        :class:`MapElement` s, the car lane graph as :class:`Lane` s, ``origin_lonlat_deg`` the
        centre of the nodes' bounding box.

    Raises:
        ValueError: the document is not OSM or has nodes without valid coordinates.
        xml.etree.ElementTree.ParseError: the file is not well-formed XML.
    """
    path = Path(path)
    return _road_map(ET.parse(path).getroot(), projector, rule, name or path.stem)


def _uncovered_ways(osm: _OsmMap, geom: _Geometry, rule: Lanelet2ClassRule) -> set[int]:
    """Ways of ``uncovered_types`` that bound no lanelet and lie beyond the margin of all lanelets."""
    if rule.uncovered_margin_m is None:
        return set()
    bounds = {w for ll in osm.lanelets.values() for w in (ll.left_id, ll.right_id)}
    cand = [
        w
        for w in sorted(osm.ways)
        if osm.ways[w].type in rule.uncovered_types and w not in bounds and len(geom.way_xy_m[w]) >= 2
    ]
    if not cand:
        return set()
    if not bounds:
        return set(cand)
    lanelet_lines = shapely.MultiLineString([geom.way_xy_m[w] for w in sorted(bounds) if len(geom.way_xy_m[w]) >= 2])
    lines = [LineString(geom.way_xy_m[w]) for w in cand]
    near = shapely.dwithin(lines, lanelet_lines, rule.uncovered_margin_m)
    return {w for w, is_near in zip(cand, near, strict=True) if not is_near}


def _road_map(root: ET.Element, projector: Projector | None, rule: Lanelet2ClassRule, name: str) -> RoadMap:
    osm = _parse_osm(root)
    if len(osm.node_ids):
        lo, hi = osm.lonlat_deg.min(axis=0), osm.lonlat_deg.max(axis=0)
        origin = (float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2))
    elif projector is None:
        raise ValueError("an empty map needs an explicit projector")
    else:
        origin = (0.0, 0.0)
    projector = projector or Projector.for_lonlat(*origin)
    geom = _Geometry(osm, projector)
    bound_counts = _drivable_bound_counts(osm, rule)
    uncovered = _uncovered_ways(osm, geom, rule)
    divider_ids = [
        w
        for w, way in osm.ways.items()
        if way.type in rule.divider_types
        and (bound_counts.get(w, 0) >= max(1, rule.divider_min_drivable_bounds) or w in uncovered)
    ]
    boundary_ids = [
        w
        for w, way in osm.ways.items()
        if way.type in rule.boundary_types
        and (bound_counts.get(w, 0) >= max(1, rule.boundary_min_drivable_bounds) or w in uncovered)
    ]
    elements = (
        _line_elements(divider_ids, geom, Category.DIVIDER, rule.merge_chains)
        + _line_elements(boundary_ids, geom, Category.BOUNDARY, rule.merge_chains)
        + _crossing_elements(osm, geom, rule)
    )
    return RoadMap(
        name=name,
        elements=VectorMap(projector.crs, elements, name),
        lanes=_lanes(osm, geom, rule),
        origin_lonlat_deg=origin,
    )
