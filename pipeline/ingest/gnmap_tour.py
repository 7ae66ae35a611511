"""The ``gnmap-tour/1`` record (the contract is in ``docs/tour-format.md``): reader and writer.

* :func:`parse_tour` validates one ``gnmap-tour/1`` object and returns a :class:`pipeline.core.tours.Tour`
  whose elements are in each frame's ego frame (``points_ego_m``: x forward, y left, metres,
  origin at the pose);
* :func:`tour_to_json` / :func:`write_tours_jsonl` are the exact inverse (used by the simulator).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from pipeline.core.elements import Category, MapElement
from pipeline.core.files import atomic_write
from pipeline.core.tours import TOUR_FORMAT, Frame, Pose, Tour
from pipeline.ingest.element_checks import (
    clean_element_vertices,
    json_type_name,
    parse_category,
    parse_finite_number,
    parse_identifier,
    parse_score,
    parse_timestamp_text,
    parse_vertices,
    required_field,
    short_number,
)
from pipeline.ingest.errors import TourFormatError, short_repr
from pipeline.ingest.limits import DEFAULT_LIMITS, InputLimits

#: Largest allowed distance of an ego point from its pose, metres (a perception range sanity check).
MAX_POINT_RANGE_M = 100.0
#: Largest frame time stamp: a signed 64-bit integer of nanoseconds, as every consumer stores it.
MAX_TIMESTAMP_NS = 2**63 - 1


def parse_tour(
    obj: object, *, file: str = "<memory>", line: int | None = None, limits: InputLimits | None = DEFAULT_LIMITS
) -> Tour:
    """Validate one ``gnmap-tour/1`` object (as parsed from JSON) into a :class:`Tour`.

    Element vertices stay in each frame's ego frame (``points_ego_m``, metres, x forward,
    y left); categories become :class:`Category`; a missing ``score`` becomes 1.0;
    consecutive duplicate points and a crossing's closing repeat are dropped. Unknown members
    are ignored (forward compatibility). ``limits``: the plausibility limits to apply
    (:mod:`pipeline.ingest.limits`); ``None`` for a record already stored, which passed them once.

    Raises:
        TourFormatError: naming file, line, tour, frame and element, on the first problem.
    """
    tour_id = obj.get("tour_id") if isinstance(obj, Mapping) else None
    context: dict[str, Any] = {"file": file, "line": line, "tour_id": tour_id if isinstance(tour_id, str) else None}
    try:
        if not isinstance(obj, Mapping):
            raise ValueError(f"wrong type: a tour must be a JSON object, got {json_type_name(obj)}")
        fmt = required_field(obj, "format")
        if fmt != TOUR_FORMAT:
            raise ValueError(f"unknown format {short_repr(fmt)}, expected {TOUR_FORMAT!r}")
        tour_id = parse_identifier(required_field(obj, "tour_id"), "tour_id")
        vehicle_id = parse_identifier(required_field(obj, "vehicle_id"), "vehicle_id")
        started_at = parse_timestamp_text(required_field(obj, "started_at"), "started_at")
        raw_frames = required_field(obj, "frames")
        if not isinstance(raw_frames, list):
            raise ValueError(f"wrong type: frames must be a list, got {json_type_name(raw_frames)}")
    except ValueError as exc:
        raise TourFormatError(str(exc), **context) from None
    frames: list[Frame] = []
    for fi, raw_frame in enumerate(raw_frames):
        try:
            timestamp_ns, pose, raw_elements = _frame_header(raw_frame)
            if limits is not None:
                limits.check_frame(len(raw_elements))
        except ValueError as exc:
            raise TourFormatError(str(exc), frame_index=fi, **context) from None
        elements: list[MapElement] = []
        for ei, raw_element in enumerate(raw_elements):
            try:
                elements.append(_ego_element(raw_element, limits))
            except ValueError as exc:
                raise TourFormatError(str(exc), frame_index=fi, element_index=ei, **context) from None
        frames.append(Frame(timestamp_ns, pose, tuple(elements)))
    return Tour(tour_id, vehicle_id, started_at, tuple(frames))


def _frame_header(raw: object) -> tuple[int, Pose, list[Any]]:
    if not isinstance(raw, Mapping):
        raise ValueError(f"wrong type: a frame must be an object, got {json_type_name(raw)}")
    timestamp_ns = required_field(raw, "timestamp_ns")
    if not isinstance(timestamp_ns, int) or isinstance(timestamp_ns, bool):
        raise ValueError(f"wrong type: timestamp_ns must be an integer, got {json_type_name(timestamp_ns)}")
    if timestamp_ns < 0:
        raise ValueError(f"timestamp_ns {short_number(timestamp_ns)} is negative")
    if timestamp_ns > MAX_TIMESTAMP_NS:
        raise ValueError(f"timestamp_ns {short_number(timestamp_ns)} does not fit in 64 bits")
    pose = required_field(raw, "pose")
    if not isinstance(pose, Mapping):
        raise ValueError(f"wrong type: pose must be an object, got {json_type_name(pose)}")
    lon = parse_finite_number(required_field(pose, "lon", "pose.lon"), "pose.lon")
    lat = parse_finite_number(required_field(pose, "lat", "pose.lat"), "pose.lat")
    heading = parse_finite_number(required_field(pose, "heading_deg", "pose.heading_deg"), "pose.heading_deg")
    if not -180.0 <= lon <= 180.0:
        raise ValueError(f"pose.lon {lon!r} is outside [-180, 180]")
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"pose.lat {lat!r} is outside [-90, 90]")
    if not 0.0 <= heading < 360.0:
        raise ValueError(f"pose.heading_deg {heading!r} is outside [0, 360)")
    elements = required_field(raw, "elements")
    if not isinstance(elements, list):
        raise ValueError(f"wrong type: elements must be a list, got {json_type_name(elements)}")
    return timestamp_ns, Pose(lon, lat, heading), elements


def _ego_element(raw: object, limits: InputLimits | None) -> MapElement:
    if not isinstance(raw, Mapping):
        raise ValueError(f"wrong type: an element must be an object, got {json_type_name(raw)}")
    category = parse_category(required_field(raw, "category"))
    points_ego_m = parse_vertices(required_field(raw, "points_ego_m"), "points_ego_m")
    if len(points_ego_m):
        dist_m = np.hypot(points_ego_m[:, 0], points_ego_m[:, 1])
        far = int(np.argmax(dist_m))
        if dist_m[far] > MAX_POINT_RANGE_M:
            raise ValueError(f"point {far} is {dist_m[far]:.1f} m from its pose (more than {MAX_POINT_RANGE_M:g} m)")
    if limits is not None:
        limits.check_element(category, points_ego_m)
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


def _compact_json(obj: object) -> str:
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
