"""Paired bootstrap of F1 differences (bench/bootstrap.py). Tolerance 1e-12 on F1."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.bootstrap import F1Difference, f1_of_samples, paired_f1_difference, score_matrices, tile_blocks
from pipeline.core.elements import Category, MapElement, VectorMap
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.eval.evaluate import evaluate_maps, evaluate_pooled

CRS = "EPSG:32632"
X0, Y0 = 400_000.0, 5_400_000.0
GRID = TileGrid(CRS, tile_size_m=12.8, resolution_m=0.2, halo_px=4)
TOL = 1e-12


def _line(cat: Category, y_m: float, x1_m: float = 50.0) -> MapElement:
    return MapElement(cat, np.array([[1.0 + X0, y_m + Y0], [x1_m + X0, y_m + Y0]]))


def _gt() -> VectorMap:
    return VectorMap(CRS, [_line(Category.DIVIDER, 5.1), _line(Category.BOUNDARY, 10.3), _line(Category.DIVIDER, 20.1)])


def test_full_sample_f1_equals_the_pixel_metric() -> None:
    gt = _gt()
    pred = VectorMap(CRS, [_line(Category.DIVIDER, 5.3), _line(Category.BOUNDARY, 10.3, 30.0)])
    result = evaluate_maps(pred, gt, GRID)
    assert len(result.tile_scores) == len(result.tiles) == result.pixel.n_tiles
    p, r = score_matrices(result.tiles, dict(zip(result.tiles, result.tile_scores, strict=True)))
    ones = np.ones((1, len(result.tiles)))
    assert f1_of_samples(p, r, ones)[0] == pytest.approx(result.pixel.F1, abs=TOL)
    # integer weights = repeating tiles: the metric of the list with tile 0 three times
    w = ones.copy()
    w[0, 0] = 3.0
    repeated = [result.tile_scores[0]] * 2 + list(result.tile_scores)
    p2, r2 = score_matrices(range(len(repeated)), dict(enumerate(repeated)))  # type: ignore[arg-type]
    expected = f1_of_samples(p2, r2, np.ones((1, len(repeated))))[0]
    assert f1_of_samples(p, r, w)[0] == pytest.approx(expected, abs=TOL)


def test_tile_blocks_group_neighbours() -> None:
    keys = [TileKey(CRS, ix, iy) for ix, iy in [(0, 0), (1, 1), (2, 0), (-1, 0), (3, 1)]]
    block = tile_blocks(keys, 2)
    assert block[0] == block[1] and block[2] == block[4] and len({block[0], block[2], block[3]}) == 3
    assert len(set(tile_blocks(keys, 1))) == 5
    with pytest.raises(ValueError):
        tile_blocks(keys, 0)


def test_identical_maps_differ_by_exactly_zero() -> None:
    gt = _gt()
    pred = VectorMap(CRS, [_line(Category.DIVIDER, 5.3)])
    a, b = evaluate_maps(pred, gt, GRID), evaluate_maps(pred, gt, GRID)
    d = paired_f1_difference(a, b, n_resamples=200)
    assert d.diff == 0.0 and d.low == 0.0 and d.high == 0.0
    assert not d.excludes_zero and d.within(0.0) and d.n_tiles == len(a.tiles) and d.n_resamples == 200


def test_a_better_map_on_every_tile_excludes_zero() -> None:
    gt = _gt()
    good = evaluate_maps(gt, gt, GRID)
    half = evaluate_maps(VectorMap(CRS, [_line(Category.DIVIDER, 5.1), _line(Category.BOUNDARY, 10.3)]), gt, GRID)
    d = paired_f1_difference(good, half, n_resamples=500, seed=3, block_tiles=1)
    assert d.diff == pytest.approx(good.pixel.F1 - half.pixel.F1, abs=TOL)
    assert d.diff > 0 and d.low > 0 and d.excludes_zero
    assert d.low <= d.diff <= d.high
    reverse = paired_f1_difference(half, good, n_resamples=500, seed=3, block_tiles=1)
    assert reverse.high < 0 and reverse.diff == pytest.approx(-d.diff, abs=TOL)


def test_tiles_only_one_map_touched_count_as_empty_for_the_other() -> None:
    gt = _gt()
    ghost = VectorMap(CRS, [*gt.elements, _line(Category.BOUNDARY, 40.0)])  # a ghost on other tiles
    a, b = evaluate_maps(ghost, gt, GRID), evaluate_maps(gt, gt, GRID)
    assert set(a.tiles) > set(b.tiles)
    d = paired_f1_difference(a, b, n_resamples=100)
    assert d.diff == pytest.approx(a.pixel.F1 - b.pixel.F1, abs=TOL) and d.diff < 0
    assert d.n_tiles == len(a.tiles)


def test_empty_results_and_pooled_results() -> None:
    empty = evaluate_maps(VectorMap(CRS, []), VectorMap(CRS, []), GRID)
    d = paired_f1_difference(empty, empty)
    assert d.n_tiles == 0 and math.isnan(d.low) and math.isnan(d.diff)
    assert not d.excludes_zero and not d.within(1.0)  # undefined decides nothing
    assert d.as_dict()["low"] is None
    gt = _gt()
    pooled = evaluate_pooled([(gt, None), (gt, None)], gt, GRID)
    with pytest.raises(ValueError, match="per-tile"):
        paired_f1_difference(pooled, evaluate_maps(gt, gt, GRID))
    with pytest.raises(ValueError):
        paired_f1_difference(empty, empty, confidence=1.0)


def test_an_uncertain_difference_has_an_interval_around_it() -> None:
    """Two maps, each better on different tiles: the interval straddles the difference and 0."""
    gt = VectorMap(CRS, [_line(Category.DIVIDER, y) for y in (2.1, 15.1, 28.1, 41.1, 54.1, 67.1)])
    a_map = VectorMap(CRS, [e for i, e in enumerate(gt.elements) if i != 0])
    b_map = VectorMap(CRS, [e for i, e in enumerate(gt.elements) if i not in (3, 5)])
    a, b = evaluate_maps(a_map, gt, GRID), evaluate_maps(b_map, gt, GRID)
    d = paired_f1_difference(a, b, n_resamples=1000, block_tiles=1)
    assert d.diff == pytest.approx(a.pixel.F1 - b.pixel.F1, abs=TOL) and d.diff > 0
    assert d.low < 0 < d.diff < d.high and not d.excludes_zero
    assert not d.within(d.diff)


def test_within_and_excludes_zero() -> None:
    d = F1Difference(0.01, -0.005, 0.015, 0.95, 10, 4, 100)
    assert d.within(0.02) and not d.within(0.01) and not d.excludes_zero
    assert F1Difference(0.05, 0.03, 0.07, 0.95, 10, 4, 100).excludes_zero
