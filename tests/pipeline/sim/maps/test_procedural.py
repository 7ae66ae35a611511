"""Tests for the procedural city generator (pipeline/sim/maps/procedural.py).

Tolerances: positions in metres; lane joins are exact by construction (checked to 1e-6 m, the
spec's bound is 0.5 m); curve sampling to 2.0 m (target 1.8 m); lane-to-curb clearance 1.0 m.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
import shapely
from shapely import LineString, Polygon, STRtree

from pipeline.core.elements import CATEGORIES, Category
from pipeline.core.projection import Projector, utm_crs_for_lonlat
from pipeline.sim.maps.procedural import SAMPLE_STEP_M, CityConfig, _bezier_connect, _lane_pairs, generate_city
from pipeline.sim.maps.road_map import RoadMap


@pytest.fixture(scope="module")
def city() -> RoadMap:
    """A 500 m city with every feature switched on, rotated to an odd bearing."""
    return generate_city(
        CityConfig(
            seed=11,
            size_m=(500.0, 450.0),
            curved_arterial_fraction=1.0,
            arterial_spacing_lines=(2, 3),
            median_probability=0.6,
            rotation_deg=23.0,
        )
    )


def _all_arrays(m: RoadMap) -> list[np.ndarray]:
    return [e.xy_m for e in m.elements.elements] + [lane.centerline_xy_m for lane in m.lanes]


def _same(a: RoadMap, b: RoadMap) -> bool:
    xa, xb = _all_arrays(a), _all_arrays(b)
    return (
        len(xa) == len(xb)
        and all(p.shape == q.shape and np.array_equal(p, q) for p, q in zip(xa, xb, strict=True))
        and [e.category for e in a.elements.elements] == [e.category for e in b.elements.elements]
        and [lane.successors for lane in a.lanes] == [lane.successors for lane in b.lanes]
    )


def test_deterministic_per_seed() -> None:
    cfg = CityConfig(seed=3, size_m=(300.0, 300.0))
    assert _same(generate_city(cfg), generate_city(cfg))
    assert not _same(generate_city(cfg), generate_city(dataclasses.replace(cfg, seed=4)))


def test_crs_name_and_origin(city: RoadMap) -> None:
    assert city.crs == utm_crs_for_lonlat(8.40, 49.00) == "EPSG:32632"
    assert city.name == "procedural-seed11"
    assert city.origin_lonlat_deg == (8.40, 49.00)
    xmin, ymin, xmax, ymax = city.elements.bounds_xy_m()
    lon, lat = Projector(city.crs).lonlat_from_xy_m(np.array([[(xmin + xmax) / 2, (ymin + ymax) / 2]]))[0]
    _, _, dist_m = Projector(city.crs).geod.inv(lon, lat, 8.40, 49.00)
    assert dist_m < 50.0  # the layout is centred on the origin (bound: 1 km)


def test_other_origin_uses_its_utm_zone() -> None:
    m = generate_city(CityConfig(seed=1, size_m=(200.0, 200.0), origin_lonlat_deg=(-73.98, -40.0)))
    assert m.crs == "EPSG:32718"
    xmin, ymin, xmax, ymax = m.elements.bounds_xy_m()
    lon, lat = Projector(m.crs).lonlat_from_xy_m(np.array([[(xmin + xmax) / 2, (ymin + ymax) / 2]]))[0]
    assert abs(lon + 73.98) < 1e-3 and abs(lat + 40.0) < 1e-3


def test_unrotated_extent_matches_size() -> None:
    m = generate_city(CityConfig(seed=2, size_m=(400.0, 250.0), rotation_deg=0.0))
    xmin, ymin, xmax, ymax = m.elements.bounds_xy_m()
    # the outer curb runs 0.5 m inside the layout box (corners are rounded, edges are straight)
    assert xmax - xmin == pytest.approx(399.0, abs=0.05)
    assert ymax - ymin == pytest.approx(249.0, abs=0.05)


def test_one_block_city() -> None:
    m = generate_city(CityConfig(seed=0, size_m=(100.0, 100.0)))
    boundaries = m.elements.of(Category.BOUNDARY)
    assert len(boundaries) == 2  # the block's curb and the outer curb of the perimeter road
    rings = sorted(Polygon(b.xy_m).area for b in boundaries)
    assert 40.0**2 < rings[0] < rings[1] < 100.0**2
    assert not m.elements.of(Category.PED_CROSSING)  # only L-bends, no intersections
    assert m.lanes and all(lane.successors for lane in m.lanes)
    _check_geometry(m)


def test_all_categories_present(city: RoadMap) -> None:
    present = {e.category for e in city.elements.elements}
    assert present == set(CATEGORIES)
    assert len(city.lanes) > 100


def test_counts_scale_with_area() -> None:
    small = generate_city(CityConfig(seed=5, size_m=(400.0, 400.0)))
    large = generate_city(CityConfig(seed=5, size_m=(800.0, 800.0)))
    for a, b in ((len(small.lanes), len(large.lanes)), (len(small.elements.elements), len(large.elements.elements))):
        assert 2.5 < b / a < 6.0  # 4x the area


def test_geometry_valid(city: RoadMap) -> None:
    _check_geometry(city)


def _check_geometry(m: RoadMap) -> None:
    for arr in _all_arrays(m):
        assert arr.dtype == np.float64 and arr.ndim == 2 and arr.shape[1] == 2 and len(arr) >= 2
        assert np.isfinite(arr).all()
        assert np.hypot(*np.diff(arr, axis=0).T).min() > 1e-3  # no zero-length segments
    for e in m.elements.elements:
        if e.category is Category.PED_CROSSING:
            assert e.xy_m.shape == (4, 2)
            poly = Polygon(e.xy_m)
            assert poly.is_valid and poly.exterior.is_ccw
            sides = np.hypot(*np.diff(np.vstack([e.xy_m, e.xy_m[:1]]), axis=0).T)
            assert min(sides) == pytest.approx(4.0, abs=1e-6)  # crossing_width_m
        else:
            assert LineString(e.xy_m).is_simple
    for lane in m.lanes:
        assert LineString(lane.centerline_xy_m).is_simple


def test_curves_are_finely_sampled(city: RoadMap) -> None:
    # straight lane pieces are 2-point lines; anything with more vertices is a curve sampled at
    # <= 2 m, and smooth (no kink above 30 degrees even on the tightest turn connectors)
    curved = [lane.centerline_xy_m for lane in city.lanes if len(lane.centerline_xy_m) > 2]
    assert len(curved) > 50
    for c in curved:
        d = np.diff(c, axis=0)
        assert np.hypot(d[:, 0], d[:, 1]).max() <= 2.0
        heading = np.arctan2(d[:, 1], d[:, 0])
        turn = np.abs((np.diff(heading) + np.pi) % (2 * np.pi) - np.pi)
        assert turn.max() < math.radians(30.0)
    # curved roads give curved curbs: the city's curb rings have many closely spaced vertices
    rings = city.elements.of(Category.BOUNDARY)
    short = np.concatenate([np.hypot(*np.diff(r.xy_m, axis=0).T) for r in rings])
    assert np.mean(short <= 2.0) > 0.9


def test_boundaries_do_not_cross_dividers(city: RoadMap) -> None:
    boundaries = [LineString(e.xy_m) for e in city.elements.of(Category.BOUNDARY)]
    dividers = [LineString(e.xy_m) for e in city.elements.of(Category.DIVIDER)]
    hits = STRtree(boundaries).query(dividers, predicate="intersects")
    assert hits.size == 0


def test_lanes_keep_clear_of_boundaries(city: RoadMap) -> None:
    boundaries = [LineString(e.xy_m) for e in city.elements.of(Category.BOUNDARY)]
    lanes = [LineString(lane.centerline_xy_m) for lane in city.lanes]
    hits = STRtree(boundaries).query(lanes, predicate="dwithin", distance=1.0)
    assert hits.size == 0


def test_lanes_lie_on_the_road(city: RoadMap) -> None:
    # every lane vertex is inside the outer curb and outside every block
    rings = [Polygon(e.xy_m) for e in city.elements.of(Category.BOUNDARY)]
    outer = max(rings, key=lambda r: r.area)
    blocks = shapely.union_all([r for r in rings if r is not outer])
    pts = shapely.points(np.concatenate([lane.centerline_xy_m for lane in city.lanes]))
    assert shapely.contains(outer, pts).all()
    assert not shapely.intersects(blocks, pts).any()


def test_lane_graph(city: RoadMap) -> None:
    by_id = {lane.lane_id: lane for lane in city.lanes}
    assert len(by_id) == len(city.lanes)
    for lane in city.lanes:
        assert lane.successors, f"lane {lane.lane_id} has no successor"
        for s in lane.successors:
            gap = np.hypot(*(by_id[s].centerline_xy_m[0] - lane.centerline_xy_m[-1]))
            assert gap < 1e-6  # spec bound: 0.5 m
    # every lane is entered from somewhere, too (a connected, drivable graph)
    entered = {s for lane in city.lanes for s in lane.successors}
    assert entered == set(by_id)


def test_connector_headings_are_continuous(city: RoadMap) -> None:
    by_id = {lane.lane_id: lane for lane in city.lanes}
    for lane in city.lanes:
        a = lane.centerline_xy_m
        h_out = np.arctan2(*(a[-1] - a[-2])[::-1])
        for s in lane.successors:
            b = by_id[s].centerline_xy_m
            h_in = np.arctan2(*(b[1] - b[0])[::-1])
            assert abs((h_in - h_out + np.pi) % (2 * np.pi) - np.pi) < math.radians(12.0)


def test_variety() -> None:
    m = generate_city(CityConfig(seed=8, size_m=(1000.0, 1000.0)))
    dividers = m.elements.of(Category.DIVIDER)
    crossings = m.elements.of(Category.PED_CROSSING)
    assert len(crossings) > 20 and len(dividers) > 100
    # several road widths: crossings span the carriageway
    spans = {round(float(np.max(np.hypot(*np.diff(c.xy_m, axis=0).T)))) for c in crossings}
    assert len(spans) >= 4


def test_no_drops_no_crossings() -> None:
    m = generate_city(CityConfig(seed=4, size_m=(300.0, 300.0), crossing_probability=0.0, street_drop_probability=0.0))
    assert not m.elements.of(Category.PED_CROSSING)
    _check_geometry(m)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_small_cities_over_seeds(seed: int) -> None:
    m = generate_city(CityConfig(seed=seed, size_m=(250.0, 160.0)))
    _check_geometry(m)
    assert all(lane.successors for lane in m.lanes)


def test_one_square_km_is_fast() -> None:
    generate_city(CityConfig(seed=0, size_m=(100.0, 100.0)))  # warm up imports and pyproj
    t0 = time.perf_counter()
    generate_city(CityConfig(seed=0, size_m=(1000.0, 1000.0)))
    assert time.perf_counter() - t0 < 2.0  # typically ~0.1 s; loose for a shared machine


@pytest.mark.parametrize(
    "change",
    [
        {"size_m": (50.0, 500.0)},
        {"size_m": (500.0, float("nan"))},
        {"block_size_m": (160.0, 80.0)},
        {"block_size_m": (30.0, 80.0)},
        {"node_jitter_m": 20.0},
        {"arterial_spacing_lines": (1, 3)},
        {"curve_amplitude_m": (8.0, 40.0)},
        {"curve_wavelength_m": (50.0, 100.0)},
        {"residential_lanes_p": (0.5, 0.2, 0.2)},
        {"lane_width_m": (1.0, 3.0)},
        {"crossing_probability": 1.5},
        {"rotation_deg": float("inf")},
        {"origin_lonlat_deg": (8.4, 85.0)},
    ],
)
def test_invalid_config_rejected(change: dict[str, object]) -> None:
    with pytest.raises(ValueError, match="CityConfig"):
        CityConfig(**change)  # type: ignore[arg-type]


def test_bezier_connect_shapes() -> None:
    east, north = np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]])
    # a 90-degree corner: quadratic through (10, 0); ends exact, spacing <= step
    (c,) = _bezier_connect(np.array([[0.0, 0.0]]), east, np.array([[10.0, 10.0]]), north, SAMPLE_STEP_M)
    assert np.array_equal(c[0], [0.0, 0.0]) and np.array_equal(c[-1], [10.0, 10.0])
    assert np.hypot(*np.diff(c, axis=0).T).max() <= SAMPLE_STEP_M + 1e-9
    mid = c[len(c) // 2]
    assert np.hypot(*(mid - [7.5, 2.5])) < 1.0  # B(0.5) of the quadratic
    # collinear: just the two ends
    (s,) = _bezier_connect(np.array([[0.0, 0.0]]), east, np.array([[30.0, 0.0]]), east, SAMPLE_STEP_M)
    assert s.shape == (2, 2)
    # parallel offset: an S-curve, tangent at both ends
    (z,) = _bezier_connect(np.array([[0.0, 0.0]]), east, np.array([[20.0, 3.0]]), east, SAMPLE_STEP_M)
    assert len(z) > 2 and abs(z[1, 1] - z[0, 1]) < 0.1 and abs(z[-1, 1] - z[-2, 1]) < 0.1
    assert _bezier_connect(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), 1.0) == []


def test_lane_pairs_t_junction() -> None:
    # ends: 0 = through road west part, 1 = through road east part, 2 = the stem (3 lanes each way)
    half = math.pi / 2
    turn = np.array([[np.nan, 0.0, half], [0.0, np.nan, -half], [-half, half, np.nan]])
    pairs = _lane_pairs(turn, [1, 1, 3], [1, 1, 3])
    # the stem's left turn leaves from lane 0, its right turn from lane 2, lane 1 still goes somewhere
    assert {i for k, i, _, _ in pairs if k == 2} == {0, 1, 2}
    assert (2, 0, 1, 0) in pairs and (2, 2, 0, 0) in pairs
    # all three stem lanes are entered (left turn into the inner ones, right turn into the outer)
    assert {o for _, _, j, o in pairs if j == 2} == {0, 1, 2}
    assert not any(k == j for k, _, j, _ in pairs)  # no U-turns


def test_roads_too_wide_for_blocks_raise() -> None:
    cfg = CityConfig(
        seed=0,
        size_m=(400.0, 400.0),
        block_size_m=(60.0, 60.0),
        curve_amplitude_m=(12.0, 12.0),
        arterial_spacing_lines=(2, 2),
        residential_lanes_p=(0.0, 0.0, 1.0),
        arterial_lanes_p=(0.0, 0.0, 1.0),
        lane_width_m=(4.5, 4.5),
        median_probability=1.0,
        median_width_m=(6.0, 6.0),
        curb_offset_m=(3.0, 3.0),
        corner_radius_m=(15.0, 15.0),
        node_jitter_m=6.0,
        curved_arterial_fraction=1.0,
        curve_wavelength_m=(300.0, 300.0),
    )
    with pytest.raises(ValueError, match="cannot hold its intersections"):
        generate_city(cfg)
