"""Tests for pipeline/sim/routes.py: the lane graph, random routes, coverage and frame stations."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.elements import VectorMap
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.road_map import Lane, RoadMap
from pipeline.sim.routes import LaneGraph, frame_stations, routes_covering
from tests.pipeline.sim.conftest import CRS, ORIGIN_LONLAT, loop_road_map, origin_xy


def test_route_on_a_loop_has_the_requested_length() -> None:
    graph = LaneGraph.from_road_map(loop_road_map(with_reverse=False))
    rng = np.random.default_rng(0)
    for length in (30.0, 250.0, 1234.5):
        route = graph.sample_route(length, rng)
        seg = np.hypot(*np.diff(route, axis=0).T)
        assert seg.sum() == pytest.approx(length, abs=1e-6)
        assert (seg > 0).all()


def test_route_avoids_u_turns_when_the_graph_allows() -> None:
    graph = LaneGraph.from_road_map(loop_road_map(with_reverse=True))
    rng = np.random.default_rng(1)

    def turns_back(route: np.ndarray) -> bool:
        d = np.diff(route, axis=0)
        d /= np.hypot(d[:, 0], d[:, 1])[:, None]
        return bool((np.einsum("ij,ij->i", d[1:], d[:-1]) < -0.9).any())

    assert not any(turns_back(graph.sample_route(900.0, rng)) for _ in range(30))
    assert any(turns_back(graph.sample_route(900.0, rng, avoid_u_turns=False)) for _ in range(30))


def test_route_takes_the_only_successor_even_if_it_is_a_u_turn(straight: RoadMap) -> None:
    graph = LaneGraph.from_road_map(straight)
    route = graph.sample_route(1000.0, np.random.default_rng(2))
    assert np.hypot(*np.diff(route, axis=0).T).sum() == pytest.approx(1000.0, abs=1e-6)


def test_route_stops_at_a_dead_end() -> None:
    xy = np.array([[0.0, 0.0], [50.0, 0.0]]) + origin_xy()
    road = RoadMap("dead-end", VectorMap(CRS, []), [Lane(7, xy, (99,))], ORIGIN_LONLAT)  # 99: dangling id
    route = LaneGraph.from_road_map(road).sample_route(500.0, np.random.default_rng(0))
    assert np.hypot(*np.diff(route, axis=0).T).sum() <= 50.0 + 1e-9
    assert np.allclose(route[-1], xy[-1], atol=1e-9)


def test_lane_graph_rejects_maps_without_lanes() -> None:
    with pytest.raises(ValueError):
        LaneGraph.from_road_map(RoadMap("none", VectorMap(CRS, [])))
    flat = Lane(0, np.array([[1.0, 1.0], [1.0, 1.0]]))
    with pytest.raises(ValueError):
        LaneGraph.from_road_map(RoadMap("degenerate", VectorMap(CRS, []), [flat]))


def test_frame_stations_spacing_and_heading() -> None:
    route = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0]])
    arc, xy, heading = frame_stations(route, 30.0)
    assert np.allclose(arc, [0, 30, 60, 90, 120, 150, 180], atol=1e-12)
    assert np.allclose(xy[1], [30.0, 0.0], atol=1e-12) and np.allclose(xy[-1], [100.0, 80.0], atol=1e-12)
    assert np.allclose(heading[[0, 1, 2]], 90.0, atol=1e-9)  # east = grid bearing 90
    assert np.allclose(heading[[4, 5, 6]], 0.0, atol=1e-9)  # north
    assert ((heading >= 0) & (heading < 360)).all()


def test_routes_covering() -> None:
    road = loop_road_map(with_reverse=True)  # 800 m of lanes, 400 m of road
    cfg = SimulatorConfig(route_length_m=(100.0, 300.0))
    assert routes_covering(road, 5.0, cfg) == 10
    assert routes_covering(road, 5.0, cfg, lanes_per_road=1.0) == 20
    assert routes_covering(road, 0.0, cfg) == 0
    with pytest.raises(ValueError):
        routes_covering(road, -1.0, cfg)
