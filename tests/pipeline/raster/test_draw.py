"""Rasterisation (pipeline/raster/draw.py). Pixel counts are exact unless a tolerance is stated."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.core.elements import CATEGORIES, CLASS_INDEX, Category, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.raster.draw import class_map, crop_halo, draw_polylines, rasterize_footprint, rasterize_tile

CRS = "EPSG:32632"
GRID = TileGrid(CRS, tile_size_m=51.2, resolution_m=0.2, halo_px=16)
KEY = TileKey(CRS, 10, 20)
X0, Y0 = 10 * 51.2, 20 * 51.2


def _el(cat: Category, xy: list[list[float]]) -> MapElement:
    return MapElement(cat, np.asarray(xy, dtype=np.float64) + np.array([X0, Y0]))


def test_horizontal_line_lands_on_the_right_row_and_width() -> None:
    r = rasterize_tile(
        [_el(Category.DIVIDER, [[0.0, 10.1], [51.2, 10.1]])], GRID, KEY, line_width_px=1, with_halo=False
    )
    ch = CATEGORIES.index(Category.DIVIDER)
    rows = np.flatnonzero(r[ch].any(axis=1))
    # y = 10.1 m -> (51.2 - 10.1) / 0.2 = 205.5 -> the centre of row 205
    assert rows.tolist() == [205]
    assert r[ch].sum() == 256
    assert r.sum() == 256  # nothing in the other channels


def test_line_widths_are_exact_for_odd_widths() -> None:
    line = _el(Category.DIVIDER, [[-3.0, 10.1], [54.2, 10.1]])
    ch = CATEGORIES.index(Category.DIVIDER)
    for width in (1, 3, 5):
        r = rasterize_tile([line], GRID, KEY, line_width_px=width)
        assert len(np.flatnonzero(r[ch].any(axis=1))) == width


def test_line_width_and_halo() -> None:
    r = rasterize_tile([_el(Category.BOUNDARY, [[-3.0, 10.1], [54.2, 10.1]])], GRID, KEY, line_width_px=3)
    ch = CATEGORIES.index(Category.BOUNDARY)
    assert r.shape == (3, 288, 288)
    assert np.flatnonzero(r[ch].any(axis=1)).tolist() == [220, 221, 222]
    assert r[ch].any(axis=0).all()  # the line spans the whole halo raster
    assert crop_halo(r, GRID).shape == (3, 256, 256)


def test_crossings_filled_or_by_outline() -> None:
    e = _el(Category.PED_CROSSING, [[10.0, 10.0], [20.0, 10.0], [20.0, 14.0], [10.0, 14.0]])
    ch = CATEGORIES.index(Category.PED_CROSSING)
    filled = rasterize_tile([e], GRID, KEY, line_width_px=1, with_halo=False)[ch]
    outline = rasterize_tile([e], GRID, KEY, line_width_px=1, filled_crossings=False, with_halo=False)[ch]
    assert abs(int(filled.sum()) - 51 * 21) <= 1  # 40 m^2 / 0.04 m^2 plus one border row and column
    assert outline.sum() < filled.sum() / 4
    assert outline[190:200, 60:90].sum() == 0  # interior (rows 187-205, cols 51-99) empty


def test_overlapping_crossings_and_footprints_do_not_cancel() -> None:
    a = [[10.0, 10.0], [30.0, 10.0], [30.0, 30.0], [10.0, 30.0]]
    b = [[20.0, 20.0], [40.0, 20.0], [40.0, 40.0], [20.0, 40.0]]
    ch = CATEGORIES.index(Category.PED_CROSSING)
    crossings = [_el(Category.PED_CROSSING, a), _el(Category.PED_CROSSING, b)]
    r = rasterize_tile(crossings, GRID, KEY, line_width_px=1, with_halo=False)
    fp = rasterize_footprint([e.xy_m for e in crossings], GRID, KEY, with_halo=False)
    expected = (2 * 400 - 100) / 0.04
    for mask in (r[ch], fp):
        assert abs(int(mask.sum()) - expected) / expected < 0.02  # 2 % for the border pixels
        assert mask[125:130, 125:130].all()  # the overlap (x, y in 20..30 m) is filled


def test_empty_and_degenerate_inputs() -> None:
    assert rasterize_tile([], GRID, KEY).sum() == 0
    assert rasterize_footprint([], GRID, KEY).sum() == 0
    # a polygon with fewer than 3 vertices is ignored, a zero-length line draws at most a dot
    assert rasterize_footprint([np.array([[X0, Y0], [X0 + 1, Y0]])], GRID, KEY).sum() == 0
    dot = rasterize_tile([_el(Category.DIVIDER, [[5.0, 5.0], [5.0, 5.0]])], GRID, KEY, line_width_px=1)
    assert dot.sum() <= 1
    far = rasterize_tile([_el(Category.DIVIDER, [[500.0, 5.0], [600.0, 5.0]])], GRID, KEY)
    assert far.sum() == 0


def test_class_map_priority() -> None:
    raster = np.zeros((3, 4, 4), dtype=np.uint8)
    raster[CATEGORIES.index(Category.PED_CROSSING)] = 1
    raster[CATEGORIES.index(Category.DIVIDER), 0, :] = 1
    raster[CATEGORIES.index(Category.BOUNDARY), :, 0] = 1
    cm = class_map(raster)
    assert cm[2, 2] == CLASS_INDEX[Category.PED_CROSSING]
    assert cm[0, 2] == CLASS_INDEX[Category.DIVIDER]
    assert cm[0, 0] == CLASS_INDEX[Category.BOUNDARY]
    assert class_map(np.zeros((3, 2, 2), dtype=np.uint8)).max() == 0


def _pixel_of_vertex(px: np.ndarray) -> np.ndarray:
    """What opencv does with a 1/16 px fixed-point vertex of a fill or 1-px line: round it to a pixel."""
    fixed = np.round((px - 0.5) * 16).astype(np.int32)
    return (fixed + 8) >> 4


def test_fills_and_one_pixel_lines_equal_drawings_from_rounded_vertices() -> None:
    """The claim in pipeline/raster/draw.py's docstring, bit for bit, on random polylines and polygons:
    open and closed, inside and beyond the canvas, with vertices on pixel borders and centres too."""
    rng = np.random.default_rng(11)
    for i in range(600):
        low, high = (4.0, 60.0) if i % 2 else (-40.0, 100.0)
        px = rng.uniform(low, high, size=(int(rng.integers(2, 8)), 2))
        if i % 3 == 0:
            px = np.round(px * 2.0) / 2.0  # on pixel borders (integers) and centres (half-integers)
        closed = bool(i % 4 == 1)
        pixels = _pixel_of_vertex(px).reshape(-1, 1, 2)
        ours = np.zeros((64, 64), dtype=np.uint8)
        draw_polylines(ours, [px], 1, closed=closed)
        rounded = np.zeros_like(ours)
        cv2.polylines(rounded, [pixels], closed, 1, thickness=1, lineType=cv2.LINE_8)
        np.testing.assert_array_equal(ours, rounded, err_msg=f"line {i}: {px.tolist()}")
        if len(px) >= 3:  # a filled crossing: the fill plus its closed outline
            ours[:] = 0
            draw_polylines(ours, [px], 1, closed=True, filled=True)
            rounded[:] = 0
            cv2.fillPoly(rounded, [pixels], 1, lineType=cv2.LINE_8)
            cv2.polylines(rounded, [pixels], True, 1, thickness=1, lineType=cv2.LINE_8)
            np.testing.assert_array_equal(ours, rounded, err_msg=f"fill {i}: {px.tolist()}")


def test_footprints_equal_fills_from_rounded_vertices() -> None:
    """rasterize_footprint (fills only, no outline) on random polygons, bit for bit."""
    rng = np.random.default_rng(12)
    for i in range(200):
        xy_m = rng.uniform(-10.0, 60.0, size=(int(rng.integers(3, 8)), 2)) + np.array([X0, Y0])
        ours = rasterize_footprint([xy_m], GRID, KEY, with_halo=False)
        pixels = _pixel_of_vertex(GRID.px_from_xy_m(KEY, xy_m) - GRID.halo_px).reshape(-1, 1, 2)
        rounded = np.zeros_like(ours)
        cv2.fillPoly(rounded, [pixels], 1, lineType=cv2.LINE_8)
        np.testing.assert_array_equal(ours, rounded, err_msg=f"polygon {i}: {xy_m.tolist()}")


def test_wide_lines_use_the_sub_pixel_vertex_position() -> None:
    """Moving the vertices by 0.3 px within their pixels leaves 1-px lines and fills alone but
    moves a 3-px line: why the fixed-point ``shift`` stays."""
    a = np.array([[2.5, 10.0], [60.5, 12.0], [30.0, 40.0]])
    b = a + np.array([0.0, 0.3])
    np.testing.assert_array_equal(_pixel_of_vertex(a), _pixel_of_vertex(b))  # the same pixels
    for width_px, filled, moves in ((1, False, False), (1, True, False), (3, False, True), (3, True, True)):
        rasters = []
        for px in (a, b):
            canvas = np.zeros((64, 64), dtype=np.uint8)
            draw_polylines(canvas, [px], width_px, closed=filled, filled=filled)
            rasters.append(canvas)
        assert (not np.array_equal(*rasters)) is moves, (width_px, filled)
