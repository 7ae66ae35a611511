"""Tests for map-level evaluation (pipeline/eval/evaluate.py). Tolerances: 1e-9 on scores, 1e-9 m on geometry."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely

from pipeline.core.elements import CATEGORIES, Category, MapElement, VectorMap
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.eval.evaluate import (
    EvaluationResult,
    clip_elements,
    element_geometries,
    evaluate_maps,
    evaluate_pooled,
    format_report_table,
)

CRS = "EPSG:32632"
TOL = 1e-9
#: A tile-aligned UTM origin (multiples of the 12.8 m tile).
X0, Y0 = 400_000.0, 5_400_000.0
GRID = TileGrid(CRS, tile_size_m=12.8, resolution_m=0.2, halo_px=4)
IX0, IY0 = round(X0 / 12.8), round(Y0 / 12.8)


def _el(cat: Category, xy: list[list[float]], score: float = 1.0) -> MapElement:
    return MapElement(cat, np.asarray(xy, dtype=np.float64) + np.array([X0, Y0]), score)


def _scene(dy_m: float = 0.0, diagonal: bool = True) -> list[MapElement]:
    """Elements over 4 x 2 tiles of 12.8 m, some crossing tile borders (local metres + origin)."""
    els = [
        _el(Category.DIVIDER, [[1.0, 5.1 + dy_m], [50.0, 5.1 + dy_m]]),
        _el(Category.DIVIDER, [[1.0, 15.3 + dy_m], [30.0, 15.3 + dy_m], [50.0, 15.3 + dy_m]]),
        _el(Category.BOUNDARY, [[1.0, 10.3 + dy_m], [50.0, 10.3 + dy_m]]),
        _el(
            Category.PED_CROSSING, [[20.1, 17.1 + dy_m], [30.1, 17.1 + dy_m], [30.1, 22.1 + dy_m], [20.1, 22.1 + dy_m]]
        ),
    ]
    if diagonal:
        els.append(_el(Category.BOUNDARY, [[2.0, 24.0], [24.0, 2.0], [48.0, 24.0]]))
    return els


def _map(elements: list[MapElement]) -> VectorMap:
    return VectorMap(CRS, elements)


def test_map_against_itself_is_perfect() -> None:
    gt = _map(_scene())
    result = evaluate_maps(_map(_scene()), gt, GRID)
    assert abs(result.pixel.F1 - 1.0) <= TOL
    assert result.pixel.mAP == pytest.approx(1.0, abs=TOL)
    assert result.chamfer.mAP == pytest.approx(1.0, abs=TOL)
    assert set(result.tiles) == GRID.keys_near_elements(gt.elements)
    assert len(result.tiles) == 8
    assert result.pixel.n_tiles == result.chamfer.n_samples == 8
    d = result.as_dict()
    assert {"AP", "AR", "mAP", "mAR", "F1", "chamfer"} <= set(d)
    assert set(d["AP"]) == {c.value for c in CATEGORIES}
    assert d["chamfer"]["mAP"] == pytest.approx(1.0, abs=TOL)
    json.dumps(d, allow_nan=False)


def test_against_an_empty_prediction() -> None:
    result = evaluate_maps(_map([]), _map(_scene()), GRID)
    assert result.pixel.mAR == 0.0
    assert math.isnan(result.pixel.mAP)
    assert result.pixel.F1 == 0.0
    assert result.chamfer.mAP == 0.0
    assert result.as_dict()["mAP"] is None


def test_both_maps_empty() -> None:
    result = evaluate_maps(_map([]), _map([]), GRID)
    assert result.tiles == ()
    assert math.isnan(result.pixel.F1) and math.isnan(result.chamfer.mAP)
    json.dumps(result.as_dict(), allow_nan=False)


def test_shift_by_0p4_m_is_perfect_and_0p7_m_fails_the_tight_chamfer_threshold() -> None:
    gt = _map(_scene(diagonal=False))
    near = evaluate_maps(_map(_scene(0.4, diagonal=False)), gt, GRID)
    lines = (Category.DIVIDER, Category.BOUNDARY)
    for cat in lines:
        assert near.pixel.AP[cat] == pytest.approx(1.0, abs=TOL)
        assert near.pixel.AR[cat] == pytest.approx(1.0, abs=TOL)
    far = evaluate_maps(_map(_scene(0.7, diagonal=False)), gt, GRID)
    for cat in lines:
        assert far.pixel.AP[cat] == 0.0
        assert far.chamfer.AP[cat] == {0.5: 0.0, 1.0: 1.0, 1.5: 1.0}


def test_scope_restricts_to_half_the_map() -> None:
    gt = _map(_scene())
    ghost = _el(Category.DIVIDER, [[30.0, 20.0], [50.0, 20.0]])
    pred = _map([*_scene(), ghost])
    assert evaluate_maps(pred, gt, GRID).pixel.F1 < 1.0 - 1e-3
    left = shapely.box(X0 - 100.0, Y0 - 100.0, X0 + 25.6, Y0 + 100.0)
    result = evaluate_maps(pred, gt, GRID, scope=left)
    assert {k.ix - IX0 for k in result.tiles} == {0, 1}
    assert abs(result.pixel.F1 - 1.0) <= TOL
    assert result.chamfer.mAP == pytest.approx(1.0, abs=TOL)


def test_scope_cutting_through_tiles_with_a_hole() -> None:
    gt = _map(_scene())
    shell = [(X0 + 3.3, Y0 - 1.0), (X0 + 41.7, Y0 - 1.0), (X0 + 41.7, Y0 + 23.9), (X0 + 3.3, Y0 + 23.9)]
    hole = [(X0 + 30.5, Y0 + 1.0), (X0 + 38.0, Y0 + 1.0), (X0 + 38.0, Y0 + 9.0), (X0 + 30.5, Y0 + 9.0)]
    scope = shapely.Polygon(shell, [hole])
    # Ghosts inside the hole and outside the shell must not count.
    ghosts = [
        _el(Category.BOUNDARY, [[31.0, 2.0], [37.0, 8.0]]),
        _el(Category.DIVIDER, [[44.0, 2.0], [49.0, 20.0]]),
    ]
    result = evaluate_maps(_map([*_scene(), *ghosts]), gt, GRID, scope=scope)
    assert abs(result.pixel.F1 - 1.0) <= TOL
    assert result.chamfer.mAP == pytest.approx(1.0, abs=TOL)
    # Without the hole the ghost boundary counts.
    no_hole = evaluate_maps(_map([*_scene(), *ghosts]), gt, GRID, scope=shapely.Polygon(shell))
    assert no_hole.pixel.AP[Category.BOUNDARY] < 1.0 - 1e-3


def test_scope_validation() -> None:
    with pytest.raises(ValueError):
        evaluate_maps(_map([]), _map(_scene()), GRID, scope=shapely.LineString([(X0, Y0), (X0 + 5, Y0)]))


def test_explicit_tiles() -> None:
    gt = _map(_scene())
    pred = _map([*_scene(), _el(Category.DIVIDER, [[30.0, 20.0], [50.0, 20.0]])])
    one = TileKey(CRS, IX0, IY0)
    far_away = TileKey(CRS, IX0 + 100, IY0)
    result = evaluate_maps(pred, gt, GRID, tiles=[one, one])
    assert result.tiles == (one,)
    assert abs(result.pixel.F1 - 1.0) <= TOL
    with_empty = evaluate_maps(pred, gt, GRID, tiles=[far_away, one])
    assert with_empty.tiles == (one, far_away)
    assert with_empty.pixel.n_tiles == 2
    assert abs(with_empty.pixel.F1 - 1.0) <= TOL
    assert evaluate_maps(pred, gt, GRID, tiles=[]).tiles == ()
    with pytest.raises(ValueError):
        evaluate_maps(pred, gt, GRID, tiles=[TileKey("EPSG:32633", 0, 0)])


def test_crs_mismatch() -> None:
    with pytest.raises(ValueError):
        evaluate_maps(VectorMap("EPSG:32633", []), _map(_scene()), GRID)
    with pytest.raises(ValueError):
        evaluate_maps(_map([]), _map([]), TileGrid("EPSG:32633"))


# --- clipping -------------------------------------------------------------------------------


def test_clip_elements_lines_and_polygons() -> None:
    box = shapely.box(0.0, 0.0, 10.0, 10.0)
    els = [
        MapElement(Category.DIVIDER, np.array([[-5.0, 5.0], [15.0, 5.0]]), 0.7),  # crosses
        MapElement(Category.DIVIDER, np.array([[9.5, 2.0], [12.0, 2.0]])),  # 0.5 m inside: dropped
        MapElement(Category.BOUNDARY, np.array([[1.0, 1.0], [3.0, 3.0], [5.0, 1.0]])),  # inside
        MapElement(Category.PED_CROSSING, np.array([[8.0, 1.0], [12.0, 1.0], [12.0, 4.0], [8.0, 4.0]])),
        MapElement(Category.PED_CROSSING, np.array([[9.9, 6.0], [12.0, 6.0], [12.0, 9.0], [9.9, 9.0]])),  # sliver
    ]
    out = clip_elements(els, element_geometries(els), box)
    assert [e.category for e in out] == [Category.DIVIDER, Category.BOUNDARY, Category.PED_CROSSING]
    np.testing.assert_allclose(np.sort(out[0].xy_m[:, 0]), [0.0, 10.0], atol=TOL)
    assert out[0].score == 0.7
    np.testing.assert_allclose(out[1].xy_m, els[2].xy_m, atol=0)
    ring = out[2].xy_m
    assert len(ring) == 4  # stored without the repeated vertex
    assert shapely.Polygon(ring).area == pytest.approx(6.0, abs=TOL)


def test_clip_elements_splits_and_handles_invalid() -> None:
    # A U-turn leaving and re-entering the region: two parts.
    region = shapely.box(0.0, 0.0, 10.0, 10.0).difference(shapely.box(4.0, -1.0, 6.0, 5.0))
    u = MapElement(Category.BOUNDARY, np.array([[1.0, 2.0], [9.0, 2.0]]))
    bowtie = MapElement(Category.PED_CROSSING, np.array([[1.0, 6.0], [3.0, 9.0], [3.0, 6.0], [1.0, 9.0]]))
    out = clip_elements([u, bowtie], element_geometries([u, bowtie]), region)
    assert [e.category for e in out] == [Category.BOUNDARY] * 2 + [Category.PED_CROSSING] * 2
    assert sorted(round(float(np.ptp(e.xy_m[:, 0])), 9) for e in out[:2]) == [3.0, 3.0]
    assert clip_elements([], element_geometries([]), region) == []
    assert clip_elements([u], element_geometries([u]), shapely.box(20.0, 20.0, 30.0, 30.0)) == []


# --- table ----------------------------------------------------------------------------------


def test_format_report_table() -> None:
    gt = _map(_scene())
    results: dict[str, EvaluationResult] = {
        "self": evaluate_maps(_map(_scene()), gt, GRID),
        "nothing|at all": evaluate_maps(_map([]), gt, GRID),
    }
    table = format_report_table(results)
    lines = table.strip().splitlines()
    assert len(lines) == 4
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header[0] == "Method" and header[-1] == "Chamfer mAP" and len(header) == 11
    assert "AP ped_crossing" in header and "AR boundary" in header
    assert lines[2] == "| self | " + " | ".join(["100.0"] * 10) + " |"
    assert lines[3].startswith("| nothing\\|at all | n/a | n/a | n/a | 0.0 | 0.0 | 0.0 | n/a | 0.0 | 0.0 | 0.0 |")
    assert format_report_table({}).count("\n") == 2


def test_pooled_single_map_equals_evaluate_maps() -> None:
    gt = _map(_scene())
    pred = _map(_scene(dy_m=0.3, diagonal=False))
    direct = evaluate_maps(pred, gt, GRID)
    pooled = evaluate_pooled([(pred, None)], gt, GRID)
    assert pooled.pixel.F1 == pytest.approx(direct.pixel.F1, abs=TOL)
    assert pooled.chamfer.mAP == pytest.approx(direct.chamfer.mAP, abs=TOL)


def test_pooled_scopes_average_over_all_pairs() -> None:
    """A perfect map on its own half and an empty map on the other half: recall is the mean of 1 and 0."""
    gt = _map(_scene(diagonal=False))
    left = shapely.box(X0, Y0, X0 + 25.6, Y0 + 25.6)
    right = shapely.box(X0 + 25.6, Y0, X0 + 51.2, Y0 + 25.6)
    pooled = evaluate_pooled([(_map(_scene(diagonal=False)), left), (_map([]), right)], gt, GRID)
    for cat in (Category.DIVIDER, Category.BOUNDARY):
        assert pooled.pixel.AP[cat] == pytest.approx(1.0, abs=TOL)
        assert 0.3 < pooled.pixel.AR[cat] < 0.7
    assert evaluate_pooled([(_map([]), shapely.Polygon())], gt, GRID).pixel.n_tiles == 0


def test_labelled_elements_are_the_chamfer_aps_parts_with_their_support_and_match() -> None:
    from pipeline.eval.chamfer import ChamferAP
    from pipeline.eval.evaluate import labelled_elements

    gt = _map(_scene())
    real = _el(Category.DIVIDER, [[1.0, 5.2], [50.0, 5.2]], score=0.9).with_evidence(0.9, 3, 4)
    ghost = _el(Category.DIVIDER, [[1.0, 8.0], [12.0, 8.0]], score=0.3).with_evidence(0.3, 1, 4)  # 2.9 m off
    elements, matched = labelled_elements(_map([real, ghost]), gt, GRID)
    # the 49 m divider is cut into its parts per 12.8 m tile; every part keeps its support
    assert len(elements) == len(matched) > 2
    assert {(e.n_tours, e.n_sensed) for e in elements} == {(3, 4), (1, 4)}
    assert all(m == (e.n_tours == 3) for e, m in zip(elements, matched, strict=True))
    with pytest.raises(ValueError, match="keep_predictions"):
        ChamferAP().labelled_predictions(1.0)


def test_pixel_totals_weigh_each_pixel_where_the_tile_mean_weighs_each_tile() -> None:
    """A crossing whose prediction runs 0.4 m on past its true end, across a tile border: within
    the tolerance, but each tile is matched on its own, so the end's pixels go unmatched in both
    (its 40 predicted pixels in the neighbouring tile, its 40 true ones in the first). The tile
    mean of the precision is that of a perfect tile and one of nothing matched."""
    gt = _map([_el(Category.PED_CROSSING, [[2.1, 2.1], [12.5, 2.1], [12.5, 10.1], [2.1, 10.1]])])
    pred = _map([_el(Category.PED_CROSSING, [[2.1, 2.1], [12.9, 2.1], [12.9, 10.1], [2.1, 10.1]])])
    result = evaluate_maps(pred, gt, GRID)
    totals = result.pixel_totals(Category.PED_CROSSING)
    assert result.pixel.AP[Category.PED_CROSSING] == pytest.approx(0.5, abs=TOL)  # (1 + 0) / 2
    assert totals.precision > result.pixel.AP[Category.PED_CROSSING] + 0.25
    assert totals.n_pred - totals.tp == pytest.approx(40, abs=4)  # the end's pixels, tolerance: rasterisation
    assert totals.recall == pytest.approx(result.pixel.AR[Category.PED_CROSSING], abs=TOL)  # one tile of truth
    assert math.isnan(result.pixel_totals(Category.DIVIDER).precision)
