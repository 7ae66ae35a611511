"""Per-tile payloads (pipeline/raster/payloads.py): what ingest stores per tile, the fused elements'
JSON and the input fingerprint. Coordinates are rounded to 1e-4 m (elements) and 1e-3 m
(footprints): round trips are compared within those."""

from __future__ import annotations

import json

import numpy as np

from pipeline.core.elements import Category, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.tours import WorldTour
from pipeline.raster.observations import observe_tile, tiles_of_tour
from pipeline.raster.payloads import (
    canonical_json,
    element_from_json,
    element_to_json,
    elements_from_payload,
    input_fingerprint,
    payload_json,
    tile_payloads,
    world_tour_from_payload,
)

CRS = "EPSG:32632"
GRID = TileGrid(CRS)
KEY = TileKey(CRS, 10, 20)
X0, Y0, X1, Y1 = GRID.bounds_xy_m(KEY)
ELEMENT_TOL_M = 0.5e-4
FOOTPRINT_TOL_M = 0.5e-3


def tour() -> WorldTour:
    """A divider across two tiles, a crossing in the first one, a footprint along the divider."""
    y = Y0 + 20.0
    divider = MapElement(Category.DIVIDER, np.array([[X0 + 5.123456, y], [X1 + 30.0, y + 0.987654]]), 0.912345)
    crossing = MapElement(Category.PED_CROSSING, np.array([[10.0, 10.0], [14.0, 10.0], [14.0, 16.0]]) + [X0, Y0])
    footprint = np.array([[X0, y - 6.0], [X1 + 40.0, y - 6.0], [X1 + 40.0, y + 6.0], [X0, y + 6.0]]) + 0.00037
    return WorldTour("t1", CRS, [divider, crossing], [footprint])


def test_element_json_round_trip_rounds_coordinates_and_score() -> None:
    e = tour().elements[0]
    obj = element_to_json(e)
    assert obj["category"] == "divider" and obj["score"] == 0.9123
    back = element_from_json(json.loads(json.dumps(obj)))
    assert back.category is e.category and back.xy_m.dtype == np.float64
    np.testing.assert_allclose(back.xy_m, e.xy_m, atol=ELEMENT_TOL_M, rtol=0)
    assert element_to_json(back) == obj  # rounding is idempotent


def test_tile_payloads_cover_the_tiles_of_the_tour_with_what_lies_near_each() -> None:
    t = tour()
    payloads = tile_payloads(t, GRID)
    assert list(payloads) == sorted(payloads) and set(payloads) <= tiles_of_tour(t, GRID)
    assert {KEY, TileKey(CRS, 11, 20)} <= set(payloads)
    categories = {k: sorted(e["category"] for e in p["elements"]) for k, p in payloads.items()}
    assert categories[KEY] == ["divider", "ped_crossing"] and categories[TileKey(CRS, 11, 20)] == ["divider"]
    first = world_tour_from_payload("t1", CRS, payloads[KEY])
    assert first.tour_id == "t1" and first.crs == CRS and len(first.footprints_xy_m) == 1
    np.testing.assert_allclose(first.footprints_xy_m[0], t.footprints_xy_m[0], atol=FOOTPRINT_TOL_M, rtol=0)
    assert json.loads(json.dumps(payloads[KEY])) == payloads[KEY]  # plain JSON


def test_a_tile_observed_from_its_payload_equals_one_observed_from_the_tour() -> None:
    """Rounding to 0.1 mm / 1 mm does not move a pixel of this tile."""
    t = tour()
    stored = world_tour_from_payload("t1", CRS, tile_payloads(t, GRID)[KEY])
    np.testing.assert_array_equal(observe_tile([stored], KEY, GRID).rasters, observe_tile([t], KEY, GRID).rasters)


def test_tile_payloads_of_an_empty_tour() -> None:
    assert tile_payloads(WorldTour("t0", CRS, [], []), GRID) == {}


def test_fused_payload_round_trip() -> None:
    elements = tour().elements
    payload = payload_json(elements)
    back = elements_from_payload(json.loads(json.dumps(payload)))
    assert [e.category for e in back] == [e.category for e in elements]
    for a, b in zip(back, elements, strict=True):
        np.testing.assert_allclose(a.xy_m, b.xy_m, atol=ELEMENT_TOL_M, rtol=0)
    assert payload_json([]) == {"elements": []} and elements_from_payload({"elements": []}) == []


def test_canonical_json_and_input_fingerprint_do_not_depend_on_order() -> None:
    assert canonical_json({"b": [1, 2], "a": {"y": 1, "x": 2}}) == '{"a":{"x":2,"y":1},"b":[1,2]}'
    pairs = [("t2", "bb"), ("t1", "aa")]
    fp = input_fingerprint(pairs)
    assert fp == input_fingerprint(reversed(pairs)) and len(fp) == 64
    assert fp != input_fingerprint([("t2", "bb"), ("t1", "ab")])
    assert fp != input_fingerprint([("t2", "bb")])
    assert input_fingerprint([]) == input_fingerprint(iter(()))
