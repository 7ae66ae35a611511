"""Tests for pipeline/sim/simulate.py (tour assembly) on the tiny road maps of ``conftest.py``."""

from __future__ import annotations

import dataclasses
import math
from datetime import datetime

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category
from pipeline.core.projection import Projector, project_to_world
from pipeline.sim.config import MAX_POINT_RANGE_M, SimulatorConfig, parse_utc
from pipeline.sim.maps.road_map import RoadMap
from pipeline.sim.perception import GHOST
from pipeline.sim.simulate import (
    SimulatedTour,
    simulate_tour_indices,
    simulate_tours,
    simulate_tours_with_truth,
    tour_start_ns,
)
from tests.pipeline.sim.conftest import CRS, loop_road_map

SHORT = {"route_length_m": (150.0, 400.0)}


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


def test_start_times_are_known_up_front_and_any_subset_of_tours_is_the_same(grid: RoadMap) -> None:
    cfg = SimulatorConfig(**SHORT)
    tours = simulate_tours_with_truth(grid, cfg, 4, seed=11)
    for i, sim in enumerate(tours):
        assert tour_start_ns(cfg, 11, i) == parse_utc(sim.tour.started_at) == sim.tour.frames[0].timestamp_ns
    subset = simulate_tour_indices(grid, cfg, [3, 1], seed=11)
    for x, y in zip(subset, [tours[3], tours[1]], strict=True):
        assert x.tour.tour_id == y.tour.tour_id and x.frame_sources == y.frame_sources
        assert all(np.array_equal(p, q) for p, q in zip(_tour_arrays(x), _tour_arrays(y), strict=True))
    assert simulate_tour_indices(grid, cfg, [], seed=11) == []
    with pytest.raises(ValueError):
        simulate_tour_indices(grid, cfg, [-1], seed=11)
    with pytest.raises(ValueError):
        tour_start_ns(cfg, -1, 0)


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
    road = loop_road_map(with_reverse=False)
    sims = simulate_tours_with_truth(road, SimulatorConfig(ghost_rate_per_100m=0.0), 2, seed=0)
    assert all(not f.elements for s in sims for f in s.tour.frames)
    assert all(s.observed_gt == () for s in sims)


def test_blind_stretches_empty_contiguous_frames_and_change_nothing_else(grid: RoadMap) -> None:
    base = SimulatorConfig(route_length_m=(800.0, 1200.0), frame_spacing_m=5.0)
    blind = dataclasses.replace(base, stretch_miss_rate_per_km=6.0, stretch_miss_length_m=(40.0, 60.0))
    plain, stretched = (
        simulate_tours_with_truth(grid, base, 4, seed=5),
        simulate_tours_with_truth(grid, blind, 4, seed=5),
    )
    emptied = 0
    for a, b in zip(plain, stretched, strict=True):
        assert np.array_equal(a.reported_xy_m_grid_heading_deg, b.reported_xy_m_grid_heading_deg)
        for fa, fb, sb in zip(a.tour.frames, b.tour.frames, b.frame_sources, strict=True):
            # a frame is either as it was or empty (with no sources either)
            same = len(fa.elements) == len(fb.elements) and all(
                np.array_equal(ea.xy_m, eb.xy_m) for ea, eb in zip(fa.elements, fb.elements, strict=True)
            )
            assert (fb.elements == () and sb == ()) or same
            emptied += bool(fa.elements) and not fb.elements
    # about 6 stretches per km of 40-60 m (some overlap): several hundred metres of 5 m frames
    assert emptied >= 20


def test_a_lateral_offset_shifts_all_a_tours_elements_by_one_ego_vector(grid: RoadMap) -> None:
    base = SimulatorConfig(**SHORT)
    shifted = dataclasses.replace(base, lateral_offset_sigma_m=0.4)
    a = simulate_tours_with_truth(grid, base, 2, seed=8)
    b = simulate_tours_with_truth(grid, shifted, 2, seed=8)
    offsets = []
    for ta, tb in zip(a, b, strict=True):
        deltas = [
            eb.xy_m - ea.xy_m
            for fa, fb in zip(ta.tour.frames, tb.tour.frames, strict=True)
            for ea, eb in zip(fa.elements, fb.elements, strict=True)
        ]
        d = np.concatenate(deltas)
        np.testing.assert_allclose(d[:, 0], 0.0, atol=1e-9)  # lateral only (ego y), tolerance: float rounding
        np.testing.assert_allclose(d[:, 1], d[0, 1], atol=1e-9)  # one offset per tour
        offsets.append(d[0, 1])
    assert offsets[0] != offsets[1] and max(abs(o) for o in offsets) > 0.01
