"""Tests for pipeline.core.geometry: polylines, rings and affine transforms (exact cases to 1e-12 m)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import shapely.affinity

from pipeline.core.geometry import (
    Affine2D,
    angle_between_deg,
    ccw_exterior,
    cross_2d,
    cumulative_length,
    cut_polyline,
    densify,
    densify_with_tangents,
    drop_repeated,
    end_direction,
    grouped_arc_length,
    grouped_cumulative_length,
    grouped_densify,
    grouped_resample,
    hole_free_pieces,
    is_ccw,
    is_closed_loop,
    oriented_ring,
    points_at,
    polyline_length,
    project_onto_polyline,
    rectangle_of_area,
    resample_by_step,
    resample_polyline,
    unit,
    wrap_360,
)
from pipeline.core.tiles import TileGrid
from pipeline.raster.draw import rasterize_footprint

TOL = 1e-12
L_SHAPE = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])  # 3 m east, then 4 m north
SQUARE_CCW = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
EMPTY = np.zeros((0, 2))
POINT = np.array([[2.0, 5.0]])

# --- arc length -----------------------------------------------------------------------------


def test_cumulative_and_total_length() -> None:
    np.testing.assert_allclose(cumulative_length(L_SHAPE), [0.0, 3.0, 7.0], atol=TOL)
    assert polyline_length(L_SHAPE) == pytest.approx(7.0, abs=TOL)
    assert cumulative_length(EMPTY).shape == (0,) and polyline_length(EMPTY) == 0.0
    np.testing.assert_array_equal(cumulative_length(POINT), [0.0])
    assert polyline_length(POINT) == 0.0
    repeated = np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 2.0]])  # a zero-length segment
    np.testing.assert_allclose(cumulative_length(repeated), [0.0, 0.0, 1.0], atol=TOL)
    closed = np.concatenate([SQUARE_CCW, SQUARE_CCW[:1]])
    assert polyline_length(closed) == pytest.approx(16.0, abs=TOL)


def test_grouped_lengths_skip_the_jumps_between_groups() -> None:
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [100.0, 0.0], [100.0, 2.0], [100.0, 5.0]])
    group = np.array([0, 0, 1, 1, 1])
    np.testing.assert_allclose(grouped_cumulative_length(xy, group), [0, 1, 1, 3, 6], atol=TOL)
    np.testing.assert_allclose(grouped_arc_length(xy, group), [0, 1, 0, 2, 5], atol=TOL)
    assert grouped_cumulative_length(POINT, np.zeros(1, dtype=np.int64)).tolist() == [0.0]


def test_points_at_interpolates_and_clamps() -> None:
    got = points_at(L_SHAPE, np.array([-1.0, 0.0, 1.5, 3.0, 5.0, 7.0, 9.0]))
    np.testing.assert_allclose(got, [[0, 0], [0, 0], [1.5, 0], [3, 0], [3, 2], [3, 4], [3, 4]], atol=TOL)
    cum = cumulative_length(L_SHAPE)
    np.testing.assert_array_equal(points_at(L_SHAPE, np.array([5.0]), cum), points_at(L_SHAPE, np.array([5.0])))


def test_cut_polyline() -> None:
    np.testing.assert_allclose(cut_polyline(L_SHAPE, 1.0, 5.0), [[1, 0], [3, 0], [3, 2]], atol=TOL)
    np.testing.assert_allclose(cut_polyline(L_SHAPE, -5.0, math.inf), L_SHAPE, atol=TOL)  # clamped
    empty_cut = cut_polyline(L_SHAPE, 5.0, 2.0)  # end before start: both ends at the start
    np.testing.assert_allclose(empty_cut, [[3, 2], [3, 2]], atol=TOL)
    # a vertex within min_gap_m of a cut is dropped
    np.testing.assert_allclose(cut_polyline(L_SHAPE, 2.9, 7.0, min_gap_m=0.2), [[2.9, 0], [3, 4]], atol=TOL)
    np.testing.assert_allclose(cut_polyline(POINT, 0.0, 1.0), [[2, 5], [2, 5]], atol=TOL)


# --- vertices -------------------------------------------------------------------------------


def test_drop_repeated() -> None:
    xy = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 1e-10], [2.0, 0.0]])
    np.testing.assert_array_equal(drop_repeated(xy), xy[[0, 2, 3, 4]])  # exact repeats only
    np.testing.assert_array_equal(drop_repeated(xy, 1e-9), xy[[0, 2, 4]])
    assert drop_repeated(POINT) is POINT and drop_repeated(EMPTY) is EMPTY


def test_densify() -> None:
    pts = densify(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]]), 1.0)
    np.testing.assert_allclose(pts, [[0, 0], [1, 0], [1, 1], [1, 2], [1, 3]], atol=TOL)
    assert densify(POINT, 1.0) is POINT and densify(EMPTY, 1.0) is EMPTY
    seg = np.diff(densify(np.array([[0.0, 0.0], [10.0, 10.0]]), 0.5), axis=0)
    assert np.hypot(seg[:, 0], seg[:, 1]).max() <= 0.5 + TOL
    zero = densify(np.array([[1.0, 1.0], [1.0, 1.0]]), 0.5)  # a zero-length segment stays one
    np.testing.assert_array_equal(zero, [[1.0, 1.0], [1.0, 1.0]])


def test_grouped_densify_equals_densify_per_group() -> None:
    a, b = np.array([[0.0, 0.0], [2.0, 0.0]]), np.array([[50.0, 0.0], [50.0, 1.5], [51.0, 1.5]])
    xy, group = grouped_densify(np.concatenate([a, b]), np.array([0, 0, 1, 1, 1]), 0.5)
    np.testing.assert_array_equal(xy[group == 0], densify(a, 0.5))
    np.testing.assert_array_equal(xy[group == 1], densify(b, 0.5))
    single, g1 = grouped_densify(POINT, np.zeros(1, dtype=np.int64), 0.5)
    assert single is POINT and g1.tolist() == [0]


def test_densify_with_tangents() -> None:
    lines = [
        np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 0.0], [3.0, 1.2]]),  # with a repeated vertex
        np.array([[1.0, 1.0]]),  # a single vertex: no points
        np.array([[5.0, 5.0], [5.0, 5.0]]),  # zero length: no points
        np.array([[9.0, 9.0], [9.0, 10.0]]),
    ]
    xy, tangent, owner = densify_with_tangents(lines, 0.5)
    np.testing.assert_array_equal(xy[owner == 0], densify(drop_repeated(lines[0]), 0.5))
    np.testing.assert_array_equal(xy[owner == 3], densify(lines[3], 0.5))
    assert set(owner.tolist()) == {0, 3}
    np.testing.assert_allclose(np.hypot(*tangent.T), 1.0, atol=TOL)
    on_first_leg = (owner == 0) & (xy[:, 1] == 0.0) & (xy[:, 0] < 3.0)
    np.testing.assert_allclose(tangent[on_first_leg], [[1.0, 0.0]] * int(on_first_leg.sum()), atol=TOL)
    np.testing.assert_allclose(tangent[owner == 0][-1], [0.0, 1.0], atol=TOL)  # last vertex: last segment
    for empty in (densify_with_tangents([], 0.5), densify_with_tangents([POINT], 0.5)):
        assert empty[0].shape == (0, 2) and empty[1].shape == (0, 2) and empty[2].shape == (0,)


def test_resample_open_polyline_keeps_ends_and_even_spacing() -> None:
    pts = resample_polyline(L_SHAPE, 100)
    assert pts.shape == (100, 2)
    np.testing.assert_allclose(pts[[0, -1]], L_SHAPE[[0, -1]], atol=TOL)
    # Arc-length spacing 7/99 everywhere (the corner step is a chord, shorter).
    step = np.hypot(*np.diff(pts, axis=0).T)
    assert np.sum(np.abs(step - 7 / 99) > 1e-9) <= 1


def test_resample_closed_ring_covers_the_closing_edge_without_duplicates() -> None:
    pts = resample_polyline(SQUARE_CCW, 100, closed=True)
    np.testing.assert_allclose(pts[0], [0.0, 0.0], atol=TOL)
    assert len(np.unique(np.round(pts, 9), axis=0)) == 100
    on_closing_edge = (np.abs(pts[:, 0]) < TOL) & (pts[:, 1] > 0.1)
    assert on_closing_edge.sum() == 25  # s = 12, 12.16, ..., 15.84 m of the 16 m perimeter


def test_resample_degenerate_and_invalid() -> None:
    pts = resample_polyline(np.array([[1.0, 2.0], [1.0, 2.0]]), 10)
    np.testing.assert_array_equal(pts, np.tile([1.0, 2.0], (10, 1)))
    assert resample_polyline(POINT, 5).shape == (5, 2)
    with pytest.raises(ValueError):
        resample_polyline(EMPTY, 10)
    with pytest.raises(ValueError):
        resample_polyline(np.zeros((3, 2)), 1)


def test_resample_by_step() -> None:
    pts = resample_by_step(L_SHAPE, 2.0)  # 7 m in 4 steps of 1.75 m
    np.testing.assert_allclose(cumulative_length(L_SHAPE)[-1] / 4, 1.75, atol=TOL)
    np.testing.assert_allclose(pts, [[0, 0], [1.75, 0], [3, 0.5], [3, 2.25], [3, 4]], atol=TOL)
    np.testing.assert_allclose(resample_by_step(L_SHAPE, 100.0), L_SHAPE[[0, -1]], atol=TOL)
    np.testing.assert_array_equal(resample_by_step(POINT, 1.0), [[2.0, 5.0], [2.0, 5.0]])


def test_grouped_resample_polylines_and_rings() -> None:
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    one = np.zeros(3, dtype=np.int64)
    out, counts = grouped_resample(line, one, 1, False, np.zeros((1, 2)), np.array([5]))
    np.testing.assert_allclose(out, [[0, 0], [5, 0], [10, 0], [10, 5], [10, 10]], atol=TOL)
    assert counts.tolist() == [5]
    # truncation: 10 % off the start, 20 % off the end, vertices kept
    out, counts = grouped_resample(line, one, 1, False, np.array([[0.1, 0.2]]), None)
    np.testing.assert_allclose(out, [[2, 0], [10, 0], [10, 6]], atol=TOL)
    ring = np.concatenate([SQUARE_CCW, SQUARE_CCW[:1]])
    five = np.zeros(5, dtype=np.int64)
    out, counts = grouped_resample(ring, five, 1, True, np.zeros((1, 2)), np.array([8]))
    np.testing.assert_allclose(out[:3], [[0, 0], [2, 0], [4, 0]], atol=TOL)
    assert counts.tolist() == [8] and shapely.Polygon(out).area == pytest.approx(16.0, abs=1e-9)
    out, counts = grouped_resample(ring, five, 1, True, np.zeros((1, 2)), None)  # drop the repeat
    np.testing.assert_array_equal(out, SQUARE_CCW)
    # two parts at once equal each part alone
    both = np.concatenate([line, line + 100.0])
    group = np.repeat([0, 1], 3)
    out, counts = grouped_resample(both, group, 2, False, np.zeros((2, 2)), np.array([3, 4]))
    assert counts.tolist() == [3, 4]
    np.testing.assert_allclose(out[3:], resample_polyline(line + 100.0, 4), atol=1e-9)


def test_project_onto_polyline() -> None:
    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    pts = np.array([[4.0, 3.0], [12.0, 6.0], [-5.0, 1.0]])
    proj, s = project_onto_polyline(path, pts)
    np.testing.assert_allclose(proj, [[4.0, 0.0], [10.0, 6.0], [0.0, 0.0]], atol=TOL)
    np.testing.assert_allclose(s, [4.0, 16.0, 0.0], atol=TOL)
    proj, s = project_onto_polyline(POINT, pts)
    np.testing.assert_array_equal(proj, np.tile(POINT, (3, 1)))
    assert s.tolist() == [0.0, 0.0, 0.0]
    proj, s = project_onto_polyline(path, EMPTY)
    assert proj.shape == (0, 2) and s.shape == (0,)


# --- directions -----------------------------------------------------------------------------


def test_unit_cross_and_angle() -> None:
    np.testing.assert_allclose(unit(np.array([[3.0, 4.0], [0.0, 0.0]])), [[0.6, 0.8], [0.0, 0.0]], atol=TOL)
    assert cross_2d(np.array([1.0, 0.0]), np.array([0.0, 2.0])) == 2.0
    np.testing.assert_array_equal(cross_2d(np.eye(2), np.eye(2)[::-1]), [1.0, -1.0])
    assert angle_between_deg(np.array([1.0, 0.0]), np.array([0.0, 1.0])) == pytest.approx(90.0, abs=1e-12)
    assert angle_between_deg(np.array([1.0, 0.0]), np.array([-1.0, 0.0])) == pytest.approx(180.0, abs=1e-12)
    assert angle_between_deg(np.zeros(2), np.array([1.0, 0.0])) == 0.0


def test_end_direction() -> None:
    np.testing.assert_allclose(end_direction(L_SHAPE, 2.0), [1.0, 0.0], atol=TOL)
    np.testing.assert_allclose(end_direction(L_SHAPE, 2.0, at_end=True), [0.0, -1.0], atol=TOL)
    # the first vertex at least reach_m away: (3, 0) from the start, 3 m off
    np.testing.assert_allclose(end_direction(L_SHAPE, 3.0), [1.0, 0.0], atol=TOL)
    # reach longer than the line: the farthest vertex (3, 4), 5 m off
    np.testing.assert_allclose(end_direction(L_SHAPE, 50.0), [0.6, 0.8], atol=TOL)
    hook = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 1.0]])  # curls back within reach
    np.testing.assert_allclose(end_direction(hook, 10.0), unit(np.array([2.0, 1.0])), atol=TOL)
    np.testing.assert_allclose(end_direction(hook, 10.0, short_line="end"), unit(np.array([1.0, 1.0])), atol=TOL)
    np.testing.assert_array_equal(end_direction(POINT, 1.0), [0.0, 0.0])
    np.testing.assert_array_equal(end_direction(np.array([[1.0, 1.0], [1.0, 1.0]]), 1.0), [0.0, 0.0])


# --- rings ----------------------------------------------------------------------------------


def test_is_closed_loop() -> None:
    assert is_closed_loop(np.concatenate([SQUARE_CCW, SQUARE_CCW[:1]]))
    assert not is_closed_loop(SQUARE_CCW)
    assert not is_closed_loop(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]))  # too short to enclose
    assert not is_closed_loop(EMPTY)


def test_orientation() -> None:
    assert is_ccw(SQUARE_CCW) and not is_ccw(SQUARE_CCW[::-1])
    assert is_ccw(np.concatenate([SQUARE_CCW, SQUARE_CCW[:1]]))  # closed input too
    assert not is_ccw(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))  # flat
    assert oriented_ring(SQUARE_CCW) is SQUARE_CCW
    np.testing.assert_array_equal(oriented_ring(SQUARE_CCW[::-1]), SQUARE_CCW)  # reversed, not rotated
    np.testing.assert_array_equal(oriented_ring(SQUARE_CCW, ccw=False), SQUARE_CCW[::-1])
    cw_polygon = shapely.Polygon(SQUARE_CCW[::-1])
    out = ccw_exterior(cw_polygon)
    assert out.shape == (4, 2) and is_ccw(out)
    assert shapely.Polygon(out).equals(cw_polygon)
    np.testing.assert_array_equal(ccw_exterior(shapely.Polygon(SQUARE_CCW)), SQUARE_CCW)


def test_hole_free_pieces_keep_holes_unsensed() -> None:
    ring = shapely.Point(0.0, 0.0).buffer(50.0).difference(shapely.Point(0.0, 0.0).buffer(20.0))
    ring = ring.difference(shapely.box(30.0, -5.0, 35.0, 5.0))  # a second hole
    assert len(ring.interiors) == 2
    pieces = hole_free_pieces(ring)
    assert all(not p.interiors for p in pieces)
    assert abs(sum(p.area for p in pieces) - ring.area) < 1e-6 * ring.area
    assert shapely.union_all(pieces).symmetric_difference(ring).area < 1e-6 * ring.area
    assert hole_free_pieces(shapely.box(0, 0, 1, 1))[0].equals(shapely.box(0, 0, 1, 1))
    # rasterised as "inside any outline", the hole stays empty
    grid = TileGrid("EPSG:32632", tile_size_m=128.0, resolution_m=1.0, halo_px=0)
    outlines = [shapely.get_coordinates(p.exterior)[:-1] + 64.0 for p in pieces]
    raster = rasterize_footprint(outlines, grid, grid.key_at(1.0, 1.0))
    assert raster[64, 64] == 0 and raster[64, 64 + 35] == 1  # centre of the hole vs inside the ring


# --- affine transforms ----------------------------------------------------------------------


def _rotation(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s], [s, c]])


def _batch() -> Affine2D:
    rng = np.random.default_rng(3)
    linear = np.stack([_rotation(d) * k for d, k in zip(rng.uniform(0, 360, 4), rng.uniform(0.5, 2, 4), strict=True)])
    return Affine2D(linear, rng.normal(size=(4, 2)) * 1e3)


def test_affine_single_apply() -> None:
    world_from_ego = Affine2D(_rotation(90.0), np.array([10.0, 20.0]))
    np.testing.assert_allclose(world_from_ego.apply(np.array([[1.0, 0.0], [0.0, 2.0]])), [[10, 21], [8, 20]], atol=TOL)
    np.testing.assert_allclose(world_from_ego.apply(np.array([1.0, 0.0])), [10.0, 21.0], atol=TOL)  # one point
    assert world_from_ego.apply(EMPTY).shape == (0, 2)
    assert world_from_ego.batch_shape == ()
    with pytest.raises(TypeError):
        len(world_from_ego)
    with pytest.raises(ValueError):
        Affine2D(np.eye(2), np.zeros(3))


def test_affine_batched_apply_equals_each_transform() -> None:
    batch = _batch()
    pts = np.array([[0.0, 0.0], [1.0, -2.0], [30.0, 15.0]])
    out = batch.apply(pts)  # one point set for all
    assert out.shape == (4, 3, 2) and len(batch) == 4
    for i in range(4):
        np.testing.assert_allclose(out[i], batch[i].apply(pts), rtol=0, atol=1e-9)
    per_transform = np.stack([pts + i for i in range(4)])  # each its own point set
    out = batch.apply(per_transform)
    for i in range(4):
        np.testing.assert_allclose(out[i], batch[i].apply(pts + i), rtol=0, atol=1e-9)
    sub = batch[np.array([2, 0])]
    np.testing.assert_array_equal(sub.translation, batch.translation[[2, 0]])


def test_affine_inverse_round_trip() -> None:
    batch = _batch()
    pts = np.array([[5.0, 5.0], [-100.0, 3.0]])
    back = batch.inverse().apply(batch.apply(pts))
    np.testing.assert_allclose(back, np.broadcast_to(pts, back.shape), rtol=0, atol=1e-9)
    single = batch[1]
    np.testing.assert_allclose(single.inverse().apply(single.apply(pts)), pts, rtol=0, atol=1e-9)
    identity = single @ single.inverse()
    np.testing.assert_allclose(identity.linear, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(identity.translation, 0.0, atol=1e-9)


def test_affine_composition_equals_sequential_apply() -> None:
    a, b = _batch(), _batch().inverse()[::-1]
    pts = np.array([[1.0, 2.0], [3.0, -4.0]])
    np.testing.assert_allclose((a @ b).apply(pts), a.apply(b.apply(pts)), rtol=0, atol=1e-8)
    a1, b1 = a[0], b[0]
    np.testing.assert_allclose((a1 @ b1).apply(pts), a1.apply(b1.apply(pts)), rtol=0, atol=1e-8)


def test_wrap_360_maps_into_the_half_open_range() -> None:
    deg = np.array([-1e-15, -90.0, 0.0, 359.5, 360.0, 725.0])
    np.testing.assert_allclose(wrap_360(deg), [0.0, 270.0, 0.0, 359.5, 0.0, 5.0], atol=1e-12)
    assert (wrap_360(deg) < 360.0).all()  # np.mod(-1e-15, 360) alone gives 360.0


def test_rectangle_of_area_keeps_centre_orientation_and_aspect() -> None:
    rect = shapely.affinity.rotate(shapely.box(0.0, 0.0, 4.0, 2.0), 30.0, origin=(0.0, 0.0))
    out = rectangle_of_area(rect, 2.0)  # a quarter of the area: half the side lengths
    assert out.area == pytest.approx(2.0, rel=1e-12)
    assert out.centroid.distance(rect.centroid) < 1e-12
    halved = shapely.affinity.scale(rect, 0.5, 0.5, origin=rect.centroid)
    assert out.normalize().equals_exact(halved.normalize(), 1e-12)
