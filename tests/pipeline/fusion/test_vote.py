"""Tests for pipeline.fusion.vote: per-pixel vote over tours and the single-tour baseline."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category, FloatArray, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.fusion.vote import VoteFusion, calibrate_fraction, probs_from_categories
from pipeline.raster.draw import rasterize_footprint, rasterize_tile
from pipeline.raster.observations import TileObservations
from pipeline.vectorize.tile import vectorize_tile

GRID = TileGrid("EPSG:32632")
KEY = TileKey("EPSG:32632", -3, 7)
X0, Y0, X1, Y1 = GRID.bounds_xy_m(KEY)
HALO = GRID.bounds_xy_m(KEY, with_halo=True)
SIZE = GRID.raster_size_px

LINE = np.array([[X0 + 3.0, Y0 + 20.0], [X0 + 48.0, Y0 + 24.0]])
GHOST = np.array([[X0 + 5.0, Y0 + 40.0], [X0 + 45.0, Y0 + 41.0]])
CROSSING = np.array([[X0 + 30.0, Y0 + 5.0], [X0 + 34.0, Y0 + 5.0], [X0 + 34.0, Y0 + 11.0], [X0 + 30.0, Y0 + 11.0]])


def box(x0: float, y0: float, x1: float, y1: float) -> FloatArray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


FULL = box(*HALO)


def observations(tours: list[list[MapElement]], footprints: list[FloatArray] | None = None) -> TileObservations:
    """TileObservations from each tour's elements (CRS metres) and sensed area (default: all)."""
    footprints = footprints or [FULL] * len(tours)
    rasters = [
        np.concatenate([rasterize_tile(els, GRID, KEY), rasterize_footprint([fp], GRID, KEY)[None]])
        for els, fp in zip(tours, footprints, strict=True)
    ]
    stack = np.stack(rasters) if rasters else np.zeros((0, 4, SIZE, SIZE), dtype=np.uint8)
    return TileObservations(KEY, stack, [f"tour-{i}" for i in range(len(tours))], tours)


def shifted(xy_m: FloatArray, dx: float, dy: float) -> FloatArray:
    return xy_m + np.array([dx, dy])


def of(elements: list[MapElement], cat: Category) -> list[MapElement]:
    return [e for e in elements if e.category is cat]


def test_majority_line_kept_and_minority_ghost_dropped() -> None:
    tours = [
        [MapElement(Category.DIVIDER, LINE), MapElement(Category.PED_CROSSING, CROSSING)],
        [MapElement(Category.DIVIDER, shifted(LINE, 0.1, -0.15)), MapElement(Category.PED_CROSSING, CROSSING)],
        [MapElement(Category.DIVIDER, GHOST)],  # misses the line and the crossing, sees a ghost
    ]
    probs = VoteFusion().fuse(observations(tours), GRID)
    assert probs.shape == (4, SIZE, SIZE) and probs.dtype == np.float32
    np.testing.assert_allclose(probs.sum(axis=0), 1.0, atol=1e-6)
    out = vectorize_tile(probs, GRID, KEY)
    dividers = of(out, Category.DIVIDER)
    assert len(dividers) == 1  # the ghost (1 of 3 observers) is gone
    d = shapely.distance(shapely.linestrings(LINE), shapely.points(dividers[0].xy_m))
    assert d.max() <= 0.25  # between the two agreeing copies (0.1-0.15 m apart) and ends
    assert len(of(out, Category.PED_CROSSING)) == 1
    # on the ghost itself: one vote among three observers -> no divider probability
    ghost_px = GRID.px_from_xy_m(KEY, GHOST.mean(axis=0, keepdims=True)).astype(int)[0]
    assert probs[2, ghost_px[1], ghost_px[0]] == 0.0


def test_tie_of_two_tours_is_kept_and_min_fraction_can_reject_it() -> None:
    tours = [[MapElement(Category.BOUNDARY, LINE)], []]
    assert len(vectorize_tile(VoteFusion().fuse(observations(tours), GRID), GRID, KEY)) == 1
    assert vectorize_tile(VoteFusion(min_fraction=0.75).fuse(observations(tours), GRID), GRID, KEY) == []


def test_unobserved_pixels_are_background() -> None:
    west = box(HALO[0], HALO[1], X0 + 25.0, HALO[3])  # both tours only sensed the west half
    tours = [[MapElement(Category.DIVIDER, LINE)], [MapElement(Category.DIVIDER, LINE)]]
    probs = VoteFusion().fuse(observations(tours, [west, west]), GRID)
    col = int(GRID.px_from_xy_m(KEY, np.array([[X0 + 30.0, Y0]]))[0, 0])
    # the line continues east of the footprint: drawn, so seen by the tours that drew it
    assert probs[2, :, col:].max() == 1.0
    far = probs[:, : SIZE // 4, col:]  # north-east: nobody sensed it, nothing drawn
    np.testing.assert_array_equal(far[0], 1.0)
    np.testing.assert_array_equal(far[1:], 0.0)


def test_tour_order_does_not_change_the_output() -> None:
    rng = np.random.default_rng(5)
    tours = [
        [MapElement(Category.DIVIDER, shifted(LINE, *rng.normal(0, 0.2, 2))), MapElement(Category.BOUNDARY, GHOST)]
        for _ in range(5)
    ]
    tours[1].append(MapElement(Category.PED_CROSSING, CROSSING))
    obs = observations(tours)
    perm = [3, 0, 4, 2, 1]
    permuted = TileObservations(KEY, obs.rasters[perm], [obs.tour_ids[i] for i in perm], [tours[i] for i in perm])
    a, b = VoteFusion().fuse(obs, GRID), VoteFusion().fuse(permuted, GRID)
    np.testing.assert_array_equal(a, b)


def test_no_tours_and_no_elements_give_background() -> None:
    for obs in (observations([]), observations([[], []])):
        probs = VoteFusion().fuse(obs, GRID)
        assert probs.shape == (4, SIZE, SIZE)
        np.testing.assert_array_equal(probs[0], 1.0)
        np.testing.assert_array_equal(probs[1:], 0.0)


def test_dilation_does_not_widen_agreeing_lines() -> None:
    tours = [[MapElement(Category.DIVIDER, LINE)]] * 3
    obs = observations(tours)
    probs = VoteFusion().fuse(obs, GRID)
    np.testing.assert_array_equal(probs[2] > 0, obs.rasters[0, 1] > 0)


def test_calibrate_fraction() -> None:
    f = np.array([0.0, 0.3, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(calibrate_fraction(f, 0.5), [0.0, 0.0, 0.5, 0.75, 1.0], atol=1e-7)
    np.testing.assert_allclose(calibrate_fraction(f, 0.25), [0.0, 0.5 + 0.5 * 0.05 / 0.75, 0.5 + 0.5 / 3, 5 / 6, 1.0])
    np.testing.assert_array_equal(calibrate_fraction(f, 1.0), [0, 0, 0, 0, 1])


def test_probs_from_categories_normalises_overlaps() -> None:
    cat = np.zeros((3, 1, 3), dtype=np.float32)
    cat[:, 0, 1] = [1.0, 0.5, 0.0]  # two categories overlap
    cat[1, 0, 2] = 0.75
    p = probs_from_categories(cat)
    np.testing.assert_allclose(p.sum(axis=0), 1.0, atol=1e-6)
    np.testing.assert_allclose(p[:, 0, 0], [1, 0, 0, 0])
    np.testing.assert_allclose(p[:, 0, 1], [0, 1 / 1.5, 0.5 / 1.5, 0], atol=1e-6)
    np.testing.assert_allclose(p[:, 0, 2], [0.25, 0, 0.75, 0], atol=1e-6)


def test_vote_declares_independent_classes_and_batches_per_tile() -> None:
    vote = VoteFusion()
    assert vote.name == "vote" and not vote.exclusive_classes
    els = [MapElement(Category.DIVIDER, LINE), MapElement(Category.PED_CROSSING, CROSSING)]
    tiles = [observations([els]), observations([[], els])]
    for tile, probs in zip(tiles, vote.fuse_batch(tiles, GRID), strict=True):
        np.testing.assert_array_equal(probs, vote.fuse(tile, GRID))
    assert vote.fuse_batch([], GRID) == []


def test_invalid_parameters() -> None:
    with pytest.raises(ValueError):
        VoteFusion(min_fraction=0.0)
    with pytest.raises(ValueError):
        VoteFusion(dilate_px=-1)
