"""Per-tile observation stacks (pipeline/raster/observations.py)."""

from __future__ import annotations

import numpy as np

from pipeline.core.elements import CATEGORIES, Category, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.tours import WorldTour
from pipeline.raster.observations import FOOTPRINT_CHANNEL, RasterConfig, observe_tile, tiles_of_tour, tours_by_tile

CRS = "EPSG:32632"
GRID = TileGrid(CRS)


def _box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _tour(tid: str, y_m: float, x_range: tuple[float, float] = (0.0, 150.0)) -> WorldTour:
    line = MapElement(Category.DIVIDER, np.array([[x_range[0], y_m], [x_range[1], y_m]]))
    boxes = [_box(x, y_m - 15, x + 60, y_m + 15) for x in np.arange(x_range[0], x_range[1] - 30, 30.0)]
    return WorldTour(tid, CRS, [line], boxes, np.array([[x_range[0], y_m], [x_range[1], y_m]]))


def test_tiles_of_tour_follow_the_footprint() -> None:
    tour = _tour("a", 25.6, (0.0, 150.0))
    keys = tiles_of_tour(tour, GRID)
    assert {TileKey(CRS, i, 0) for i in range(3)} <= keys
    assert TileKey(CRS, 5, 0) not in keys
    assert all(-1 <= k.iy <= 1 for k in keys)


def test_observe_tile_channels_and_dropping_non_observers() -> None:
    near = _tour("near", 25.6)
    far = _tour("far", 25.6 + 500.0)
    key = TileKey(CRS, 1, 0)
    obs = observe_tile([near, far], key, GRID)
    assert obs.tour_ids == ["near"]
    assert obs.rasters.shape == (1, 4, GRID.raster_size_px, GRID.raster_size_px)
    assert obs.rasters[0, CATEGORIES.index(Category.DIVIDER)].sum() > 0
    assert obs.rasters[0, FOOTPRINT_CHANNEL].mean() > 0.5
    assert len(obs.elements[0]) == 1


def test_empty_tile_and_min_footprint() -> None:
    obs = observe_tile([], TileKey(CRS, 0, 0), GRID)
    assert obs.n_tours == 0 and obs.rasters.shape[0] == 0
    # a tour whose footprint only grazes the halo does not count as observing the tile
    graze = _tour("graze", -15.5)
    assert observe_tile([graze], TileKey(CRS, 0, 0), GRID, RasterConfig(min_footprint_fraction=0.02)).n_tours == 0


def test_tours_by_tile_indexes_every_tour_once_per_tile() -> None:
    tours = [_tour("a", 25.6), _tour("b", 27.0)]
    index = tours_by_tile(tours, GRID)
    key = TileKey(CRS, 1, 0)
    assert sorted(t.tour.tour_id for t in index[key]) == ["a", "b"]
    obs = observe_tile(index[key], key, GRID)
    assert obs.n_tours == 2
