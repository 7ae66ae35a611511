"""Tests for pipeline.fusion.evidence: how many tours drew and passed each fused element."""

from __future__ import annotations

import numpy as np

from pipeline.core.elements import Category, FloatArray, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.fusion.evidence import EvidenceConfig, count_support
from pipeline.raster.draw import rasterize_footprint, rasterize_tile
from pipeline.raster.observations import TileObservations

GRID = TileGrid("EPSG:32632")
KEY = TileKey("EPSG:32632", 4, -2)
X0, Y0, X1, Y1 = GRID.bounds_xy_m(KEY)
HALO = GRID.bounds_xy_m(KEY, with_halo=True)


def box(x0: float, y0: float, x1: float, y1: float) -> FloatArray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def line(y: float, x0: float = X0 + 5.0, x1: float = X0 + 45.0) -> FloatArray:
    return np.array([[x0, y], [x1, y]])


def observations(tours: list[list[MapElement]], footprints: list[FloatArray]) -> TileObservations:
    rasters = [
        np.concatenate([rasterize_tile(els, GRID, KEY), rasterize_footprint([fp], GRID, KEY)[None]])
        for els, fp in zip(tours, footprints, strict=True)
    ]
    return TileObservations(KEY, np.stack(rasters), [f"t{i}" for i in range(len(tours))], tours)


FULL = box(*HALO)
NORTH_HALF = box(HALO[0], Y0 + 30.0, HALO[2], HALO[3])
DIVIDER_Y = Y0 + 20.0


def test_tours_that_drew_and_tours_that_passed_are_counted() -> None:
    drawn = [MapElement(Category.DIVIDER, line(DIVIDER_Y))]
    # t0 and t1 drew the divider (t1 0.6 m off: its pose error), t2 passed it and saw nothing,
    # t3 sensed only the north half of the tile: it never passed the divider
    shifted = [MapElement(Category.DIVIDER, line(DIVIDER_Y + 0.6))]
    tile = observations([drawn, shifted, [], []], [FULL, FULL, FULL, NORTH_HALF])
    fused = MapElement(Category.DIVIDER, line(DIVIDER_Y + 0.2), 0.7)
    (out,) = count_support([fused], tile, GRID)
    assert (out.n_tours, out.n_sensed) == (2, 3)
    assert out.score == 0.7 and out.xy_m is fused.xy_m


def test_a_line_too_far_from_a_tours_line_or_of_another_category_is_not_drawn_by_it() -> None:
    tile = observations([[MapElement(Category.DIVIDER, line(DIVIDER_Y))]], [FULL])
    far = MapElement(Category.DIVIDER, line(DIVIDER_Y + 2.0))  # beyond the 1.0 m radius
    other_class = MapElement(Category.BOUNDARY, line(DIVIDER_Y))
    half = MapElement(Category.DIVIDER, line(DIVIDER_Y, X0 + 25.0, X0 + 65.0))  # half of it beyond the drawn end
    counts = [(e.n_tours, e.n_sensed) for e in count_support([far, other_class, half], tile, GRID)]
    assert counts == [(0, 1), (0, 1), (1, 1)]
    assert count_support([half], tile, GRID, EvidenceConfig(min_fraction=0.6))[0].n_tours == 0


def test_crossings_are_looked_up_along_their_outline_and_no_elements_give_none() -> None:
    outline = box(X0 + 10.0, Y0 + 10.0, X0 + 14.0, Y0 + 16.0)
    tile = observations([[MapElement(Category.PED_CROSSING, outline)], []], [FULL, FULL])
    (out,) = count_support([MapElement(Category.PED_CROSSING, outline + 0.3)], tile, GRID)
    assert (out.n_tours, out.n_sensed) == (1, 2)
    assert count_support([], tile, GRID) == []


def test_points_outside_the_halo_raster_count_as_neither() -> None:
    tile = observations([[MapElement(Category.DIVIDER, line(DIVIDER_Y))]], [FULL])
    outside = MapElement(Category.DIVIDER, line(DIVIDER_Y, X1 + 10.0, X1 + 30.0))
    assert [(e.n_tours, e.n_sensed) for e in count_support([outside], tile, GRID)] == [(0, 0)]
