"""Tests for pipeline/sim/changes.py (world changes) on small procedural cities."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category, MapElement, element_geometry
from pipeline.core.geometry import cumulative_length, points_at
from pipeline.sim import changes as changes_module
from pipeline.sim.changes import (
    ALL_KINDS,
    CROSSING_CLEARANCE_M,
    ChangeKind,
    WorldChange,
    apply_changes,
    change_time_between,
    changes_scenario,
    plan_changes,
    simulate_tours_over_time,
)
from pipeline.sim.config import SimulatorConfig, parse_utc
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.maps.road_map import RoadMap
from pipeline.sim.routes import LaneGraph
from pipeline.sim.simulate import SimulatedTour, simulate_tour_indices, simulate_tours_with_truth, tour_start_ns

AT_NS = parse_utc("2024-06-03T12:00:00Z")
SHORT = SimulatorConfig(route_length_m=(150.0, 400.0))
#: Tolerance of the geometric checks, metres.
TOL_M = 1e-6


@pytest.fixture(scope="module")
def city() -> RoadMap:
    return generate_city(CityConfig(seed=0, size_m=(400.0, 400.0)))


@pytest.fixture(scope="module")
def planned(city: RoadMap) -> dict[ChangeKind, WorldChange]:
    changes = plan_changes(city, 0, AT_NS)
    assert [c.kind for c in changes] == list(ALL_KINDS)
    return {c.kind: c for c in changes}


def _has(elements: list[MapElement], e: MapElement) -> bool:
    return any(x.category is e.category and np.array_equal(x.xy_m, e.xy_m) for x in elements)


def _hausdorff_m(a: MapElement, b: MapElement) -> float:
    return float(shapely.hausdorff_distance(element_geometry(a), element_geometry(b), densify=0.01))


def test_every_change_appears_at_its_time_and_not_before(city: RoadMap, planned: dict[ChangeKind, WorldChange]) -> None:
    changes = list(planned.values())
    before = apply_changes(city, changes, AT_NS - 1)
    after = apply_changes(city, changes, AT_NS)
    assert len(before.elements.elements) == len(city.elements.elements)
    assert all(x is y for x, y in zip(before.elements.elements, city.elements.elements, strict=True))
    assert [lane.lane_id for lane in before.lanes] == [lane.lane_id for lane in city.lanes]
    for change in changes:
        assert change.at_ns == AT_NS
        assert all(_has(before.elements.elements, e) and not _has(after.elements.elements, e) for e in change.removed)
        assert all(_has(after.elements.elements, e) and not _has(before.elements.elements, e) for e in change.added)
        assert all(e.category is change.category for e in change.removed + change.added)
    n_added = sum(len(c.added) for c in changes) - sum(len(c.removed) for c in changes)
    assert len(after.elements.elements) == len(city.elements.elements) + n_added


def test_crossing_removed_and_added(city: RoadMap, planned: dict[ChangeKind, WorldChange]) -> None:
    gone = planned[ChangeKind.CROSSING_REMOVED]
    assert len(gone.removed) == 1 and gone.added == () and gone.removed[0].category is Category.PED_CROSSING
    assert any(e is gone.removed[0] for e in city.elements.elements)

    new = planned[ChangeKind.CROSSING_ADDED]
    assert new.removed == () and len(new.added) == 1
    crossing = new.added[0]
    assert crossing.category is Category.PED_CROSSING and crossing.xy_m.shape == (4, 2)
    polygon = element_geometry(crossing)
    assert polygon.is_valid and polygon.exterior.is_ccw and polygon.area > 4.0 * 5.0
    centre = polygon.centroid
    existing = [element_geometry(e) for e in city.elements.of(Category.PED_CROSSING)]
    assert min(shapely.distance(centre, g) for g in existing) >= CROSSING_CLEARANCE_M - TOL_M
    assert any(shapely.intersects(polygon, shapely.LineString(lane.centerline_xy_m)) for lane in city.lanes)
    # curb to curb (less the 0.25 m gap), touching no curb
    curbs = [element_geometry(e) for e in city.elements.of(Category.BOUNDARY)]
    gap = min(shapely.distance(polygon, g) for g in curbs)
    assert 0.0 < gap <= 0.25 + 0.5


def test_divider_moved_sideways_by_half_to_two_metres(planned: dict[ChangeKind, WorldChange]) -> None:
    change = planned[ChangeKind.DIVIDER_MOVED]
    (old,), (new,) = change.removed, change.added
    assert old.category is new.category is Category.DIVIDER
    assert 0.5 - TOL_M <= _hausdorff_m(old, new) <= 2.0 + TOL_M
    # the same direction and length: a parallel line, not a reversed or truncated one
    assert np.hypot(*(new.xy_m[0] - old.xy_m[0])) <= 2.0 + TOL_M
    assert abs(cumulative_length(new.xy_m)[-1] - cumulative_length(old.xy_m)[-1]) <= 0.1
    assert change.where_xy_m().length == pytest.approx(
        element_geometry(old).length + element_geometry(new).length, abs=0.1
    )


def test_divider_removed(planned: dict[ChangeKind, WorldChange]) -> None:
    change = planned[ChangeKind.DIVIDER_REMOVED]
    assert change.added == () and len(change.removed) == 1
    assert change.removed[0].category is Category.DIVIDER and element_geometry(change.removed[0]).length >= 20.0


def test_boundary_moved_outward_on_a_stretch(city: RoadMap, planned: dict[ChangeKind, WorldChange]) -> None:
    change = planned[ChangeKind.BOUNDARY_MOVED]
    (old,), (new,) = change.removed, change.added
    assert old.category is new.category is Category.BOUNDARY
    assert 0.5 - TOL_M <= _hausdorff_m(old, new) <= 3.0 + TOL_M
    assert np.array_equal(new.xy_m[0], old.xy_m[0]) and np.array_equal(new.xy_m[-1], old.xy_m[-1])
    # only a ~50 m stretch moves (40 m at the full shift, 5 m ramps), the rest of the curb stays
    where = change.where_xy_m()
    old_part = shapely.intersection(where, shapely.buffer(element_geometry(old), TOL_M))
    assert 35.0 <= old_part.length <= 55.0 < element_geometry(old).length
    # outward: the moved stretch lies farther from the lanes than the old one
    lanes = shapely.union_all([shapely.LineString(lane.centerline_xy_m) for lane in city.lanes])
    new_part = shapely.difference(where, shapely.buffer(element_geometry(old), TOL_M))
    mid_old = shapely.line_interpolate_point(shapely.line_merge(old_part), 0.5, normalized=True)
    mid_new = shapely.line_interpolate_point(shapely.line_merge(new_part), 0.5, normalized=True)
    assert shapely.distance(mid_new, lanes) >= shapely.distance(mid_old, lanes) + 0.5 - TOL_M


def test_stretch_closed_leaves_the_graph_and_gets_barriers(
    city: RoadMap, planned: dict[ChangeKind, WorldChange]
) -> None:
    change = planned[ChangeKind.STRETCH_CLOSED]
    closed = set(change.closed_lane_ids)
    assert change.removed == () and len(change.added) == 2 and len(closed) >= 2
    assert all(e.category is Category.BOUNDARY and e.xy_m.shape == (2, 2) for e in change.added)
    assert all(3.0 <= element_geometry(e).length <= 30.0 for e in change.added)
    after = apply_changes(city, [change], AT_NS)
    assert {lane.lane_id for lane in after.lanes} == {lane.lane_id for lane in city.lanes} - closed
    assert not any(s in closed for lane in after.lanes for s in lane.successors)
    # the barriers stand across the closed road lanes (both directions)
    road = [lane for lane in city.lanes if lane.lane_id in closed and cumulative_length(lane.centerline_xy_m)[-1] >= 40]
    assert len(road) >= 2
    for barrier in change.added:
        assert all(shapely.intersects(element_geometry(barrier), shapely.LineString(r.centerline_xy_m)) for r in road)
    # random walks on the changed world never drive the closed road lanes; on the old one they do
    mids = shapely.points(
        [points_at(r.centerline_xy_m, np.array([cumulative_length(r.centerline_xy_m)[-1] / 2]))[0] for r in road]
    )

    def driven(world: RoadMap) -> int:
        graph, rng = LaneGraph.from_road_map(world), np.random.default_rng(3)
        routes = [shapely.LineString(graph.sample_route(400.0, rng)) for _ in range(300)]
        return sum(int((shapely.distance(mids, r) < 0.01).any()) for r in routes)

    assert driven(city) > 0
    assert driven(after) == 0


def test_apply_changes_matches_by_geometry_and_rejects_unknown_elements(
    city: RoadMap, planned: dict[ChangeKind, WorldChange]
) -> None:
    gone = planned[ChangeKind.CROSSING_REMOVED].removed[0]
    copy = MapElement(gone.category, gone.xy_m.copy())
    after = apply_changes(city, [WorldChange(ChangeKind.CROSSING_REMOVED, AT_NS, removed=(copy,))], AT_NS)
    assert not _has(after.elements.elements, gone)
    stranger = MapElement(Category.PED_CROSSING, gone.xy_m + 1000.0)
    with pytest.raises(ValueError, match="not in the map"):
        apply_changes(city, [WorldChange(ChangeKind.CROSSING_REMOVED, AT_NS, removed=(stranger,))], AT_NS)
    everything = WorldChange(
        ChangeKind.STRETCH_CLOSED, AT_NS, closed_lane_ids=tuple(lane.lane_id for lane in city.lanes)
    )
    with pytest.raises(ValueError, match="without a lane"):
        apply_changes(city, [everything], AT_NS)
    assert apply_changes(city, [everything], AT_NS - 1).lanes == city.lanes


def _same_change(a: WorldChange, b: WorldChange) -> bool:
    pairs = list(zip(a.removed, b.removed, strict=True)) + list(zip(a.added, b.added, strict=True))
    return (
        a.kind is b.kind
        and a.closed_lane_ids == b.closed_lane_ids
        and len(a.removed) == len(b.removed)
        and len(a.added) == len(b.added)
        and all(np.array_equal(x.xy_m, y.xy_m) for x, y in pairs)
    )


def test_plan_is_deterministic_for_a_seed(city: RoadMap) -> None:
    one = plan_changes(city, 5, AT_NS)
    two = plan_changes(city, np.random.default_rng(5), AT_NS)
    assert len(one) == len(two) == len(ALL_KINDS)
    assert all(_same_change(a, b) for a, b in zip(one, two, strict=True))
    other = plan_changes(city, 6, AT_NS)
    assert not all(_same_change(a, b) for a, b in zip(one, other, strict=True))
    scenario = changes_scenario(city, 5, AT_NS)
    assert scenario.name == f"{city.name}-changes-seed5" and scenario.seed == 5
    assert all(_same_change(a, b) for a, b in zip(one, scenario.changes, strict=True))


def test_planned_changes_are_spread_apart_and_touch_each_element_once() -> None:
    city = generate_city(CityConfig(seed=2, size_m=(600.0, 600.0)))
    changes = plan_changes(city, 1, AT_NS, per_kind=2, min_separation_m=60.0, strict=False)
    assert len(changes) >= len(ALL_KINDS)
    places = [c.where_xy_m() for c in changes]
    gaps = [shapely.distance(a, b) for i, a in enumerate(places) for b in places[i + 1 :]]
    assert min(gaps) >= 60.0 - TOL_M
    removed_ids = [id(e) for c in changes for e in c.removed]
    assert len(removed_ids) == len(set(removed_ids))
    apply_changes(city, changes, AT_NS)  # every removed element is still there when its change applies


def test_a_map_without_crossings_cannot_lose_one() -> None:
    city = generate_city(CityConfig(seed=4, size_m=(300.0, 300.0), crossing_probability=0.0))
    assert city.elements.of(Category.PED_CROSSING) == []
    with pytest.raises(ValueError, match="crossing_removed"):
        plan_changes(city, 0, AT_NS, kinds=[ChangeKind.CROSSING_REMOVED])
    assert plan_changes(city, 0, AT_NS, kinds=[ChangeKind.CROSSING_REMOVED], strict=False) == []
    added = plan_changes(city, 0, AT_NS, kinds=[ChangeKind.CROSSING_ADDED])
    assert len(added) == 1 and added[0].kind is ChangeKind.CROSSING_ADDED
    with pytest.raises(ValueError):
        plan_changes(city, 0, AT_NS, per_kind=-1)


def test_change_time_between_splits_the_tours() -> None:
    for k in range(1, 6):
        at = change_time_between(SHORT, 9, k)
        assert tour_start_ns(SHORT, 9, k - 1) < at <= tour_start_ns(SHORT, 9, k)
    assert change_time_between(SHORT, 9, 0) == parse_utc(SHORT.start_time_utc) <= tour_start_ns(SHORT, 9, 0)
    with pytest.raises(ValueError):
        change_time_between(SHORT, 9, -1)


def _arrays(sim: SimulatedTour) -> list[np.ndarray]:
    out = [sim.route_xy_m, sim.true_xy_m_grid_heading_deg, sim.reported_xy_m_grid_heading_deg]
    for frame in sim.tour.frames:
        out.append(np.array([frame.timestamp_ns, frame.pose.lon_deg, frame.pose.lat_deg, frame.pose.heading_deg]))
        out.extend(e.xy_m for e in frame.elements)
    return out


def _identical(a: SimulatedTour, b: SimulatedTour) -> bool:
    return (
        a.tour.tour_id == b.tour.tour_id
        and a.tour.started_at == b.tour.started_at
        and a.frame_sources == b.frame_sources
        and a.observed_gt == b.observed_gt
        and all(np.array_equal(x, y) for x, y in zip(_arrays(a), _arrays(b), strict=True))
    )


def test_tours_before_a_change_are_unchanged_and_after_see_the_new_world(
    city: RoadMap, planned: dict[ChangeKind, WorldChange], monkeypatch: pytest.MonkeyPatch
) -> None:
    n_before, n_after, seed = 3, 25, 4
    at = change_time_between(SHORT, seed, n_before)
    changes = [dataclasses.replace(c, at_ns=at) for c in planned.values()]
    calls: list[int] = []
    real_apply = changes_module.apply_changes
    monkeypatch.setattr(changes_module, "apply_changes", lambda *a: calls.append(1) or real_apply(*a))
    tours = simulate_tours_over_time(city, changes, SHORT, n_before + n_after, seed)
    assert len(calls) == 1  # one world per epoch, not one per tour
    assert [t.tour.tour_id for t in tours] == [f"sim-{seed}-{i:05d}" for i in range(n_before + n_after)]

    plain = simulate_tours_with_truth(city, SHORT, n_before, seed)
    assert all(_identical(a, b) for a, b in zip(tours[:n_before], plain, strict=True))

    world = real_apply(city, changes, at)
    after = tours[n_before:]
    assert all(parse_utc(t.tour.started_at) >= at for t in after)
    again = simulate_tour_indices(world, SHORT, range(n_before, n_before + n_after), seed)
    assert all(_identical(a, b) for a, b in zip(after, again, strict=True))

    gone = planned[ChangeKind.CROSSING_REMOVED].removed[0]
    gone_place = element_geometry(gone)
    passing = [t for t in after if shapely.distance(shapely.LineString(t.route_xy_m), gone_place) < 10.0]
    assert passing
    # on the old world the same tours report the crossing: the check below is not vacuous
    k_gone = next(k for k, e in enumerate(city.elements.elements) if e is gone)
    old_world = simulate_tour_indices(city, SHORT, range(n_before, n_before + n_after), seed)
    assert any(k_gone in {s for frame in t.frame_sources for s in frame} for t in old_world)
    for t in after:
        sources = {s for frame in t.frame_sources for s in frame if s >= 0} | set(t.observed_gt)
        assert not any(_has([world.elements.elements[s]], gone) for s in sources)

    closed = set(planned[ChangeKind.STRETCH_CLOSED].closed_lane_ids)
    road = [lane for lane in city.lanes if lane.lane_id in closed and cumulative_length(lane.centerline_xy_m)[-1] >= 40]
    mids = shapely.points(
        [points_at(r.centerline_xy_m, np.array([cumulative_length(r.centerline_xy_m)[-1] / 2]))[0] for r in road]
    )
    for t in after:
        assert shapely.distance(mids, shapely.LineString(t.route_xy_m)).min() > 0.01


def test_no_changes_means_the_plain_simulation(city: RoadMap) -> None:
    tours = simulate_tours_over_time(city, [], SHORT, 2, 8, vehicle_prefix="x")
    plain = simulate_tours_with_truth(city, SHORT, 2, 8, vehicle_prefix="x")
    assert all(_identical(a, b) for a, b in zip(tours, plain, strict=True))
    assert simulate_tours_over_time(city, [], SHORT, 0, 8) == []
    with pytest.raises(ValueError):
        simulate_tours_over_time(city, [], SHORT, -1, 8)
