"""Tests for pipeline.ingest.geojson_maps: map layers and regions as RFC 7946 GeoJSON."""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pyproj
import pytest
import shapely

from pipeline.core.elements import Category, MapElement, VectorMap
from pipeline.core.projection import Projector
from pipeline.ingest.geojson_maps import (
    GeoJSONError,
    read_region_geojson,
    vector_map_from_geojson,
    vector_map_to_geojson,
    write_geojson,
)

LON, LAT = 8.4197, 49.0043
PROJECTOR = Projector.for_lonlat(LON, LAT)
GEOD = pyproj.Geod(ellps="WGS84")


def sample_map() -> VectorMap:
    x0, y0 = PROJECTOR.xy_m_from_lonlat(np.array([[LON, LAT]]))[0]
    cw_square = np.array([[0.0, 0.0], [0.0, 4.0], [6.0, 4.0], [6.0, 0.0]]) + np.array([x0 + 10.0, y0])
    ccw_square = cw_square[::-1] + np.array([20.0, 0.0])
    return VectorMap(
        PROJECTOR.crs,
        [
            MapElement(Category.DIVIDER, np.array([[x0, y0], [x0 + 25.123456, y0 + 0.5], [x0 + 50.0, y0 + 3.25]]), 0.8),
            MapElement(Category.BOUNDARY, np.array([[x0 - 3.0, y0 - 7.0], [x0 + 60.0, y0 - 7.5]])),
            MapElement(Category.PED_CROSSING, cw_square, 0.6),
            MapElement(Category.PED_CROSSING, ccw_square, 0.7),
        ],
        name="fused",
    )


def _ring_area(ring: list[list[float]]) -> float:
    xy = np.asarray(ring)[:-1]
    return 0.5 * float(np.dot(xy[:, 0], np.roll(xy[:, 1], -1)) - np.dot(np.roll(xy[:, 0], -1), xy[:, 1]))


def test_map_to_geojson_structure() -> None:
    fc = vector_map_to_geojson(sample_map(), PROJECTOR)
    assert fc["type"] == "FeatureCollection" and fc["name"] == "fused" and "crs" not in fc
    kinds = [f["geometry"]["type"] for f in fc["features"]]
    assert kinds == ["LineString", "LineString", "Polygon", "Polygon"]
    assert [f["properties"] for f in fc["features"]] == [
        {"category": "divider", "score": 0.8},
        {"category": "boundary", "score": 1.0},
        {"category": "ped_crossing", "score": 0.6},
        {"category": "ped_crossing", "score": 0.7},
    ]
    for f in fc["features"][2:]:
        (ring,) = f["geometry"]["coordinates"]
        assert ring[0] == ring[-1] and len(ring) == 5  # closed
        assert _ring_area(ring) > 0.0  # counter-clockwise exterior (RFC 7946 section 3.1.6)
    lon, lat = fc["features"][0]["geometry"]["coordinates"][0]
    assert abs(lon - LON) < 1e-3 and abs(lat - LAT) < 1e-3  # lon first
    json.dumps(fc, allow_nan=False)  # plain JSON types only


def test_map_round_trip_below_1mm(tmp_path: Path) -> None:
    vmap = sample_map()
    path = tmp_path / "map.geojson"
    write_geojson(vector_map_to_geojson(vmap, PROJECTOR), path)
    back = vector_map_from_geojson(path, PROJECTOR)
    assert back.crs == vmap.crs and back.name == "fused" and len(back.elements) == len(vmap.elements)
    for a, b in zip(vmap.elements, back.elements, strict=True):
        assert a.category is b.category and a.score == b.score
        if a.category.is_polygon:
            # the ring may be reversed to be counter-clockwise: compare as sets of vertices
            assert shapely.Polygon(a.xy_m).symmetric_difference(shapely.Polygon(b.xy_m)).area < 1e-3 * 6.0
            d = np.min(np.hypot(*(a.xy_m[:, None, :] - b.xy_m[None, :, :]).transpose(2, 0, 1)), axis=1)
        else:
            d = np.hypot(*(a.xy_m - b.xy_m).T)
        assert d.max() < 1e-3, d.max()  # metres


def test_map_round_trip_decimals_7_is_about_a_centimetre() -> None:
    vmap = sample_map()
    back = vector_map_from_geojson(vector_map_to_geojson(vmap, PROJECTOR, decimals=7), PROJECTOR)
    d = np.hypot(*(vmap.elements[0].xy_m - back.elements[0].xy_m).T)
    assert 0.0 < d.max() < 0.015
    with pytest.raises(ValueError, match="decimals"):
        vector_map_to_geojson(vmap, PROJECTOR, decimals=6)


def test_empty_map_round_trip() -> None:
    fc = vector_map_to_geojson(VectorMap(PROJECTOR.crs), PROJECTOR)
    assert fc == {"type": "FeatureCollection", "features": []}
    back = vector_map_from_geojson(fc, PROJECTOR)
    assert back.elements == [] and back.crs == PROJECTOR.crs


def test_extra_properties_forms() -> None:
    vmap = sample_map()
    fc = vector_map_to_geojson(vmap, PROJECTOR, {"run": "2026-12-13"})
    assert all(f["properties"]["run"] == "2026-12-13" for f in fc["features"])
    fc = vector_map_to_geojson(vmap, PROJECTOR, [{"id": i} for i in range(4)])
    assert [f["properties"]["id"] for f in fc["features"]] == [0, 1, 2, 3]
    fc = vector_map_to_geojson(vmap, PROJECTOR, lambda i, e: {"n_vertices": len(e.xy_m), "i": i})
    assert [f["properties"]["n_vertices"] for f in fc["features"]] == [3, 2, 4, 4]
    with pytest.raises(ValueError, match="3 entries for 4 elements"):
        vector_map_to_geojson(vmap, PROJECTOR, [{}] * 3)
    with pytest.raises(ValueError, match="must not redefine"):
        vector_map_to_geojson(vmap, PROJECTOR, {"category": "x"})
    with pytest.raises(ValueError, match="must not redefine"):
        vector_map_to_geojson(vmap, PROJECTOR, lambda i, e: {"score": 0.0})


def test_map_crs_mismatch() -> None:
    with pytest.raises(ValueError, match="not the projector's"):
        vector_map_to_geojson(VectorMap("EPSG:32631"), PROJECTOR)


def test_read_confidence_multi_geometries_and_single_feature() -> None:
    line = [[LON, LAT], [LON + 1e-4, LAT]]
    fc = {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "geometry": {
                    "type": "MultiLineString",
                    "coordinates": [line, [[LON, LAT + 1e-4], [LON + 1e-4, LAT + 1e-4]]],
                },
                "properties": {"category": "divider", "confidence": 0.25, "other": "ignored"},
            },
            {
                "type": "Feature",
                "geometry": {
                    "type": "MultiPolygon",
                    "coordinates": [[[[LON, LAT], [LON + 1e-4, LAT], [LON + 1e-4, LAT + 5e-5], [LON, LAT]]]],
                },
                "properties": {"category": "ped_crossing"},
            },
        ],
    }
    vmap = vector_map_from_geojson(fc, PROJECTOR, name="in")
    assert vmap.name == "in"
    assert [(e.category, e.score, len(e.xy_m)) for e in vmap.elements] == [
        (Category.DIVIDER, 0.25, 2),
        (Category.DIVIDER, 0.25, 2),
        (Category.PED_CROSSING, 1.0, 3),
    ]
    np.testing.assert_allclose(vmap.elements[0].xy_m, PROJECTOR.xy_m_from_lonlat(np.array(line)), atol=1e-9)
    single = vector_map_from_geojson(fc["features"][0], PROJECTOR)
    assert len(single.elements) == 2


def _fc(geometry: Any, **props: Any) -> dict[str, Any]:
    return {"type": "FeatureCollection", "features": [{"type": "Feature", "geometry": geometry, "properties": props}]}


LINE = {"type": "LineString", "coordinates": [[LON, LAT], [LON + 1e-4, LAT]]}


@pytest.mark.parametrize(
    ("obj", "reason"),
    [
        (_fc(LINE), "missing field 'properties.category'"),
        (_fc(LINE, category="lane"), "category 'lane' is not one of ped_crossing, divider, boundary"),
        (_fc(LINE, category="ped_crossing"), "ped_crossing needs a Polygon or MultiPolygon geometry, got LineString"),
        (_fc({"type": "Point", "coordinates": [LON, LAT]}, category="divider"), "got Point"),
        (_fc(None, category="divider"), "missing field 'geometry'"),
        (_fc({"type": "LineString", "coordinates": [[LON, LAT], [LON, LAT]]}, category="divider"), "too few points"),
        (_fc({"type": "LineString", "coordinates": [[LON, LAT], [200.0, LAT]]}, category="divider"), "outside lon"),
        (
            _fc({"type": "LineString", "coordinates": [[LON, LAT], [float("inf"), LAT]]}, category="boundary"),
            "NaN or inf",
        ),
        (_fc({"type": "LineString", "coordinates": "nope"}, category="boundary"), "wrong type"),
        (_fc(LINE, category="divider", score=1.01), "outside [0, 1]"),
        (
            _fc(
                {
                    "type": "Polygon",
                    "coordinates": [[[LON, LAT], [LON + 1e-4, LAT + 1e-4], [LON + 1e-4, LAT], [LON, LAT + 1e-4]]],
                },
                category="ped_crossing",
            ),
            "invalid polygon: Self-intersection",
        ),
        (
            {"type": "FeatureCollection", "features": [{"type": "Feature", "geometry": LINE}]},
            "missing field 'properties'",
        ),
        ({"type": "FeatureCollection", "features": [42]}, "expected a GeoJSON Feature"),
        ({"type": "FeatureCollection"}, "needs a 'features' list"),
        ({"type": "LineString", "coordinates": []}, "expected a FeatureCollection or Feature"),
    ],
)
def test_bad_map_features(obj: dict[str, Any], reason: str) -> None:
    with pytest.raises(GeoJSONError) as info:
        vector_map_from_geojson(obj, PROJECTOR)
    assert reason in info.value.reason
    assert info.value.file == "<memory>"


def test_bad_map_files(tmp_path: Path) -> None:
    path = tmp_path / "m.geojson"
    for content, reason in [
        (b"", "empty file"),
        (b"{nope", "not JSON"),
        (b"[1]", "got list"),
        (b"\xff\xfe{", "not UTF-8"),
    ]:
        path.write_bytes(content)
        with pytest.raises(GeoJSONError, match=reason) as info:
            vector_map_from_geojson(path, PROJECTOR)
        assert info.value.file == str(path)
    path.write_text(json.dumps(_fc(LINE, category="lane")), encoding="utf-8")
    with pytest.raises(GeoJSONError) as info:
        vector_map_from_geojson(path, PROJECTOR)
    assert str(info.value) == f"{path}: feature 0: category 'lane' is not one of ped_crossing, divider, boundary"
    clone = pickle.loads(pickle.dumps(info.value))
    assert (clone.file, clone.feature_index, clone.reason) == (info.value.file, 0, info.value.reason)


# --------------------------------------------------------------------------- regions


def _box(lon: float, lat: float, dlon: float, dlat: float) -> list[list[float]]:
    return [[lon, lat], [lon + dlon, lat], [lon + dlon, lat + dlat], [lon, lat + dlat], [lon, lat]]


def _geodesic_area_m2(ring: list[list[float]]) -> float:
    xy = np.asarray(ring)
    area, _ = GEOD.polygon_area_perimeter(xy[:, 0], xy[:, 1])
    return abs(area)


def test_region_polygon_feature_area(tmp_path: Path) -> None:
    ring = _box(8.40, 49.00, 0.02, 0.01)  # about 1.5 km x 1.1 km
    path = tmp_path / "region.geojson"
    path.write_text(
        json.dumps({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]}, "properties": {}})
    )
    region = read_region_geojson(path, PROJECTOR)
    assert isinstance(region, shapely.Polygon) and region.is_valid
    # grid area = ground area * k^2 with the UTM scale factor k in [0.9996, 1.0004]: tolerance 1e-3 relative
    assert region.area == pytest.approx(_geodesic_area_m2(ring), rel=1e-3)
    # densified before projection: no edge is longer than ~11 m
    edges = np.diff(shapely.get_coordinates(region.exterior), axis=0)
    assert np.hypot(*edges.T).max() < 12.0
    inside = PROJECTOR.xy_m_from_lonlat(np.array([[8.41, 49.005]]))[0]
    outside = PROJECTOR.xy_m_from_lonlat(np.array([[8.43, 49.005]]))[0]
    assert region.contains(shapely.Point(inside)) and not region.contains(shapely.Point(outside))


def test_region_collection_union_holes_and_bare_geometry() -> None:
    a, b = _box(8.40, 49.00, 0.01, 0.01), _box(8.45, 49.00, 0.01, 0.01)
    fc = {
        "type": "FeatureCollection",
        "features": [
            {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [a]}, "properties": {}},
            {"type": "Feature", "geometry": {"type": "MultiPolygon", "coordinates": [[b]]}, "properties": {}},
        ],
    }
    region = read_region_geojson(fc, PROJECTOR)
    assert isinstance(region, shapely.MultiPolygon) and len(region.geoms) == 2
    holed = read_region_geojson(
        {"type": "Polygon", "coordinates": [a, _box(8.402, 49.002, 0.002, 0.002)[::-1]]}, PROJECTOR
    )
    assert len(holed.interiors) == 1
    hole_centre = PROJECTOR.xy_m_from_lonlat(np.array([[8.403, 49.003]]))[0]
    assert not holed.contains(shapely.Point(hole_centre))
    with_z = read_region_geojson({"type": "Polygon", "coordinates": [[[*p, 100.0] for p in a]]}, PROJECTOR)
    assert not with_z.has_z


@pytest.mark.parametrize(
    ("obj", "reason"),
    [
        (
            {"type": "LineString", "coordinates": [[8.4, 49.0], [8.5, 49.0]]},
            "must be a Polygon or MultiPolygon, got LineString",
        ),
        ({"type": "Feature", "geometry": None, "properties": {}}, "must be a Polygon or MultiPolygon"),
        ({"type": "FeatureCollection", "features": []}, "has no features"),
        ({"type": "Polygon", "coordinates": []}, "empty"),
        (
            {"type": "Polygon", "coordinates": [[[8.4, 49.0], [8.5, 49.1], [8.5, 49.0], [8.4, 49.1], [8.4, 49.0]]]},
            "Self-intersection",
        ),
        ({"type": "Polygon", "coordinates": [_box(8.4, 89.5, 0.1, 1.0)]}, "outside lon"),
        ({"type": "Polygon", "coordinates": "x"}, "bad Polygon coordinates"),
    ],
)
def test_bad_regions(obj: dict[str, Any], reason: str) -> None:
    with pytest.raises(GeoJSONError, match=reason):
        read_region_geojson(obj, PROJECTOR)


def test_bad_region_feature_index() -> None:
    fc = {
        "type": "FeatureCollection",
        "features": [
            {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [_box(8.4, 49.0, 0.01, 0.01)]}},
            {"type": "Feature", "geometry": {"type": "Point", "coordinates": [8.4, 49.0]}},
        ],
    }
    with pytest.raises(GeoJSONError) as info:
        read_region_geojson(fc, PROJECTOR)
    assert info.value.feature_index == 1


def test_write_geojson_atomic(tmp_path: Path) -> None:
    path = tmp_path / "out.geojson"
    write_geojson({"type": "FeatureCollection", "features": []}, path)
    assert json.loads(path.read_text()) == {"type": "FeatureCollection", "features": []}
    with pytest.raises(ValueError):
        write_geojson({"bad": float("nan")}, path)
    assert json.loads(path.read_text()) == {"type": "FeatureCollection", "features": []}
    assert [p.name for p in tmp_path.iterdir()] == ["out.geojson"]
