"""The quality report's bootstrap lines (bench/quality.py)."""

from __future__ import annotations

import json

import numpy as np

from bench.quality import ScenarioResult, comparisons_markdown, markdown_report
from pipeline.core.elements import Category, MapElement, VectorMap
from pipeline.core.tiles import TileGrid
from pipeline.eval.evaluate import evaluate_maps

CRS = "EPSG:32632"
X0, Y0 = 400_000.0, 5_400_000.0
GRID = TileGrid(CRS, tile_size_m=12.8, resolution_m=0.2, halo_px=4)


def _line(cat: Category, y_m: float) -> MapElement:
    return MapElement(cat, np.array([[1.0 + X0, y_m + Y0], [50.0 + X0, y_m + Y0]]))


def _result() -> ScenarioResult:
    gt = VectorMap(CRS, [_line(Category.DIVIDER, 5.1), _line(Category.BOUNDARY, 10.3), _line(Category.DIVIDER, 20.1)])
    half = VectorMap(CRS, gt.elements[:2])
    results = {
        "vote": evaluate_maps(half, gt, GRID),
        "gnmap w/ pretraining": evaluate_maps(gt, gt, GRID),
        "gnmap w/o pretraining": evaluate_maps(gt, gt, GRID),
    }
    return ScenarioResult("toy", results, n_tours=3, n_tiles=8, mean_tours_per_tile=3.0, seconds={})


def test_comparisons_cover_present_pairs_only() -> None:
    result = _result()
    pairs = [(a, b) for a, b, _ in result.comparisons()]
    assert pairs == [("gnmap w/ pretraining", "gnmap w/o pretraining"), ("gnmap w/ pretraining", "vote")]
    text = comparisons_markdown(result)
    assert "gnmap w/ pretraining vs gnmap w/o pretraining: +0.0 F1" in text
    assert "(includes 0: not distinguishable on these tiles)" in text.splitlines()[0]
    assert text.splitlines()[1].startswith("- gnmap w/ pretraining vs vote: +")
    assert text in markdown_report([result])


def test_comparisons_are_in_the_json() -> None:
    data = json.loads(json.dumps(_result().as_dict(), allow_nan=False))
    first = data["comparisons"][0]
    assert first["a"] == "gnmap w/ pretraining" and first["F1_diff"] == 0.0
    assert data["comparisons"][1]["F1_diff"] > 0 and data["comparisons"][1]["low"] >= 0
