"""Map release export as RFC 7946 GeoJSON: a FeatureCollection in WGS84 lon/lat degrees.

Written feature by feature through :func:`pipeline.ingest.geojson_maps.vector_map_to_geojson` (bounded
memory), atomically. ``docs/exports.md`` documents the file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from pipeline.core.elements import MapElement, VectorMap
from pipeline.core.files import atomic_write
from pipeline.core.projection import Projector
from pipeline.export.features import ExportFeature, batches
from pipeline.ingest.geojson_maps import vector_map_to_geojson


def export_geojson(
    features: Iterable[ExportFeature], projector: Projector, path: str | os.PathLike[str], *, decimals: int = 9
) -> int:
    """Write a release as an RFC 7946 FeatureCollection in WGS84 lon/lat degrees.

    Each feature carries the properties ``category``, ``feature_id``, ``release``, ``n_tours``,
    ``n_sensed``, ``confidence`` and ``score``
    (:func:`~pipeline.ingest.geojson_maps.vector_map_to_geojson` always writes it; here it equals
    ``confidence``, so readers of either name agree). Features are converted and
    written in batches of :data:`~pipeline.export.features.BATCH_SIZE`, so memory does not grow with the release when
    ``features`` is a generator. The file appears whole (temporary file, then rename) or not at all.

    Args:
        features: the release, in the region's metric CRS (the projector's).
        projector: the region's projector.
        path: the output file (``.geojson``).
        decimals: decimal places of the coordinates (>= 7; 9 keeps a round trip below 1 mm).

    Returns:
        The number of features written.

    Raises:
        ValueError: duplicate ``feature_id`` (nothing is written).
    """
    ids: set[str] = set()
    count = 0
    with atomic_write(path) as tmp, tmp.open("w", encoding="utf-8", newline="\n") as out:
        out.write('{"type":"FeatureCollection","features":[')
        for batch in batches(features, ids):
            for feature in geojson_features(batch, projector, decimals=decimals):
                out.write(("," if count else "") + _dumps(feature))
                count += 1
        out.write("]}\n")
    return count


def feature_collection(
    features: Iterable[ExportFeature],
    projector: Projector,
    extra_properties: Mapping[str, Mapping[str, Any]] | None = None,
    *,
    decimals: int = 9,
) -> dict[str, Any]:
    """The features as one in-memory RFC 7946 FeatureCollection (lon/lat degrees), properties as
    :func:`export_geojson` writes them plus ``extra_properties[feature_id]`` where given (for a
    page that shows a release, not for a file). Raises ``ValueError`` on a duplicate id."""
    extra = extra_properties or {}
    out: list[dict[str, Any]] = []
    for batch in batches(features, set()):
        for f, feature in zip(batch, geojson_features(batch, projector, decimals=decimals), strict=True):
            feature["properties"].update(extra.get(f.feature_id, {}))
            out.append(feature)
    return {"type": "FeatureCollection", "features": out}


def geojson_features(
    batch: Sequence[ExportFeature], projector: Projector, *, decimals: int = 9
) -> list[dict[str, Any]]:
    """One batch of features (region CRS metres) as GeoJSON Feature objects in lon/lat degrees
    with the properties of :func:`export_geojson`."""
    vmap = VectorMap(projector.crs, [MapElement(f.element.category, f.element.xy_m, f.confidence) for f in batch])
    props = [
        {
            "feature_id": f.feature_id,
            "release": f.release_id,
            "n_tours": f.n_tours,
            "n_sensed": f.n_sensed,
            "confidence": f.confidence,
        }
        for f in batch
    ]
    return list(vector_map_to_geojson(vmap, projector, props, decimals=decimals)["features"])


def _dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
