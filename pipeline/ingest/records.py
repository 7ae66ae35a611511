"""A tour's canonical record, the one the database stores verbatim, and its content hash.

Either format's record: ``gnmap-tour/1`` JSON for a :class:`~pipeline.core.tours.Tour`, a
GeoJSON FeatureCollection for a :class:`~pipeline.core.tours.GeoTour`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

from pipeline.core.tours import GeoTour, Tour
from pipeline.ingest.geojson_tours import geo_tour_to_geojson, parse_geo_tours
from pipeline.ingest.gnmap_tour import parse_tour, tour_to_json


def tour_record(tour: Tour | GeoTour) -> dict[str, Any]:
    """The canonical record stored verbatim (and hashed): gnmap-tour/1 JSON or a GeoJSON tour."""
    return tour_to_json(tour) if isinstance(tour, Tour) else geo_tour_to_geojson(tour)


def parse_tour_record(raw: str) -> Tour | GeoTour:
    """A stored record (:func:`tour_record`, as JSON text) back as its tour. The plausibility
    limits are not applied again: the record passed those of its ingest."""
    obj = json.loads(raw)
    if obj.get("type") == "FeatureCollection":
        return parse_geo_tours(obj, limits=None)[0]
    return parse_tour(obj, limits=None)


def tour_content_sha256(obj: Mapping[str, Any] | Tour | GeoTour) -> str:
    """Hex SHA-256 of a record's canonical JSON (sorted keys, no whitespace, UTF-8).

    A mapping is hashed as given (so ``1`` and ``1.0`` differ, and non-finite numbers hash as
    the tokens ``NaN``/``Infinity``); a :class:`Tour` is hashed as :func:`tour_to_json` of it and a
    :class:`GeoTour` as :func:`geo_tour_to_geojson` of it, i.e. by their normalised content.
    """
    if isinstance(obj, Tour | GeoTour):
        obj = tour_record(obj)
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def observation_sha256(record: Mapping[str, Any]) -> str:
    """Hex SHA-256 of a record (:func:`tour_record`) without its tour ids, canonical JSON as
    :func:`tour_content_sha256`: the same vehicle, start time and content resubmitted under a new
    id hashes the same (a duplicate, counted once)."""
    text = json.dumps(_without_ids(record), sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _without_ids(obj: Any) -> Any:
    """``obj`` with every ``tour_id`` key dropped, at any depth (a GeoJSON tour repeats it per feature)."""
    if isinstance(obj, Mapping):
        return {k: _without_ids(v) for k, v in obj.items() if k != "tour_id"}
    if isinstance(obj, list):
        return [_without_ids(v) for v in obj]
    return obj
