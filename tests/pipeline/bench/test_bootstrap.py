"""Paired bootstrap of F1 differences (pipeline/bench/bootstrap.py). Tolerance 1e-12 on F1."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.bench.bootstrap import f1_of_samples, paired_f1_difference, score_matrices
from pipeline.elements import Category, MapElement, VectorMap
from pipeline.evaluate import evaluate_maps, evaluate_pooled
from pipeline.tiles import TileGrid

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
    assert f1_of_samples(p[None], r[None])[0] == pytest.approx(result.pixel.F1, abs=TOL)


def test_identical_maps_differ_by_exactly_zero() -> None:
    gt = _gt()
    pred = VectorMap(CRS, [_line(Category.DIVIDER, 5.3)])
    a, b = evaluate_maps(pred, gt, GRID), evaluate_maps(pred, gt, GRID)
    d = paired_f1_difference(a, b, n_resamples=200)
    assert d.diff == 0.0 and d.low == 0.0 and d.high == 0.0
    assert not d.excludes_zero and d.n_tiles == len(a.tiles)


def test_a_better_map_on_every_tile_excludes_zero() -> None:
    gt = _gt()
    good = evaluate_maps(gt, gt, GRID)
    half = evaluate_maps(VectorMap(CRS, [_line(Category.DIVIDER, 5.1), _line(Category.BOUNDARY, 10.3)]), gt, GRID)
    d = paired_f1_difference(good, half, n_resamples=500, seed=3)
    assert d.diff == pytest.approx(good.pixel.F1 - half.pixel.F1, abs=TOL)
    assert d.diff > 0 and d.low > 0 and d.excludes_zero
    assert d.low <= d.diff <= d.high
    reverse = paired_f1_difference(half, good, n_resamples=500, seed=3)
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
    gt = _gt()
    pooled = evaluate_pooled([(gt, None), (gt, None)], gt, GRID)
    with pytest.raises(ValueError, match="per-tile"):
        paired_f1_difference(pooled, evaluate_maps(gt, gt, GRID))
    with pytest.raises(ValueError):
        paired_f1_difference(empty, empty, confidence=1.0)
