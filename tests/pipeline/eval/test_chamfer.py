"""Tests for MapTR's Chamfer AP (pipeline/eval/chamfer.py). Tolerances: 1e-9 m on distances, 1e-12 on APs,
1e-6 against MapTR's own evaluator (its values are float32)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from pipeline.core.elements import CATEGORIES, Category, MapElement
from pipeline.core.geometry import resample_polyline
from pipeline.eval.chamfer import (
    CHAMFER_THRESHOLDS_M,
    N_SAMPLE_POINTS,
    ChamferAP,
    average_precision,
    chamfer_matrix,
    element_samples,
    match_nearest,
)
from tests.conftest import SHARED_DATA

TOL_M = 1e-9
TOL = 1e-12
#: A UTM-sized offset: distances must stay accurate in large CRS coordinates.
UTM = np.array([456_789.0, 5_432_101.0])


def _line(y_m: float, score: float = 1.0, cat: Category = Category.DIVIDER, x0: float = 0.0) -> MapElement:
    return MapElement(cat, np.array([[x0, y_m], [x0 + 10.0, y_m], [x0 + 20.0, y_m]]) + UTM, score)


def _square(dx_m: float = 0.0, score: float = 1.0) -> MapElement:
    xy = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]) + np.array([dx_m, 0.0]) + UTM
    return MapElement(Category.PED_CROSSING, xy, score)


# --- distances ------------------------------------------------------------------------------


def test_chamfer_matrix_matches_brute_force_in_utm_coordinates() -> None:
    rng = np.random.default_rng(1)
    pred = UTM + rng.uniform(0, 20, (5, 100, 2))
    gt = UTM + rng.uniform(0, 20, (4, 100, 2))
    got = chamfer_matrix(pred, gt)
    for i in range(5):
        for j in range(4):
            d = cdist(pred[i], gt[j])
            assert got[i, j] == pytest.approx(0.5 * (d.min(1).mean() + d.min(0).mean()), abs=TOL_M)


def test_chamfer_of_parallel_shift_and_pruning() -> None:
    a = element_samples(_line(0.0))[None]
    b = np.stack([element_samples(_line(0.7)), element_samples(_line(50.0))])
    got = chamfer_matrix(a, b, max_distance_m=1.5)
    assert got[0, 0] == pytest.approx(0.7, abs=TOL_M)
    assert got[0, 1] == math.inf  # pruned by its bounding box
    assert chamfer_matrix(a, b)[0, 1] == pytest.approx(50.0, abs=TOL_M)
    assert chamfer_matrix(a, np.zeros((0, 100, 2))).shape == (1, 0)
    assert chamfer_matrix(np.zeros((0, 100, 2)), b).shape == (0, 2)


def test_match_nearest_counts_a_taken_nearest_gt_as_a_false_positive() -> None:
    # P1 (second) is nearest to G0, which P0 took: MapTR counts a FP although G1 is within 0.6 m.
    d = np.array([[0.3, 0.5], [0.1, 0.55]])
    assert match_nearest(d, np.array([0, 1]), 0.6).tolist() == [True, False]
    assert match_nearest(d, np.array([1, 0]), 0.6).tolist() == [False, True]  # P0's nearest is G0 too
    assert match_nearest(np.array([[0.2, 0.2]]), np.array([0]), 0.6).tolist() == [True]  # a tie: the first
    assert match_nearest(np.zeros((2, 0)), np.array([0, 1]), 1.0).tolist() == [False, False]


REFERENCE = SHARED_DATA / "maptr_chamfer_reference"


def _reference_element(d: dict) -> MapElement:  # type: ignore[type-arg]
    pts = np.asarray(d["pts"], dtype=np.float64)
    cat = Category(d["category"])
    if cat.is_polygon and np.array_equal(pts[0], pts[-1]):
        pts = pts[:-1]  # a crossing's closed outline, stored without the repeat
    return MapElement(cat, pts, float(d.get("score", 1.0)))


@pytest.mark.shared_data
@pytest.mark.skipif(not REFERENCE.exists(), reason="../shared/data is not available")
@pytest.mark.parametrize("case", ["offsets", "crowded", "no_ped_gt"])
def test_equals_maptr_s_own_evaluator_on_the_reference_cases(case: str) -> None:
    """What MapTR's evaluator (hustvl/MapTR a6872d8d) returns, equal to 1e-6 per cell and in mAP;
    ``crowded`` is where the matching rule decides, ``no_ped_gt`` where the mAP's rule does."""
    samples = json.loads((REFERENCE / f"{case}.samples.json").read_text())["samples"]
    want = json.loads((REFERENCE / f"{case}.maptr.json").read_text())
    ap = ChamferAP()
    for sample in samples:
        ap.add([_reference_element(p) for p in sample["pred"]], [_reference_element(g) for g in sample["gt"]])
    got = ap.report()
    for cat, per_t in want["AP"].items():
        for t, value in per_t.items():
            assert got.AP[Category(cat)][float(t)] == pytest.approx(value, abs=1e-6), (cat, t)
    assert got.mAP == pytest.approx(want["mAP"], abs=1e-6)


def test_average_precision_voc_area() -> None:
    # precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1: interpolated 1 on [0, 1/2], 2/3 on [1/2, 1].
    assert average_precision([True, False, True], 2) == pytest.approx(0.5 + 1 / 3, abs=TOL)
    assert average_precision([True, True], 2) == pytest.approx(1.0, abs=TOL)
    assert average_precision([True], 4) == pytest.approx(0.25, abs=TOL)
    assert average_precision([False, False], 2) == 0.0
    assert average_precision([], 2) == 0.0
    assert math.isnan(average_precision([True], 0))


# --- the accumulator ------------------------------------------------------------------------


def _all_categories(dy_m: float = 0.0) -> list[MapElement]:
    return [_line(dy_m), _line(10.0 + dy_m, cat=Category.BOUNDARY), _square(dy_m)]


def test_perfect_prediction_scores_one() -> None:
    ap = ChamferAP()
    for _ in range(3):
        ap.add(_all_categories(), _all_categories())
    report = ap.report()
    assert report.mAP == pytest.approx(1.0, abs=TOL)
    for cat in CATEGORIES:
        assert report.AP_mean[cat] == pytest.approx(1.0, abs=TOL)
        assert report.n_gt[cat] == report.n_pred[cat] == 3
    assert report.n_samples == 3


def test_shift_counts_at_one_metre_not_half() -> None:
    maptr = ChamferAP()
    maptr.add([_line(0.7)], [_line(0.0)])
    assert maptr.report().AP[Category.DIVIDER] == {0.5: 0.0, 1.0: 1.0, 1.5: 1.0}
    assert maptr.report().AP_mean[Category.DIVIDER] == pytest.approx(2 / 3, abs=TOL)
    assert maptr.report().mAP == pytest.approx(2 / 9, abs=TOL)  # MapTR: the other categories count as AP 0
    assert maptr.report().AP_mean[Category.BOUNDARY] == 0.0


@pytest.mark.parametrize(("fp_score", "expected"), [(0.1, 1.0), (0.95, 2 / 3)])
def test_score_order_matters(fp_score: float, expected: float) -> None:
    ap = ChamferAP(thresholds_m=(1.0,))
    ap.add([_line(0.0, 0.9), _line(30.0, fp_score)], [_line(0.0)])
    ap.add([_line(0.0, 0.8)], [_line(0.0)])
    assert ap.report().AP[Category.DIVIDER][1.0] == pytest.approx(expected, abs=TOL)


def test_duplicate_prediction_is_a_false_positive() -> None:
    ap = ChamferAP(thresholds_m=(1.0,))
    ap.add([_line(0.0, 0.9), _line(0.1, 0.8)], [_line(0.0)])
    assert ap.report().AP[Category.DIVIDER][1.0] == pytest.approx(1.0, abs=TOL)  # FP ranked last
    ap = ChamferAP(thresholds_m=(1.0,))
    ap.add([_line(0.1, 0.9), _line(0.0, 0.8)], [_line(0.0), _line(20.0)])
    assert ap.report().AP[Category.DIVIDER][1.0] == pytest.approx(0.5, abs=TOL)


def test_categories_never_match_each_other() -> None:
    ap = ChamferAP()
    ap.add([_line(0.0, cat=Category.BOUNDARY)], [_line(0.0, cat=Category.DIVIDER)])
    report = ap.report()
    assert report.AP_mean[Category.DIVIDER] == 0.0
    boundary = report.AP_mean[Category.BOUNDARY]  # predictions but no ground truth
    assert boundary == 0.0
    assert report.mAP == 0.0


def test_empty_cases() -> None:
    nothing = ChamferAP()
    nothing.add([], [])
    r = nothing.report()
    assert r.mAP == 0.0 and all(v == 0.0 for v in r.AP_mean.values())  # MapTR: no ground truth is AP 0
    assert ChamferAP().report().n_samples == 0
    assert math.isnan(ChamferAP().report().mAP)  # nothing evaluated at all

    missed = ChamferAP()
    missed.add([], _all_categories())
    r = missed.report()
    assert r.mAP == 0.0 and all(v == 0.0 for v in r.AP_mean.values())

    ghosts = ChamferAP()
    ghosts.add(_all_categories(), [])
    assert ghosts.report().mAP == 0.0


def test_polygon_outline() -> None:
    sq = _square()
    # Same outline starting at another vertex, and reversed: the same point set.
    rotated = MapElement(Category.PED_CROSSING, np.roll(sq.xy_m, 1, axis=0))
    reversed_ = MapElement(Category.PED_CROSSING, sq.xy_m[::-1].copy())
    samples = np.stack([element_samples(e) for e in (sq, rotated, reversed_)])
    np.testing.assert_allclose(chamfer_matrix(samples[:1], samples), 0.0, atol=TOL_M)
    # Shifted 1.2 m along x, the outlines share most of two sides: 0.5 m < Chamfer < 1.0 m.
    shifted = chamfer_matrix(samples[:1], element_samples(_square(1.2))[None])[0, 0]
    assert 0.5 < shifted < 1.0
    ap = ChamferAP()
    ap.add([_square(1.2)], [_square()])
    assert ap.report().AP[Category.PED_CROSSING] == {0.5: 0.0, 1.0: 1.0, 1.5: 1.0}


def test_report_as_dict_is_json_ready() -> None:
    ap = ChamferAP()
    ap.add([_line(0.7)], [_line(0.0)])
    d = ap.report().as_dict()
    assert d["thresholds_m"] == list(CHAMFER_THRESHOLDS_M)
    assert d["AP"]["divider"] == {"0.5": 0.0, "1.0": 1.0, "1.5": 1.0}
    assert d["AP_mean"]["boundary"] == 0.0
    json.dumps(d, allow_nan=False)


def test_invalid_configuration() -> None:
    with pytest.raises(ValueError):
        ChamferAP(thresholds_m=())
    with pytest.raises(ValueError):
        ChamferAP(thresholds_m=(0.0, 1.0))
    with pytest.raises(ValueError):
        ChamferAP(n_points=1)


def test_element_samples_resample_crossings_along_their_closed_outline() -> None:
    sq = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
    crossing = element_samples(MapElement(Category.PED_CROSSING, sq))
    np.testing.assert_array_equal(crossing, resample_polyline(sq, N_SAMPLE_POINTS, closed=True))
    line = element_samples(MapElement(Category.DIVIDER, sq))
    np.testing.assert_array_equal(line, resample_polyline(sq, N_SAMPLE_POINTS))
