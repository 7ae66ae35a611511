"""Quality by coverage (bench/coverage.py): tiles and (tour, tile) pairs land in the
bucket of their tile's tour count, and AP/AR are the bucket's tile means. Tolerance 1e-12."""

from __future__ import annotations

import math

import pytest

from bench.coverage import COVERAGE_BUCKETS, bucket_of, by_coverage, coverage_markdown
from pipeline.core.elements import Category
from pipeline.core.tiles import TileKey
from pipeline.eval.chamfer import ChamferAP
from pipeline.eval.evaluate import EvaluationResult
from pipeline.eval.metric import PixelMetric, TileScore

TOL = 1e-12
CRS = "EPSG:32632"


def _result(keys: list[TileKey], scores: list[dict[Category, TileScore]]) -> EvaluationResult:
    pixel = PixelMetric()
    for s in scores:
        pixel.add(s)
    return EvaluationResult(pixel.report(), ChamferAP().report(), tuple(sorted(set(keys))), tuple(scores), tuple(keys))


def test_buckets() -> None:
    assert [bucket_of(n) for n in (1, 2, 3, 4, 5, 9)] == [1, 2, 3, 4, 5, 5]
    assert COVERAGE_BUCKETS[-1] == 5


def test_tiles_and_pairs_go_to_the_bucket_of_their_tile() -> None:
    a, b, c = TileKey(CRS, 0, 0), TileKey(CRS, 1, 0), TileKey(CRS, 2, 0)
    coverage = {a: 1, b: 2, c: 7}
    div = Category.DIVIDER
    # tile a twice (two tours' own maps on it, as the 'single' row has), b once, c once
    result = _result(
        [a, a, b, c],
        [{div: TileScore(1, 2, 4)}, {div: TileScore(3, 4, 4)}, {div: TileScore(0, 5, 1)}, {div: TileScore(2, 2, 2)}],
    )
    rows = {r.bucket: r for r in by_coverage("single", result, coverage)}
    assert rows[1].n_tiles == 2 and rows[1].AP[div] == pytest.approx((0.5 + 0.75) / 2, abs=TOL)
    assert rows[1].AR[div] == pytest.approx((0.25 + 0.75) / 2, abs=TOL)
    assert rows[2].AP[div] == 0.0 and rows[2].AR[div] == 0.0
    assert rows[5].label == "5+" and rows[5].AP[div] == 1.0
    assert rows[3].n_tiles == 0 and math.isnan(rows[3].AP[div])
    assert math.isnan(rows[1].AP[Category.BOUNDARY])  # nothing predicted there
    table = coverage_markdown(list(rows.values()))
    assert "| single | 5+ | 1 |" in table and "| single | 3 | 0 | - |" in table
