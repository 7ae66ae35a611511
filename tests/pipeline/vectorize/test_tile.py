"""Tests for pipeline.vectorize.tile: probabilities / tour rasters -> vector elements (CRS metres)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category, FloatArray, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.raster.draw import class_map, rasterize_tile
from pipeline.vectorize.config import VectorizeConfig
from pipeline.vectorize.tile import vectorize_raster, vectorize_tile

GRID = TileGrid("EPSG:32632")
KEY = TileKey("EPSG:32632", 10, 20)
X0, Y0, X1, Y1 = GRID.bounds_xy_m(KEY)
SIZE = GRID.raster_size_px

#: Centre-line tolerance of interior vertices (half a pixel at 0.2 m/px).
CENTRE_TOL_M = 0.1
#: End vertices: the end position along the line is quantised by the drawn round cap.
END_TOL_M = 0.2


def probs_of(elements: list[MapElement], value: float = 1.0) -> np.ndarray:
    """(4, H, W) probabilities: ``value`` on the rasterised elements (default drawing), else background."""
    cat = rasterize_tile(elements, GRID, KEY).astype(np.float32) * value
    out = np.concatenate([1.0 - cat.max(axis=0, keepdims=True), cat])
    return out / out.sum(axis=0, keepdims=True)


def tile_xy(*pts: tuple[float, float]) -> FloatArray:
    """Points given relative to the tile's lower-left corner -> CRS metres."""
    return np.array(pts, dtype=np.float64) + np.array([X0, Y0])


def distances(reference_xy_m: FloatArray | list[FloatArray], xy_m: FloatArray) -> FloatArray:
    refs = reference_xy_m if isinstance(reference_xy_m, list) else [reference_xy_m]
    geom = shapely.union_all([shapely.linestrings(r) for r in refs])
    return shapely.distance(geom, shapely.points(xy_m))


def assert_on_centre_line(reference: FloatArray, xy_m: FloatArray) -> None:
    d = distances(reference, xy_m)
    assert d[1:-1].max(initial=0.0) <= CENTRE_TOL_M
    assert max(d[0], d[-1]) <= END_TOL_M


def lines(elements: list[MapElement], cat: Category = Category.DIVIDER) -> list[MapElement]:
    return [e for e in elements if e.category is cat]


# --------------------------------------------------------------------------------------------
# Polylines
# --------------------------------------------------------------------------------------------


def test_straight_thick_line_gives_one_centred_polyline() -> None:
    true = tile_xy((3.13, 5.27), (45.71, 30.9))
    out = vectorize_tile(probs_of([MapElement(Category.DIVIDER, true)]), GRID, KEY)
    assert len(out) == 1 and out[0].category is Category.DIVIDER
    assert len(out[0].xy_m) <= 4  # the staircase is simplified away
    assert_on_centre_line(true, out[0].xy_m)
    # ends within a pixel or two of the true ends (0.5 m, the metric's tolerance)
    ends = out[0].xy_m[[0, -1]]
    assert min(np.hypot(*(ends - true[::-1]).T).max(), np.hypot(*(ends - true).T).max()) < 0.5
    assert out[0].score == pytest.approx(1.0, abs=1e-6)


def test_curved_line_gives_one_centred_polyline() -> None:
    t = np.linspace(0.2, 2.2, 300)
    arc = np.column_stack([X0 + 25.6 + 17 * np.cos(t), Y0 + 3 + 15 * np.sin(t)])
    out = vectorize_tile(probs_of([MapElement(Category.BOUNDARY, arc)]), GRID, KEY)
    assert len(out) == 1 and out[0].category is Category.BOUNDARY
    assert_on_centre_line(arc, out[0].xy_m)
    length = shapely.length(shapely.linestrings(out[0].xy_m))
    assert length == pytest.approx(shapely.length(shapely.linestrings(arc)), abs=1.0)


def test_closed_ring_is_one_closed_polyline() -> None:
    a = np.linspace(0, 2 * np.pi, 120)
    ring = np.column_stack([X0 + 25 + 9 * np.cos(a), Y0 + 25 + 7 * np.sin(a)])
    out = vectorize_tile(probs_of([MapElement(Category.BOUNDARY, ring)]), GRID, KEY)
    assert len(out) == 1
    xy = out[0].xy_m
    np.testing.assert_allclose(xy[0], xy[-1], atol=1e-9)
    assert distances(ring, xy).max() <= 0.13  # no free end; 0.13 m on the tightest bend
    assert shapely.length(shapely.linestrings(xy)) == pytest.approx(shapely.length(shapely.linestrings(ring)), rel=0.03)


def test_t_junction_has_no_spur_and_joins_the_through_line() -> None:
    bar = tile_xy((5, 25), (45, 25))
    stem = tile_xy((25, 25), (25, 5))
    out = lines(
        vectorize_tile(probs_of([MapElement(Category.DIVIDER, bar), MapElement(Category.DIVIDER, stem)]), GRID, KEY)
    )
    assert 2 <= len(out) <= 3
    for e in out:  # every vertex on the true geometry: no spur sticks out
        assert distances([bar, stem], e.xy_m).max() <= 0.25
    total = sum(shapely.length(shapely.linestrings(e.xy_m)) for e in out)
    assert total == pytest.approx(60.0, abs=1.5)
    # the through-line is one polyline spanning the bar
    longest = max(out, key=lambda e: shapely.length(shapely.linestrings(e.xy_m)))
    assert shapely.length(shapely.linestrings(longest.xy_m)) == pytest.approx(40.0, abs=1.0)


def test_x_junction_gives_two_straight_lines() -> None:
    a = tile_xy((10, 10), (40, 40))
    b = tile_xy((10, 40), (40, 10))
    out = lines(vectorize_tile(probs_of([MapElement(Category.DIVIDER, a), MapElement(Category.DIVIDER, b)]), GRID, KEY))
    assert len(out) == 2
    for e in out:
        assert shapely.length(shapely.linestrings(e.xy_m)) == pytest.approx(30 * np.sqrt(2), abs=1.0)
        assert distances([a, b], e.xy_m).max() <= 0.25


def test_tiny_noise_blob_gives_nothing() -> None:
    probs = probs_of([])
    probs[:, 100:103, 100:103] = np.array([0, 0, 1, 0])[:, None, None]  # 3 x 3 px divider blob
    probs[:, 150:155, 150:155] = np.array([0, 0, 0, 1])[:, None, None]  # 5 x 5 px: a 1 m^2 dot
    assert vectorize_tile(probs, GRID, KEY) == []


def test_score_is_mean_probability_along_the_line() -> None:
    true = tile_xy((5, 20), (45, 22))
    out = vectorize_tile(probs_of([MapElement(Category.DIVIDER, true)], value=0.8), GRID, KEY)
    assert len(out) == 1
    assert out[0].score == pytest.approx(0.8, abs=0.02)


# --------------------------------------------------------------------------------------------
# Crossings
# --------------------------------------------------------------------------------------------


def iou(a: FloatArray, b: FloatArray) -> float:
    pa, pb = shapely.Polygon(a), shapely.Polygon(b)
    return float(pa.intersection(pb).area / pa.union(pb).area)


@pytest.mark.parametrize(
    "outline",
    [
        tile_xy((10, 10), (14, 10), (14, 16), (10, 16)),
        tile_xy((30, 30), (34, 31.5), (32.5, 37), (28.5, 35.5)),  # rotated rectangle
    ],
)
def test_crossing_rectangle_is_recovered(outline: FloatArray) -> None:
    out = vectorize_tile(probs_of([MapElement(Category.PED_CROSSING, outline)]), GRID, KEY)
    assert len(out) == 1 and out[0].category is Category.PED_CROSSING
    poly = shapely.Polygon(out[0].xy_m)
    assert 4 <= len(out[0].xy_m) <= 6
    assert poly.is_valid and poly.exterior.is_ccw
    assert not np.allclose(out[0].xy_m[0], out[0].xy_m[-1])  # no repeated first vertex
    assert iou(out[0].xy_m, outline) > 0.9


def one_hot_class_probs(elements: list[MapElement]) -> np.ndarray:
    """(4, H, W) one class per pixel, as the neural model learns it (lines win over crossings)."""
    return np.eye(4, dtype=np.float32)[class_map(rasterize_tile(elements, GRID, KEY))].transpose(2, 0, 1)


def test_exclusive_classes_bridge_the_slit_a_line_cuts_through_a_crossing() -> None:
    outline = tile_xy((10, 10), (16, 10), (16, 14), (10, 14))
    divider = tile_xy((13, 2), (13, 30))  # runs straight through the crossing
    elements = [MapElement(Category.PED_CROSSING, outline), MapElement(Category.DIVIDER, divider)]
    probs = one_hot_class_probs(elements)
    cut = lines(vectorize_tile(probs, GRID, KEY), Category.PED_CROSSING)
    assert len(cut) == 2  # without bridging: two halves
    out = vectorize_tile(probs, GRID, KEY, exclusive_classes=True)
    (crossing,) = lines(out, Category.PED_CROSSING)
    assert iou(crossing.xy_m, outline) > 0.9
    (line,) = lines(out, Category.DIVIDER)  # the divider itself is untouched
    assert_on_centre_line(divider, line.xy_m)
    off = VectorizeConfig(crossing_slit_px=0)
    assert len(lines(vectorize_tile(probs, GRID, KEY, off, exclusive_classes=True), Category.PED_CROSSING)) == 2


def test_exclusive_classes_extend_a_crossing_to_the_curbs_it_ends_on_and_keep_its_score() -> None:
    """One class per pixel gives the curbs' pixels to the boundary, and the crossing stops short
    of them (``crossing_to_edge_lines`` off); by default its outline moves back out under the
    curbs, a quarter of their width short of their centres (within a pixel: a 3 px curb whose
    centre lies on a pixel edge is drawn half a pixel off it, and the probes step half a pixel),
    and its score is still that of its crossing pixels (0.9), not lowered by the curb pixels it
    now covers."""
    outline = tile_xy((20, 10), (24, 10), (24, 24), (20, 24))
    curbs = [MapElement(Category.BOUNDARY, tile_xy((0, y), (51.2, y))) for y in (10.0, 24.0)]
    probs = one_hot_class_probs([MapElement(Category.PED_CROSSING, outline), *curbs])
    probs[1] *= 0.9  # the crossing's probability, the rest to the background
    probs[0] += np.where(probs[1] > 0, 0.1 / 0.9 * probs[1], 0.0)
    off = VectorizeConfig(crossing_to_edge_lines=False)
    (plain,) = lines(vectorize_tile(probs, GRID, KEY, off, exclusive_classes=True), Category.PED_CROSSING)
    (crossing,) = lines(vectorize_tile(probs, GRID, KEY, exclusive_classes=True), Category.PED_CROSSING)
    y_plain, y = plain.xy_m[:, 1] - Y0, crossing.xy_m[:, 1] - Y0
    assert y_plain.min() > 10.4 and y_plain.max() < 23.6  # 0.5 m or more short of each curb
    # a quarter of the 0.6 m curb short of its centre
    assert y.min() == pytest.approx(10.15, abs=0.2) and y.max() == pytest.approx(23.85, abs=0.2)
    assert crossing.score == pytest.approx(0.9, abs=1e-6)


def test_small_crossing_is_dropped() -> None:
    outline = tile_xy((10, 10), (11, 10), (11, 11), (10, 11))  # 1 m^2 < 2 m^2
    assert vectorize_tile(probs_of([MapElement(Category.PED_CROSSING, outline)]), GRID, KEY) == []


# --------------------------------------------------------------------------------------------
# Tile clipping
# --------------------------------------------------------------------------------------------


def test_line_crossing_the_tile_border_is_clipped() -> None:
    true = tile_xy((-3.0, 20.0), (30.0, 22.0))  # starts in the halo, left of the tile
    probs = probs_of([MapElement(Category.DIVIDER, true)])
    clipped = vectorize_tile(probs, GRID, KEY)
    unclipped = vectorize_tile(probs, GRID, KEY, clip_to_tile=False)
    assert len(clipped) == 1 and len(unclipped) == 1
    xy = clipped[0].xy_m
    assert xy[:, 0].min() == pytest.approx(X0, abs=1e-9)  # ends on the border
    assert (xy[:, 0] >= X0 - 1e-9).all() and (xy[:, 1] >= Y0).all() and (xy[:, 1] <= Y1).all()
    assert unclipped[0].xy_m[:, 0].min() < X0 - 2.0
    assert_on_centre_line(true, xy[1:])  # the border point is interpolated on the centre line


def test_crossing_over_the_tile_border_is_clipped() -> None:
    outline = tile_xy((49.0, 10.0), (53.0, 10.0), (53.0, 15.0), (49.0, 15.0))
    out = vectorize_tile(probs_of([MapElement(Category.PED_CROSSING, outline)]), GRID, KEY)
    assert len(out) == 1
    xy = out[0].xy_m
    assert xy[:, 0].max() == pytest.approx(X1, abs=1e-9)
    assert shapely.Polygon(xy).is_valid and shapely.Polygon(xy).exterior.is_ccw
    inside = shapely.Polygon(outline).intersection(shapely.box(X0, Y0, X1, Y1))
    assert iou(xy, np.asarray(inside.exterior.coords)[:-1]) > 0.85


def test_piece_clipped_shorter_than_min_length_is_dropped() -> None:
    true = tile_xy((-3.0, 20.0), (0.5, 20.0))  # only 0.5 m inside the tile
    assert vectorize_tile(probs_of([MapElement(Category.DIVIDER, true)]), GRID, KEY) == []


# --------------------------------------------------------------------------------------------
# Single tour rasters, empty input
# --------------------------------------------------------------------------------------------


def test_vectorize_raster_matches_probabilities_path() -> None:
    els = [
        MapElement(Category.DIVIDER, tile_xy((5, 20), (45, 22))),
        MapElement(Category.PED_CROSSING, tile_xy((10, 30), (14, 30), (14, 36), (10, 36))),
    ]
    raster = rasterize_tile(els, GRID, KEY)
    with_footprint = np.concatenate([raster, np.ones((1, SIZE, SIZE), dtype=np.uint8)])
    a = vectorize_raster(raster, GRID, KEY)
    b = vectorize_raster(with_footprint, GRID, KEY)
    c = vectorize_tile(probs_of(els), GRID, KEY)
    assert [e.category for e in a] == [Category.PED_CROSSING, Category.DIVIDER]
    for x, y, z in zip(a, b, c, strict=True):
        np.testing.assert_allclose(x.xy_m, y.xy_m)
        np.testing.assert_allclose(x.xy_m, z.xy_m, atol=1e-9)
    with pytest.raises(ValueError):
        vectorize_raster(raster[:2], GRID, KEY)


def test_empty_input_gives_nothing() -> None:
    assert vectorize_tile(probs_of([]), GRID, KEY) == []
    assert vectorize_raster(np.zeros((3, SIZE, SIZE), dtype=np.uint8), GRID, KEY) == []
