"""World changes: roads that change at a given time, and tours simulated from the world of their time.

A :class:`WorldChange` says which ground-truth elements disappear and which appear at ``at_ns``
(UTC ns since the epoch), and which lanes leave the drivable graph. :func:`apply_changes` gives
the world at a time, :func:`plan_changes` places seeded changes of each :class:`ChangeKind` on a
road map (spread apart, where tours drive), and :func:`simulate_tours_over_time` simulates each
tour from the world at its start time, otherwise exactly like
:func:`~pipeline.sim.simulate.simulate_tours_with_truth`. All geometry is in the road map's CRS,
metres. See ``docs/simulator.md#world-changes`` for what each kind does to the ground truth.

Not modelled: a dashed divider made solid. The ground truth has no line-style attribute (a
divider is a category and a polyline), so such a change would leave the ground truth unchanged;
there is no ``ChangeKind`` for it.

About 610 lines: one function per change kind (six), their placement on a map and the tours over
time, all over the same world-at-a-time model.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import shapely

from pipeline.core.elements import Category, FloatArray, MapElement, VectorMap, element_geometry
from pipeline.core.geometry import cumulative_length, points_at, unit
from pipeline.sim.config import SimulatorConfig, parse_utc
from pipeline.sim.maps.road_map import Lane, RoadMap
from pipeline.sim.simulate import SimulatedTour, simulate_tour_indices, tour_start_ns

#: Default distance between two planned changes' places (:meth:`WorldChange.where_xy_m`), metres.
MIN_SEPARATION_M = 60.0
#: An element counts as "where tours drive" when a lane centre line passes this close, metres.
_NEAR_LANE_M = 5.0
#: Shortest divider that is moved or removed, metres.
_MIN_DIVIDER_M = 20.0
#: (min, max) lateral shift of a moved divider, metres.
DIVIDER_SHIFT_M = (0.5, 2.0)
#: (min, max) outward shift of a moved boundary stretch, metres.
BOUNDARY_SHIFT_M = (0.5, 3.0)
#: Length of a moved boundary stretch at its full shift, and of the ramp at each of its ends, metres.
_BOUNDARY_STRETCH_M = 40.0
_BOUNDARY_RAMP_M = 5.0
#: An added crossing keeps this far from every existing crossing, metres.
CROSSING_CLEARANCE_M = 30.0
#: Width of an added crossing along the road, its gap to the curbs, and the reach of the curb search, metres.
_CROSSING_WIDTH_M = 4.0
_CROSSING_CURB_GAP_M = 0.25
_CURB_SEARCH_M = 15.0
#: Shortest lane whose stretch is closed; lanes of the same road lie within this corridor of it, metres.
_MIN_CLOSED_LANE_M = 40.0
_ROAD_CORRIDOR_M = 15.0
#: Half lane width added beyond the outer closed lanes' centre lines by a closure barrier, metres.
_BARRIER_HALF_LANE_M = 1.75
#: Barriers stand this far inside the ends of the closed lane (behind a crossing there), metres.
_BARRIER_SETBACK_M = 8.0
#: Lanes closed along with a road (connectors) lie within this distance of it, metres.
_CLOSURE_REACH_M = 30.0
#: Two lanes (or a lane and a crossing) are parallel when their directions differ by less than this.
_PARALLEL_DEG = 20.0
#: Differences between an old and a moved element below this are the unchanged part, metres.
_SAME_M = 0.01


class ChangeKind(StrEnum):
    """What changes in the world; the value is the public string used in reports."""

    CROSSING_REMOVED = "crossing_removed"
    CROSSING_ADDED = "crossing_added"
    DIVIDER_MOVED = "divider_moved"
    DIVIDER_REMOVED = "divider_removed"
    BOUNDARY_MOVED = "boundary_moved"
    STRETCH_CLOSED = "stretch_closed"


#: Every kind, in planning order.
ALL_KINDS: tuple[ChangeKind, ...] = tuple(ChangeKind)

_CATEGORY: dict[ChangeKind, Category] = {
    ChangeKind.CROSSING_REMOVED: Category.PED_CROSSING,
    ChangeKind.CROSSING_ADDED: Category.PED_CROSSING,
    ChangeKind.DIVIDER_MOVED: Category.DIVIDER,
    ChangeKind.DIVIDER_REMOVED: Category.DIVIDER,
    ChangeKind.BOUNDARY_MOVED: Category.BOUNDARY,
    ChangeKind.STRETCH_CLOSED: Category.BOUNDARY,
}
_MOVED = (ChangeKind.DIVIDER_MOVED, ChangeKind.BOUNDARY_MOVED)


@dataclass(frozen=True, eq=False)
class WorldChange:
    """One change of the world at ``at_ns`` (CRS metres).

    Attributes:
        kind: what changes.
        at_ns: when, integer UTC ns since the epoch; a tour starting at or after it sees the new world.
        removed: ground-truth elements that disappear (matched in the map by identity, else by
            category and exact vertices). A moved element: the old one here, the moved one in ``added``.
        added: elements that appear.
        closed_lane_ids: lanes that leave the drivable graph (a closed stretch).
    """

    kind: ChangeKind
    at_ns: int
    removed: tuple[MapElement, ...] = ()
    added: tuple[MapElement, ...] = ()
    closed_lane_ids: tuple[int, ...] = ()

    @property
    def category(self) -> Category:
        """The category the change is about (a closed stretch: its barriers, boundaries)."""
        return _CATEGORY[self.kind]

    def where_xy_m(self) -> shapely.Geometry:
        """The changed place, CRS metres.

        A moved element: the parts of the old and the moved element that differ by more than
        1 cm (the displaced stretch, not a whole block's curb). A closed stretch: the convex hull
        of its barriers (the road between them). Otherwise the union of the removed and added
        elements.
        """
        removed = shapely.union_all([element_geometry(e) for e in self.removed])
        added = shapely.union_all([element_geometry(e) for e in self.added])
        if self.kind in _MOVED:
            old_part = shapely.difference(removed, shapely.buffer(added, _SAME_M))
            new_part = shapely.difference(added, shapely.buffer(removed, _SAME_M))
            return shapely.union(old_part, new_part)
        if self.kind is ChangeKind.STRETCH_CLOSED:
            return shapely.convex_hull(shapely.union(added, removed))
        return shapely.union(removed, added)


@dataclass(frozen=True, eq=False)
class ChangeScenario:
    """A named, seeded set of world changes (see :func:`changes_scenario`)."""

    name: str
    seed: int
    changes: tuple[WorldChange, ...]


# --------------------------------------------------------------------------------------------
# The world at a time
# --------------------------------------------------------------------------------------------


def apply_changes(road_map: RoadMap, changes: Sequence[WorldChange], at_ns: int) -> RoadMap:
    """The world at ``at_ns``: ``road_map`` with every change of ``change.at_ns <= at_ns`` applied.

    Changes apply in time order (ties in the given order): the removed elements leave the
    element list, the added ones are appended, closed lanes leave the lanes and every other
    lane's successors. Returns a new :class:`RoadMap` (same name, CRS and origin) sharing the
    unchanged elements and lanes; with no change due it holds exactly the original elements.
    Raises ``ValueError`` when a change removes an element that is not in the map, or when no
    lane is left.
    """
    due = sorted((c for c in changes if c.at_ns <= at_ns), key=lambda c: c.at_ns)
    elements = list(road_map.elements.elements)
    closed: set[int] = set()
    for change in due:
        for gone in change.removed:
            k = _index_of(elements, gone)
            if k is None:
                raise ValueError(
                    f"{change.kind.value} change at {change.at_ns} removes a {gone.category.value} not in the map"
                )
            del elements[k]
        elements.extend(change.added)
        closed.update(change.closed_lane_ids)
    lanes = list(road_map.lanes)
    if closed:
        lanes = [
            Lane(lane.lane_id, lane.centerline_xy_m, tuple(s for s in lane.successors if s not in closed))
            for lane in lanes
            if lane.lane_id not in closed
        ]
        if not lanes:
            raise ValueError(f"closing lanes leaves road map {road_map.name!r} without a lane")
    vector_map = VectorMap(road_map.elements.crs, elements, road_map.elements.name)
    return RoadMap(road_map.name, vector_map, lanes, road_map.origin_lonlat_deg)


def _index_of(elements: list[MapElement], target: MapElement) -> int | None:
    for k, e in enumerate(elements):
        if e is target:
            return k
    for k, e in enumerate(elements):
        if e.category is target.category and e.xy_m.shape == target.xy_m.shape and np.array_equal(e.xy_m, target.xy_m):
            return k
    return None


# --------------------------------------------------------------------------------------------
# Tours over time
# --------------------------------------------------------------------------------------------


def simulate_tours_over_time(
    road_map: RoadMap,
    changes: Sequence[WorldChange],
    config: SimulatorConfig,
    n_tours: int,
    seed: int,
    vehicle_prefix: str = "sim",
) -> list[SimulatedTour]:
    """Tours ``0 .. n_tours - 1`` of :func:`~pipeline.sim.simulate.simulate_tours_with_truth`, each
    simulated from the world at its start time (:func:`~pipeline.sim.simulate.tour_start_ns`).

    Same seeding, start times, tour and vehicle ids; a tour that starts before every change is
    bit-identical to the one ``simulate_tours_with_truth`` gives on ``road_map``. A tour sees one
    world for its whole drive (the one at its start). Its ``observed_gt``, ``detected_gt`` and
    ``frame_sources`` index the elements of that world:
    ``apply_changes(road_map, changes, tour_start_ns(config, seed, i))``. The world is built once
    per set of due changes. Raises ``ValueError`` for a negative count or seed.
    """
    if n_tours < 0 or seed < 0:
        raise ValueError("n_tours and seed must be >= 0")
    starts_ns = [tour_start_ns(config, seed, i) for i in range(n_tours)]
    by_epoch: dict[tuple[int, ...], list[int]] = {}
    for i, start_ns in enumerate(starts_ns):
        due = tuple(k for k, c in enumerate(changes) if c.at_ns <= start_ns)
        by_epoch.setdefault(due, []).append(i)
    tours: dict[int, SimulatedTour] = {}
    for due, indices in by_epoch.items():
        world = apply_changes(road_map, changes, starts_ns[indices[0]]) if due else road_map
        for i, tour in zip(indices, simulate_tour_indices(world, config, indices, seed, vehicle_prefix), strict=True):
            tours[i] = tour
    return [tours[i] for i in range(n_tours)]


def change_time_between(config: SimulatorConfig, seed: int, index: int) -> int:
    """A change time (UTC ns) that tour ``index - 1`` of ``seed`` starts before and tour ``index`` at or after.

    So "k tours before, then the change, then m tours after" is ``at_ns =
    change_time_between(config, seed, k)`` with ``n_tours = k + m``. ``index = 0``: the config's
    ``start_time_utc`` (every tour sees the change). Raises ``ValueError`` for a negative index,
    or when the two tours start in the same nanosecond (a tiny ``tour_interval_s``).
    """
    if index < 0:
        raise ValueError("index must be >= 0")
    if index == 0:
        return parse_utc(config.start_time_utc)
    before_ns, after_ns = tour_start_ns(config, seed, index - 1), tour_start_ns(config, seed, index)
    if after_ns <= before_ns:
        raise ValueError(f"tours {index - 1} and {index} start together; raise tour_interval_s")
    return before_ns + (after_ns - before_ns + 1) // 2


# --------------------------------------------------------------------------------------------
# Planning
# --------------------------------------------------------------------------------------------


def changes_scenario(
    road_map: RoadMap,
    seed: int,
    at_ns: int,
    kinds: Sequence[ChangeKind] = ALL_KINDS,
    per_kind: int = 1,
    min_separation_m: float = MIN_SEPARATION_M,
    strict: bool = True,
) -> ChangeScenario:
    """The changes :func:`plan_changes` places for ``seed``, named ``"{map}-changes-seed{seed}"``."""
    changes = plan_changes(road_map, seed, at_ns, kinds, per_kind, min_separation_m, strict)
    return ChangeScenario(f"{road_map.name}-changes-seed{seed}", seed, tuple(changes))


def plan_changes(
    road_map: RoadMap,
    rng_or_seed: np.random.Generator | int,
    at_ns: int,
    kinds: Sequence[ChangeKind] = ALL_KINDS,
    per_kind: int = 1,
    min_separation_m: float = MIN_SEPARATION_M,
    strict: bool = True,
) -> list[WorldChange]:
    """Place ``per_kind`` changes of each kind (in ``kinds`` order) on ``road_map``, all at ``at_ns``.

    Deterministic for a seed (and map). Changes touch elements and lanes where tours drive (a
    lane centre line within 5 m), each element at most once, and their places
    (:meth:`WorldChange.where_xy_m`) are at least ``min_separation_m`` apart. A kind that cannot
    be placed ``per_kind`` times (e.g. ``CROSSING_REMOVED`` on a map without a crossing) raises
    ``ValueError`` naming it, or with ``strict=False`` is placed as often as it fits (maybe not at
    all). Give the changes other times with ``dataclasses.replace(change, at_ns=...)``.
    """
    if per_kind < 0 or min_separation_m < 0:
        raise ValueError("per_kind and min_separation_m must be >= 0")
    rng = rng_or_seed if isinstance(rng_or_seed, np.random.Generator) else np.random.default_rng(rng_or_seed)
    planner = _Planner(road_map, rng, at_ns, min_separation_m)
    place: dict[ChangeKind, Callable[[], WorldChange | None]] = {
        ChangeKind.CROSSING_REMOVED: planner.crossing_removed,
        ChangeKind.CROSSING_ADDED: planner.crossing_added,
        ChangeKind.DIVIDER_MOVED: planner.divider_moved,
        ChangeKind.DIVIDER_REMOVED: planner.divider_removed,
        ChangeKind.BOUNDARY_MOVED: planner.boundary_moved,
        ChangeKind.STRETCH_CLOSED: planner.stretch_closed,
    }
    changes: list[WorldChange] = []
    for kind in kinds:
        for n in range(per_kind):
            change = place[ChangeKind(kind)]()
            if change is None:
                if strict:
                    raise ValueError(
                        f"cannot place {ChangeKind(kind).value} change {n + 1} of {per_kind} on road map "
                        f"{road_map.name!r} (no suitable element at least {min_separation_m} m from the others)"
                    )
                break
            planner.accept(change)
            changes.append(change)
    return changes


class _Planner:
    """Candidate places of each kind on one map; remembers what earlier changes took (CRS metres)."""

    def __init__(self, road_map: RoadMap, rng: np.random.Generator, at_ns: int, min_separation_m: float) -> None:
        self.road_map = road_map
        self.rng = rng
        self.at_ns = at_ns
        self.min_separation_m = min_separation_m
        self.elements = list(road_map.elements.elements)
        self.geoms = np.array([element_geometry(e) for e in self.elements], dtype=object)
        self.tree = shapely.STRtree(self.geoms)
        self.lane_lines = np.array([shapely.LineString(lane.centerline_xy_m) for lane in road_map.lanes], dtype=object)
        self.lane_tree = shapely.STRtree(self.lane_lines)
        self.near_lane = np.zeros(len(self.elements), dtype=bool)
        if len(self.lane_lines):
            hit_element, _ = self.lane_tree.query(self.geoms, predicate="dwithin", distance=_NEAR_LANE_M)
            self.near_lane[hit_element] = True
        self.used: set[int] = set()
        self.places: list[shapely.Geometry] = []

    def accept(self, change: WorldChange) -> None:
        for e in change.removed:
            self.used.update(k for k, x in enumerate(self.elements) if x is e)
        self.places.append(change.where_xy_m())

    def _near(self, geom: shapely.Geometry, category: Category, distance_m: float, but: int = -1) -> bool:
        """Whether an element of ``category`` (other than element ``but``) is within ``distance_m`` of ``geom``."""
        hits = (
            self.tree.query(geom, predicate="dwithin", distance=distance_m)
            if distance_m > 0
            else self.tree.query(geom, predicate="intersects")
        )
        return any(self.elements[k].category is category and k != but for k in hits)

    def _separated(self, place: shapely.Geometry) -> bool:
        return all(shapely.distance(place, p) >= self.min_separation_m for p in self.places)

    def _candidates(self, category: Category, min_length_m: float = 0.0) -> list[int]:
        """Unused elements of a category near lanes, in a seeded random order."""
        ks = [
            k
            for k, e in enumerate(self.elements)
            if e.category is category
            and k not in self.used
            and self.near_lane[k]
            and (category.is_polygon or self.geoms[k].length >= min_length_m)
        ]
        return [ks[j] for j in self.rng.permutation(len(ks))]

    def _first_separated(self, changes: Iterable[WorldChange | None]) -> WorldChange | None:
        """The first candidate change (made lazily, in order) whose place keeps its distance to the others."""
        return next((c for c in changes if c is not None and self._separated(c.where_xy_m())), None)

    # --- crossings -------------------------------------------------------------------------

    def crossing_removed(self) -> WorldChange | None:
        ks = self._candidates(Category.PED_CROSSING)
        return self._first_separated(
            WorldChange(ChangeKind.CROSSING_REMOVED, self.at_ns, removed=(self.elements[k],)) for k in ks
        )

    def crossing_added(self) -> WorldChange | None:
        order = self.rng.permutation(len(self.road_map.lanes))
        stations = self.rng.random(len(order))
        rects = (self._crossing_across(int(j), float(stations[j])) for j in order)
        return self._first_separated(
            WorldChange(ChangeKind.CROSSING_ADDED, self.at_ns, added=(MapElement(Category.PED_CROSSING, r),))
            for r in rects
            if r is not None
        )

    def _crossing_across(self, lane: int, u: float) -> FloatArray | None:
        """A crossing rectangle (4 vertices, counter-clockwise) across lane ``lane``'s road at a
        station drawn by ``u``, curb to curb; None where the road has no two curbs, other lanes
        cross it (an intersection) or a crossing is within :data:`CROSSING_CLEARANCE_M`."""
        xy = self.road_map.lanes[lane].centerline_xy_m
        cum = cumulative_length(xy)
        margin = _CROSSING_WIDTH_M + 6.0
        if cum[-1] < 2 * margin + 10.0:
            return None
        s = margin + u * (float(cum[-1]) - 2 * margin)
        p, ahead, behind = points_at(xy, np.array([s, s + 2.0, s - 2.0]), cum)
        t = unit(ahead - behind)
        n = np.array([-t[1], t[0]])
        if self._near(shapely.Point(p), Category.PED_CROSSING, CROSSING_CLEARANCE_M):
            return None
        left_curb_m, right_curb_m = self._curb_distance(p, n), self._curb_distance(p, -n)
        if left_curb_m is None or right_curb_m is None or min(left_curb_m, right_curb_m) < 1.0:
            return None
        left, right = left_curb_m - _CROSSING_CURB_GAP_M, right_curb_m - _CROSSING_CURB_GAP_M
        h = _CROSSING_WIDTH_M / 2
        rect = np.array([p - h * t - right * n, p + h * t - right * n, p + h * t + left * n, p - h * t + left * n])
        polygon = shapely.Polygon(rect)
        if self._near(polygon, Category.BOUNDARY, 0.0):
            return None
        for j in self.lane_tree.query(polygon, predicate="intersects"):
            line = self.lane_lines[j]
            at = line.project(shapely.Point(p))
            a, b = line.interpolate(max(at - 1.0, 0.0)), line.interpolate(min(at + 1.0, line.length))
            d = unit(np.array([b.x - a.x, b.y - a.y]))
            if abs(float(d @ t)) < math.cos(math.radians(_PARALLEL_DEG)):
                return None
        return rect

    def _curb_distance(self, p: FloatArray, direction: FloatArray) -> float | None:
        """Distance from ``p`` along ``direction`` to the first boundary within :data:`_CURB_SEARCH_M`."""
        ray = shapely.LineString([p, p + _CURB_SEARCH_M * direction])
        best: float | None = None
        for k in self.tree.query(ray, predicate="intersects"):
            if self.elements[k].category is not Category.BOUNDARY:
                continue
            hit = shapely.get_coordinates(shapely.intersection(ray, self.geoms[k]))
            d = float(np.hypot(*(hit - p).T).min())
            best = d if best is None else min(best, d)
        return best

    # --- dividers --------------------------------------------------------------------------

    def divider_removed(self) -> WorldChange | None:
        ks = self._candidates(Category.DIVIDER, _MIN_DIVIDER_M)
        return self._first_separated(
            WorldChange(ChangeKind.DIVIDER_REMOVED, self.at_ns, removed=(self.elements[k],)) for k in ks
        )

    def divider_moved(self) -> WorldChange | None:
        ks = self._candidates(Category.DIVIDER, _MIN_DIVIDER_M)
        shifts = self.rng.uniform(*DIVIDER_SHIFT_M, len(ks)) * self.rng.choice([-1.0, 1.0], len(ks))
        return self._first_separated(self._moved_divider(k, float(d)) for k, d in zip(ks, shifts, strict=True))

    def _moved_divider(self, k: int, shift_m: float) -> WorldChange | None:
        """Divider ``k`` shifted by ``shift_m`` to its left (negative: right), same direction."""
        old = self.elements[k]
        moved = shapely.offset_curve(self.geoms[k], shift_m, join_style="mitre", mitre_limit=5.0)
        if not isinstance(moved, shapely.LineString) or moved.is_empty:
            return None
        xy = shapely.get_coordinates(moved)
        if len(xy) < 2 or np.hypot(*(xy[0] - old.xy_m[0])) > 2 * abs(shift_m) + 1e-6:
            return None
        hausdorff = shapely.hausdorff_distance(self.geoms[k], moved, densify=0.1)
        if not abs(hausdorff - abs(shift_m)) <= 1e-6:
            return None
        return WorldChange(ChangeKind.DIVIDER_MOVED, self.at_ns, removed=(old,), added=(old.transformed(xy),))

    # --- boundaries ------------------------------------------------------------------------

    def boundary_moved(self) -> WorldChange | None:
        for k in self._candidates(Category.BOUNDARY, _BOUNDARY_STRETCH_M + 2 * _BOUNDARY_RAMP_M):
            change = self._moved_boundary(k, float(self.rng.uniform(*BOUNDARY_SHIFT_M)))
            if change is not None:
                return change
        return None

    def _moved_boundary(self, k: int, shift_m: float) -> WorldChange | None:
        """A straight stretch of boundary ``k`` along lanes pushed ``shift_m`` away from them
        (tapered over the ramps), the rest untouched; None where no stretch fits."""
        old = self.elements[k]
        xy = old.xy_m
        cum = cumulative_length(xy)
        total = _BOUNDARY_STRETCH_M + 2 * _BOUNDARY_RAMP_M
        starts = np.arange(2.0, float(cum[-1]) - total - 2.0, 2.0)
        for s0 in starts[self.rng.permutation(len(starts))][:40]:
            probe = points_at(xy, np.linspace(s0, s0 + total, 11), cum)
            heading = unit(np.diff(probe, axis=0))
            if (heading @ heading[0]).min() < math.cos(math.radians(7.5)):
                continue  # not straight
            _, dist = self.lane_tree.query_nearest(shapely.points(probe), return_distance=True, all_matches=False)
            if dist.max() > _NEAR_LANE_M + 1.0:
                continue  # not along lanes all the way
            new_xy = _displaced_stretch(xy, cum, float(s0), total, shift_m, self._outward_sign(probe[5], heading[5]))
            new_line = shapely.LineString(new_xy)
            if not new_line.is_simple or self._near(new_line, Category.BOUNDARY, 0.5, but=k):
                continue
            change = WorldChange(
                ChangeKind.BOUNDARY_MOVED, self.at_ns, removed=(old,), added=(old.transformed(new_xy),)
            )
            if self._separated(change.where_xy_m()):
                return change
        return None

    def _outward_sign(self, p: FloatArray, heading: FloatArray) -> float:
        """+1 when the side away from the nearest lane is the left of ``heading``, else -1."""
        j = int(self.lane_tree.nearest(shapely.Point(p)))
        q = _nearest_on(self.lane_lines[j], p)
        left = np.array([-heading[1], heading[0]])
        return 1.0 if float((p - q) @ left) > 0 else -1.0

    # --- closed stretches ------------------------------------------------------------------

    def stretch_closed(self) -> WorldChange | None:
        order = self.rng.permutation(len(self.road_map.lanes))
        long_enough = [int(j) for j in order if self.lane_lines[j].length >= _MIN_CLOSED_LANE_M]
        return self._first_separated(self._closed_stretch(j) for j in long_enough)

    def _closed_stretch(self, anchor: int) -> WorldChange | None:
        """Close lane ``anchor``'s road: it and the lanes along it (parallel or opposite, within
        :data:`_ROAD_CORRIDOR_M`, 80-125 % of its length), plus the lanes within
        :data:`_CLOSURE_REACH_M` left without a successor or predecessor (connectors); barriers
        across the road near both ends of the anchor lane."""
        lanes = self.road_map.lanes
        line = self.lane_lines[anchor]
        corridor = shapely.buffer(line, _ROAD_CORRIDOR_M)
        t_anchor = _chord(lanes[anchor].centerline_xy_m)
        road = [anchor]
        for j in self.lane_tree.query(corridor, predicate="intersects"):
            j = int(j)
            other = self.lane_lines[j]
            if j == anchor or not 0.8 * line.length <= other.length <= 1.25 * line.length:
                continue
            parallel = abs(float(_chord(lanes[j].centerline_xy_m) @ t_anchor)) >= math.cos(math.radians(_PARALLEL_DEG))
            if parallel and shapely.length(shapely.intersection(other, corridor)) >= 0.95 * other.length:
                road.append(j)
        reach = shapely.buffer(line, _CLOSURE_REACH_M)
        nearby = {lanes[int(j)].lane_id for j in self.lane_tree.query(reach, predicate="covers")}
        closed = _closure(lanes, {lanes[j].lane_id for j in road}, nearby)
        if len(closed) >= len(lanes):
            return None  # nothing left to drive
        barriers = tuple(MapElement(Category.BOUNDARY, self._barrier(anchor, road, at_end)) for at_end in (False, True))
        if any(
            self._near(element_geometry(b), c, 0.0)
            for b in barriers
            for c in (Category.BOUNDARY, Category.PED_CROSSING)
        ):
            return None  # a barrier through a crossing or a curb
        ids = tuple(lane.lane_id for lane in lanes if lane.lane_id in closed)
        return WorldChange(ChangeKind.STRETCH_CLOSED, self.at_ns, added=barriers, closed_lane_ids=ids)

    def _barrier(self, anchor: int, road: list[int], at_end: bool) -> FloatArray:
        """A 2-vertex line across the closed lanes ``road``, :data:`_BARRIER_SETBACK_M` inside
        one end of the anchor lane, half a lane beyond the outer lanes' centre lines."""
        xy = self.road_map.lanes[anchor].centerline_xy_m
        cum = cumulative_length(xy)
        s = float(cum[-1]) - _BARRIER_SETBACK_M if at_end else _BARRIER_SETBACK_M
        p, ahead, behind = points_at(xy, np.array([s, s + 1.0, s - 1.0]), cum)
        t = unit(ahead - behind)
        n = np.array([-t[1], t[0]])
        offsets = [float((_nearest_on(self.lane_lines[j], p) - p) @ n) for j in road]
        lo, hi = min(offsets) - _BARRIER_HALF_LANE_M, max(offsets) + _BARRIER_HALF_LANE_M
        return np.array([p + lo * n, p + hi * n])


def _closure(lanes: list[Lane], closed_ids: set[int], may_close: set[int]) -> set[int]:
    """``closed_ids`` plus, until nothing changes, the lanes of ``may_close`` whose successors are
    all closed or whose predecessors are all closed (the connectors into and out of a closed
    road). A lane farther away keeps its place in the graph and may become a dead end (routes
    stop there) or a start."""
    closed = set(closed_ids)
    predecessors: dict[int, list[int]] = {lane.lane_id: [] for lane in lanes}
    for lane in lanes:
        for s in lane.successors:
            if s in predecessors:
                predecessors[s].append(lane.lane_id)
    while True:
        more = {
            lane.lane_id
            for lane in lanes
            if lane.lane_id not in closed
            and lane.lane_id in may_close
            and (
                (lane.successors and all(s in closed for s in lane.successors))
                or (predecessors[lane.lane_id] and all(p in closed for p in predecessors[lane.lane_id]))
            )
        }
        if not more:
            return closed
        closed |= more


def _nearest_on(line: shapely.LineString, p: FloatArray) -> FloatArray:
    """(2,) the point of ``line`` nearest to ``p``."""
    q = line.interpolate(line.project(shapely.Point(p)))
    return np.array([q.x, q.y])


def _chord(xy_m: FloatArray) -> FloatArray:
    """Unit direction from a polyline's first to its last vertex."""
    return unit(xy_m[-1] - xy_m[0])


def _displaced_stretch(
    xy_m: FloatArray, cum_m: FloatArray, start_m: float, length_m: float, shift_m: float, sign: float
) -> FloatArray:
    """The polyline with the part in [start, start + length] (arc metres) moved ``shift_m`` along its
    left normal times ``sign``: full shift between the ramps, linear over the
    :data:`_BOUNDARY_RAMP_M` at each end. Vertices outside stay exactly as they are; the moved
    part is resampled every metre (plus the ramp ends)."""
    end_m = start_m + length_m
    s = np.union1d(
        np.arange(start_m, end_m, 1.0),
        [start_m, start_m + _BOUNDARY_RAMP_M, end_m - _BOUNDARY_RAMP_M, end_m],
    )
    inside = points_at(xy_m, s, cum_m)
    t = unit(points_at(xy_m, s + 0.5, cum_m) - points_at(xy_m, s - 0.5, cum_m))
    left = np.column_stack([-t[:, 1], t[:, 0]])
    weight = np.clip(np.minimum(s - start_m, end_m - s) / _BOUNDARY_RAMP_M, 0.0, 1.0)
    moved = inside + (sign * shift_m * weight)[:, None] * left
    before = xy_m[cum_m < start_m]
    after = xy_m[cum_m > end_m]
    return np.concatenate([before, moved, after], axis=0)
