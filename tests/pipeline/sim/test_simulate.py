"""Tests for pipeline/sim/simulate.py on tiny hand-built road maps (no dependency on map generators)."""

from __future__ import annotations

import dataclasses
import math
from datetime import datetime

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category, MapElement, VectorMap
from pipeline.core.geometry import Affine2D
from pipeline.core.projection import Projector, project_to_world, utm_crs_for_lonlat
from pipeline.core.tours import SensorRange
from pipeline.sim.maps.road_map import Lane, RoadMap
from pipeline.sim.simulate import (
    GHOST,
    MAX_POINT_RANGE_M,
    LaneGraph,
    PerceivedElement,
    SimulatedTour,
    SimulatorConfig,
    frame_stations,
    render_frames,
    routes_covering,
    simulate_tours,
    simulate_tours_with_truth,
    smooth_process,
)

ORIGIN_LONLAT = (8.4037, 49.0069)  # Karlsruhe
CRS = utm_crs_for_lonlat(*ORIGIN_LONLAT)


def _origin_xy() -> np.ndarray:
    return Projector(CRS).xy_m_from_lonlat(np.array([ORIGIN_LONLAT]))[0]


def _straight_road_map(half_length_m: float = 200.0) -> RoadMap:
    """Two opposite straight lanes along +x (U-turn only at the ends), a split divider, two
    boundaries and one crossing, around the origin in UTM 32N."""
    x0, y0 = _origin_xy()
    L = half_length_m
    east = np.array([[x0 - L, y0 - 1.75], [x0 + L, y0 - 1.75]])
    west = np.array([[x0 + L, y0 + 1.75], [x0 - L, y0 + 1.75]])
    elements = [
        MapElement(Category.DIVIDER, np.array([[x0 - L, y0], [x0 - 5, y0]])),
        MapElement(Category.DIVIDER, np.array([[x0 + 5, y0], [x0 + 80, y0], [x0 + L, y0]])),
        MapElement(Category.BOUNDARY, np.array([[x0 - L, y0 - 3.5], [x0 + L, y0 - 3.5]])),
        MapElement(Category.BOUNDARY, np.array([[x0 - L, y0 + 3.5], [x0 + L, y0 + 3.5]])),
        MapElement(
            Category.PED_CROSSING,
            np.array([[x0 - 2, y0 - 3.5], [x0 + 2, y0 - 3.5], [x0 + 2, y0 + 3.5], [x0 - 2, y0 + 3.5]]),
        ),
    ]
    lanes = [Lane(0, east, (1,)), Lane(1, west, (0,))]
    return RoadMap("straight", VectorMap(CRS, elements), lanes, ORIGIN_LONLAT)


def _grid_road_map(n_blocks: int = 3, block_m: float = 100.0) -> RoadMap:
    """A Manhattan grid of two-lane roads with turns at every node (lanes may U-turn)."""
    x0, y0 = _origin_xy()
    nodes = [(i, j) for i in range(n_blocks + 1) for j in range(n_blocks + 1)]
    edges = [((i, j), (i + 1, j)) for i, j in nodes if i < n_blocks]
    edges += [((i, j), (i, j + 1)) for i, j in nodes if j < n_blocks]
    lanes_by_start: dict[tuple[int, int], list[int]] = {}
    lane_defs: list[tuple[np.ndarray, tuple[int, int]]] = []
    elements: list[MapElement] = []
    for a, b in edges:
        pa = np.array([x0 + a[0] * block_m, y0 + a[1] * block_m])
        pb = np.array([x0 + b[0] * block_m, y0 + b[1] * block_m])
        d = (pb - pa) / np.linalg.norm(pb - pa)
        n = np.array([-d[1], d[0]])
        for start, end, sign in ((pa, pb, -1.0), (pb, pa, 1.0)):
            lanes_by_start.setdefault((a if start is pa else b), []).append(len(lane_defs))
            lane_defs.append((np.array([start + sign * 1.75 * n, end + sign * 1.75 * n]), b if start is pa else a))
        s, e = pa + 9 * d, pb - 9 * d
        elements.append(MapElement(Category.DIVIDER, np.array([s, (s + e) / 2, e])))
        for side in (-3.5, 3.5):
            elements.append(MapElement(Category.BOUNDARY, np.array([s + side * n, e + side * n])))
        for c in (pa + 6.5 * d, pb - 6.5 * d):
            corners = [c - 2 * d - 3.5 * n, c + 2 * d - 3.5 * n, c + 2 * d + 3.5 * n, c - 2 * d + 3.5 * n]
            elements.append(MapElement(Category.PED_CROSSING, np.array(corners)))
    lanes = [Lane(i, xy, tuple(lanes_by_start[end])) for i, (xy, end) in enumerate(lane_defs)]
    return RoadMap(f"grid{n_blocks}", VectorMap(CRS, elements), lanes, ORIGIN_LONLAT)


@pytest.fixture(scope="module")
def straight() -> RoadMap:
    return _straight_road_map()


@pytest.fixture(scope="module")
def grid() -> RoadMap:
    return _grid_road_map()


SHORT = {"route_length_m": (150.0, 400.0)}


# ------------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        {"frame_spacing_m": 0.0},
        {"detection_prob": 1.5},
        {"pose_bias_xy_sigma_m": -0.1},
        {"route_length_m": (10.0, 5.0)},
        {"resample_points": (2, 20)},
        {"sensor": SensorRange(-80.0, 80.0, -60.0, 60.0)},
        {"sensor": SensorRange(10.0, -10.0, -15.0, 15.0)},
        {"truncation_max_fraction": 1.0},
        {"ghost_kind_weights": (0.0, 0.0, 0.0)},
        {"start_time_utc": "yesterday"},
        {"speed_mps": math.nan},
        {"ghost_rate_per_100m": -1},
        {"n_vehicles": 0},
    ],
)
def test_config_rejects_invalid_values(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SimulatorConfig(**bad)  # type: ignore[arg-type]


def test_resolved_folds_scales_into_knobs() -> None:
    base = SimulatorConfig()
    doubled = dataclasses.replace(base, pose_error_scale=2.0).resolved()
    assert doubled.pose_bias_xy_sigma_m == pytest.approx(2 * base.pose_bias_xy_sigma_m, abs=1e-12)
    assert doubled.vertex_noise_sigma_m == pytest.approx(base.vertex_noise_sigma_m, abs=1e-12)
    assert doubled.pose_error_scale == 1.0
    noisy = dataclasses.replace(base, noise_scale=2.0).resolved()
    assert 1 - noisy.detection_prob == pytest.approx(2 * (1 - base.detection_prob), abs=1e-12)
    assert noisy.ghost_rate_per_100m == pytest.approx(2 * base.ghost_rate_per_100m, abs=1e-12)
    assert dataclasses.replace(base, noise_scale=10.0).resolved().detection_prob == 0.0  # clamped
    off = dataclasses.replace(base, noise_scale=0.0).resolved()
    assert off.detection_prob == 1.0
    assert off.ghost_rate_per_100m == off.pose_bias_xy_sigma_m == off.flicker_miss_prob == 0.0


def test_noiseless_allows_switching_one_error_on() -> None:
    cfg = SimulatorConfig.noiseless(confusion_prob=1.0).resolved()
    assert cfg.confusion_prob == 1.0
    assert cfg.detection_prob == 1.0 and cfg.pose_bias_heading_sigma_deg == 0.0


def test_randomized_is_seeded_and_bounded() -> None:
    a = SimulatorConfig.randomized(np.random.default_rng(3))
    b = SimulatorConfig.randomized(np.random.default_rng(3))
    assert a == b
    base = SimulatorConfig()
    draws = [SimulatorConfig.randomized(np.random.default_rng(i), spread=2.0) for i in range(20)]
    ratios = np.array([d.pose_bias_xy_sigma_m / base.pose_bias_xy_sigma_m for d in draws])
    assert ratios.min() >= 0.5 - 1e-12 and ratios.max() <= 2.0 + 1e-12
    assert len(set(ratios.round(6))) == 20  # varied
    assert all(0.0 <= d.detection_prob <= 1.0 for d in draws)
    with pytest.raises(ValueError):
        SimulatorConfig.randomized(np.random.default_rng(0), spread=0.5)


# ------------------------------------------------------------------------------------------------
# Routes and stations
# ------------------------------------------------------------------------------------------------


def _loop_road_map(with_reverse: bool) -> RoadMap:
    sq = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]]) + _origin_xy()
    lanes = [Lane(i, np.array([sq[i], sq[(i + 1) % 4]]), ((i + 1) % 4,)) for i in range(4)]
    if with_reverse:  # lanes 4..7 run the loop backwards; every lane may also U-turn
        lanes = [Lane(i, lane.centerline_xy_m, ((i + 1) % 4, 4 + i)) for i, lane in enumerate(lanes)]
        lanes += [Lane(4 + i, np.array([sq[(i + 1) % 4], sq[i]]), ((i - 1) % 4 + 4, i)) for i in range(4)]
    return RoadMap("loop", VectorMap(CRS, []), lanes, ORIGIN_LONLAT)


def test_route_on_a_loop_has_the_requested_length() -> None:
    graph = LaneGraph.from_road_map(_loop_road_map(with_reverse=False))
    rng = np.random.default_rng(0)
    for length in (30.0, 250.0, 1234.5):
        route = graph.sample_route(length, rng)
        seg = np.hypot(*np.diff(route, axis=0).T)
        assert seg.sum() == pytest.approx(length, abs=1e-6)
        assert (seg > 0).all()


def test_route_avoids_u_turns_when_the_graph_allows() -> None:
    graph = LaneGraph.from_road_map(_loop_road_map(with_reverse=True))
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
    xy = np.array([[0.0, 0.0], [50.0, 0.0]]) + _origin_xy()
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
    road = _loop_road_map(with_reverse=True)  # 800 m of lanes, 400 m of road
    cfg = SimulatorConfig(route_length_m=(100.0, 300.0))
    assert routes_covering(road, 5.0, cfg) == 10
    assert routes_covering(road, 5.0, cfg, lanes_per_road=1.0) == 20
    assert routes_covering(road, 0.0, cfg) == 0
    with pytest.raises(ValueError):
        routes_covering(road, -1.0, cfg)


# ------------------------------------------------------------------------------------------------
# Error processes and geometry helpers
# ------------------------------------------------------------------------------------------------


def test_smooth_process_statistics_and_smoothness() -> None:
    s = np.linspace(0.0, 1000.0, 201)
    samples = np.stack([smooth_process(s, 0.2, 200.0, 1, np.random.default_rng(i))[:, 0] for i in range(400)])
    assert samples.std() == pytest.approx(0.2, rel=0.1)
    # correlation at a lag of one correlation length ~ exp(-1/2), tolerance 0.1
    lag = 40  # 200 m at 5 m spacing
    corr = np.mean(samples[:, :-lag] * samples[:, lag:]) / samples.var()
    assert corr == pytest.approx(math.exp(-0.5), abs=0.1)
    assert np.abs(np.diff(samples, axis=1)).max() < 0.1  # no jumps over 5 m
    ring = smooth_process(np.array([0.0, 30.0]), 1.0, 8.0, 2, np.random.default_rng(0), period_m=30.0)
    assert np.allclose(ring[0], ring[1], atol=1e-9)
    assert np.allclose(smooth_process(s, 0.0, 10.0, 2, np.random.default_rng(0)), 0.0)


def _identity_frame() -> Affine2D:
    """One frame whose ego frame is the world frame."""
    return Affine2D(np.eye(2)[None], np.zeros((1, 2)))


def test_render_splits_a_line_that_leaves_and_reenters_the_box() -> None:
    u_shape = np.array([[-20.0, 0.0], [-20.0, 40.0], [20.0, 40.0], [20.0, 0.0]])  # out at y=15, back in
    perceived = [PerceivedElement(u_shape, Category.BOUNDARY, 4)]
    cfg = SimulatorConfig.noiseless().resolved()
    elements, sources = render_frames(perceived, _identity_frame(), cfg, np.random.default_rng(0))
    assert len(elements[0]) == 2 and sources[0] == [4, 4]
    for e in elements[0]:
        assert np.allclose(np.abs(e.xy_m[:, 0]), 20.0, atol=1e-9)
        assert e.xy_m[:, 1].max() == pytest.approx(15.0, abs=1e-9)


def test_render_clips_crossings_and_drops_slivers_and_empty_input() -> None:
    big = np.array([[25.0, -5.0], [35.0, -5.0], [35.0, 5.0], [25.0, 5.0]])  # half inside (x <= 30)
    sliver = np.array([[29.9, -5.0], [31.0, -5.0], [31.0, 5.0], [29.9, 5.0]])  # 0.1 m x 10 m inside
    outside = np.array([[40.0, 0.0], [50.0, 0.0]])
    perceived = [
        PerceivedElement(big, Category.PED_CROSSING, 0),
        PerceivedElement(sliver, Category.PED_CROSSING, 1),
        PerceivedElement(outside, Category.DIVIDER, 2),
    ]
    cfg = SimulatorConfig.noiseless().resolved()
    elements, sources = render_frames(perceived, _identity_frame(), cfg, np.random.default_rng(0))
    assert sources == [[0]]
    assert shapely.Polygon(elements[0][0].xy_m).area == pytest.approx(50.0, abs=1e-9)
    empty, empty_sources = render_frames([], _identity_frame(), cfg, np.random.default_rng(0))
    assert empty == [[]] and empty_sources == [[]]


def test_range_dependent_miss_drops_far_parts_more() -> None:
    near = np.array([[-1.0, 0.5], [1.0, 0.5]])
    far = np.array([[27.0, 14.0], [29.0, 14.0]])
    perceived = [PerceivedElement(near, Category.DIVIDER, 0), PerceivedElement(far, Category.DIVIDER, 1)]
    cfg = SimulatorConfig.noiseless(range_miss_prob=1.0).resolved()
    shown = np.zeros(2)
    for i in range(200):
        _, sources = render_frames(perceived, _identity_frame(), cfg, np.random.default_rng(i))
        shown += np.isin([0, 1], sources[0])
    # miss probability = distance / 33.5 m: near ~0.03, far ~0.93; tolerance ~4 binomial std
    assert shown[0] / 200 > 0.9 and shown[1] / 200 < 0.2


# ------------------------------------------------------------------------------------------------
# Tours
# ------------------------------------------------------------------------------------------------


def _tour_arrays(sim: SimulatedTour) -> list[np.ndarray]:
    out = [sim.true_xy_m_grid_heading_deg, sim.reported_xy_m_grid_heading_deg, sim.pose_error]
    for frame in sim.tour.frames:
        out.append(np.array([frame.timestamp_ns, frame.pose.lon_deg, frame.pose.lat_deg, frame.pose.heading_deg]))
        out.extend(np.append(e.xy_m.ravel(), e.score) for e in frame.elements)
    return out


def test_same_seed_same_output_and_tours_independent_of_count(grid: RoadMap) -> None:
    cfg = SimulatorConfig(**SHORT)
    a = simulate_tours_with_truth(grid, cfg, 3, seed=11)
    b = simulate_tours_with_truth(grid, cfg, 3, seed=11)
    c = simulate_tours_with_truth(grid, cfg, 2, seed=11)
    for x, y in zip(a, b, strict=True):
        assert x.tour.tour_id == y.tour.tour_id and x.tour.started_at == y.tour.started_at
        assert all(np.array_equal(p, q) for p, q in zip(_tour_arrays(x), _tour_arrays(y), strict=True))
    assert all(np.array_equal(p, q) for p, q in zip(_tour_arrays(a[1]), _tour_arrays(c[1]), strict=True))
    other = simulate_tours_with_truth(grid, cfg, 1, seed=12)[0]
    assert not np.array_equal(other.route_xy_m, a[0].route_xy_m) or other.tour.tour_id != a[0].tour.tour_id
    assert len({t.tour.tour_id for t in a}) == 3
    assert simulate_tours(grid, cfg, 0, seed=1) == []
    with pytest.raises(ValueError):
        simulate_tours(grid, cfg, 1, seed=-1)


def test_noise_sweep_keeps_routes_and_scales_the_same_pose_error(grid: RoadMap) -> None:
    cfg = SimulatorConfig(**SHORT)
    one = simulate_tours_with_truth(grid, cfg, 2, seed=5)
    two = simulate_tours_with_truth(grid, dataclasses.replace(cfg, pose_error_scale=2.0), 2, seed=5)
    for x, y in zip(one, two, strict=True):
        assert np.array_equal(x.route_xy_m, y.route_xy_m)
        assert np.allclose(y.pose_error, 2.0 * x.pose_error, atol=1e-12)


def test_noiseless_tours_reproduce_the_ground_truth_within_2cm(straight: RoadMap, grid: RoadMap) -> None:
    cfg = SimulatorConfig.noiseless(route_length_m=(300.0, 600.0), frame_spacing_m=20.0)
    projector = Projector(CRS)
    for road in (straight, grid):
        gt = {c: shapely.union_all([shapely.LineString(e.xy_m) for e in road.elements.of(c)]) for c in Category}
        gt[Category.PED_CROSSING] = shapely.union_all(
            [shapely.Polygon(e.xy_m) for e in road.elements.of(Category.PED_CROSSING)]
        )
        n_elements = 0
        for sim in simulate_tours_with_truth(road, cfg, 3, seed=7):
            assert np.array_equal(sim.pose_error, np.zeros_like(sim.pose_error))
            assert sim.detected_gt == sim.observed_gt
            world = project_to_world(sim.tour, projector)
            assert np.allclose(world.trajectory_xy_m, sim.true_xy_m_grid_heading_deg[:, :2], atol=1e-3)
            for e in world.elements:
                n_elements += 1
                if e.category is Category.PED_CROSSING:
                    assert gt[e.category].buffer(0.02).contains(shapely.Polygon(e.xy_m))
                else:
                    line = shapely.LineString(e.xy_m)
                    probe = shapely.points(shapely.get_coordinates(shapely.segmentize(line, 0.5)))
                    assert shapely.distance(probe, gt[e.category]).max() <= 0.02
        assert n_elements > 10


def test_reported_pose_error_displaces_the_projected_elements(straight: RoadMap) -> None:
    cfg = SimulatorConfig.noiseless(pose_bias_xy_sigma_m=1.0, **SHORT)  # translation bias only
    projector = Projector(CRS)
    lines = shapely.union_all([shapely.LineString(e.xy_m) for e in straight.elements.elements])
    for sim in simulate_tours_with_truth(straight, cfg, 3, seed=6):
        assert np.allclose(sim.pose_error, sim.pose_bias, atol=1e-12) and np.abs(sim.pose_bias[:2]).max() > 0.05
        world = project_to_world(sim.tour, projector)
        for e in world.elements:
            if e.category.is_polygon:
                continue
            # elements are in the true ego frame: shifted back by the bias they lie on the truth (2 cm)
            back = shapely.points(e.xy_m - sim.pose_bias[:2])
            assert shapely.distance(back, lines).max() <= 0.02


def test_detection_rate_matches_the_configured_probability(straight: RoadMap) -> None:
    cfg = SimulatorConfig(
        route_length_m=(150.0, 300.0),
        detection_prob=0.65,
        flicker_miss_prob=0.0,
        range_miss_prob=0.0,
        ghost_rate_per_100m=0.0,
        min_line_length_m=0.05,
        min_crossing_area_m2=0.05,
    )
    sims = simulate_tours_with_truth(straight, cfg, 150, seed=3)
    observed = sum(len(s.observed_gt) for s in sims)
    detected = sum(len(s.detected_gt) for s in sims)
    emitted = sum(len({i for f in s.frame_sources for i in f}) for s in sims)
    assert observed > 400
    # binomial std ~ 0.02 at this n; tolerance 0.06
    assert detected / observed == pytest.approx(0.65, abs=0.06)
    assert emitted / observed == pytest.approx(detected / observed, abs=0.03)


def test_pose_bias_statistics_and_reported_poses(straight: RoadMap) -> None:
    cfg = SimulatorConfig(route_length_m=(60.0, 120.0), ghost_rate_per_100m=0.0)
    sims = simulate_tours_with_truth(straight, cfg, 300, seed=9)
    bias = np.stack([s.pose_bias for s in sims])
    # std within 15 % of the configured sigma; means within 4 standard errors
    assert bias[:, :2].std() == pytest.approx(cfg.pose_bias_xy_sigma_m, rel=0.15)
    assert bias[:, 2].std() == pytest.approx(cfg.pose_bias_heading_sigma_deg, rel=0.15)
    assert np.abs(bias[:, :2].mean(axis=0)).max() < 4 * cfg.pose_bias_xy_sigma_m / math.sqrt(300)
    error = np.concatenate([s.pose_error - s.pose_bias for s in sims])  # drift + jitter
    expected = math.hypot(cfg.pose_drift_xy_sigma_m, cfg.pose_jitter_xy_sigma_m)
    assert error[:, :2].std() == pytest.approx(expected, rel=0.25)
    projector = Projector(CRS)
    for s in sims[:5]:
        lonlat = np.array([[f.pose.lon_deg, f.pose.lat_deg] for f in s.tour.frames])
        assert np.allclose(projector.xy_m_from_lonlat(lonlat), s.reported_xy_m_grid_heading_deg[:, :2], atol=1e-3)
        assert np.allclose(
            s.reported_xy_m_grid_heading_deg[:, :2],
            s.true_xy_m_grid_heading_deg[:, :2] + s.pose_error[:, :2],
            atol=1e-9,
        )


def _assert_valid_tour(sim: SimulatedTour) -> None:
    tour = sim.tour
    assert tour.tour_id and tour.vehicle_id and len(tour.frames) >= 1
    started_ns = datetime.fromisoformat(tour.started_at).timestamp() * 1e9
    ts = np.array([f.timestamp_ns for f in tour.frames])
    assert abs(ts[0] - started_ns) < 1e3 and (np.diff(ts) > 0).all()
    for frame, sources in zip(tour.frames, sim.frame_sources, strict=True):
        assert 0.0 <= frame.pose.heading_deg < 360.0
        assert -180 <= frame.pose.lon_deg <= 180 and -90 <= frame.pose.lat_deg <= 90
        assert len(sources) == len(frame.elements)
        for e in frame.elements:
            assert isinstance(e.category, Category) and 0.0 <= e.score <= 1.0
            assert np.isfinite(e.xy_m).all() and np.hypot(*e.xy_m.T).max() < MAX_POINT_RANGE_M
            if e.category.is_polygon:
                assert len(e.xy_m) >= 3 and shapely.Polygon(e.xy_m).is_valid
            else:
                assert len(e.xy_m) >= 2 and shapely.LineString(e.xy_m).length > 0


@pytest.mark.parametrize("spacing_m", [5.0, 30.0, 60.0])
def test_emitted_records_are_valid(grid: RoadMap, spacing_m: float) -> None:
    cfg = SimulatorConfig(route_length_m=(200.0, 500.0), frame_spacing_m=spacing_m, ghost_rate_per_100m=4.0)
    sims = simulate_tours_with_truth(grid, cfg, 4, seed=21)
    for sim in sims:
        _assert_valid_tour(sim)
        length = np.hypot(*np.diff(sim.route_xy_m, axis=0).T).sum()
        assert len(sim.tour.frames) == math.floor(length / spacing_m + 1e-9) + 1
        for frame in sim.tour.frames:  # defaults resample every instance to 20 vertices
            assert all(len(e.xy_m) == 20 for e in frame.elements)
    assert len({s.tour.tour_id for s in sims}) == 4
    assert sum(len(f.elements) for s in sims for f in s.tour.frames) > 20


def test_confusion_swaps_divider_and_boundary_only(straight: RoadMap) -> None:
    cfg = SimulatorConfig.noiseless(confusion_prob=1.0, **SHORT)
    sim = simulate_tours_with_truth(straight, cfg, 2, seed=4)
    truth = straight.elements.elements
    seen = 0
    for s in sim:
        for frame, sources in zip(s.tour.frames, s.frame_sources, strict=True):
            for e, src in zip(frame.elements, sources, strict=True):
                seen += 1
                expected = {"divider": "boundary", "boundary": "divider", "ped_crossing": "ped_crossing"}
                assert e.category == expected[truth[src].category]
    assert seen > 0


def test_ghosts_have_lower_scores_and_scale_with_rate(straight: RoadMap) -> None:
    cfg = SimulatorConfig.noiseless(ghost_rate_per_100m=5.0, route_length_m=(300.0, 300.0))
    sims = simulate_tours_with_truth(straight, cfg, 20, seed=8)
    scores = {True: [], False: []}
    for s in sims:
        for frame, sources in zip(s.tour.frames, s.frame_sources, strict=True):
            for e, src in zip(frame.elements, sources, strict=True):
                scores[src == GHOST].append(e.score)
        _assert_valid_tour(s)
    assert len(scores[True]) > 100
    assert np.mean(scores[True]) < np.mean(scores[False]) - 0.2
    none = simulate_tours_with_truth(straight, dataclasses.replace(cfg, ghost_rate_per_100m=0.0), 20, seed=8)
    assert all(src != GHOST for s in none for f in s.frame_sources for src in f)


def test_truncation_shortens_lines(straight: RoadMap) -> None:
    base = SimulatorConfig.noiseless(**SHORT)
    cut = SimulatorConfig.noiseless(truncation_prob=1.0, truncation_max_fraction=0.4, **SHORT)

    def total_length(cfg: SimulatorConfig) -> float:
        sims = simulate_tours_with_truth(straight, cfg, 3, seed=2)
        return sum(
            shapely.LineString(e.xy_m).length
            for s in sims
            for f in s.tour.frames
            for e in f.elements
            if not e.category.is_polygon
        )

    ratio = total_length(cut) / total_length(base)
    assert 0.6 < ratio < 0.9  # expected 1 - 2 * 0.2 = 0.6 + part-length effects; loose tolerance


def test_map_without_elements_gives_empty_frames() -> None:
    road = _loop_road_map(with_reverse=False)
    sims = simulate_tours_with_truth(road, SimulatorConfig(ghost_rate_per_100m=0.0), 2, seed=0)
    assert all(not f.elements for s in sims for f in s.tour.frames)
    assert all(s.observed_gt == () for s in sims)
