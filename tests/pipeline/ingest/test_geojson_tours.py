"""Tests for pipeline.ingest.geojson_tours: GeoJSON tours grouped by tour_id, validated, and written back."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.core.elements import Category
from pipeline.core.tours import GeoTour
from pipeline.ingest.errors import TourFormatError
from pipeline.ingest.geojson_tours import geo_tour_to_geojson, parse_geo_tours
from pipeline.ingest.reader import iter_tour_file
from pipeline.ingest.records import tour_content_sha256
from tests.pipeline.ingest.tour_samples import LAT, LON, geo_collection, geo_feature, lonlat_square


def test_geo_tours_grouped_and_validated() -> None:
    results = parse_geo_tours(geo_collection(), file="geo.json")
    errors = [r for r in results if isinstance(r, TourFormatError)]
    tours = [r for r in results if isinstance(r, GeoTour)]
    assert [t.tour_id for t in tours] == ["g1"]
    g1 = tours[0]
    assert g1.vehicle_id == "veh1" and g1.started_at == ""
    assert [e.category for e in g1.elements] == [Category.DIVIDER] + [Category.BOUNDARY] * 2 + [
        Category.PED_CROSSING
    ] * 2
    assert [e.score for e in g1.elements] == [0.9, 0.4, 0.4, 1.0, 1.0]
    assert g1.elements[2].lonlat_deg.shape == (2, 2)  # altitude dropped
    assert g1.elements[3].lonlat_deg.shape == (4, 2)  # closing repeat dropped
    by_reason = {e.feature_index: e for e in errors}
    assert by_reason[5].tour_id is None and "missing field 'properties.tour_id'" in by_reason[5].reason
    assert by_reason[4].tour_id == "g2" and "invalid polygon" in by_reason[4].reason  # whole tour g2 rejected
    assert str(by_reason[4]).startswith("geo.json: tour 'g2' feature 4: invalid polygon")


@pytest.mark.parametrize(
    ("feature", "reason"),
    [
        (
            geo_feature("t", "divider", {"type": "Polygon", "coordinates": [lonlat_square(LON, LAT, 1e-4)]}),
            "needs a LineString",
        ),
        (
            geo_feature("t", "ped_crossing", {"type": "LineString", "coordinates": [[LON, LAT], [LON, LAT + 1e-4]]}),
            "needs a Polygon",
        ),
        (
            geo_feature("t", "lane", {"type": "LineString", "coordinates": [[LON, LAT], [LON, LAT + 1e-4]]}),
            "is not one of",
        ),
        (geo_feature("t", "divider", {"type": "LineString", "coordinates": [[LON, LAT], [LON, 91.0]]}), "outside lon"),
        (geo_feature("t", "divider", {"type": "LineString", "coordinates": [[LON, LAT], [LON, float("nan")]]}), "NaN"),
        (geo_feature("t", "divider", {"type": "LineString", "coordinates": [[LON, LAT]]}), "too few points"),
        (geo_feature("t", "divider", None), "missing field 'geometry'"),  # type: ignore[arg-type]
        (
            geo_feature(
                "t",
                "ped_crossing",
                {"type": "Polygon", "coordinates": [lonlat_square(LON, LAT, 1e-4), lonlat_square(LON, LAT, 1e-5)]},
            ),
            "no holes",
        ),
        (
            geo_feature(
                "t", "divider", {"type": "LineString", "coordinates": [[LON, LAT], [LON, LAT + 1e-4]]}, score=2
            ),
            "outside [0, 1]",
        ),
        (
            geo_feature(
                "t",
                "divider",
                {"type": "LineString", "coordinates": [[LON, LAT], [LON, LAT + 1e-4]]},
                score=0.5,
                confidence=0.6,
            ),
            "disagree",
        ),
        (
            geo_feature(
                "t",
                "divider",
                {"type": "LineString", "coordinates": [[LON, LAT], [LON, LAT + 1e-4]]},
                started_at="noon",
            ),
            "ISO 8601",
        ),
    ],
)
def test_bad_geo_features(feature: dict[str, Any], reason: str) -> None:
    (err,) = parse_geo_tours({"type": "FeatureCollection", "features": [feature]})
    assert isinstance(err, TourFormatError) and reason in err.reason and err.feature_index == 0


def test_geo_collection_level_errors() -> None:
    (err,) = parse_geo_tours({"type": "FeatureCollection", "features": []})
    assert isinstance(err, TourFormatError) and "no features" in err.reason
    (err,) = parse_geo_tours({"type": "FeatureCollection"})
    assert isinstance(err, TourFormatError) and "missing field 'features'" in err.reason
    (err,) = parse_geo_tours({"type": "Feature"})
    assert isinstance(err, TourFormatError) and "FeatureCollection" in err.reason


def test_geo_tours_from_file_and_hash(tmp_path: Path) -> None:
    path = tmp_path / "geo.geojson"
    path.write_text(json.dumps(geo_collection(), indent=1), encoding="utf-8")
    results = list(iter_tour_file(path))
    (g1,) = [r for r in results if isinstance(r, GeoTour)]
    assert sum(isinstance(r, TourFormatError) for r in results) == 2
    (again,) = [r for r in parse_geo_tours(geo_tour_to_geojson(g1)) if isinstance(r, GeoTour)]
    for a, b in zip(again.elements, g1.elements, strict=True):
        assert a.category is b.category and a.score == b.score
        np.testing.assert_array_equal(a.lonlat_deg, b.lonlat_deg)
    assert tour_content_sha256(again) == tour_content_sha256(g1)
