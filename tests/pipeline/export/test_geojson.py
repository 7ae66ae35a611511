"""Tests for pipeline.export.geojson: release exports as GeoJSON (RFC 7946).

Tolerance: coordinates carry 9 decimals (about 0.1 mm), so lon/lat round trips are checked to 1 mm.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely

import pipeline.export.features as features_module
from pipeline.core.elements import CATEGORIES
from pipeline.export.geojson import export_geojson, feature_collection
from pipeline.ingest.geojson_maps import vector_map_from_geojson
from tests.pipeline.export.conftest import LAT, LON, PROJECTOR, release


def _shoelace(ring: np.ndarray) -> float:
    x, y = ring[:-1, 0], ring[:-1, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def test_geojson_export(tmp_path: Path) -> None:
    features = release(release_id=12)
    path = tmp_path / "release.geojson"
    assert export_geojson(features, PROJECTOR, path) == len(features)
    fc = json.loads(path.read_text(encoding="utf-8"))
    assert fc["type"] == "FeatureCollection" and "crs" not in fc  # RFC 7946: WGS84 implied
    assert len(fc["features"]) == len(features)
    counts = {c.value: sum(f["properties"]["category"] == c.value for f in fc["features"]) for c in CATEGORIES}
    assert counts == {"ped_crossing": 2, "divider": 2, "boundary": 2}
    for out, f in zip(fc["features"], features, strict=True):
        props = out["properties"]
        assert {"category", "feature_id", "release", "n_tours", "confidence"} <= set(props)
        assert props["category"] == f.element.category.value and props["feature_id"] == f.feature_id
        assert props["release"] == 12 and props["n_tours"] == f.n_tours
        assert props["confidence"] == props["score"] == f.confidence
        geometry = out["geometry"]
        if f.element.category.is_polygon:
            assert geometry["type"] == "Polygon" and len(geometry["coordinates"]) == 1
            ring = np.array(geometry["coordinates"][0])
            np.testing.assert_array_equal(ring[0], ring[-1])  # closed
            assert len(ring) == len(f.element.xy_m) + 1
            assert _shoelace(ring) > 0.0  # counter-clockwise in lon/lat
        else:
            assert geometry["type"] == "LineString"
            ring = np.array(geometry["coordinates"])
        assert (np.abs(ring[:, 0]) <= 180.0).all() and (np.abs(ring[:, 1]) <= 90.0).all()
        np.testing.assert_allclose(ring.mean(axis=0), [LON, LAT], atol=1e-3)  # within ~100 m
        decimals = [len(repr(v).split(".")[-1]) for v in ring.ravel().tolist()]
        assert max(decimals) <= 9

    back = vector_map_from_geojson(path, PROJECTOR)
    for e, f in zip(back.elements, features, strict=True):
        assert e.category is f.element.category and e.score == f.confidence
        if f.element.category.is_polygon:  # the ring may come back reversed (counter-clockwise)
            assert len(e.xy_m) == len(f.element.xy_m)
            assert shapely.hausdorff_distance(shapely.LinearRing(e.xy_m), shapely.LinearRing(f.element.xy_m)) < 1e-3
        else:
            np.testing.assert_allclose(e.xy_m, f.element.xy_m, rtol=0.0, atol=1e-3)


def test_geojson_empty_and_batched(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "empty.geojson"
    assert export_geojson(iter([]), PROJECTOR, path) == 0
    assert json.loads(path.read_text(encoding="utf-8")) == {"type": "FeatureCollection", "features": []}

    monkeypatch.setattr(features_module, "BATCH_SIZE", 4)
    features = release()
    batched = tmp_path / "batched.geojson"
    assert export_geojson((f for f in features), PROJECTOR, batched) == len(features)
    monkeypatch.setattr(features_module, "BATCH_SIZE", 4096)
    whole = tmp_path / "whole.geojson"
    export_geojson(features, PROJECTOR, whole)
    assert batched.read_bytes() == whole.read_bytes()


def test_geojson_failure_is_atomic(tmp_path: Path) -> None:
    path = tmp_path / "release.geojson"
    path.write_text("previous", encoding="utf-8")
    features = release()
    with pytest.raises(ValueError, match="duplicate feature_id"):
        export_geojson([*features, features[-1]], PROJECTOR, path)
    assert path.read_text(encoding="utf-8") == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["release.geojson"]


def test_feature_collection_matches_the_file_and_adds_extra_properties(tmp_path: Path) -> None:
    features = release(release_id=3)
    export_geojson(features, PROJECTOR, tmp_path / "r.geojson")
    on_disk = json.loads((tmp_path / "r.geojson").read_text(encoding="utf-8"))
    in_memory = feature_collection(features, PROJECTOR, {"f-1": {"kind": "moved"}})
    assert in_memory["features"][1]["properties"].pop("kind") == "moved"
    assert in_memory == on_disk
    assert feature_collection([], PROJECTOR) == {"type": "FeatureCollection", "features": []}
    with pytest.raises(ValueError, match="duplicate"):
        feature_collection([features[0], features[0]], PROJECTOR)
