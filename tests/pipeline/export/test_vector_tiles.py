"""Mapbox Vector Tiles of a release's layers: decoded here by the specification's rules, written
out in this file (command integers, zig-zag deltas, the cursor over parts, ring winding), not by
the encoder's own code. Tile units are exact integers; geometry tolerances are one tile unit."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import shapely

from pipeline.core.projection import WEB_MERCATOR, Projector
from pipeline.export.vector_tiles import EXTENT, MAX_ZOOM, Tile, VectorTileSet, tile_bounds_merc_m, valid_tile

LON, LAT = 8.4, 49.0  # Karlsruhe
MERC = Projector(WEB_MERCATOR)


def _tile_of(lon: float, lat: float, z: int) -> tuple[int, int, int]:
    n = 1 << z
    x = int((lon + 180.0) / 360.0 * n)
    y = int((1.0 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2.0 * n)
    return z, x, y


def _unzigzag(v: int) -> int:
    return (v >> 1) ^ -(v & 1)


def _decode_geometry(commands: list[int]) -> list[tuple[list[tuple[int, int]], bool]]:
    """Paths of a feature as (vertices, closed), by the specification's command rules."""
    paths: list[tuple[list[tuple[int, int]], bool]] = []
    x = y = i = 0
    while i < len(commands):
        cid, count = commands[i] & 7, commands[i] >> 3
        i += 1
        if cid == 7:
            assert count == 1
            paths[-1] = (paths[-1][0], True)
            continue
        assert cid in (1, 2) and (cid != 1 or count == 1)
        for _ in range(count):
            dx, dy = _unzigzag(commands[i]), _unzigzag(commands[i + 1])
            i += 2
            if cid == 2:
                assert (dx, dy) != (0, 0), "a LineTo by (0, 0)"
            x, y = x + dx, y + dy
            if cid == 1:
                paths.append(([], False))
            paths[-1][0].append((x, y))
    return paths


def _area2(ring: list[tuple[int, int]]) -> int:
    return sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(ring, ring[1:] + ring[:1], strict=True))


def _decode(data: bytes) -> dict[str, list[dict[str, Any]]]:
    """Layer name -> features: id, type, properties (from the keys and values tables), paths."""
    out = {}
    for layer in Tile.FromString(data).layers:
        assert layer.version == 2 and layer.extent == EXTENT
        values = [v.ListFields()[0][1] for v in layer.values]  # exactly one field is set
        feats = []
        for f in layer.features:
            tags = list(f.tags)
            props = {layer.keys[k]: values[v] for k, v in zip(tags[::2], tags[1::2], strict=True)}
            feats.append({"id": f.id, "type": f.type, "properties": props, "paths": _decode_geometry(list(f.geometry))})
        out[layer.name] = feats
    return out


def _feature(geom: shapely.Geometry, **props: Any) -> dict[str, Any]:
    return {"type": "Feature", "properties": props, "geometry": shapely.geometry.mapping(geom)}


def _lonlat(xy_merc_m: np.ndarray) -> np.ndarray:
    return MERC.lonlat_from_xy_m(xy_merc_m)


def _in_tile(z: int, x: int, y: int, fractions: list[tuple[float, float]]) -> np.ndarray:
    """Lon/lat of points given as fractions (right, down) of tile z/x/y."""
    x0, y0, x1, y1 = tile_bounds_merc_m(z, x, y)
    return _lonlat(np.array([[x0 + fx * (x1 - x0), y1 - fy * (y1 - y0)] for fx, fy in fractions]))


def test_the_pyramid_zoom_0_is_the_world_and_each_zoom_halves_it() -> None:
    x0, y0, x1, y1 = tile_bounds_merc_m(0, 0, 0)
    assert x0 == pytest.approx(-20037508.342789244, abs=1e-6) and x1 == pytest.approx(-x0, abs=1e-6)
    assert y0 == pytest.approx(x0, abs=1e-6) and y1 == pytest.approx(x1, abs=1e-6)
    assert tile_bounds_merc_m(1, 1, 0) == pytest.approx((0.0, 0.0, x1, y1), abs=1e-6)  # north-east quarter
    assert valid_tile(0, 0, 0) and valid_tile(MAX_ZOOM, (1 << MAX_ZOOM) - 1, 0)
    for bad in ((-1, 0, 0), (MAX_ZOOM + 1, 0, 0), (3, 8, 0), (3, 0, -1)):
        assert not valid_tile(*bad)
    with pytest.raises(ValueError, match="no tile"):
        VectorTileSet({}).tile(MAX_ZOOM + 1, 0, 0)


def test_a_line_and_a_crossing_decode_to_their_tile_units_and_properties() -> None:
    z, x, y = _tile_of(LON, LAT, 16)
    line = shapely.LineString(_in_tile(z, x, y, [(0.1, 0.1), (0.5, 0.25), (0.9, 0.9)]))
    square = shapely.Polygon(_in_tile(z, x, y, [(0.2, 0.6), (0.4, 0.6), (0.4, 0.8), (0.2, 0.8)]))
    tiles = VectorTileSet(
        {
            "map": {
                "features": [
                    _feature(line, feature_id="a", category="divider", confidence=0.75, n_tours=3, provisional=False),
                    _feature(square, feature_id="b", category="ped_crossing", confidence=0.5, n_tours=2, note=None),
                ]
            },
            "provisional": {"features": []},
        }
    )
    assert tiles.counts() == {"map": 2, "provisional": 0}
    layers = _decode(tiles.tile(z, x, y))
    assert set(layers) == {"map"}  # an empty layer is left out
    a, b = layers["map"]
    assert a["type"] == 2 and a["properties"] == {
        "feature_id": "a",
        "category": "divider",
        "confidence": 0.75,
        "n_tours": 3,
        "provisional": False,
    }
    ((points, closed),) = a["paths"]
    assert not closed
    want = np.array([[0.1, 0.1], [0.5, 0.25], [0.9, 0.9]]) * EXTENT
    np.testing.assert_allclose(points, want, atol=1.0)  # one tile unit: the rounding
    assert b["type"] == 3 and b["properties"] == {
        "feature_id": "b",
        "category": "ped_crossing",
        "confidence": 0.5,
        "n_tours": 2,
    }  # a null is left out
    ((ring, closed),) = b["paths"]
    assert closed and len(ring) == 4 and _area2(ring) > 0  # exterior: positive area, y down
    assert abs(_area2(ring)) / 2 == pytest.approx((0.2 * EXTENT) ** 2, rel=0.01)
    assert a["id"] != b["id"]


def test_a_line_across_tiles_is_in_each_with_its_id_and_clipped_within_the_buffer() -> None:
    z, x, y = _tile_of(LON, LAT, 16)
    line = shapely.LineString(_in_tile(z, x, y, [(0.5, 0.5), (1.5, 0.5)]))  # into the tile to the east
    tiles = VectorTileSet({"map": {"features": [_feature(line, feature_id="a")]}})
    west, east = _decode(tiles.tile(z, x, y))["map"], _decode(tiles.tile(z, x + 1, y))["map"]
    assert west[0]["id"] == east[0]["id"]
    (w,), (e,) = (f["paths"][0][0] for f in west), (f["paths"][0][0] for f in east)
    assert w[0] == pytest.approx((EXTENT / 2, EXTENT / 2), abs=1) and w[-1][0] == pytest.approx(EXTENT + 64, abs=1)
    assert e[0][0] == pytest.approx(-64, abs=1) and e[-1] == pytest.approx((EXTENT / 2, EXTENT / 2), abs=1)
    assert tiles.tile(z, x, y + 2) == b""  # nothing there: an empty tile


def test_parts_carry_the_cursor_and_holes_wind_against_their_exterior() -> None:
    z, x, y = _tile_of(LON, LAT, 16)
    two = shapely.MultiLineString(
        [_in_tile(z, x, y, [(0.1, 0.1), (0.2, 0.1)]), _in_tile(z, x, y, [(0.5, 0.5), (0.5, 0.7)])]
    )
    # the exterior given clockwise on the map, the hole too: the encoder winds both as the specification says
    outer = _in_tile(z, x, y, [(0.1, 0.3), (0.1, 0.9), (0.7, 0.9), (0.7, 0.3)])[::-1]
    hole = _in_tile(z, x, y, [(0.3, 0.5), (0.5, 0.5), (0.5, 0.7), (0.3, 0.7)])
    donut = shapely.Polygon(outer, [hole])
    feats = _decode(
        VectorTileSet({"map": {"features": [_feature(two, feature_id="m"), _feature(donut, feature_id="d")]}}).tile(
            z, x, y
        )
    )["map"]
    lines, rings = feats[0]["paths"], feats[1]["paths"]
    assert [p[0][0] for p in lines] == [
        pytest.approx((0.1 * EXTENT, 0.1 * EXTENT), abs=1),
        pytest.approx((0.5 * EXTENT, 0.5 * EXTENT), abs=1),
    ]  # the second part's MoveTo is relative to the first part's end: decoded right only if it carried
    assert len(rings) == 2 and all(closed for _, closed in rings)
    assert _area2(rings[0][0]) > 0 > _area2(rings[1][0])


def test_what_rounding_collapses_stays_drawn_one_unit_wide() -> None:
    """At zoom 8 a tile unit is about 25 m here: a 2 m line and a 3 m crossing collapse to a point.
    They are still in the tile (a release's feature is visible and countable at every zoom)."""
    z, x, y = _tile_of(LON, LAT, 8)
    x0, y0, x1, y1 = tile_bounds_merc_m(z, x, y)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    short = shapely.LineString(_lonlat(np.array([[cx, cy], [cx + 2.0, cy]])))
    tiny = shapely.Polygon(_lonlat(np.array([[cx, cy + 40], [cx + 3, cy + 40], [cx + 3, cy + 43]])))
    feats = _decode(VectorTileSet({"map": {"features": [_feature(short), _feature(tiny)]}}).tile(z, x, y))["map"]
    ((line, _),) = feats[0]["paths"]
    assert len(line) == 2 and line[1][0] - line[0][0] == 1 and line[1][1] == line[0][1]
    ((ring, closed),) = feats[1]["paths"]
    assert closed and len(ring) == 4 and _area2(ring) == 2


def test_bounds_span_every_layer_and_an_empty_set_has_none() -> None:
    a = shapely.LineString([(8.40, 49.00), (8.41, 49.01)])
    b = shapely.Point(8.39, 49.02).buffer(0.001)
    tiles = VectorTileSet({"map": {"features": [_feature(a)]}, "diff": {"features": [_feature(b)]}})
    assert tiles.bounds_lonlat_deg() == pytest.approx((8.389, 49.0, 8.41, 49.021), abs=1e-6)
    assert VectorTileSet({"map": {"features": []}}).bounds_lonlat_deg() is None
