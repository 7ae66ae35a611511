"""Tests for pipeline.fusion.gmm: Gaussian-mixture fusion of the tours' element points."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category, FloatArray, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.fusion.gmm import GMMFusion
from pipeline.raster.draw import rasterize_footprint, rasterize_tile
from pipeline.raster.observations import TileObservations
from pipeline.vectorize.tile import vectorize_tile

GRID = TileGrid("EPSG:25832")
KEY = TileKey("EPSG:25832", 4, -2)
X0, Y0, X1, Y1 = GRID.bounds_xy_m(KEY)
HALO = GRID.bounds_xy_m(KEY, with_halo=True)
SIZE = GRID.raster_size_px

LINE = np.array([[X0 + 2.0, Y0 + 15.0], [X0 + 25.0, Y0 + 18.0], [X0 + 49.0, Y0 + 26.0]])
GHOST = np.array([[X0 + 8.0, Y0 + 42.0], [X0 + 40.0, Y0 + 44.0]])
CROSSING = np.array([[X0 + 30.0, Y0 + 3.0], [X0 + 34.0, Y0 + 3.0], [X0 + 34.0, Y0 + 9.0], [X0 + 30.0, Y0 + 9.0]])


def box(x0: float, y0: float, x1: float, y1: float) -> FloatArray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def observations(tours: list[list[MapElement]], footprints: list[FloatArray] | None = None) -> TileObservations:
    """TileObservations from each tour's elements (CRS metres) and sensed area (default: all)."""
    footprints = footprints or [box(*HALO)] * len(tours)
    rasters = [
        np.concatenate([rasterize_tile(els, GRID, KEY), rasterize_footprint([fp], GRID, KEY)[None]])
        for els, fp in zip(tours, footprints, strict=True)
    ]
    stack = np.stack(rasters) if rasters else np.zeros((0, 4, SIZE, SIZE), dtype=np.uint8)
    return TileObservations(KEY, stack, [f"tour-{i}" for i in range(len(tours))], tours)


def jittered(xy_m: FloatArray, rng: np.random.Generator, sigma_m: float = 0.15) -> FloatArray:
    """A tour's copy: a rigid offset plus per-vertex noise, metres."""
    return xy_m + rng.normal(0.0, sigma_m, 2) + rng.normal(0.0, sigma_m / 3, xy_m.shape)


#: Recovered centre line: every vertex within this of the true line (extended at its ends by
#: END_SLACK_M, the along-line uncertainty of where a jittered line ends), metres.
LINE_TOL_M = 0.3
END_SLACK_M = 0.5


def assert_recovers(true_xy_m: FloatArray, xy_m: FloatArray) -> None:
    head = true_xy_m[0] - END_SLACK_M * _unit(true_xy_m[1] - true_xy_m[0])
    tail = true_xy_m[-1] + END_SLACK_M * _unit(true_xy_m[-1] - true_xy_m[-2])
    extended = shapely.linestrings(np.vstack([head, true_xy_m, tail]))
    assert shapely.distance(extended, shapely.points(xy_m)).max() <= LINE_TOL_M


def _unit(v: FloatArray) -> FloatArray:
    return v / np.hypot(*v)


def of(elements: list[MapElement], cat: Category) -> list[MapElement]:
    return [e for e in elements if e.category is cat]


def test_three_jittered_copies_recover_the_line() -> None:
    rng = np.random.default_rng(0)
    tours = [[MapElement(Category.DIVIDER, jittered(LINE, rng))] for _ in range(3)]
    probs = GMMFusion().fuse(observations(tours), GRID)
    assert probs.shape == (4, SIZE, SIZE) and probs.dtype == np.float32
    np.testing.assert_allclose(probs.sum(axis=0), 1.0, atol=1e-6)
    out = vectorize_tile(probs, GRID, KEY)
    assert [e.category for e in out] == [Category.DIVIDER]
    assert_recovers(LINE, out[0].xy_m)
    assert shapely.length(shapely.linestrings(out[0].xy_m)) == pytest.approx(
        shapely.length(shapely.linestrings(LINE)), abs=1.5
    )


def test_ghost_from_one_of_four_tours_is_removed_even_when_repeated() -> None:
    rng = np.random.default_rng(1)
    tours = [[MapElement(Category.DIVIDER, jittered(LINE, rng))] for _ in range(4)]
    # the ghost appears in five frames of the same tour: still one tour's support
    tours[2].extend(MapElement(Category.DIVIDER, GHOST + rng.normal(0, 0.05, 2)) for _ in range(5))
    out = vectorize_tile(GMMFusion().fuse(observations(tours), GRID), GRID, KEY)
    dividers = of(out, Category.DIVIDER)
    assert len(dividers) == 1
    assert_recovers(LINE, dividers[0].xy_m)
    ghost_px = GRID.px_from_xy_m(KEY, GHOST.mean(axis=0, keepdims=True)).astype(int)[0]
    assert GMMFusion().fuse(observations(tours), GRID)[2, ghost_px[1], ghost_px[0]] == 0.0


def test_line_seen_only_where_one_tour_looked_is_kept() -> None:
    rng = np.random.default_rng(2)
    north = box(HALO[0], Y0 + 35.0, HALO[2], HALO[3])
    south = box(HALO[0], HALO[1], HALO[2], Y0 + 35.0)
    tours = [[MapElement(Category.BOUNDARY, GHOST)], [MapElement(Category.DIVIDER, jittered(LINE, rng))]]
    out = vectorize_tile(GMMFusion().fuse(observations(tours, [north, south]), GRID), GRID, KEY)
    assert len(of(out, Category.BOUNDARY)) == 1 and len(of(out, Category.DIVIDER)) == 1


def test_crossing_is_recovered() -> None:
    rng = np.random.default_rng(3)
    tours = [[MapElement(Category.PED_CROSSING, jittered(CROSSING, rng, 0.1))] for _ in range(3)]
    out = vectorize_tile(GMMFusion().fuse(observations(tours), GRID), GRID, KEY)
    assert [e.category for e in out] == [Category.PED_CROSSING]
    got, true = shapely.Polygon(out[0].xy_m), shapely.Polygon(CROSSING)
    assert got.intersection(true).area / got.union(true).area > 0.75


def test_deterministic_and_independent_of_tour_order() -> None:
    rng = np.random.default_rng(4)
    tours = [
        [MapElement(Category.DIVIDER, jittered(LINE, rng)), MapElement(Category.PED_CROSSING, jittered(CROSSING, rng))]
        for _ in range(4)
    ]
    tours[0].append(MapElement(Category.BOUNDARY, GHOST))
    obs = observations(tours)
    perm = [2, 0, 3, 1]
    permuted = TileObservations(KEY, obs.rasters[perm], [obs.tour_ids[i] for i in perm], [tours[i] for i in perm])
    a = GMMFusion().fuse(obs, GRID)
    np.testing.assert_array_equal(a, GMMFusion().fuse(obs, GRID))
    np.testing.assert_array_equal(a, GMMFusion().fuse(permuted, GRID))


def test_empty_tile_is_background() -> None:
    for obs in (observations([]), observations([[], []])):
        probs = GMMFusion().fuse(obs, GRID)
        assert probs.shape == (4, SIZE, SIZE)
        np.testing.assert_array_equal(probs[0], 1.0)
        np.testing.assert_array_equal(probs[1:], 0.0)


def test_points_outside_the_halo_and_degenerate_elements_are_ignored() -> None:
    far = np.array([[X1 + 50.0, Y0], [X1 + 80.0, Y0]])
    tours = [
        [
            MapElement(Category.DIVIDER, far),
            MapElement(Category.DIVIDER, LINE[:1]),  # a single vertex
            MapElement(Category.PED_CROSSING, np.array([[X0 + 5, Y0 + 5], [X0 + 6, Y0 + 6], [X0 + 7, Y0 + 7]])),
        ]
    ]
    probs = GMMFusion().fuse(observations(tours), GRID)
    np.testing.assert_array_equal(probs[0], 1.0)


def test_invalid_parameters() -> None:
    with pytest.raises(ValueError):
        GMMFusion(min_fraction=1.5)
    with pytest.raises(ValueError):
        GMMFusion(point_spacing_m=0.0)
    assert GMMFusion().name == "gmm"


def test_gmm_declares_independent_classes_and_batches_per_tile() -> None:
    gmm = GMMFusion()
    assert not gmm.exclusive_classes
    rng = np.random.default_rng(5)
    tiles = [observations([[MapElement(Category.DIVIDER, jittered(LINE, rng))] for _ in range(2)]), observations([])]
    for tile, probs in zip(tiles, gmm.fuse_batch(tiles, GRID), strict=True):
        np.testing.assert_array_equal(probs, gmm.fuse(tile, GRID))
    assert gmm.fuse_batch([], GRID) == []
