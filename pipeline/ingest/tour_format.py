"""The ``gnmap-tour/1`` record format: validation, streaming file reader, writer, content hash.

This module is the input boundary for tours (the contract is in ``docs/tour-format.md``):

* :func:`parse_tour` validates one ``gnmap-tour/1`` object and returns a :class:`pipeline.core.tours.Tour`
  whose elements are in each frame's ego frame (``points_ego_m``: x forward, y left, metres,
  origin at the pose);
* :func:`parse_geo_tours` reads already georeferenced tours from a GeoJSON FeatureCollection
  (RFC 7946, lon/lat degrees) into :class:`GeoTour` records (which
  :func:`pipeline.core.projection.project_to_world` turns into a :class:`pipeline.core.tours.WorldTour`);
* :func:`iter_tour_file` streams a file (JSON Lines line by line, a single object or a
  FeatureCollection whole) and yields a :class:`TourFormatError` for each bad tour instead of
  stopping: a tour is taken whole or not at all;
* :func:`tour_to_json` / :func:`write_tours_jsonl` are the exact inverse (used by the simulator);
* :func:`tour_content_sha256` hashes a record's canonical JSON (for the database).

The element checks (:func:`parse_category`, :func:`parse_score`, :func:`parse_vertices`,
:func:`clean_element_vertices`, :func:`elements_from_feature`) are public because
:mod:`pipeline.core.geojson` applies the same rules to map layers.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from datetime import datetime
from itertools import chain
from typing import Any, BinaryIO

import numpy as np
import shapely

from pipeline.core.elements import CATEGORIES, Category, FloatArray, MapElement
from pipeline.core.files import atomic_write
from pipeline.core.tours import TOUR_FORMAT, Frame, Pose, Tour

#: Largest allowed distance of an ego point from its pose, metres (a perception range sanity check).
MAX_POINT_RANGE_M = 100.0
#: Longest accepted ``tour_id`` / ``vehicle_id``, characters.
MAX_ID_LENGTH = 256

_CATEGORY_NAMES = ", ".join(c.value for c in CATEGORIES)
_BY_VALUE: dict[str, Category] = {c.value: c for c in CATEGORIES}
_GEOJSON_NON_COLLECTION = {
    "Feature",
    "Point",
    "MultiPoint",
    "LineString",
    "MultiLineString",
    "Polygon",
    "MultiPolygon",
    "GeometryCollection",
}
_UTF8_BOM = b"\xef\xbb\xbf"


class TourFormatError(ValueError):
    """A tour (or a whole file) that does not follow ``gnmap-tour/1``.

    Attributes:
        file: the file name as given (``"<memory>"`` for in-memory objects).
        line: 1-based line of a JSON Lines file, ``None`` for single-document files.
        tour_id: the tour's id when it could be read, else ``None``.
        frame_index: 0-based frame index, ``None`` for tour- or file-level errors.
        element_index: 0-based element index within the frame, ``None`` above element level.
        feature_index: 0-based feature index in a GeoJSON FeatureCollection, else ``None``.
        reason: what is wrong, for humans.
    """

    def __init__(
        self,
        reason: str,
        *,
        file: str = "<memory>",
        line: int | None = None,
        tour_id: str | None = None,
        frame_index: int | None = None,
        element_index: int | None = None,
        feature_index: int | None = None,
    ) -> None:
        self.reason = reason
        self.file = file
        self.line = line
        self.tour_id = tour_id
        self.frame_index = frame_index
        self.element_index = element_index
        self.feature_index = feature_index
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = self.file if self.line is None else f"{self.file}:{self.line}"
        parts = [where + ":"]
        if self.tour_id is not None:
            parts.append(f"tour {self.tour_id!r}")
        if self.frame_index is not None:
            parts.append(f"frame {self.frame_index}")
        if self.element_index is not None:
            parts.append(f"element {self.element_index}")
        if self.feature_index is not None:
            parts.append(f"feature {self.feature_index}")
        if len(parts) > 1:
            parts[-1] += ":"
        return " ".join([*parts, self.reason])

    def __reduce__(self) -> tuple[Any, ...]:
        # Keep the attributes across pickling (flows hand errors between processes).
        return (_rebuild_error, (self.reason, self.__dict__.copy()))


def _rebuild_error(reason: str, attrs: dict[str, Any]) -> TourFormatError:
    keys = ("file", "line", "tour_id", "frame_index", "element_index", "feature_index")
    return TourFormatError(reason, **{k: attrs.get(k) for k in keys if attrs.get(k) is not None})


@dataclass(frozen=True, slots=True)
class LonLatElement:
    """A map element in WGS84.

    Attributes:
        category: what it is.
        lonlat_deg: (N, 2) float64 longitude, latitude in degrees (lon first); a ``ped_crossing``
            outline without the repeated first vertex (N >= 3), a polyline otherwise (N >= 2).
        score: confidence in [0, 1].
    """

    category: Category
    lonlat_deg: FloatArray
    score: float = 1.0


@dataclass(frozen=True, slots=True)
class GeoTour:
    """A tour delivered already georeferenced (GeoJSON features sharing a ``tour_id``).

    It has no poses: its footprint is derived from its elements (:func:`pipeline.core.projection.project_to_world`).

    Attributes:
        tour_id: the tour's id.
        vehicle_id: the ``vehicle_id`` property of its features, ``""`` when absent.
        started_at: the ``started_at`` property of its features, ``""`` when absent.
        elements: the elements in lon/lat degrees, in feature order (multi-geometries split).
    """

    tour_id: str
    vehicle_id: str
    started_at: str
    elements: tuple[LonLatElement, ...]


# --------------------------------------------------------------------------- element checks


def parse_category(value: object) -> Category:
    """A category from its public string; ``ValueError`` naming the allowed values otherwise."""
    if not isinstance(value, str):
        raise ValueError(f"wrong type: category must be a string, got {_type_name(value)}")
    try:
        return _BY_VALUE[value]
    except KeyError:
        raise ValueError(f"category {value!r} is not one of {_CATEGORY_NAMES}") from None


def parse_score(value: object, name: str = "score") -> float:
    """A confidence in [0, 1] (``None`` means absent: 1.0); ``ValueError`` otherwise."""
    if value is None:
        return 1.0
    score = _finite_number(value, name)
    if not 0.0 <= score <= 1.0:
        raise ValueError(f"{name} {score!r} is outside [0, 1]")
    return score


def parse_vertices(value: object, name: str, *, allow_z: bool = False) -> FloatArray:
    """A JSON list of ``[x, y]`` pairs -> (N, 2) float64, checked for type and finiteness.

    Frame-agnostic (ego metres, CRS metres or lon/lat degrees). With ``allow_z`` a third
    coordinate (GeoJSON altitude) is accepted and dropped. An empty list gives a (0, 2) array
    (the caller's point-count check reports it).
    """
    if not isinstance(value, list):
        raise ValueError(f"wrong type: {name} must be a list of [x, y] pairs, got {_type_name(value)}")
    if not value:
        return np.zeros((0, 2))
    try:
        arr = np.array(value)
    except (ValueError, TypeError, OverflowError):
        arr = None
    widths = (2, 3) if allow_z else (2,)
    if arr is None or arr.ndim != 2 or arr.shape[1] not in widths:
        pairs = "[x, y] or [x, y, z] positions" if allow_z else "[x, y] pairs"
        raise ValueError(f"wrong type: {name} must be a list of {pairs}")
    # numpy turns JSON true/false into 1/0 next to numbers: catch them (C-speed scan of types).
    if arr.dtype.kind not in "iuf" or bool in set(map(type, chain.from_iterable(value))):
        raise ValueError(f"wrong type: {name} must hold numbers")
    xy = np.ascontiguousarray(arr[:, :2], dtype=np.float64)
    if not np.isfinite(xy).all():
        bad = int(np.flatnonzero(~np.isfinite(xy).all(axis=1))[0])
        raise ValueError(f"{name} point {bad} is NaN or inf")
    return xy


def clean_element_vertices(category: Category, xy: FloatArray) -> FloatArray:
    """Normalise and check one element's (N, 2) vertices (any planar frame).

    Drops consecutive duplicate vertices and, for a ``ped_crossing``, the repeated closing
    vertex. A crossing needs >= 3 distinct vertices forming a valid (non-self-intersecting,
    non-degenerate) polygon; a divider or boundary needs >= 2 distinct points.

    Raises:
        ValueError: with the reason.
    """
    if len(xy) > 1:
        keep = np.ones(len(xy), dtype=bool)
        keep[1:] = np.any(xy[1:] != xy[:-1], axis=1)
        xy = xy[keep]
    if category.is_polygon:
        if len(xy) > 1 and np.array_equal(xy[0], xy[-1]):
            xy = xy[:-1]
        if len(xy) < 3:
            raise ValueError(f"too few points: {category.value} needs >= 3 distinct vertices, got {len(xy)}")
        outline = shapely.Polygon(xy)
        if not outline.is_valid:
            raise ValueError(f"invalid polygon: {shapely.is_valid_reason(outline)}")
    elif len(xy) < 2:
        raise ValueError(f"too few points: {category.value} needs >= 2 distinct points, got {len(xy)}")
    return np.ascontiguousarray(xy, dtype=np.float64)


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
            f"{name} point {i} ({lonlat[i, 0]!r}, {lonlat[i, 1]!r}) is outside lon [-180, 180], lat [-90, 90]"
        )


# --------------------------------------------------------------------------- gnmap-tour/1 records


def parse_tour(obj: object, *, file: str = "<memory>", line: int | None = None) -> Tour:
    """Validate one ``gnmap-tour/1`` object (as parsed from JSON) into a :class:`Tour`.

    Element vertices stay in each frame's ego frame (``points_ego_m``, metres, x forward,
    y left); categories become :class:`Category`; a missing ``score`` becomes 1.0;
    consecutive duplicate points and a crossing's closing repeat are dropped. Unknown members
    are ignored (forward compatibility).

    Raises:
        TourFormatError: naming file, line, tour, frame and element, on the first problem.
    """
    tour_id = obj.get("tour_id") if isinstance(obj, Mapping) else None
    context: dict[str, Any] = {"file": file, "line": line, "tour_id": tour_id if isinstance(tour_id, str) else None}
    try:
        if not isinstance(obj, Mapping):
            raise ValueError(f"wrong type: a tour must be a JSON object, got {_type_name(obj)}")
        fmt = _field(obj, "format")
        if fmt != TOUR_FORMAT:
            raise ValueError(f"unknown format {fmt!r}, expected {TOUR_FORMAT!r}")
        tour_id = _identifier(_field(obj, "tour_id"), "tour_id")
        vehicle_id = _identifier(_field(obj, "vehicle_id"), "vehicle_id")
        started_at = _timestamp_text(_field(obj, "started_at"), "started_at")
        raw_frames = _field(obj, "frames")
        if not isinstance(raw_frames, list):
            raise ValueError(f"wrong type: frames must be a list, got {_type_name(raw_frames)}")
    except ValueError as exc:
        raise TourFormatError(str(exc), **context) from None
    frames: list[Frame] = []
    for fi, raw_frame in enumerate(raw_frames):
        try:
            timestamp_ns, pose, raw_elements = _frame_header(raw_frame)
        except ValueError as exc:
            raise TourFormatError(str(exc), frame_index=fi, **context) from None
        elements: list[MapElement] = []
        for ei, raw_element in enumerate(raw_elements):
            try:
                elements.append(_ego_element(raw_element))
            except ValueError as exc:
                raise TourFormatError(str(exc), frame_index=fi, element_index=ei, **context) from None
        frames.append(Frame(timestamp_ns, pose, tuple(elements)))
    return Tour(tour_id, vehicle_id, started_at, tuple(frames))


def _frame_header(raw: object) -> tuple[int, Pose, list[Any]]:
    if not isinstance(raw, Mapping):
        raise ValueError(f"wrong type: a frame must be an object, got {_type_name(raw)}")
    timestamp_ns = _field(raw, "timestamp_ns")
    if not isinstance(timestamp_ns, int) or isinstance(timestamp_ns, bool):
        raise ValueError(f"wrong type: timestamp_ns must be an integer, got {_type_name(timestamp_ns)}")
    if timestamp_ns < 0:
        raise ValueError(f"timestamp_ns {timestamp_ns} is negative")
    pose = _field(raw, "pose")
    if not isinstance(pose, Mapping):
        raise ValueError(f"wrong type: pose must be an object, got {_type_name(pose)}")
    lon = _finite_number(_field(pose, "lon", "pose.lon"), "pose.lon")
    lat = _finite_number(_field(pose, "lat", "pose.lat"), "pose.lat")
    heading = _finite_number(_field(pose, "heading_deg", "pose.heading_deg"), "pose.heading_deg")
    if not -180.0 <= lon <= 180.0:
        raise ValueError(f"pose.lon {lon!r} is outside [-180, 180]")
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"pose.lat {lat!r} is outside [-90, 90]")
    if not 0.0 <= heading < 360.0:
        raise ValueError(f"pose.heading_deg {heading!r} is outside [0, 360)")
    elements = _field(raw, "elements")
    if not isinstance(elements, list):
        raise ValueError(f"wrong type: elements must be a list, got {_type_name(elements)}")
    return timestamp_ns, Pose(lon, lat, heading), elements


def _ego_element(raw: object) -> MapElement:
    if not isinstance(raw, Mapping):
        raise ValueError(f"wrong type: an element must be an object, got {_type_name(raw)}")
    category = parse_category(_field(raw, "category"))
    points_ego_m = parse_vertices(_field(raw, "points_ego_m"), "points_ego_m")
    if len(points_ego_m):
        dist_m = np.hypot(points_ego_m[:, 0], points_ego_m[:, 1])
        far = int(np.argmax(dist_m))
        if dist_m[far] > MAX_POINT_RANGE_M:
            raise ValueError(f"point {far} is {dist_m[far]:.1f} m from its pose (more than {MAX_POINT_RANGE_M:g} m)")
    score = parse_score(raw.get("score"))
    return MapElement(category, clean_element_vertices(category, points_ego_m), score)


def tour_to_json(tour: Tour) -> dict[str, Any]:
    """The ``gnmap-tour/1`` object of a tour: the exact inverse of :func:`parse_tour`.

    ``parse_tour(tour_to_json(t))`` equals ``t`` for every valid tour (floats survive JSON
    exactly); ``score`` is always written. No validation here: see :func:`write_tours_jsonl`.
    """
    return {
        "format": TOUR_FORMAT,
        "tour_id": tour.tour_id,
        "vehicle_id": tour.vehicle_id,
        "started_at": tour.started_at,
        "frames": [
            {
                "timestamp_ns": int(frame.timestamp_ns),
                "pose": {
                    "lon": float(frame.pose.lon_deg),
                    "lat": float(frame.pose.lat_deg),
                    "heading_deg": float(frame.pose.heading_deg),
                },
                "elements": [
                    {
                        "category": Category(e.category).value,
                        "points_ego_m": np.asarray(e.xy_m, dtype=np.float64).tolist(),
                        "score": float(e.score),
                    }
                    for e in frame.elements
                ],
            }
            for frame in tour.frames
        ],
    }


def write_tours_jsonl(tours: Iterable[Tour], path: str | os.PathLike[str], *, validate: bool = True) -> int:
    """Write tours as JSON Lines (one compact ``gnmap-tour/1`` object per line, UTF-8).

    The file appears atomically (written to a temporary file next to it, then renamed); on
    any error the previous file, if any, is untouched. With ``validate`` every record is
    re-read by :func:`parse_tour` first, so the writer never produces a file the reader rejects.

    Returns:
        The number of tours written.

    Raises:
        TourFormatError: a tour that would not read back (``validate``); nothing is written.
        ValueError: a NaN/inf anywhere (JSON has none).
    """
    count = 0
    with atomic_write(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as out:
        for tour in tours:
            record = tour_to_json(tour)
            if validate:
                parse_tour(record, file=str(path), line=count + 1)
            out.write(_compact_json(record))
            out.write("\n")
            count += 1
    return count


def tour_content_sha256(obj: Mapping[str, Any] | Tour | GeoTour) -> str:
    """Hex SHA-256 of a record's canonical JSON (sorted keys, no whitespace, UTF-8).

    A mapping is hashed as given (so ``1`` and ``1.0`` differ, and non-finite numbers hash as
    the tokens ``NaN``/``Infinity``); a :class:`Tour` is hashed as :func:`tour_to_json` of it and a
    :class:`GeoTour` as :func:`geo_tour_to_geojson` of it, i.e. by their normalised content.
    """
    if isinstance(obj, Tour):
        obj = tour_to_json(obj)
    elif isinstance(obj, GeoTour):
        obj = geo_tour_to_geojson(obj)
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# --------------------------------------------------------------------------- georeferenced tours


def parse_geo_tours(obj: object, *, file: str = "<memory>", line: int | None = None) -> list[GeoTour | TourFormatError]:
    """Georeferenced tours from a GeoJSON FeatureCollection (RFC 7946, lon/lat degrees).

    Features are grouped by their ``tour_id`` property (in order of first appearance); each
    feature is read by :func:`elements_from_feature`. One bad feature makes its whole tour a
    :class:`TourFormatError` (with the feature index); a feature without a usable ``tour_id``
    is an error of its own. ``vehicle_id`` and ``started_at`` properties are optional but must
    agree across a tour's features.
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
            tour_id = _identifier(_field(props, "tour_id", "properties.tour_id"), "tour_id")
        except ValueError as exc:
            results.append(TourFormatError(str(exc), feature_index=i, **context))
            continue
        groups.setdefault(tour_id, []).append((i, feature))
    for tour_id, members in groups.items():
        results.append(_geo_tour(tour_id, members, context))
    return results


def _geo_tour(
    tour_id: str, members: list[tuple[int, Mapping[str, Any]]], context: dict[str, Any]
) -> GeoTour | TourFormatError:
    elements: list[LonLatElement] = []
    meta: dict[str, str] = {}
    for i, feature in members:
        try:
            elements.extend(elements_from_feature(feature))
            props = feature["properties"]
            for key in ("vehicle_id", "started_at"):
                if key not in props:
                    continue
                value = _identifier(props[key], key) if key == "vehicle_id" else _timestamp_text(props[key], key)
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


# --------------------------------------------------------------------------- files


def iter_tour_file(path: str | os.PathLike[str]) -> Iterator[Tour | GeoTour | TourFormatError]:
    """Read every tour of a file, yielding a :class:`TourFormatError` for each bad one.

    Accepted layouts (UTF-8, optional BOM):

    * JSON Lines: one JSON object per line, streamed line by line (memory bounded by the
      longest line); blank lines are skipped; errors carry the 1-based line number. Chosen
      when one of the first two non-blank lines is a whole ``{...}`` object on its own.
    * a single JSON object (e.g. pretty-printed), parsed whole;
    * a GeoJSON FeatureCollection (whole file or one line of a JSON Lines file), which yields
      :class:`GeoTour` records grouped by ``tour_id`` (see :func:`parse_geo_tours`).

    A ``tour_id`` seen earlier in the same file is an error for the later record.

    Raises:
        OSError: the file cannot be opened (a missing file is not a format error).
    """
    name = str(path)
    seen: dict[str, int | None] = {}
    with open(path, "rb") as stream:
        for line, record in _iter_located(stream, name):
            if isinstance(record, (Tour, GeoTour)):
                if record.tour_id in seen:
                    first = seen[record.tour_id]
                    also = f" (first at line {first})" if first is not None else ""
                    yield TourFormatError(f"duplicate tour_id{also}", file=name, line=line, tour_id=record.tour_id)
                    continue
                seen[record.tour_id] = line
            yield record


def _iter_located(stream: BinaryIO, name: str) -> Iterator[tuple[int | None, Tour | GeoTour | TourFormatError]]:
    head: list[bytes] = []
    for raw in stream:
        stripped = raw.strip()
        if not head:
            stripped = stripped.removeprefix(_UTF8_BOM).strip()
        if stripped:
            head.append(stripped)
            if len(head) == 2:
                break
    if not head:
        yield None, TourFormatError("empty file", file=name)
        return
    stream.seek(0)
    if any(_is_object_line(h) for h in head):
        yield from _iter_jsonl(stream, name)
        return
    data = stream.read()
    try:
        obj = json.loads(data.removeprefix(_UTF8_BOM).decode("utf-8"))
    except UnicodeDecodeError as exc:
        yield None, TourFormatError(f"not UTF-8 text (byte {exc.start})", file=name)
        return
    except json.JSONDecodeError as exc:
        lines = data.splitlines()
        if len(lines) > 1 and any(_is_object_line(raw.strip()) for raw in lines):
            # JSON Lines whose first records are broken: read it line by line after all.
            stream.seek(0)
            del data, lines
            yield from _iter_jsonl(stream, name)
            return
        yield None, TourFormatError(f"not JSON: {exc.msg} (line {exc.lineno} column {exc.colno})", file=name)
        return
    for record in _records_from_object(obj, name, None):
        yield None, record


def _iter_jsonl(stream: BinaryIO, name: str) -> Iterator[tuple[int | None, Tour | GeoTour | TourFormatError]]:
    for lineno, raw in enumerate(stream, start=1):
        raw = raw.removeprefix(_UTF8_BOM) if lineno == 1 else raw
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            yield lineno, TourFormatError(f"not UTF-8 text (byte {exc.start})", file=name, line=lineno)
            continue
        except json.JSONDecodeError as exc:
            yield lineno, TourFormatError(f"not JSON: {exc.msg} (column {exc.colno})", file=name, line=lineno)
            continue
        for record in _records_from_object(obj, name, lineno):
            yield lineno, record


def _records_from_object(obj: object, name: str, line: int | None) -> list[Tour | GeoTour | TourFormatError]:
    if isinstance(obj, Mapping) and obj.get("type") == "FeatureCollection":
        return list(parse_geo_tours(obj, file=name, line=line))
    kind = obj.get("type") if isinstance(obj, Mapping) and "format" not in obj else None
    if isinstance(kind, str) and kind in _GEOJSON_NON_COLLECTION:
        return [TourFormatError(f"GeoJSON tours must be a FeatureCollection, got {kind}", file=name, line=line)]
    if not isinstance(obj, Mapping):
        reason = f"wrong type: expected a JSON object (a tour or a FeatureCollection), got {_type_name(obj)}"
        return [TourFormatError(reason, file=name, line=line)]
    try:
        return [parse_tour(obj, file=name, line=line)]
    except TourFormatError as exc:
        return [exc]


def _is_object_line(stripped: bytes) -> bool:
    return len(stripped) >= 2 and stripped.startswith(b"{") and stripped.endswith(b"}")


# --------------------------------------------------------------------------- small helpers


def _compact_json(obj: object) -> str:
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def _field(obj: Mapping[str, Any], key: str, path: str | None = None) -> Any:
    if key not in obj:
        raise ValueError(f"missing field {path or key!r}")
    return obj[key]


def _finite_number(value: object, name: str) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise ValueError(f"wrong type: {name} must be a number, got {_type_name(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name} is {value!r} (NaN/inf)")
    return number


def _identifier(value: object, name: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"wrong type: {name} must be a string, got {_type_name(value)}")
    if not value or value != value.strip() or not value.isprintable() or len(value) > MAX_ID_LENGTH:
        raise ValueError(
            f"{name} {value[:40]!r} must be 1-{MAX_ID_LENGTH} printable characters without surrounding blanks"
        )
    return value


def _timestamp_text(value: object, name: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"wrong type: {name} must be a string, got {_type_name(value)}")
    try:
        parsed = datetime.fromisoformat(value)
    except ValueError:
        raise ValueError(f"{name} {value[:40]!r} is not an ISO 8601 date-time") from None
    if parsed.tzinfo is None:
        raise ValueError(f"{name} {value!r} has no time zone (write e.g. '2026-12-01T08:15:00Z')")
    return value


def _type_name(value: object) -> str:
    names = {dict: "object", list: "array", str: "string", bool: "boolean", int: "integer", float: "number"}
    return "null" if value is None else names.get(type(value), type(value).__name__)
