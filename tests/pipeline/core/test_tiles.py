"""Tile grid (pipeline/core/tiles.py). Tolerance 1e-9 m on coordinates."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.elements import Category, MapElement
from pipeline.core.tiles import TileGrid, TileKey

CRS = "EPSG:32632"


def test_default_grid_geometry() -> None:
    g = TileGrid(CRS)
    assert g.tile_size_px == 256
    assert g.raster_size_px == 288
    assert g.key_at(0.0, 0.0) == TileKey(CRS, 0, 0)
    assert g.key_at(-0.01, 51.2) == TileKey(CRS, -1, 1)


def test_pixel_round_trip_and_orientation() -> None:
    g = TileGrid(CRS)
    key = TileKey(CRS, 3, -2)
    xy = np.array([[3 * 51.2 + 1.0, -2 * 51.2 + 2.0], [3 * 51.2 + 50.0, -2 * 51.2 + 51.0]])
    px = g.px_from_xy_m(key, xy)
    assert np.allclose(g.xy_m_from_px(key, px), xy, atol=1e-9)
    assert px[1, 0] > px[0, 0]  # +x is right
    assert px[1, 1] < px[0, 1]  # +y is up (rows go down)
    assert np.allclose(px[0], [16 + 5.0, 16 + 256 - 10.0])


def test_invalid_grids() -> None:
    with pytest.raises(ValueError):
        TileGrid(CRS, tile_size_m=51.3, resolution_m=0.2)
    with pytest.raises(ValueError):
        TileGrid(CRS, halo_px=-1)


def test_key_text_round_trip() -> None:
    key = TileKey("EPSG:32632", 12, -4)
    assert TileKey.parse(str(key)) == key


def test_keys_near_elements_with_and_without_the_halo_margin() -> None:
    g = TileGrid(CRS)
    line = MapElement(Category.DIVIDER, np.array([[1.0, 1.0], [150.0, 1.0]]))
    assert g.keys_near_elements([line]) == {TileKey(CRS, i, 0) for i in range(3)}
    # 1 m from the bottom edge: the halo (3.2 m) reaches into the tiles below
    assert TileKey(CRS, 0, -1) in g.keys_near_elements([line], g.halo_m)
    assert g.keys_near_elements([]) == set()
    # a crossing's ring is closed: its last edge counts too
    s = g.tile_size_m
    ring = MapElement(Category.PED_CROSSING, np.array([[s - 1.0, 5.0], [s - 1.0, 1.0], [s + 1.0, 1.0], [s + 1.0, 5.0]]))
    assert g.keys_near_elements([ring]) == {TileKey(CRS, 0, 0), TileKey(CRS, 1, 0)}
    point = MapElement(Category.DIVIDER, np.array([[1.0, 1.0]]))
    assert g.keys_near_elements([point]) == {TileKey(CRS, 0, 0)}


def test_keys_near_footprints_include_tiles_wholly_inside() -> None:
    g = TileGrid(CRS)
    s = g.tile_size_m
    big = np.array([[0.5, 0.5], [3 * s - 0.5, 0.5], [3 * s - 0.5, 3 * s - 0.5], [0.5, 3 * s - 0.5]])
    assert g.keys_near_footprints([big]) == {TileKey(CRS, ix, iy) for ix in range(3) for iy in range(3)}
    small = np.array([[10.0, 10.0], [20.0, 10.0], [20.0, 20.0], [10.0, 20.0]])
    assert g.keys_near_footprints([small]) == {TileKey(CRS, 0, 0)}
    near_edge = small - [9.0, 0.0]  # 1 m from the tile's left edge
    assert g.keys_near_footprints([near_edge], g.halo_m) == {TileKey(CRS, 0, 0), TileKey(CRS, -1, 0)}
    assert g.keys_near_footprints([]) == set()


def test_owned_bounds_share_edges_bit_for_bit() -> None:
    g = TileGrid(CRS)
    for ix in (-19998, -3, 0, 7, 9704, 10001):  # 9704 * 51.2 + 51.2 != 9705 * 51.2 in float64
        left, right = g.owned_bounds_xy_m(TileKey(CRS, ix, 0)), g.owned_bounds_xy_m(TileKey(CRS, ix + 1, 0))
        assert left[2] == right[0]
        np.testing.assert_allclose(left, g.bounds_xy_m(TileKey(CRS, ix, 0)), rtol=0, atol=1e-9)


def test_keys_covering_catches_a_corner_clip() -> None:
    """A segment whose vertices lie in tiles (0, 0) and (1, 1) clips the corner of (1, 0):
    keys_near_elements (vertex samples) misses it, keys_covering does not (exact tile sets)."""
    g = TileGrid(CRS)  # 51.2 m tiles
    s = g.tile_size_m
    corner = MapElement(Category.DIVIDER, np.array([[s - 0.5, s - 1.0], [s + 0.5, s + 0.01]]))
    assert TileKey(CRS, 1, 0) not in g.keys_near_elements([corner])
    keys = g.keys_covering([corner])
    assert {TileKey(CRS, 0, 0), TileKey(CRS, 1, 0), TileKey(CRS, 1, 1)} <= keys
    assert keys <= {TileKey(CRS, ix, iy) for ix in (0, 1) for iy in (0, 1)}  # a bounding-box superset
    far = MapElement(Category.DIVIDER, np.array([[1.0, 10.0], [40.0, 10.0]]))
    assert g.keys_covering([far]) == {TileKey(CRS, 0, 0)}
    assert g.keys_covering([far], margin_m=1.5) == {TileKey(CRS, 0, 0), TileKey(CRS, -1, 0)}
    point_like = MapElement(Category.DIVIDER, np.array([[1.0, 1.0]]))
    assert g.keys_covering([point_like]) == {TileKey(CRS, 0, 0)} and g.keys_covering([]) == set()


def test_owned_bounds_of_keys_is_the_union_of_their_owned_bounds() -> None:
    g = TileGrid(CRS)
    keys = [TileKey(CRS, 3, -2), TileKey(CRS, 5, 1), TileKey(CRS, 4, 0)]
    boxes = np.array([g.owned_bounds_xy_m(k) for k in keys])
    want = (*boxes[:, :2].min(axis=0), *boxes[:, 2:].max(axis=0))
    assert g.owned_bounds_of(keys) == want  # exact: the same index * tile_size_m edges
    assert g.owned_bounds_of(keys, 2.5) == (want[0] - 2.5, want[1] - 2.5, want[2] + 2.5, want[3] + 2.5)
