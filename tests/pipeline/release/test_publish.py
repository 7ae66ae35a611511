"""Tests for pipeline.release.publish: the plan of a release from fused tiles and its parent (CRS metres)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.fusion.confidence import MIN_CONFIDENCE
from pipeline.release.feature_ids import new_feature_id
from pipeline.release.publish import (
    PublishPlan,
    feature_row,
    incremental_read_box,
    plan_full_release,
    plan_incremental_release,
)
from pipeline.release.stitch import StitchConfig, StitchedFeature

GRID = TileGrid("EPSG:32632")  # 51.2 m tiles, 3.2 m halo
IX0, IY0 = 10_000, 105_000  # UTM-like coordinates, to catch precision problems
X0_M, Y0_M = IX0 * GRID.tile_size_m, IY0 * GRID.tile_size_m
A, B, D = (TileKey(GRID.crs, IX0 + dx, IY0) for dx in (0, 1, 3))
#: Publish thresholds that put everything in the map.
ALL: dict[Category, float] = {}


def el(cat: Category, *pts: tuple[float, float], score: float = 0.8, drawn: int = 3, sensed: int = 4) -> MapElement:
    return MapElement(cat, np.array(pts, dtype=np.float64) + [X0_M, Y0_M], score, drawn, sensed)


def fused_tiles(dy_m: float = 0.0) -> dict[TileKey, list[MapElement]]:
    """Halo outputs of three tiles: a divider crossing the A|B border (traced by both, into the
    halo), a crossing in A 1.2 m from B (inside the incremental read box of B, farther than the snap
    distance), a boundary alone in D; everything but the crossing ``dy_m`` north."""
    return {
        A: [
            el(Category.DIVIDER, (5.0, 20.0 + dy_m), (54.4, 20.0 + dy_m)),
            el(Category.PED_CROSSING, (46.0, 30.0), (50.0, 30.0), (50.0, 35.0), (46.0, 35.0)),
        ],
        B: [el(Category.DIVIDER, (48.0, 20.0 + dy_m), (95.0, 20.0 + dy_m), drawn=5, sensed=5)],
        D: [el(Category.BOUNDARY, (160.0, 10.0 + dy_m), (200.0, 10.0 + dy_m), score=0.4, drawn=1, sensed=2)],
    }


def by_category(plan: PublishPlan) -> dict[Category, tuple[str, StitchedFeature]]:
    return {f.element.category: (fid, f) for fid, f in plan.fresh}


def test_first_release_stitches_the_tiles_and_builds_its_rows() -> None:
    plan = plan_full_release(fused_tiles(), GRID, [])
    assert plan.kept == () and len(plan.fresh) == 3
    feats = by_category(plan)
    _, divider = feats[Category.DIVIDER]
    assert divider.tiles == {A, B} and divider.n_pieces == 2
    assert [fid for fid, _ in plan.fresh] == [new_feature_id(f.element) for _, f in plan.fresh]
    rows = {Category(r.category): r for r in plan.rows(ALL)}
    divider_row, boundary_row = rows[Category.DIVIDER], rows[Category.BOUNDARY]
    # anchor A; the support is the most of its pieces' (B's): tours are not identified across tiles
    assert (divider_row.tile_ix, divider_row.n_tours, divider_row.n_sensed) == (A.ix, 5, 5)
    assert (boundary_row.tile_ix, boundary_row.n_tours, boundary_row.n_sensed) == (D.ix, 1, 2)
    assert not any(r.provisional for r in rows.values())
    for cat, (fid, f) in feats.items():
        row = rows[cat]
        assert row.feature_id == fid and row.confidence == pytest.approx(f.element.score, abs=1e-12)
        assert (row.element().n_tours, row.element().n_sensed) == (row.n_tours, row.n_sensed)
        # WKB holds float64: the geometry comes back bit for bit, crossings without the closing vertex
        np.testing.assert_array_equal(row.element().xy_m, f.element.xy_m)
        assert row.element().category is cat
        bounds = shapely.bounds(shapely.from_wkb(row.geometry_wkb))
        assert (row.min_x_m, row.min_y_m, row.max_x_m, row.max_y_m) == tuple(bounds.tolist())


def test_a_full_release_keeps_the_parents_ids() -> None:
    first = plan_full_release(fused_tiles(), GRID, [])
    parent = first.rows(ALL)
    again = plan_full_release(fused_tiles(dy_m=0.1), GRID, parent)  # re-fused: moved by 10 cm
    assert again.kept == ()
    assert {c: fid for c, (fid, _) in by_category(again).items()} == {
        c: fid for c, (fid, _) in by_category(first).items()
    }
    # without the parent the moved features would get new ids
    fresh_ids = {fid for fid, _ in plan_full_release(fused_tiles(dy_m=0.1), GRID, []).fresh}
    assert fresh_ids.isdisjoint(r.feature_id for r in parent if r.category != Category.PED_CROSSING.value)


def test_an_incremental_release_keeps_far_rows_and_restitches_near_ones() -> None:
    parent = plan_full_release(fused_tiles(), GRID, []).rows(ALL)
    box = incremental_read_box(GRID, [B])
    margin_m = StitchConfig().snap_distance_m + 1.0
    assert box == (
        B.ix * 51.2 - margin_m,
        B.iy * 51.2 - margin_m,
        (B.ix + 1) * 51.2 + margin_m,
        (B.iy + 1) * 51.2 + margin_m,
    )
    near = [r for r in parent if r.min_x_m <= box[2] and r.max_x_m >= box[0]]  # type: ignore[operator]
    assert {r.category for r in near} == {"divider", "ped_crossing"}  # D's boundary is copied by the caller
    new_b = {B: fused_tiles(dy_m=0.1)[B]}  # B re-fused: its part of the divider moved by 10 cm
    plan = plan_incremental_release(new_b, GRID, near)
    crossing = next(r for r in parent if r.category == "ped_crossing")
    assert plan.kept == (crossing,)  # the very same row: same id, geometry and tour count
    ((fid, divider),) = plan.fresh
    assert fid == next(r.feature_id for r in parent if r.category == "divider")
    assert divider.tiles == {A, B}
    assert plan.rows(ALL)[0] is crossing


def test_empty_inputs_give_an_empty_plan() -> None:
    for plan in (plan_full_release({}, GRID, []), plan_full_release({A: []}, GRID, [])):
        assert plan == PublishPlan((), ()) and plan.rows(ALL) == []
    assert plan_incremental_release({B: []}, GRID, []) == PublishPlan((), ())


def test_a_closed_loop_keeps_its_repeated_vertex() -> None:
    loop = el(Category.DIVIDER, (1.0, 1.0), (9.0, 1.0), (9.0, 9.0), (1.0, 1.0))
    row = feature_row("loop", StitchedFeature(loop, frozenset({A}), 1), {})
    assert row.n_tours == 3 and (row.tile_ix, row.tile_iy) == (A.ix, A.iy)
    np.testing.assert_array_equal(row.element().xy_m, loop.xy_m)


def test_features_below_their_categorys_publish_threshold_are_provisional() -> None:
    plan = plan_full_release(fused_tiles(), GRID, [])
    # the boundary (0.4) is below 0.5; the divider (0.8) is at its threshold and stays in the map
    rows = {r.category: r for r in plan.rows({Category.BOUNDARY: 0.5, Category.DIVIDER: 0.8})}
    assert rows["boundary"].provisional
    assert not rows["divider"].provisional and not rows["ped_crossing"].provisional


def test_features_below_the_confidence_floor_are_in_neither_layer() -> None:
    tiles = fused_tiles()
    tiles[D] = [el(Category.BOUNDARY, (160.0, 10.0), (200.0, 10.0), score=MIN_CONFIDENCE - 0.01, drawn=1, sensed=5)]
    plan = plan_full_release(tiles, GRID, [])
    assert {r.category for r in plan.rows({Category.BOUNDARY: 0.5})} == {"divider", "ped_crossing"}
    assert {r.category for r in plan.rows(ALL)} == {"divider", "ped_crossing", "boundary"}  # raw scores: no floor
    tiles[D] = [el(Category.BOUNDARY, (160.0, 10.0), (200.0, 10.0), score=MIN_CONFIDENCE, drawn=1, sensed=5)]
    (boundary,) = [
        r for r in plan_full_release(tiles, GRID, []).rows({Category.BOUNDARY: 0.5}) if r.category == "boundary"
    ]
    assert boundary.provisional  # at the floor: kept, in the provisional layer


def test_release_areas_group_tiles_in_sweep_order() -> None:
    from pipeline.release.publish import release_areas

    keys = [TileKey("EPSG:32632", ix, iy) for ix in range(-3, 5) for iy in range(0, 3)]
    areas = release_areas(keys, 4)
    assert sorted(k for a in areas for k in a) == sorted(keys)  # each tile once
    assert [(a[0].ix // 4, a[0].iy // 4) for a in areas] == [(-1, 0), (0, 0), (1, 0)]  # row by row
    assert all(len({(k.ix // 4, k.iy // 4) for k in a}) == 1 for a in areas)
    with pytest.raises(ValueError, match="area_tiles"):
        release_areas(keys, 0)


def test_area_waves_are_a_checkerboard_of_areas_an_area_apart() -> None:
    from pipeline.release.publish import area_waves, release_areas

    keys = [TileKey("EPSG:32632", ix, iy) for ix in range(-5, 11) for iy in range(-2, 9)]
    waves = area_waves(keys, 4)
    assert len(waves) == 4
    assert sorted(map(tuple, (a for w in waves for a in w))) == sorted(map(tuple, release_areas(keys, 4)))
    for wave in waves:
        cells = [(a[0].ix // 4, a[0].iy // 4) for a in wave]
        assert cells == sorted(cells, key=lambda c: (c[1], c[0]))  # sweep order within a wave
        for i, (ax, ay) in enumerate(cells):  # any two areas of a wave: one area or more between
            assert all(max(abs(ax - bx), abs(ay - by)) >= 2 for bx, by in cells[i + 1 :])
    # one area: one wave; a row of areas: two waves
    assert area_waves(keys[:1], 4) == [[keys[:1]]]
    assert len(area_waves([TileKey("EPSG:32632", ix, 0) for ix in range(12)], 4)) == 2
