"""Map layers and regions as RFC 7946 GeoJSON (WGS84 lon/lat degrees, lon first).

* :func:`vector_map_to_geojson`: a :class:`pipeline.core.elements.VectorMap` (region CRS metres) ->
  FeatureCollection; one feature per element with properties ``category`` and ``score``;
  LineString for dividers and boundaries, Polygon (closed ring, counter-clockwise exterior)
  for crossings; coordinates rounded to ``decimals`` (9 by default: 0.1 mm).
* :func:`vector_map_from_geojson`: the inverse (also reads ``confidence`` as the score and
  splits MultiLineString / MultiPolygon features into one element per part).
* :func:`read_region_geojson`: a ``--region`` file (Polygon/MultiPolygon feature, collection or
  bare geometry) -> a shapely polygon in CRS metres.

Element geometry follows the same rules as tours (:func:`pipeline.ingest.geojson_tours.elements_from_feature`).
Straight GeoJSON edges are straight in lon/lat; map elements are densely sampled, so their
vertices are projected as they are, while region outlines are densified before projection.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyproj
import shapely
import shapely.geometry

from pipeline.core.elements import MapElement, VectorMap
from pipeline.core.files import atomic_write
from pipeline.core.geometry import oriented_ring
from pipeline.core.projection import Projector, lonlat_elements_to_xy_m
from pipeline.core.tours import LonLatElement
from pipeline.ingest.geojson_tours import elements_from_feature

#: Per-feature extra properties: one mapping for all, one per element, or ``f(index, element)``.
ExtraProperties = Mapping[str, Any] | Sequence[Mapping[str, Any]] | Callable[[int, MapElement], Mapping[str, Any]]
#: Longest edge of a region outline before projection, degrees (about 11 m of latitude).
REGION_MAX_EDGE_DEG = 1e-4
_RESERVED_PROPERTIES = frozenset({"category", "score"})


class GeoJSONError(ValueError):
    """A GeoJSON map or region file that cannot be used.

    Attributes:
        file: the file name as given (``"<memory>"`` for in-memory objects).
        feature_index: 0-based feature index, ``None`` for file-level errors.
        reason: what is wrong.
    """

    def __init__(self, reason: str, *, file: str = "<memory>", feature_index: int | None = None) -> None:
        self.reason = reason
        self.file = file
        self.feature_index = feature_index
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = self.file if self.feature_index is None else f"{self.file}: feature {self.feature_index}"
        return f"{where}: {self.reason}"

    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild_error, (self.reason, self.file, self.feature_index))


def _rebuild_error(reason: str, file: str, feature_index: int | None) -> GeoJSONError:
    return GeoJSONError(reason, file=file, feature_index=feature_index)


def vector_map_to_geojson(
    vmap: VectorMap, projector: Projector, properties: ExtraProperties | None = None, *, decimals: int = 9
) -> dict[str, Any]:
    """A map as an RFC 7946 FeatureCollection in lon/lat degrees.

    Args:
        vmap: the map; its ``crs`` must be the projector's.
        projector: the region's projector.
        properties: extra per-feature properties (must not redefine ``category`` or ``score``):
            a mapping for every feature, a sequence with one mapping per element, or a callback
            ``(index, element) -> mapping``.
        decimals: decimal places of the coordinates (>= 7; 9 keeps a round trip below 1 mm).

    Returns:
        ``{"type": "FeatureCollection", "features": [...]}`` plus ``"name"`` when the map has one.
    """
    if pyproj.CRS.from_user_input(vmap.crs).to_string() != projector.crs:
        raise ValueError(f"map CRS {vmap.crs} is not the projector's {projector.crs}")
    if decimals < 7:
        raise ValueError("decimals must be >= 7 (1 cm)")
    extra = _extra_properties(properties, vmap.elements)
    out: dict[str, Any] = {"type": "FeatureCollection", "features": []}
    if vmap.name:
        out["name"] = vmap.name
    if not vmap.elements:
        return out
    sizes = np.array([len(e.xy_m) for e in vmap.elements])
    lonlat = np.round(projector.lonlat_from_xy_m(np.concatenate([e.xy_m for e in vmap.elements])), decimals)
    for i, (e, ring) in enumerate(zip(vmap.elements, np.split(lonlat, np.cumsum(sizes)[:-1]), strict=True)):
        if e.category.is_polygon:
            ring = oriented_ring(ring)
            coords = ring.tolist()
            geometry = {"type": "Polygon", "coordinates": [[*coords, coords[0]]]}
        else:
            geometry = {"type": "LineString", "coordinates": ring.tolist()}
        props = {"category": e.category.value, "score": float(e.score), **extra(i, e)}
        out["features"].append({"type": "Feature", "geometry": geometry, "properties": props})
    return out


def vector_map_from_geojson(
    obj_or_path: Mapping[str, Any] | str | os.PathLike[str], projector: Projector, *, name: str | None = None
) -> VectorMap:
    """Read a map layer (FeatureCollection or single Feature, lon/lat) into the projector's CRS.

    Every feature needs a ``category`` property and a geometry of the matching type (see
    :func:`pipeline.ingest.geojson_tours.elements_from_feature`); the score comes from ``score`` or
    ``confidence`` (default 1.0). Other properties are ignored. The map is read whole or not at all.

    Raises:
        GeoJSONError: naming file, feature index and reason.
    """
    obj, file = _load(obj_or_path)
    if obj.get("type") == "Feature":
        features: object = [obj]
    elif obj.get("type") == "FeatureCollection":
        features = obj.get("features")
        if not isinstance(features, list):
            raise GeoJSONError("FeatureCollection needs a 'features' list", file=file)
    else:
        raise GeoJSONError(f"expected a FeatureCollection or Feature, got type {obj.get('type')!r}", file=file)
    lonlat_elements: list[LonLatElement] = []
    for i, feature in enumerate(features):
        try:
            lonlat_elements.extend(elements_from_feature(feature))
        except ValueError as exc:
            raise GeoJSONError(str(exc), file=file, feature_index=i) from None
    if name is None:
        name = obj.get("name") if isinstance(obj.get("name"), str) else Path(file).stem if file != "<memory>" else ""
    return VectorMap(projector.crs, lonlat_elements_to_xy_m(lonlat_elements, projector), name)


def read_region_geojson(
    path: Mapping[str, Any] | str | os.PathLike[str], projector: Projector
) -> shapely.Polygon | shapely.MultiPolygon:
    """A region outline in the projector's CRS metres, from GeoJSON in lon/lat degrees.

    Accepts a Polygon or MultiPolygon as a bare geometry, a Feature, or a FeatureCollection
    (the union of its features). Holes are kept. Edges are densified to
    :data:`REGION_MAX_EDGE_DEG` before projecting, since GeoJSON edges are straight in lon/lat.

    Raises:
        GeoJSONError: not polygonal, empty, invalid (self-intersecting), or out of range.
    """
    obj, file = _load(path)
    kind = obj.get("type")
    if kind == "FeatureCollection":
        features = obj.get("features")
        if not isinstance(features, list) or not features:
            raise GeoJSONError("region FeatureCollection has no features", file=file)
        geometries = [(i, f.get("geometry") if isinstance(f, Mapping) else None) for i, f in enumerate(features)]
    elif kind == "Feature":
        geometries = [(None, obj.get("geometry"))]
    else:
        geometries = [(None, obj)]
    shapes = [_region_polygon(g, file, i) for i, g in geometries]
    region = shapely.union_all(shapes) if len(shapes) > 1 else shapes[0]
    region = shapely.segmentize(region, REGION_MAX_EDGE_DEG)
    region_xy_m = shapely.transform(region, projector.xy_m_from_lonlat)
    if not region_xy_m.is_valid:
        raise GeoJSONError(f"region is invalid in {projector.crs}: {shapely.is_valid_reason(region_xy_m)}", file=file)
    return region_xy_m


def write_geojson(obj: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """Write a GeoJSON object as compact UTF-8 JSON, atomically (temporary file, then rename)."""
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False), encoding="utf-8")


def _region_polygon(geometry: object, file: str, index: int | None) -> shapely.Polygon | shapely.MultiPolygon:
    if not isinstance(geometry, Mapping) or geometry.get("type") not in ("Polygon", "MultiPolygon"):
        kind = geometry.get("type") if isinstance(geometry, Mapping) else type(geometry).__name__
        raise GeoJSONError(f"a region must be a Polygon or MultiPolygon, got {kind}", file=file, feature_index=index)
    try:
        shape = shapely.force_2d(shapely.geometry.shape(geometry))
    except (ValueError, TypeError, IndexError, AttributeError, shapely.errors.GEOSException) as exc:
        raise GeoJSONError(f"bad {geometry['type']} coordinates: {exc}", file=file, feature_index=index) from None
    coords = shapely.get_coordinates(shape)
    if shape.is_empty or len(coords) == 0:
        raise GeoJSONError("region polygon is empty", file=file, feature_index=index)
    if not np.isfinite(coords).all():
        raise GeoJSONError("region has NaN or inf coordinates", file=file, feature_index=index)
    if (np.abs(coords[:, 0]) > 180.0).any() or (np.abs(coords[:, 1]) > 90.0).any():
        raise GeoJSONError(
            "region coordinates are outside lon [-180, 180], lat [-90, 90]", file=file, feature_index=index
        )
    if not shape.is_valid:
        raise GeoJSONError(f"invalid region polygon: {shapely.is_valid_reason(shape)}", file=file, feature_index=index)
    return shape


def _load(obj_or_path: Mapping[str, Any] | str | os.PathLike[str]) -> tuple[Mapping[str, Any], str]:
    if isinstance(obj_or_path, Mapping):
        return obj_or_path, "<memory>"
    file = str(obj_or_path)
    data = Path(obj_or_path).read_bytes()
    if not data.strip():
        raise GeoJSONError("empty file", file=file)
    try:
        obj = json.loads(data.decode("utf-8-sig"))
    except UnicodeDecodeError as exc:
        raise GeoJSONError(f"not UTF-8 text (byte {exc.start})", file=file) from None
    except json.JSONDecodeError as exc:
        raise GeoJSONError(f"not JSON: {exc.msg} (line {exc.lineno} column {exc.colno})", file=file) from None
    if not isinstance(obj, Mapping):
        raise GeoJSONError(f"expected a GeoJSON object, got {type(obj).__name__}", file=file)
    return obj, file


def _extra_properties(
    properties: ExtraProperties | None, elements: Sequence[MapElement]
) -> Callable[[int, MapElement], Mapping[str, Any]]:
    if properties is None:
        return lambda i, e: {}
    if isinstance(properties, Mapping):
        fixed = dict(properties)
        _check_reserved(fixed)
        return lambda i, e: fixed
    if callable(properties):
        callback = properties

        def checked(i: int, e: MapElement) -> Mapping[str, Any]:
            props = callback(i, e)
            _check_reserved(props)
            return props

        return checked
    per_element = list(properties)
    if len(per_element) != len(elements):
        raise ValueError(f"properties has {len(per_element)} entries for {len(elements)} elements")
    for props in per_element:
        _check_reserved(props)
    return lambda i, e: per_element[i]


def _check_reserved(props: Mapping[str, Any]) -> None:
    clash = _RESERVED_PROPERTIES.intersection(props)
    if clash:
        raise ValueError(f"extra properties must not redefine {sorted(clash)}")
