"""Tests for pipeline.ingest.records: the canonical record of both tour kinds and its content hash."""

from __future__ import annotations

import copy
import json

from pipeline.core.tours import GeoTour
from pipeline.ingest.geojson_tours import parse_geo_tours
from pipeline.ingest.gnmap_tour import parse_tour
from pipeline.ingest.records import tour_content_sha256, tour_record
from tests.pipeline.ingest.tour_samples import geo_tour, make_tour, pose_tour


def test_content_hash() -> None:
    obj = make_tour()
    digest = tour_content_sha256(obj)
    assert len(digest) == 64 and int(digest, 16) >= 0
    reordered = json.loads(json.dumps(obj, indent=3, sort_keys=True))
    reordered = dict(reversed(list(reordered.items())))
    assert tour_content_sha256(reordered) == digest
    changed = copy.deepcopy(obj)
    changed["frames"][0]["elements"][0]["score"] = 0.86
    assert tour_content_sha256(changed) != digest
    assert tour_content_sha256(parse_tour(obj)) == digest  # canonical record -> same hash as its Tour
    # Known value: sorted keys, no whitespace, UTF-8 (pins the canonical form for the database).
    import hashlib

    assert tour_content_sha256({"b": 1, "a": "é"}) == hashlib.sha256('{"a":"é","b":1}'.encode()).hexdigest()


def test_tour_record_round_trips_through_its_own_format() -> None:
    tour = pose_tour((8.4, 49.0), (8.4001, 49.0))
    record = tour_record(tour)
    assert record["tour_id"] == "tour-1" and tour_record(parse_tour(record)) == record
    geo = geo_tour((8.4, 49.0), (8.4001, 49.0))
    record = tour_record(geo)
    assert record["type"] == "FeatureCollection"
    (parsed,) = parse_geo_tours(record)
    assert isinstance(parsed, GeoTour) and tour_record(parsed) == record
