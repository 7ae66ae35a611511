"""The checks shared by both tour formats (and by map layers): categories, scores, vertex lists,
element geometry, and the small field validators (ids, time stamps, numbers, JSON type names).

Each raises ``ValueError`` with a reason; the format readers wrap it in a
:class:`~pipeline.ingest.errors.TourFormatError` that says where. :mod:`pipeline.ingest.geojson_maps`
applies the same element rules to map layers (through
:func:`pipeline.ingest.geojson_tours.elements_from_feature`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from datetime import UTC, datetime, timedelta
from itertools import chain
from typing import Any

import numpy as np
import shapely

from pipeline.core.elements import CATEGORIES, Category, FloatArray
from pipeline.ingest.errors import short_repr

#: Longest accepted ``tour_id`` / ``vehicle_id``, characters (the database columns are this wide).
MAX_ID_LENGTH = 256
#: Longest accepted ``started_at`` text, characters (ISO 8601 with nanoseconds and an offset is 35).
MAX_TIMESTAMP_LENGTH = 64

_CATEGORY_NAMES = ", ".join(c.value for c in CATEGORIES)
_BY_VALUE: dict[str, Category] = {c.value: c for c in CATEGORIES}


def parse_category(value: object) -> Category:
    """A category from its public string; ``ValueError`` naming the allowed values otherwise."""
    if not isinstance(value, str):
        raise ValueError(f"wrong type: category must be a string, got {json_type_name(value)}")
    try:
        return _BY_VALUE[value]
    except KeyError:
        raise ValueError(f"category {short_repr(value)} is not one of {_CATEGORY_NAMES}") from None


def parse_score(value: object, name: str = "score") -> float:
    """A confidence in [0, 1] (``None`` means absent: 1.0); ``ValueError`` otherwise."""
    if value is None:
        return 1.0
    score = parse_finite_number(value, name)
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
        raise ValueError(f"wrong type: {name} must be a list of [x, y] pairs, got {json_type_name(value)}")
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


# --------------------------------------------------------------------------- field validators


def required_field(obj: Mapping[str, Any], key: str, path: str | None = None) -> Any:
    """``obj[key]``; ``ValueError`` naming the field (``path`` when nested) if it is missing."""
    if key not in obj:
        raise ValueError(f"missing field {path or key!r}")
    return obj[key]


def parse_finite_number(value: object, name: str) -> float:
    """A JSON number (not a boolean) as a finite float; ``ValueError`` otherwise."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise ValueError(f"wrong type: {name} must be a number, got {json_type_name(value)}")
    try:
        number = float(value)
    except OverflowError:  # an integer beyond the float range (JSON allows any number of digits)
        raise ValueError(f"{name} is {short_number(value)}, out of range") from None
    if not math.isfinite(number):
        raise ValueError(f"{name} is {value!r} (NaN/inf)")
    return number


def short_number(value: object) -> str:
    """A number as a message shows it: plain Python text (never ``np.float64(...)``), and an
    integer of more than 20 digits by its length instead of all its digits."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return repr(value)
    if isinstance(value, (int, np.integer)):
        text = str(int(value))
        return text if len(text.lstrip("-")) <= 20 else f"an integer of {len(text.lstrip('-'))} digits"
    return repr(float(value))


def parse_identifier(value: object, name: str) -> str:
    """An id string (``tour_id``, ``vehicle_id``): 1-:data:`MAX_ID_LENGTH` printable characters, unpadded."""
    if not isinstance(value, str):
        raise ValueError(f"wrong type: {name} must be a string, got {json_type_name(value)}")
    if not value or value != value.strip() or not value.isprintable() or len(value) > MAX_ID_LENGTH:
        raise ValueError(
            f"{name} {value[:40]!r}{'...' if len(value) > 40 else ''} must be 1-{MAX_ID_LENGTH} printable"
            f" characters without surrounding blanks (got {len(value)})"
        )
    return value


#: The window a tour's time must lie in: no vehicle of a fleet mapped before 1990, and a clock that
#: runs more than a day ahead is wrong (times must also fit int64 nanoseconds, 1677-2262, which
#: every release step uses).
EARLIEST_TOUR_UTC = datetime(1990, 1, 1, tzinfo=UTC)
MAX_AHEAD = timedelta(days=1)


def parse_timestamp_text(value: object, name: str) -> str:
    """An ISO 8601 date-time with a time zone, between :data:`EARLIEST_TOUR_UTC` and a day ahead
    of now, kept verbatim; ``ValueError`` otherwise."""
    if not isinstance(value, str):
        raise ValueError(f"wrong type: {name} must be a string, got {json_type_name(value)}")
    if len(value) > MAX_TIMESTAMP_LENGTH:
        raise ValueError(f"{name} {value[:40]!r}... is longer than {MAX_TIMESTAMP_LENGTH} characters")
    try:
        parsed = datetime.fromisoformat(value)
    except ValueError:
        raise ValueError(f"{name} {value[:40]!r} is not an ISO 8601 date-time") from None
    if parsed.tzinfo is None:
        raise ValueError(f"{name} {short_repr(value)} has no time zone (write e.g. '2026-12-01T08:15:00Z')")
    try:
        plausible = EARLIEST_TOUR_UTC <= parsed <= datetime.now(UTC) + MAX_AHEAD
    except OverflowError:  # an offset that takes it beyond year 1 or 9999
        plausible = False
    if not plausible:
        raise ValueError(f"{name} {short_repr(value)} is outside {EARLIEST_TOUR_UTC:%Y-%m-%d} .. a day from now (UTC)")
    return value


def json_type_name(value: object) -> str:
    """The JSON name of a parsed value's type (``object``, ``array``, ...), for error messages."""
    names = {dict: "object", list: "array", str: "string", bool: "boolean", int: "integer", float: "number"}
    return "null" if value is None else names.get(type(value), type(value).__name__)
