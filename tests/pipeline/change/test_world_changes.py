"""Time-aware fusion on simulated world changes: a removed crossing leaves the map, an unchanged
world with many old tours shows no change (the issue's two acceptance cases, in memory)."""

from __future__ import annotations

import shapely

from pipeline.align.correction import apply_corrections
from pipeline.align.estimator import align_tours
from pipeline.change.config import TIMELESS, FreshnessConfig
from pipeline.change.detect import ChangeKind
from pipeline.core.elements import Category, element_geometry
from pipeline.core.projection import Projector, project_to_world
from pipeline.core.tiles import TileGrid
from pipeline.fusion.driver import fuse_tiles
from pipeline.fusion.vote import VoteFusion
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from tests.conftest import RemovedCrossing


def _crossings_at(elements: list, place: shapely.Geometry) -> list:  # type: ignore[type-arg]
    return [e for e in elements if e.category is Category.PED_CROSSING and element_geometry(e).intersects(place)]


def test_a_removed_crossing_leaves_the_map_and_is_listed_as_removed(removed_crossing: RemovedCrossing) -> None:
    city, change = removed_crossing.road_map, removed_crossing.change
    projector = Projector(city.crs)
    world = [project_to_world(t, projector) for t in removed_crossing.tours]
    grid = TileGrid(city.crs)
    place = change.where_xy_m()
    fresh = fuse_tiles(world, grid, {"vote": VoteFusion()}, freshness=FreshnessConfig())
    assert _crossings_at(fresh.maps["vote"].elements, place) == []
    removed = [c for c in fresh.changes if c.kind is ChangeKind.REMOVED and c.category is Category.PED_CROSSING]
    assert any(shapely.Polygon(c.outline_xy_m).intersects(place) for c in removed), fresh.changes
    (listed,) = [c for c in removed if shapely.Polygon(c.outline_xy_m).intersects(place)]
    # the split is the one the evidence supports: old tours that happened to miss the crossing just
    # before it went look like post-change ones; within a few tours (an hour apart) of the truth
    assert abs(listed.since_ns - change.at_ns) < 6 * 3600 * 10**9 and listed.before_ns < listed.since_ns
    # without the age rule nothing is listed
    assert fuse_tiles(world, grid, {"vote": VoteFusion()}, freshness=TIMELESS).changes == []
    # the same tours before the change only: the crossing is there (the control of the control)
    before = fuse_tiles(world[: removed_crossing.n_before], grid, {"vote": VoteFusion()}, freshness=FreshnessConfig())
    assert _crossings_at(before.maps["vote"].elements, place)
    assert not [c for c in before.changes if c.category is Category.PED_CROSSING]


def test_an_unchanged_world_with_many_old_tours_shows_no_change() -> None:
    # one seeded world (80 tours, 9 days of history); the false-change rate over many nights and a
    # larger city is what `gnmap bench freshness` measures
    city = generate_city(CityConfig(seed=12, size_m=(300.0, 300.0)))
    projector = Projector(city.crs)
    tours = simulate_tours(city, SimulatorConfig(route_length_m=(300.0, 800.0)), 80, seed=7)
    world = [project_to_world(t, projector) for t in tours]
    world = apply_corrections(world, align_tours(world))  # as the service's rebuild does
    fused = fuse_tiles(world, TileGrid(city.crs), {"vote": VoteFusion()}, freshness=FreshnessConfig())
    assert fused.changes == []
