"""Reading tour files: sniffing the layout (JSON Lines, a single JSON object, a GeoJSON
FeatureCollection), streaming JSON Lines line by line, and reporting each bad tour as a
:class:`~pipeline.ingest.errors.TourFormatError` instead of stopping: a tour is taken whole or
not at all (the contract is in ``docs/tour-format.md``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping
from typing import BinaryIO

from pipeline.core.tours import GeoTour, Tour
from pipeline.ingest.element_checks import json_type_name
from pipeline.ingest.errors import TourFormatError, short_repr
from pipeline.ingest.geojson_tours import parse_geo_tours
from pipeline.ingest.gnmap_tour import parse_tour
from pipeline.ingest.limits import DEFAULT_LIMITS, InputLimits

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
#: How a rejection starts when the reader itself failed on a record (the fuzz test asserts none).
READER_BUG = "could not be read (a reader bug, please report it)"


def iter_tour_file(
    path: str | os.PathLike[str], limits: InputLimits = DEFAULT_LIMITS
) -> Iterator[Tour | GeoTour | TourFormatError]:
    """Read every tour of a file, yielding a :class:`TourFormatError` for each bad one.

    Accepted layouts (UTF-8, optional BOM):

    * JSON Lines: one JSON object per line, streamed line by line (memory bounded by the
      longest line); blank lines are skipped; errors carry the 1-based line number. Chosen
      when one of the first two non-blank lines is a whole ``{...}`` object on its own.
    * a single JSON object (e.g. pretty-printed), parsed whole;
    * a GeoJSON FeatureCollection (whole file or one line of a JSON Lines file), which yields
      :class:`GeoTour` records grouped by ``tour_id`` (see :func:`parse_geo_tours`).

    A ``tour_id`` seen earlier in the same file is an error for the later record. ``limits``: the
    plausibility limits (:mod:`pipeline.ingest.limits`).

    Raises:
        OSError: the file cannot be opened (a missing file is not a format error).
    """
    name = str(path)
    seen: dict[str, int | None] = {}
    with open(path, "rb") as stream:
        for line, record in _iter_located(stream, name, limits):
            if isinstance(record, (Tour, GeoTour)):
                if record.tour_id in seen:
                    first = seen[record.tour_id]
                    also = f" (first at line {first})" if first is not None else ""
                    yield TourFormatError(f"duplicate tour_id{also}", file=name, line=line, tour_id=record.tour_id)
                    continue
                seen[record.tour_id] = line
            yield record


def _iter_located(
    stream: BinaryIO, name: str, limits: InputLimits
) -> Iterator[tuple[int | None, Tour | GeoTour | TourFormatError]]:
    head: list[bytes] = []
    oversized = False  # a line over the record limit among the first: JSON Lines
    for raw in _bounded_lines(stream, limits.max_record_bytes):
        if raw is None:
            oversized = True
            break
        stripped = raw.strip()
        if not head:
            stripped = stripped.removeprefix(_UTF8_BOM).strip()
        if stripped:
            head.append(stripped)
            if len(head) == 2:
                break
    if not head and not oversized:
        yield None, TourFormatError("empty file", file=name)
        return
    stream.seek(0)
    if oversized or any(_is_object_line(h) for h in head):
        yield from _iter_jsonl(stream, name, limits)
        return
    if _size(stream) > limits.max_record_bytes:  # one JSON object, parsed whole: by size first
        yield None, TourFormatError(_too_large(limits), file=name)
        return
    data = stream.read()
    try:
        obj = _decode_json(data.removeprefix(_UTF8_BOM))
    except UnicodeDecodeError as exc:
        yield None, TourFormatError(f"not UTF-8 text (byte {exc.start})", file=name)
        return
    except _JsonLimitError as exc:
        yield None, TourFormatError(str(exc), file=name)
        return
    except json.JSONDecodeError as exc:
        lines = data.splitlines()
        if len(lines) > 1 and any(_is_object_line(raw.strip()) for raw in lines):
            # JSON Lines whose first records are broken: read it line by line after all.
            stream.seek(0)
            del data, lines
            yield from _iter_jsonl(stream, name, limits)
            return
        yield None, TourFormatError(f"not JSON: {exc.msg} (line {exc.lineno} column {exc.colno})", file=name)
        return
    for record in _records_from_object(obj, name, None, limits):
        yield None, record


def _iter_jsonl(
    stream: BinaryIO, name: str, limits: InputLimits
) -> Iterator[tuple[int | None, Tour | GeoTour | TourFormatError]]:
    for lineno, raw in enumerate(_bounded_lines(stream, limits.max_record_bytes), start=1):
        if raw is None:
            yield lineno, TourFormatError(_too_large(limits), file=name, line=lineno)
            continue
        raw = raw.removeprefix(_UTF8_BOM) if lineno == 1 else raw
        if not raw.strip():
            continue
        try:
            obj = _decode_json(raw)
        except UnicodeDecodeError as exc:
            yield lineno, TourFormatError(f"not UTF-8 text (byte {exc.start})", file=name, line=lineno)
            continue
        except _JsonLimitError as exc:
            yield lineno, TourFormatError(str(exc), file=name, line=lineno)
            continue
        except json.JSONDecodeError as exc:
            yield lineno, TourFormatError(f"not JSON: {exc.msg} (column {exc.colno})", file=name, line=lineno)
            continue
        for record in _records_from_object(obj, name, lineno, limits):
            yield lineno, record


#: Bytes read at a time while skipping the rest of a line over the record limit.
_SKIP_CHUNK = 1 << 20


def _bounded_lines(stream: BinaryIO, max_bytes: int) -> Iterator[bytes | None]:
    """The stream's lines, each at most ``max_bytes`` (its newline not counted); a longer line is
    skipped in chunks, never held whole, and given as ``None``."""
    while True:
        raw = stream.readline(max_bytes + 2)
        if not raw:
            return
        if len(raw.rstrip(b"\r\n")) <= max_bytes:
            yield raw
            continue
        while raw and not raw.endswith(b"\n"):
            raw = stream.readline(_SKIP_CHUNK)
        yield None


def _size(stream: BinaryIO) -> int:
    return os.fstat(stream.fileno()).st_size


def _too_large(limits: InputLimits) -> str:
    return f"record over {limits.max_record_bytes} bytes (limit max_record_bytes): not parsed"


class _JsonLimitError(ValueError):
    """Valid JSON that the decoder refuses: nested deeper than the interpreter's recursion limit,
    or an integer longer than Python's digit limit (a defence against quadratic int parsing)."""


def _decode_json(raw: bytes) -> object:
    """``json.loads`` of UTF-8 bytes, with the decoder's own limits turned into :class:`_JsonLimitError`.

    Raises:
        UnicodeDecodeError: not UTF-8.
        json.JSONDecodeError: not JSON.
        _JsonLimitError: too deeply nested, or an integer with too many digits.
    """
    text = raw.decode("utf-8")
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise
    except RecursionError:
        raise _JsonLimitError("not accepted: JSON nested too deeply") from None
    except ValueError as exc:  # "Exceeds the limit (4300 digits) for integer string conversion"
        raise _JsonLimitError(f"not accepted: {str(exc).split(';')[0]}") from None


def _records_from_object(
    obj: object, name: str, line: int | None, limits: InputLimits = DEFAULT_LIMITS
) -> list[Tour | GeoTour | TourFormatError]:
    try:
        return _parse_records(obj, name, line, limits)
    except Exception as exc:  # a reader bug must cost one recorded tour, never the batch
        reason = f"{READER_BUG}: {type(exc).__name__}: {short_repr(str(exc), 200)}"
        tour_id = obj.get("tour_id") if isinstance(obj, Mapping) else None
        return [TourFormatError(reason, file=name, line=line, tour_id=tour_id if isinstance(tour_id, str) else None)]


def _parse_records(
    obj: object, name: str, line: int | None, limits: InputLimits = DEFAULT_LIMITS
) -> list[Tour | GeoTour | TourFormatError]:
    if isinstance(obj, Mapping) and obj.get("type") == "FeatureCollection":
        return list(parse_geo_tours(obj, file=name, line=line, limits=limits))
    kind = obj.get("type") if isinstance(obj, Mapping) and "format" not in obj else None
    if isinstance(kind, str) and kind in _GEOJSON_NON_COLLECTION:
        return [TourFormatError(f"GeoJSON tours must be a FeatureCollection, got {kind}", file=name, line=line)]
    if not isinstance(obj, Mapping):
        reason = f"wrong type: expected a JSON object (a tour or a FeatureCollection), got {json_type_name(obj)}"
        return [TourFormatError(reason, file=name, line=line)]
    try:
        return [parse_tour(obj, file=name, line=line, limits=limits)]
    except TourFormatError as exc:
        return [exc]


def _is_object_line(stripped: bytes) -> bool:
    return len(stripped) >= 2 and stripped.startswith(b"{") and stripped.endswith(b"}")
