"""Tests for pipeline.release.stitch: per-tile vectorized elements -> one seamless layer (CRS metres)."""

from __future__ import annotations

import random

import numpy as np
import pytest
import shapely
from shapely.ops import substring

from pipeline.core.elements import Category, FloatArray, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.raster.draw import rasterize_tile
from pipeline.release.stitch import StitchConfig, StitchedFeature, stitch_incremental, stitch_tiles
from pipeline.vectorize.config import VectorizeConfig
from pipeline.vectorize.tile import vectorize_raster

CRS = "EPSG:32632"
GRID = TileGrid(CRS)
S = GRID.tile_size_m
#: A realistic UTM origin (large coordinates), on a tile corner: tile (10000, 105490).
ORIGIN = np.array([10000 * S, 105490 * S])

#: Centre-line tolerance of stitched lines against the ground truth (Hausdorff, metres).
HAUSDORFF_TOL_M = 0.3
#: Free line ends: the vectorizer places them within this of the true end (round caps).
END_TOL_M = 0.5
#: Largest turning angle at a vertex near a tile border for a smooth (R >= 150 m) curve, degrees.
KINK_TOL_DEG = 10.0
#: Two same-category features may share at most this much length (no doubled pieces), metres.
DOUBLE_TOL_M = 1.0


def key(ix: int, iy: int) -> TileKey:
    return TileKey(CRS, 10000 + ix, 105490 + iy)


def el(cat: Category, *pts: tuple[float, float]) -> MapElement:
    """An element from points relative to the origin ``ORIGIN``."""
    return MapElement(cat, np.array(pts, dtype=np.float64) + ORIGIN)


def vectorized(
    gt: list[MapElement], clip_to_tile: bool = False, config: VectorizeConfig | None = None
) -> dict[TileKey, list[MapElement]]:
    """Every tile the GT touches: rasterized (3 px lines, halo) and vectorized, CRS metres."""
    keys = sorted(GRID.keys_near_elements(gt, GRID.halo_m))
    return {k: vectorize_raster(rasterize_tile(gt, GRID, k), GRID, k, config, clip_to_tile=clip_to_tile) for k in keys}


def line(f: StitchedFeature | MapElement) -> shapely.LineString:
    e = f.element if isinstance(f, StitchedFeature) else f
    return shapely.LineString(e.xy_m)


def turning_deg(xy: FloatArray) -> FloatArray:
    """(N-2,) turning angle at each interior vertex, degrees."""
    v = np.diff(xy, axis=0)
    cross = v[1:, 0] * v[:-1, 1] - v[1:, 1] * v[:-1, 0]
    return np.degrees(np.abs(np.arctan2(cross, (v[1:] * v[:-1]).sum(axis=1))))


def border_distance(xy: FloatArray) -> FloatArray:
    """Distance of each point to the nearest tile border line, metres."""
    dx = np.abs(xy[:, 0] - np.round(xy[:, 0] / S) * S)
    dy = np.abs(xy[:, 1] - np.round(xy[:, 1] / S) * S)
    return np.minimum(dx, dy)


def interior_hausdorff(out: shapely.LineString, gt: shapely.LineString, trim_m: float = 1.0) -> float:
    """Hausdorff distance except that the GT's last ``trim_m`` at both free ends need not be
    covered (the vectorizer's end accuracy is :data:`END_TOL_M`, checked separately)."""
    inner = gt if shapely.is_closed(gt) else substring(gt, trim_m, gt.length - trim_m)
    out_pts = shapely.points(shapely.get_coordinates(shapely.segmentize(out, 0.05)))
    gt_pts = shapely.points(shapely.get_coordinates(shapely.segmentize(inner, 0.05)))
    return float(max(shapely.distance(gt, out_pts).max(), shapely.distance(out, gt_pts).max()))


def assert_no_doubles(features: list[StitchedFeature]) -> None:
    geoms = [(f.element.category, line(f)) for f in features if not f.element.category.is_polygon]
    for i, (ca, a) in enumerate(geoms):
        for cb, b in geoms[i + 1 :]:
            if ca is cb:
                shared = shapely.intersection(shapely.segmentize(a, 0.1), b.buffer(0.3, cap_style="flat")).length
                assert shared <= DOUBLE_TOL_M


# --------------------------------------------------------------------------------------------
# Lines through the raster -> vectorize -> stitch chain
# --------------------------------------------------------------------------------------------


def road() -> list[MapElement]:
    """A curved divider (R = 150 m arc), a boundary parallel to it and a straight divider."""
    t = np.linspace(0.05, 1.5, 600)
    arc = np.column_stack([150 * np.cos(t), 150 * np.sin(t)]) + ORIGIN + [7.3, 3.1]
    bnd = np.column_stack([156 * np.cos(t), 156 * np.sin(t)]) + ORIGIN + [7.3, 3.1]
    return [
        MapElement(Category.DIVIDER, arc),
        MapElement(Category.BOUNDARY, bnd),
        el(Category.DIVIDER, (3.0, 30.0), (140.0, 45.0)),
    ]


@pytest.mark.parametrize("clip_to_tile", [False, True])
def test_long_curved_road_comes_out_as_one_continuous_feature_per_line(clip_to_tile: bool) -> None:
    gt = road()
    per_tile = vectorized(gt, clip_to_tile)
    out = stitch_tiles(per_tile, GRID)
    assert len(out) == len(gt)  # count: one feature per GT line
    assert_no_doubles(out)
    for g in gt:
        gl = line(g)
        f = min(out, key=lambda f: shapely.hausdorff_distance(line(f), gl))
        assert f.element.category is g.category
        assert len(f.tiles) >= 3 and f.n_pieces == len(f.tiles)
        fl = line(f)
        assert interior_hausdorff(fl, gl) < HAUSDORFF_TOL_M
        ends = f.element.xy_m[[0, -1]]
        assert (
            shapely.distance(shapely.points(ends), shapely.points(g.xy_m[[0, -1]]).reshape(2, 1)).min(axis=0).max()
            < END_TOL_M
        )
        # no gap: the stitched line covers the GT length within 2 %
        assert fl.length == pytest.approx(gl.length, rel=0.02)
        covered = shapely.intersection(gl, fl.buffer(HAUSDORFF_TOL_M)).length
        assert covered >= 0.98 * gl.length
        # no kink at borders: turning angle at every vertex within 3 m of a border
        xy = f.element.xy_m
        near = border_distance(xy[1:-1]) < 3.0
        assert turning_deg(xy)[near].max(initial=0.0) < KINK_TOL_DEG
        assert f.element.score == pytest.approx(1.0, abs=1e-6)


def test_two_parallel_lines_1m_apart_are_not_cross_joined() -> None:
    gt = [
        el(Category.DIVIDER, (20.0, 10.0), (80.0, 30.0)),
        el(Category.DIVIDER, (20.0, 11.0), (80.0, 31.0)),
    ]
    out = stitch_tiles(vectorized(gt), GRID)
    assert len(out) == 2
    for g in gt:
        f = min(out, key=lambda f: shapely.hausdorff_distance(line(f), line(g)))
        assert interior_hausdorff(line(f), line(g)) < HAUSDORFF_TOL_M
        assert len(f.tiles) == 2


@pytest.mark.parametrize("angle_deg", [3.0, 5.0, 30.0])
def test_shallow_border_crossing_is_one_line(angle_deg: float) -> None:
    """At 5 deg the two tiles' traces cross the border 0.64 m apart (a 0.05 m lateral
    difference / sin 5 deg): beyond the snap distance, joined by the lateral rule."""
    th = np.radians(angle_deg)
    p0 = np.array([S + 0.007 - 40 * np.sin(th), 5.0])
    gt = [MapElement(Category.DIVIDER, np.array([p0, p0 + 90 * np.array([np.sin(th), np.cos(th)])]) + ORIGIN)]
    out = stitch_tiles(vectorized(gt), GRID)
    assert len(out) == 1
    assert interior_hausdorff(line(out[0]), line(gt[0])) < HAUSDORFF_TOL_M
    assert line(out[0]).length == pytest.approx(line(gt[0]).length, rel=0.02)


def test_circle_around_a_tile_corner_stays_one_closed_loop() -> None:
    t = np.linspace(0.0, 2 * np.pi, 400)
    ring = np.column_stack([20 * np.cos(t), 20 * np.sin(t)]) + ORIGIN + [S, S]
    ring[-1] = ring[0]
    out = stitch_tiles(vectorized([MapElement(Category.BOUNDARY, ring)]), GRID)
    assert len(out) == 1
    xy = out[0].element.xy_m
    assert np.array_equal(xy[0], xy[-1]) and len(xy) >= 8
    assert out[0].tiles == {key(0, 0), key(1, 0), key(0, 1), key(1, 1)}
    assert shapely.hausdorff_distance(line(out[0]), shapely.LineString(ring), densify=0.05) < HAUSDORFF_TOL_M
    closed = np.concatenate([xy, xy[1:2]])  # turning at the closing vertex too
    assert turning_deg(closed).max() < 15.0  # R = 20 m: DP vertices ~2.8 m apart turn ~8 deg


def test_loop_inside_one_tile_is_kept_as_is() -> None:
    ring = el(Category.DIVIDER, (10.0, 10.0), (20.0, 10.0), (20.0, 20.0), (10.0, 20.0), (10.0, 10.0))
    out = stitch_tiles({key(0, 0): [ring]}, GRID)
    assert len(out) == 1 and out[0].element.xy_m is ring.xy_m and out[0].tiles == {key(0, 0)}


def test_line_ending_exactly_at_a_border() -> None:
    gt = [el(Category.DIVIDER, (10.0, 20.0), (S, 25.0))]
    out = stitch_tiles(vectorized(gt), GRID)
    assert len(out) == 1
    assert interior_hausdorff(line(out[0]), line(gt[0])) < HAUSDORFF_TOL_M
    # given directly to both tiles: the neighbour's share is a single point, ignored
    direct = stitch_tiles({key(0, 0): gt, key(1, 0): gt}, GRID)
    assert len(direct) == 1 and direct[0].tiles == {key(0, 0)}
    np.testing.assert_allclose(direct[0].element.xy_m, gt[0].xy_m, atol=1e-9)


def test_line_exactly_on_a_border_belongs_to_one_tile_only() -> None:
    """Degenerate: on the shared edge x = S both closed tile boxes contain it; half-open tiles
    give it to the tile on the +x side, and the pieces are joined across the y border."""
    gt = [el(Category.BOUNDARY, (S, 10.0), (S, 90.0))]
    per_tile = {k: gt for k in (key(0, 0), key(1, 0), key(0, 1), key(1, 1))}
    out = stitch_tiles(per_tile, GRID)
    assert len(out) == 1
    assert out[0].tiles == {key(1, 0), key(1, 1)}
    assert line(out[0]).length == pytest.approx(80.0, abs=1e-6)
    assert shapely.hausdorff_distance(line(out[0]), line(gt[0])) < 1e-6


def test_line_along_a_border_through_rasters_has_no_double() -> None:
    gt = [el(Category.DIVIDER, (S + 0.02, 8.0), (S + 0.03, 44.0))]
    out = stitch_tiles(vectorized(gt), GRID)
    assert len(out) == 1
    assert interior_hausdorff(line(out[0]), line(gt[0])) < HAUSDORFF_TOL_M


def test_two_traces_either_side_of_a_border_are_deduplicated() -> None:
    a = el(Category.DIVIDER, (S - 0.05, 5.0), (S - 0.05, 40.0))
    b = el(Category.DIVIDER, (S + 0.05, 5.2), (S + 0.05, 40.1))
    out = stitch_tiles({key(0, 0): [a], key(1, 0): [b]}, GRID)
    assert len(out) == 1
    # a piece of a line continuing across a corner is not a duplicate of its neighbours
    corner = el(Category.DIVIDER, (40.0, 40.0), (60.0, 62.0))
    per_tile = {k: [corner] for k in (key(0, 0), key(1, 0), key(1, 1), key(0, 1))}
    out = stitch_tiles(per_tile, GRID)
    assert len(out) == 1 and line(out[0]).length == pytest.approx(line(corner).length, abs=1e-6)


def test_self_crossing_line_stays_one_line() -> None:
    """Intersecting with the tile box nodes a line where it crosses itself; the pieces of one
    element meeting exactly are re-joined straight through."""
    bowtie = el(Category.DIVIDER, (10.0, 10.0), (40.0, 40.0), (40.0, 10.0), (10.0, 40.0))
    out = stitch_tiles({key(0, 0): [bowtie]}, GRID)
    assert len(out) == 1
    assert line(out[0]).length == pytest.approx(line(bowtie).length, abs=1e-6)
    assert shapely.hausdorff_distance(line(out[0]), line(bowtie)) < 1e-6


def test_ends_meeting_at_a_right_angle_are_not_joined() -> None:
    a = el(Category.BOUNDARY, (30.0, 20.0), (S, 20.0))
    b = el(Category.BOUNDARY, (S, 20.0), (S + 0.1, 45.0))
    out = stitch_tiles({key(0, 0): [a], key(1, 0): [b]}, GRID)
    assert len(out) == 2


def test_different_categories_are_never_joined() -> None:
    a = el(Category.BOUNDARY, (30.0, 20.0), (S, 20.0))
    b = el(Category.DIVIDER, (S, 20.0), (80.0, 20.0))
    out = stitch_tiles({key(0, 0): [a], key(1, 0): [b]}, GRID)
    assert len(out) == 2 and {f.element.category for f in out} == {Category.DIVIDER, Category.BOUNDARY}


def test_joint_jitter_is_smoothed_without_a_jump() -> None:
    """Two independent traces meet at the border 0.2 m apart: joined at the midpoint and
    re-simplified, no step and no kink."""
    a = el(Category.DIVIDER, (10.0, 20.0), (30.0, 20.0), (S, 20.0))
    b = el(Category.DIVIDER, (S, 20.2), (70.0, 20.2), (90.0, 20.2))
    out = stitch_tiles({key(0, 0): [a], key(1, 0): [b]}, GRID)
    assert len(out) == 1
    xy = out[0].element.xy_m
    assert turning_deg(xy).max(initial=0.0) < 1.0
    assert shapely.hausdorff_distance(line(out[0]), shapely.union_all([line(a), line(b)])) < 0.15


def test_tiny_unjoined_pieces_are_dropped() -> None:
    stub = el(Category.DIVIDER, (10.0, 10.0), (10.5, 10.0))
    assert stitch_tiles({key(0, 0): [stub]}, GRID) == []


def test_empty_and_degenerate_input() -> None:
    assert stitch_tiles({}, GRID) == []
    assert stitch_tiles({key(0, 0): [], key(1, 0): []}, GRID) == []
    degenerate = [
        el(Category.DIVIDER, (1.0, 1.0)),
        el(Category.DIVIDER, (5.0, 5.0), (5.0, 5.0)),
        el(Category.PED_CROSSING, (1.0, 1.0), (2.0, 2.0)),
        el(Category.PED_CROSSING, (1.0, 1.0), (5.0, 1.0), (9.0, 1.0)),  # zero area
        el(Category.DIVIDER, (200.0, 200.0), (210.0, 200.0)),  # outside its tile
    ]
    assert stitch_tiles({key(0, 0): degenerate}, GRID) == []


def test_result_is_independent_of_mapping_and_list_order() -> None:
    per_tile = vectorized(road())
    ref = stitch_tiles(per_tile, GRID)
    rng = random.Random(3)
    items = list(per_tile.items())
    rng.shuffle(items)
    shuffled = {k: rng.sample(v, len(v)) for k, v in items}
    again = stitch_tiles(shuffled, GRID)
    assert len(again) == len(ref)
    for f, g in zip(ref, again, strict=True):
        assert f.tiles == g.tiles and f.element.category is g.element.category
        np.testing.assert_array_equal(f.element.xy_m, g.element.xy_m)


# --------------------------------------------------------------------------------------------
# Crossings
# --------------------------------------------------------------------------------------------


def test_crossing_straddling_a_tile_corner_is_one_polygon() -> None:
    c = np.array([S, S])
    half = np.array([[-3.0, -2.0], [3.0, -2.0], [3.0, 2.0], [-3.0, 2.0]])
    th = np.radians(20.0)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    gt = MapElement(Category.PED_CROSSING, half @ rot.T + c + ORIGIN + [0.4, -0.3])
    out = stitch_tiles(vectorized([gt]), GRID)
    assert len(out) == 1
    f = out[0]
    assert f.element.category is Category.PED_CROSSING and f.tiles == {key(0, 0), key(1, 0), key(0, 1), key(1, 1)}
    a, b = shapely.Polygon(f.element.xy_m), shapely.Polygon(gt.xy_m)
    assert a.is_valid and shapely.intersection(a, b).area / shapely.union(a, b).area > 0.9
    assert len(f.element.xy_m) == 4  # snapped back to a rectangle
    assert shapely.is_ccw(shapely.LinearRing(f.element.xy_m))


def test_crossing_legs_across_a_tile_border_stay_legs() -> None:
    """Two 3 x 18 m legs of one corner (Argoverse 2 draws each leg on its own), the north leg
    crossing the border between tiles (0, 0) and (0, 1): the tiles' pieces are unioned, and the
    union is split into the legs again (the default); with the split off, one L."""
    x0, y0 = 20.0, S - 10.0
    legs = [
        el(Category.PED_CROSSING, (x0, y0), (x0 + 18, y0), (x0 + 18, y0 + 3), (x0, y0 + 3)),
        el(Category.PED_CROSSING, (x0, y0), (x0 + 3, y0), (x0 + 3, y0 + 18), (x0, y0 + 18)),
    ]
    off = stitch_tiles(
        vectorized(legs, config=VectorizeConfig(crossing_leg_probe_m=0.0)), GRID, StitchConfig(crossing_leg_probe_m=0.0)
    )
    assert len(off) == 1  # one L-shaped polygon
    out = stitch_tiles(vectorized(legs), GRID)
    assert len(out) == 2
    stitched = [shapely.Polygon(f.element.xy_m) for f in out]
    for gt in legs:
        b = shapely.Polygon(gt.xy_m)
        assert max(shapely.intersection(a, b).area / shapely.union(a, b).area for a in stitched) > 0.85


def test_separate_crossings_in_one_tile_stay_separate() -> None:
    a = el(Category.PED_CROSSING, (10.0, 10.0), (16.0, 10.0), (16.0, 14.0), (10.0, 14.0))
    b = el(Category.PED_CROSSING, (10.0, 14.1), (16.0, 14.1), (16.0, 18.0), (10.0, 18.0))
    out = stitch_tiles({key(0, 0): [a, b]}, GRID)
    assert len(out) == 2


# --------------------------------------------------------------------------------------------
# Incremental re-stitching
# --------------------------------------------------------------------------------------------


def far_line() -> MapElement:
    """A divider three tiles away from the road, inside tiles (5, 0) and (6, 0)."""
    return el(Category.DIVIDER, (5 * S + 10.0, 20.0), (6 * S + 30.0, 25.0))


def test_incremental_keeps_untouched_features_and_rebuilds_the_rest() -> None:
    gt = [*road(), far_line()]
    per_tile = vectorized(gt)
    full = stitch_tiles(per_tile, GRID)
    updated = key(2, 1)
    assert updated in per_tile
    out = stitch_incremental(full, {updated: per_tile[updated]}, GRID)
    assert len(out) == len(full)
    far = [f for f in full if key(5, 0) in f.tiles]
    assert len(far) == 1 and any(f is far[0] for f in out)  # the very same object
    for f, g in zip(full, out, strict=True):
        assert f.tiles == g.tiles
        # only the joints at the re-fused tile's border are smoothed again (joint tolerance 0.1 m)
        assert shapely.hausdorff_distance(line(f), line(g), densify=0.05) < 0.15


def test_incremental_refusing_a_gap_tile_joins_the_two_halves() -> None:
    gt = [el(Category.DIVIDER, (10.0, 20.0), (3 * S - 10.0, 30.0))]
    per_tile = vectorized(gt)
    middle = key(1, 0)
    before = stitch_tiles({k: v for k, v in per_tile.items() if k != middle}, GRID)
    assert len(before) == 2
    after = stitch_incremental(before, {middle: per_tile[middle]}, GRID)
    assert len(after) == 1
    assert after[0].tiles == {key(0, 0), key(1, 0), key(2, 0)}
    assert interior_hausdorff(line(after[0]), line(gt[0])) < HAUSDORFF_TOL_M


def test_incremental_refusing_to_nothing_splits_the_line() -> None:
    gt = [el(Category.DIVIDER, (10.0, 20.0), (3 * S - 10.0, 30.0)), far_line()]
    full = stitch_tiles(vectorized(gt), GRID)
    out = stitch_incremental(full, {key(1, 0): []}, GRID)
    assert len(out) == 3
    assert all(key(1, 0) not in f.tiles for f in out)
    assert stitch_incremental(full, {}, GRID) == full


def test_incremental_rebuilds_a_crossing_across_the_refused_border() -> None:
    gt = [el(Category.PED_CROSSING, (S - 3.0, 10.0), (S + 3.0, 10.0), (S + 3.0, 14.0), (S - 3.0, 14.0))]
    per_tile = vectorized(gt)
    full = stitch_tiles(per_tile, GRID)
    assert len(full) == 1 and full[0].tiles == {key(0, 0), key(1, 0)}
    out = stitch_incremental(full, {key(1, 0): per_tile[key(1, 0)]}, GRID)
    assert len(out) == 1 and out[0].tiles == full[0].tiles
    a, b = shapely.Polygon(full[0].element.xy_m), shapely.Polygon(out[0].element.xy_m)
    assert shapely.intersection(a, b).area / shapely.union(a, b).area > 0.98


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        {"snap_distance_m": -1.0},
        {"max_join_angle_deg": 200.0},
        {"dedupe_cover_fraction": 0.0},
        {"crossing_rect_fill": 0.0},
        {"joint_window_m": float("nan")},
    ],
)
def test_invalid_config_is_rejected(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        StitchConfig(**kwargs)
