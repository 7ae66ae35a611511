"""Tests for the GNMap pixel metric (pipeline/eval/metric.py). Tolerances: exact counts, 1e-12 on ratios."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.core.elements import CATEGORIES, Category, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.eval.metric import (
    MetricReport,
    PixelMetric,
    TileScore,
    f1_score,
    match_pixels,
    nan_to_none,
    tile_scores,
)
from pipeline.raster.draw import rasterize_tile

RES_M = 0.2
TOL = 1e-12
PED, DIV, BOU = (CATEGORIES.index(c) for c in (Category.PED_CROSSING, Category.DIVIDER, Category.BOUNDARY))


def _raster(size: int = 64) -> np.ndarray:
    return np.zeros((len(CATEGORIES), size, size), dtype=np.uint8)


def _figure5() -> tuple[np.ndarray, np.ndarray]:
    """The paper's Fig. 5: P_div = 3/7, R_div = 3/4, P_bou = 4/8, R_bou = 4/5."""
    pred, gt = _raster(), _raster()
    gt[DIV, 10, 10:14] = 1  # 4 GT pixels
    pred[DIV, 11, 10:13] = 1  # 3 predictions 0.2 m below: the 4th GT pixel's nearest is taken
    pred[DIV, 40, 20:24] = 1  # 4 far predictions
    gt[BOU, 50, 10:15] = 1  # 5 GT pixels
    pred[BOU, 51, 10:14] = 1  # 4 matching predictions
    pred[BOU, 30, 40:44] = 1  # 4 far predictions
    return pred, gt


def test_figure5_example() -> None:
    pred, gt = _figure5()
    scores = tile_scores(pred, gt, RES_M)
    assert scores[Category.DIVIDER] == TileScore(tp=3, n_pred=7, n_gt=4)
    assert scores[Category.BOUNDARY] == TileScore(tp=4, n_pred=8, n_gt=5)
    assert scores[Category.PED_CROSSING] == TileScore(0, 0, 0)
    assert scores[Category.DIVIDER].precision == pytest.approx(3 / 7, abs=TOL)
    assert scores[Category.DIVIDER].recall == pytest.approx(3 / 4, abs=TOL)
    assert scores[Category.BOUNDARY].precision == pytest.approx(4 / 8, abs=TOL)
    assert scores[Category.BOUNDARY].recall == pytest.approx(4 / 5, abs=TOL)

    metric = PixelMetric()
    metric.add(scores)
    report = metric.report()
    assert report.AP[Category.DIVIDER] == pytest.approx(3 / 7, abs=TOL)
    assert report.AR[Category.BOUNDARY] == pytest.approx(4 / 5, abs=TOL)
    # No crossing anywhere: undefined, excluded from the means.
    assert math.isnan(report.AP[Category.PED_CROSSING]) and math.isnan(report.AR[Category.PED_CROSSING])
    m_ap, m_ar = (3 / 7 + 4 / 8) / 2, (3 / 4 + 4 / 5) / 2
    assert report.mAP == pytest.approx(m_ap, abs=TOL)
    assert report.mAR == pytest.approx(m_ar, abs=TOL)
    assert abs(report.F1 - 2 * m_ap * m_ar / (m_ap + m_ar)) <= TOL
    assert report.n_tiles == 1


def test_match_pixels_distance_threshold() -> None:
    gt = np.zeros((16, 16), dtype=bool)
    gt[8, 8] = True
    tol_px = 0.5 / RES_M  # 2.5 px
    for (dr, dc), expected in {
        (0, 0): 1,
        (2, 0): 1,  # 0.4 m
        (2, 1): 1,  # 0.447 m
        (2, 2): 0,  # 0.566 m
        (3, 0): 0,  # 0.6 m
    }.items():
        pred = np.zeros_like(gt)
        pred[8 + dr, 8 + dc] = True
        assert match_pixels(pred, gt, tol_px) == expected, (dr, dc)


def test_match_pixels_tolerance_is_inclusive() -> None:
    gt = np.zeros((8, 8), dtype=bool)
    pred = np.zeros_like(gt)
    gt[2, 2] = pred[2, 4] = True
    assert match_pixels(pred, gt, 2.0) == 1
    assert match_pixels(pred, gt, 1.999) == 0


def test_two_predictions_near_one_gt_pixel_count_once() -> None:
    gt = np.zeros((8, 8), dtype=bool)
    pred = np.zeros_like(gt)
    gt[4, 4] = True
    pred[4, 3] = pred[4, 5] = True
    assert match_pixels(pred, gt, 2.5) == 1
    pred_r, gt_r = _raster(8), _raster(8)
    pred_r[DIV], gt_r[DIV] = pred, gt
    score = tile_scores(pred_r, gt_r, RES_M)[Category.DIVIDER]
    assert (score.precision, score.recall) == (0.5, 1.0)


def test_gt_pixels_sharing_a_nearest_prediction_count_once() -> None:
    gt = np.zeros((8, 8), dtype=bool)
    pred = np.zeros_like(gt)
    gt[4, 2:7] = True
    pred[5, 4] = True
    assert match_pixels(pred, gt, 2.5) == 1


def test_empty_masks() -> None:
    empty = np.zeros((8, 8), dtype=bool)
    full = np.ones((8, 8), dtype=bool)
    assert match_pixels(empty, full, 2.5) == 0
    assert match_pixels(full, empty, 2.5) == 0
    assert match_pixels(empty, empty, 2.5) == 0


def test_match_pixels_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        match_pixels(np.zeros((4, 4)), np.zeros((4, 5)), 1.0)
    with pytest.raises(ValueError):
        match_pixels(np.zeros(4), np.zeros(4), 1.0)
    with pytest.raises(ValueError):
        match_pixels(np.zeros((4, 4)), np.zeros((4, 4)), -1.0)
    with pytest.raises(ValueError):
        match_pixels(np.zeros((4, 4)), np.zeros((4, 4)), math.nan)


def test_tile_scores_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        tile_scores(_raster(8), _raster(9), RES_M)
    with pytest.raises(ValueError):
        tile_scores(np.zeros((2, 8, 8)), np.zeros((2, 8, 8)), RES_M)
    with pytest.raises(ValueError):
        tile_scores(_raster(8), _raster(8), 0.0)
    with pytest.raises(ValueError):
        tile_scores(_raster(8), _raster(8), RES_M, scope_mask=np.ones((4, 4), dtype=bool))


def test_category_mismatch_never_matches() -> None:
    pred, gt = _raster(), _raster()
    pred[DIV, 20, 5:30] = 1
    gt[BOU, 20, 5:30] = 1
    scores = tile_scores(pred, gt, RES_M)
    assert scores[Category.DIVIDER] == TileScore(0, 25, 0)
    assert scores[Category.BOUNDARY] == TileScore(0, 0, 25)


# --- rasterised elements -------------------------------------------------------------------

GRID = TileGrid("EPSG:32632", tile_size_m=12.8, resolution_m=RES_M, halo_px=4)
KEY = TileKey("EPSG:32632", 0, 0)


def _rasterize(elements: list[MapElement]) -> np.ndarray:
    return rasterize_tile(elements, GRID, KEY, line_width_px=1, filled_crossings=False, with_halo=False)


def _scene(dy_m: float = 0.0) -> list[MapElement]:
    """A divider, a boundary and a crossing well inside the 12.8 m tile, shifted by ``dy_m`` in y."""
    shift = np.array([0.0, dy_m])
    return [
        MapElement(Category.DIVIDER, np.array([[1.0, 3.1], [11.0, 3.1]]) + shift),
        MapElement(Category.BOUNDARY, np.array([[1.0, 9.1], [6.0, 9.1], [11.0, 9.1]]) + shift),
        MapElement(Category.PED_CROSSING, np.array([[2.1, 5.1], [5.1, 5.1], [5.1, 7.1], [2.1, 7.1]]) + shift),
    ]


@pytest.mark.parametrize(("dy_m", "expected"), [(0.0, 1.0), (0.4, 1.0), (0.6, 0.0)])
def test_shifted_prediction(dy_m: float, expected: float) -> None:
    gt = _rasterize(_scene())
    pred = _rasterize(_scene(dy_m))
    metric = PixelMetric()
    scores = metric.add_rasters(pred, gt, RES_M)
    report = metric.report()
    for cat in (Category.DIVIDER, Category.BOUNDARY):
        assert scores[cat].n_pred > 0 and scores[cat].n_gt > 0
        assert report.AP[cat] == pytest.approx(expected, abs=TOL)
        assert report.AR[cat] == pytest.approx(expected, abs=TOL)
    # A crossing's outline shifted along y: its vertical sides still overlap (partial match at
    # 0.6 m); at 0.4 m the one-to-one rule loses a few corner pixels.
    ped = scores[Category.PED_CROSSING]
    assert ped.n_pred == ped.n_gt > 0
    assert {0.0: 1.0, 0.4: 0.85, 0.6: 0.2}[dy_m] <= ped.precision <= {0.0: 1.0, 0.4: 1.0, 0.6: 0.5}[dy_m]


def test_crossings_are_scored_by_outline_only() -> None:
    gt = _rasterize(_scene())
    ped = gt[PED].astype(bool)
    assert ped[29:38, 11:25].sum() == 0  # the interior of the crossing is empty
    assert ped[28, 10:26].all() and ped[38, 10:26].all() and ped[28:39, 10].all()


def test_scope_mask_drops_pixels_of_both() -> None:
    pred, gt = _raster(), _raster()
    gt[DIV, 10, 0:40] = 1
    pred[DIV, 11, 0:40] = 1
    pred[DIV, 50, 0:10] = 1  # FP outside the scope
    scope = np.zeros((64, 64), dtype=bool)
    scope[:, :20] = True
    scope[40:, :] = False
    score = tile_scores(pred, gt, RES_M, scope_mask=scope)[Category.DIVIDER]
    assert score == TileScore(tp=20, n_pred=20, n_gt=20)
    # A prediction just inside the scope does not match ground truth just outside it.
    scope2 = np.zeros((64, 64), dtype=bool)
    scope2[11:, :] = True
    assert tile_scores(pred, gt, RES_M, scope_mask=scope2)[Category.DIVIDER] == TileScore(0, 50, 0)


def test_ap_is_mean_over_tiles_not_pooled() -> None:
    metric = PixelMetric()
    metric.add({Category.DIVIDER: TileScore(tp=1, n_pred=1, n_gt=1)})
    metric.add({Category.DIVIDER: TileScore(tp=0, n_pred=3, n_gt=0)})
    metric.add({Category.DIVIDER: TileScore(tp=0, n_pred=0, n_gt=4)})
    metric.add({})  # an empty tile counts in n_tiles only
    report = metric.report()
    assert report.AP[Category.DIVIDER] == pytest.approx(0.5, abs=TOL)
    assert report.AR[Category.DIVIDER] == pytest.approx(0.5, abs=TOL)
    assert report.n_tiles == 4


def test_empty_prediction_and_empty_ground_truth() -> None:
    pred, gt = _figure5()
    none = PixelMetric()
    none.add_rasters(np.zeros_like(pred), gt, RES_M)
    r = none.report()
    assert r.mAR == 0.0 and math.isnan(r.mAP) and r.F1 == 0.0

    ghosts = PixelMetric()
    ghosts.add_rasters(pred, np.zeros_like(gt), RES_M)
    r = ghosts.report()
    assert r.mAP == 0.0 and math.isnan(r.mAR) and r.F1 == 0.0


def test_report_with_nothing_is_undefined_and_json_ready() -> None:
    report = PixelMetric().report()
    assert math.isnan(report.mAP) and math.isnan(report.mAR) and math.isnan(report.F1)
    d = report.as_dict()
    assert d == {
        "AP": {c.value: None for c in CATEGORIES},
        "AR": {c.value: None for c in CATEGORIES},
        "mAP": None,
        "mAR": None,
        "F1": None,
        "n_tiles": 0,
    }
    json.dumps(d, allow_nan=False)


def test_as_dict_uses_category_strings() -> None:
    pred, gt = _figure5()
    metric = PixelMetric()
    metric.add_rasters(pred, gt, RES_M)
    d = metric.report().as_dict()
    assert set(d["AP"]) == {"ped_crossing", "divider", "boundary"}
    assert d["AP"]["divider"] == pytest.approx(3 / 7, abs=TOL)
    assert d["AP"]["ped_crossing"] is None
    assert isinstance(json.loads(json.dumps(d, allow_nan=False)), dict)
    assert isinstance(metric.report(), MetricReport)


def test_f1_and_nan_helpers() -> None:
    assert f1_score(0.5, 0.5) == pytest.approx(0.5, abs=TOL)
    assert f1_score(1.0, 0.0) == 0.0
    assert f1_score(math.nan, 0.0) == 0.0
    assert math.isnan(f1_score(math.nan, 0.5))
    assert nan_to_none(math.nan) is None
    assert nan_to_none(0.25) == 0.25


def test_one_pixel_diagonal_shift_is_fully_matched() -> None:
    """A diagonal line 0.2 m (one pixel) off is within 0.5 m everywhere: P = R = 1 (maximum matching)."""
    n = 60
    gt = np.zeros((n + 2, n + 2), dtype=bool)
    pred = np.zeros_like(gt)
    idx = np.arange(n)
    gt[idx, idx] = True
    pred[idx + 1, idx] = True  # same staircase, one row down
    assert match_pixels(pred, gt, tolerance_px=2.5) == n
    # coincident pixels (distance 0) match too
    assert match_pixels(gt, gt, tolerance_px=0.0) == n


def test_crossing_thick_lines_shifted_by_a_pixel_match_fully_and_fast() -> None:
    """Two crossing 3 px lines, prediction one pixel off: a perfect matching exists and is found
    (scipy's Hopcroft-Karp stalled for minutes on exactly this shape)."""
    import time

    gt = np.zeros((256, 256), dtype=bool)
    gt[100:103, :] = True
    gt[:, 50:52] = True
    pred = np.zeros_like(gt)
    pred[101:104, :] = True
    pred[:, 51:53] = True
    t0 = time.perf_counter()
    assert match_pixels(pred, gt, tolerance_px=2.5) == int(gt.sum()) == int(pred.sum())
    assert time.perf_counter() - t0 < 2.0


def test_matching_is_maximum_on_random_sparse_masks() -> None:
    """Against networkx's exact Hopcroft-Karp on small random masks (tolerance 1.5 px)."""
    import networkx as nx
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(3)
    for _ in range(5):
        gt = rng.random((30, 30)) < 0.15
        pred = rng.random((30, 30)) < 0.15
        g_rc, p_rc = np.argwhere(gt), np.argwhere(pred)
        graph = nx.Graph()
        graph.add_nodes_from((("g", i) for i in range(len(g_rc))), bipartite=0)
        graph.add_nodes_from((("p", j) for j in range(len(p_rc))), bipartite=1)
        for i, js in enumerate(cKDTree(p_rc).query_ball_point(g_rc, 1.5 * (1 + 1e-9))):
            graph.add_edges_from((("g", i), ("p", j)) for j in js)
        exact = nx.bipartite.hopcroft_karp_matching(graph, top_nodes=[("g", i) for i in range(len(g_rc))])
        assert match_pixels(pred, gt, tolerance_px=1.5) == len(exact) // 2
