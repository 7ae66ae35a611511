"""Georeferenced tours: GeoJSON FeatureCollections (RFC 7946, lon/lat degrees) of map elements
grouped by ``tour_id`` (the contract is in ``docs/tour-format.md``).

* :func:`parse_geo_tours` reads them into :class:`pipeline.core.tours.GeoTour` records (which
  :func:`pipeline.core.projection.project_to_world` turns into a :class:`pipeline.core.tours.WorldTour`);
* :func:`geo_tour_to_geojson` is the inverse;
* :func:`elements_from_feature` reads one feature's element(s); it is public because
  :mod:`pipeline.ingest.geojson_maps` applies the same rules to map layers.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.core.elements import Category, FloatArray
from pipeline.core.tours import GeoTour, LonLatElement
from pipeline.ingest.element_checks import (
    clean_element_vertices,
    parse_category,
    parse_identifier,
    parse_score,
    parse_timestamp_text,
    parse_vertices,
    required_field,
)
from pipeline.ingest.errors import TourFormatError
from pipeline.ingest.limits import DEFAULT_LIMITS, InputLimits


def elements_from_feature(feature: object) -> list[LonLatElement]:
    """The element(s) of one GeoJSON Feature (lon/lat degrees), validated.

    The feature needs a ``category`` property; the geometry must be a LineString or
    MultiLineString for dividers and boundaries, a Polygon or MultiPolygon without holes for
    crossings (multi-geometries give one element per part). ``score`` (or ``confidence``) is
    optional, default 1.0. Polygon rings may or may not repeat their first position.

    Raises:
        ValueError: with the reason.
    """
    if not isinstance(feature, Mapping) or feature.get("type") != "Feature":
        raise ValueError("wrong type: expected a GeoJSON Feature object")
    props = feature.get("properties")
    if not isinstance(props, Mapping):
        raise ValueError("missing field 'properties'" if props is None else "wrong type: properties must be an object")
    if "category" not in props:
        raise ValueError("missing field 'properties.category'")
    category = parse_category(props["category"])
    score = parse_score(props.get("score"), "score")
    if "confidence" in props:
        confidence = parse_score(props["confidence"], "confidence")
        if "score" in props and confidence != score:
            raise ValueError(f"score {score!r} and confidence {confidence!r} disagree")
        score = confidence
    parts = _geometry_parts(feature.get("geometry"), category)
    return [LonLatElement(category, lonlat, score) for lonlat in parts]


def _geometry_parts(geometry: object, category: Category) -> list[FloatArray]:
    if geometry is None:
        raise ValueError("missing field 'geometry'")
    if not isinstance(geometry, Mapping) or not isinstance(geometry.get("type"), str):
        raise ValueError("wrong type: geometry must be a GeoJSON geometry object")
    kind = geometry["type"]
    single, multi = ("Polygon", "MultiPolygon") if category.is_polygon else ("LineString", "MultiLineString")
    if kind not in (single, multi):
        raise ValueError(f"{category.value} needs a {single} or {multi} geometry, got {kind}")
    if "coordinates" not in geometry:
        raise ValueError("missing field 'geometry.coordinates'")
    coords = geometry["coordinates"]
    if kind == multi:
        if not isinstance(coords, list) or not coords:
            raise ValueError(f"wrong type: {kind} coordinates must be a non-empty list")
        members = coords
    else:
        members = [coords]
    parts: list[FloatArray] = []
    for i, member in enumerate(members):
        label = f"part {i}" if kind == multi else "coordinates"
        if category.is_polygon:
            if not isinstance(member, list) or not member:
                raise ValueError(f"wrong type: {label} must be a non-empty list of rings")
            if len(member) > 1:
                raise ValueError(f"invalid polygon: a ped_crossing has no holes, {label} has {len(member) - 1}")
            member = member[0]
        lonlat = parse_vertices(member, label, allow_z=True)
        _check_lonlat_range(lonlat, label)
        parts.append(clean_element_vertices(category, lonlat))
    return parts


def _check_lonlat_range(lonlat: FloatArray, name: str) -> None:
    bad = (np.abs(lonlat[:, 0]) > 180.0) | (np.abs(lonlat[:, 1]) > 90.0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name} point {i} ({float(lonlat[i, 0])!r}, {float(lonlat[i, 1])!r}) is outside lon [-180, 180],"
            " lat [-90, 90]"
        )


def parse_geo_tours(
    obj: object, *, file: str = "<memory>", line: int | None = None, limits: InputLimits | None = DEFAULT_LIMITS
) -> list[GeoTour | TourFormatError]:
    """Georeferenced tours from a GeoJSON FeatureCollection (RFC 7946, lon/lat degrees).

    Features are grouped by their ``tour_id`` property (in order of first appearance); each
    feature is read by :func:`elements_from_feature`. One bad feature makes its whole tour a
    :class:`TourFormatError` (with the feature index); a feature without a usable ``tour_id``
    is an error of its own. ``vehicle_id`` and ``started_at`` properties are optional but must
    agree across a tour's features. ``limits``: as for :func:`pipeline.ingest.gnmap_tour.parse_tour`.
    """
    context: dict[str, Any] = {"file": file, "line": line}
    if not isinstance(obj, Mapping) or obj.get("type") != "FeatureCollection":
        return [TourFormatError("wrong type: expected a GeoJSON FeatureCollection", **context)]
    features = obj.get("features")
    if not isinstance(features, list):
        reason = "missing field 'features'" if features is None else "wrong type: features must be a list"
        return [TourFormatError(reason, **context)]
    if not features:
        return [TourFormatError("FeatureCollection has no features", **context)]
    results: list[GeoTour | TourFormatError] = []
    groups: dict[str, list[tuple[int, Mapping[str, Any]]]] = {}
    for i, feature in enumerate(features):
        props = feature.get("properties") if isinstance(feature, Mapping) else None
        try:
            if not isinstance(props, Mapping):
                raise ValueError("wrong type: expected a GeoJSON Feature with properties")
            tour_id = parse_identifier(required_field(props, "tour_id", "properties.tour_id"), "tour_id")
        except ValueError as exc:
            results.append(TourFormatError(str(exc), feature_index=i, **context))
            continue
        groups.setdefault(tour_id, []).append((i, feature))
    for tour_id, members in groups.items():
        results.append(_geo_tour(tour_id, members, context, limits))
    return results


def _geo_tour(
    tour_id: str, members: list[tuple[int, Mapping[str, Any]]], context: dict[str, Any], limits: InputLimits | None
) -> GeoTour | TourFormatError:
    elements: list[LonLatElement] = []
    meta: dict[str, str] = {}
    for i, feature in members:
        try:
            found = elements_from_feature(feature)
            if limits is not None:
                for e in found:
                    limits.check_element(e.category, e.lonlat_deg, lonlat=True)
            elements.extend(found)
            props = feature["properties"]
            for key in ("vehicle_id", "started_at"):
                if key not in props:
                    continue
                value = (
                    parse_identifier(props[key], key) if key == "vehicle_id" else parse_timestamp_text(props[key], key)
                )
                if meta.setdefault(key, value) != value:
                    raise ValueError(f"{key} {value!r} differs from {meta[key]!r} of the tour's first feature")
        except ValueError as exc:
            return TourFormatError(str(exc), tour_id=tour_id, feature_index=i, **context)
    return GeoTour(tour_id, meta.get("vehicle_id", ""), meta.get("started_at", ""), tuple(elements))


def geo_tour_to_geojson(tour: GeoTour) -> dict[str, Any]:
    """A FeatureCollection (one feature per element) that :func:`parse_geo_tours` reads back."""
    features = []
    for e in tour.elements:
        coords = e.lonlat_deg.tolist()
        geometry = (
            {"type": "Polygon", "coordinates": [[*coords, coords[0]]]}
            if e.category.is_polygon
            else {
                "type": "LineString",
                "coordinates": coords,
            }
        )
        props: dict[str, Any] = {"category": e.category.value, "tour_id": tour.tour_id, "score": float(e.score)}
        if tour.vehicle_id:
            props["vehicle_id"] = tour.vehicle_id
        if tour.started_at:
            props["started_at"] = tour.started_at
        features.append({"type": "Feature", "geometry": geometry, "properties": props})
    return {"type": "FeatureCollection", "features": features}
