"""Tests for pipeline.ingest.tour_format: validation, streaming reader, writer, hashing, GeoJSON tours."""

from __future__ import annotations

import copy
import json
import pickle
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category
from pipeline.core.projection import Projector, project_to_world
from pipeline.core.tours import Tour
from pipeline.ingest.tour_format import (
    GeoTour,
    TourFormatError,
    clean_element_vertices,
    geo_tour_to_geojson,
    iter_tour_file,
    parse_geo_tours,
    parse_tour,
    tour_content_sha256,
    tour_to_json,
    write_tours_jsonl,
)

KARLSRUHE = (8.41970, 49.00430)


def make_tour(tour_id: str = "veh042-20261201T0815Z", n_frames: int = 4) -> dict[str, Any]:
    """A valid canonical record (every element has a score, no duplicate points)."""
    frames = []
    for i in range(n_frames):
        frames.append(
            {
                "timestamp_ns": 1764576900000000000 + i * 100_000_000,
                "pose": {"lon": KARLSRUHE[0] + i * 1e-5, "lat": KARLSRUHE[1], "heading_deg": 87.5},
                "elements": [
                    {"category": "divider", "points_ego_m": [[-20.0, 1.75], [0.0, 1.8], [20.0, 1.85]], "score": 0.87},
                    {"category": "boundary", "points_ego_m": [[-25.0, -5.5], [25.0, -5.4]], "score": 1.0},
                    {
                        "category": "ped_crossing",
                        "points_ego_m": [[5.0, -4.0], [9.0, -4.0], [9.0, 4.0], [5.0, 4.0]],
                        "score": 0.5,
                    },
                ],
            }
        )
    return {
        "format": "gnmap-tour/1",
        "tour_id": tour_id,
        "vehicle_id": "veh042",
        "started_at": "2026-12-01T08:15:00Z",
        "frames": frames,
    }


def assert_same_tour(a: Tour, b: Tour) -> None:
    assert (a.tour_id, a.vehicle_id, a.started_at, len(a.frames)) == (
        b.tour_id,
        b.vehicle_id,
        b.started_at,
        len(b.frames),
    )
    for fa, fb in zip(a.frames, b.frames, strict=True):
        assert fa.timestamp_ns == fb.timestamp_ns
        assert fa.pose == fb.pose
        assert len(fa.elements) == len(fb.elements)
        for ea, eb in zip(fa.elements, fb.elements, strict=True):
            assert ea.category is eb.category
            assert ea.score == eb.score
            np.testing.assert_array_equal(ea.xy_m, eb.xy_m)  # exact: floats survive JSON


# --------------------------------------------------------------------------- valid records


def test_parse_valid_tour() -> None:
    obj = make_tour()
    del obj["frames"][0]["elements"][0]["score"]
    tour = parse_tour(obj)
    assert tour.tour_id == "veh042-20261201T0815Z" and tour.vehicle_id == "veh042"
    assert len(tour.frames) == 4
    f0 = tour.frames[0]
    assert f0.timestamp_ns == 1764576900000000000
    assert (f0.pose.lon_deg, f0.pose.lat_deg, f0.pose.heading_deg) == (8.4197, 49.0043, 87.5)
    cats = [e.category for e in f0.elements]
    assert cats == [Category.DIVIDER, Category.BOUNDARY, Category.PED_CROSSING]
    assert all(isinstance(c, Category) for c in cats)
    assert f0.elements[0].score == 1.0  # default
    assert f0.elements[2].score == 0.5
    xy = f0.elements[2].xy_m
    assert xy.dtype == np.float64 and xy.shape == (4, 2) and xy.flags.c_contiguous


def test_round_trip_json_and_tour() -> None:
    obj = make_tour()
    tour = parse_tour(obj)
    assert tour_to_json(tour) == obj
    assert_same_tour(parse_tour(tour_to_json(tour)), tour)
    # through actual JSON text as well
    assert_same_tour(parse_tour(json.loads(json.dumps(tour_to_json(tour)))), tour)


def test_integer_coordinates_and_unknown_members_accepted() -> None:
    obj = make_tour(n_frames=1)
    obj["frames"][0]["elements"][1]["points_ego_m"] = [[-25, -5], [25, -5]]
    obj["extra"] = {"ignored": True}
    tour = parse_tour(obj)
    np.testing.assert_array_equal(tour.frames[0].elements[1].xy_m, [[-25.0, -5.0], [25.0, -5.0]])
    assert tour.frames[0].elements[1].xy_m.dtype == np.float64


def test_empty_frames_and_elements_are_valid() -> None:
    obj = make_tour(n_frames=1)
    obj["frames"][0]["elements"] = []
    assert parse_tour(obj).frames[0].elements == ()
    obj["frames"] = []
    assert parse_tour(obj).frames == ()


def test_normalisation_drops_closing_repeat_and_duplicates() -> None:
    obj = make_tour(n_frames=1)
    els = obj["frames"][0]["elements"]
    els[0]["points_ego_m"] = [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    els[2]["points_ego_m"] = [[5.0, -4.0], [9.0, -4.0], [9.0, -4.0], [9.0, 4.0], [5.0, 4.0], [5.0, -4.0]]
    f0 = parse_tour(obj).frames[0]
    np.testing.assert_array_equal(f0.elements[0].xy_m, [[0, 0], [1, 0], [2, 0]])
    np.testing.assert_array_equal(f0.elements[2].xy_m, [[5, -4], [9, -4], [9, 4], [5, 4]])


def test_clean_element_vertices_edge_cases() -> None:
    with pytest.raises(ValueError, match="too few points"):
        clean_element_vertices(Category.DIVIDER, np.zeros((0, 2)))
    with pytest.raises(ValueError, match="too few points"):
        clean_element_vertices(Category.BOUNDARY, np.array([[1.0, 2.0], [1.0, 2.0]]))
    with pytest.raises(ValueError, match="too few points"):
        clean_element_vertices(Category.PED_CROSSING, np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="invalid polygon"):  # zero area
        clean_element_vertices(Category.PED_CROSSING, np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    back_and_forth = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(clean_element_vertices(Category.DIVIDER, back_and_forth), back_and_forth)


# --------------------------------------------------------------------------- invalid records

Mutation = Callable[[dict[str, Any]], None]


def _set(path: tuple[Any, ...], value: Any) -> Mutation:
    def mutate(obj: dict[str, Any]) -> None:
        target = obj
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return mutate


def _delete(path: tuple[Any, ...]) -> Mutation:
    def mutate(obj: dict[str, Any]) -> None:
        target = obj
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    return mutate


F, E = "frames", "elements"
BAD_CASES: list[tuple[str, Mutation, str, int | None, int | None]] = [
    ("unknown format", _set(("format",), "gnmap-tour/2"), "unknown format 'gnmap-tour/2'", None, None),
    ("missing format", _delete(("format",)), "missing field 'format'", None, None),
    ("missing tour_id", _delete(("tour_id",)), "missing field 'tour_id'", None, None),
    ("missing vehicle_id", _delete(("vehicle_id",)), "missing field 'vehicle_id'", None, None),
    ("missing frames", _delete(("frames",)), "missing field 'frames'", None, None),
    ("tour_id int", _set(("tour_id",), 42), "wrong type: tour_id must be a string", None, None),
    ("tour_id empty", _set(("tour_id",), ""), "tour_id '' must be", None, None),
    ("started_at junk", _set(("started_at",), "yesterday"), "not an ISO 8601", None, None),
    ("started_at naive", _set(("started_at",), "2026-12-01T08:15:00"), "no time zone", None, None),
    ("frames dict", _set(("frames",), {}), "wrong type: frames must be a list", None, None),
    ("frame not object", _set((F, 1), [1, 2]), "wrong type: a frame must be an object", 1, None),
    ("missing pose", _delete((F, 2, "pose")), "missing field 'pose'", 2, None),
    ("missing heading", _delete((F, 2, "pose", "heading_deg")), "missing field 'pose.heading_deg'", 2, None),
    ("missing timestamp", _delete((F, 0, "timestamp_ns")), "missing field 'timestamp_ns'", 0, None),
    ("missing elements", _delete((F, 3, E)), "missing field 'elements'", 3, None),
    ("timestamp float", _set((F, 1, "timestamp_ns"), 1.7e18), "timestamp_ns must be an integer", 1, None),
    ("timestamp bool", _set((F, 1, "timestamp_ns"), True), "timestamp_ns must be an integer", 1, None),
    ("timestamp negative", _set((F, 1, "timestamp_ns"), -5), "negative", 1, None),
    ("lon string", _set((F, 1, "pose", "lon"), "8.4"), "wrong type: pose.lon must be a number", 1, None),
    ("lat NaN", _set((F, 1, "pose", "lat"), float("nan")), "pose.lat is nan (NaN/inf)", 1, None),
    ("heading inf", _set((F, 1, "pose", "heading_deg"), float("inf")), "NaN/inf", 1, None),
    ("lat out of range", _set((F, 1, "pose", "lat"), 90.5), "pose.lat 90.5 is outside [-90, 90]", 1, None),
    ("lon out of range", _set((F, 1, "pose", "lon"), -180.01), "outside [-180, 180]", 1, None),
    ("heading 360", _set((F, 1, "pose", "heading_deg"), 360.0), "outside [0, 360)", 1, None),
    ("heading negative", _set((F, 1, "pose", "heading_deg"), -0.5), "outside [0, 360)", 1, None),
    ("elements dict", _set((F, 1, E), {}), "wrong type: elements must be a list", 1, None),
    ("element not object", _set((F, 1, E, 2), "divider"), "an element must be an object", 1, 2),
    (
        "unknown category",
        _set((F, 3, E, 2, "category"), "lane"),
        "category 'lane' is not one of ped_crossing, divider, boundary",
        3,
        2,
    ),
    ("category int", _set((F, 3, E, 2, "category"), 1), "wrong type: category must be a string", 3, 2),
    ("missing category", _delete((F, 0, E, 1, "category")), "missing field 'category'", 0, 1),
    ("missing points", _delete((F, 0, E, 1, "points_ego_m")), "missing field 'points_ego_m'", 0, 1),
    ("points not list", _set((F, 0, E, 1, "points_ego_m"), "0,0 1,1"), "wrong type: points_ego_m", 0, 1),
    ("points ragged", _set((F, 0, E, 1, "points_ego_m"), [[0.0, 1.0], [2.0]]), "wrong type: points_ego_m", 0, 1),
    ("points 3d", _set((F, 0, E, 1, "points_ego_m"), [[0.0, 1.0, 2.0], [2.0, 1.0, 0.0]]), "[x, y] pairs", 0, 1),
    ("points strings", _set((F, 0, E, 1, "points_ego_m"), [["0", "1"], ["2", "3"]]), "must hold numbers", 0, 1),
    ("points bool", _set((F, 0, E, 1, "points_ego_m"), [[0.0, True], [2.0, 3.0]]), "must hold numbers", 0, 1),
    ("points null", _set((F, 0, E, 1, "points_ego_m"), [[0.0, None], [2.0, 3.0]]), "must hold numbers", 0, 1),
    ("point NaN", _set((F, 0, E, 1, "points_ego_m"), [[0.0, 1.0], [float("nan"), 3.0]]), "point 1 is NaN", 0, 1),
    ("point inf", _set((F, 0, E, 1, "points_ego_m"), [[float("-inf"), 1.0], [2.0, 3.0]]), "point 0 is NaN", 0, 1),
    ("divider one point", _set((F, 2, E, 0, "points_ego_m"), [[1.0, 2.0]]), "too few points: divider", 2, 0),
    ("divider empty", _set((F, 2, E, 0, "points_ego_m"), []), "too few points: divider", 2, 0),
    ("boundary duplicates", _set((F, 2, E, 1, "points_ego_m"), [[1.0, 2.0]] * 3), "too few points: boundary", 2, 1),
    (
        "crossing two vertices",
        _set((F, 2, E, 2, "points_ego_m"), [[1.0, 2.0], [3.0, 2.0], [1.0, 2.0]]),
        "too few points: ped_crossing needs >= 3 distinct vertices, got 2",
        2,
        2,
    ),
    (
        "point too far",
        _set((F, 1, E, 1, "points_ego_m"), [[0.0, 0.0], [100.0, 1.0]]),
        "point 1 is 100.0 m from its pose (more than 100 m)",
        1,
        1,
    ),
    (
        "self-intersecting crossing",
        _set((F, 1, E, 2, "points_ego_m"), [[0.0, 0.0], [4.0, 4.0], [4.0, 0.0], [0.0, 4.0]]),
        "invalid polygon: Self-intersection",
        1,
        2,
    ),
    (
        "collinear crossing",
        _set((F, 1, E, 2, "points_ego_m"), [[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]]),
        "invalid polygon",
        1,
        2,
    ),
    ("score above 1", _set((F, 1, E, 0, "score"), 1.5), "score 1.5 is outside [0, 1]", 1, 0),
    ("score negative", _set((F, 1, E, 0, "score"), -0.01), "outside [0, 1]", 1, 0),
    ("score bool", _set((F, 1, E, 0, "score"), True), "wrong type: score must be a number", 1, 0),
    ("score NaN", _set((F, 1, E, 0, "score"), float("nan")), "NaN/inf", 1, 0),
]


@pytest.mark.parametrize(
    ("mutate", "reason", "frame", "element"), [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES]
)
def test_bad_records(mutate: Mutation, reason: str, frame: int | None, element: int | None) -> None:
    obj = make_tour()
    mutate(obj)
    with pytest.raises(TourFormatError) as info:
        parse_tour(obj, file="tours.jsonl", line=7)
    err = info.value
    assert reason in err.reason
    assert (err.file, err.line, err.frame_index, err.element_index) == ("tours.jsonl", 7, frame, element)
    expected_id = obj["tour_id"] if isinstance(obj.get("tour_id"), str) else None
    assert err.tour_id == expected_id


@pytest.mark.parametrize("obj", [[1, 2], "tour", None, 3.5])
def test_non_object_record(obj: object) -> None:
    with pytest.raises(TourFormatError, match="a tour must be a JSON object"):
        parse_tour(obj)


def test_error_message_format_and_pickle() -> None:
    obj = make_tour()
    obj["frames"][3]["elements"][2]["category"] = "lane"
    with pytest.raises(TourFormatError) as info:
        parse_tour(obj, file="tours.jsonl")
    err = info.value
    assert isinstance(err, ValueError)
    assert str(err) == (
        "tours.jsonl: tour 'veh042-20261201T0815Z' frame 3 element 2: "
        "category 'lane' is not one of ped_crossing, divider, boundary"
    )
    assert str(TourFormatError("empty file", file="a.jsonl")) == "a.jsonl: empty file"
    assert str(TourFormatError("x", file="a.jsonl", line=3, tour_id="t")) == "a.jsonl:3: tour 't': x"
    clone = pickle.loads(pickle.dumps(err))
    assert (clone.reason, clone.tour_id, clone.frame_index, clone.element_index) == (err.reason, err.tour_id, 3, 2)
    assert str(clone) == str(err)


# --------------------------------------------------------------------------- files


def _write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_jsonl_streaming_continues_after_bad_lines(tmp_path: Path) -> None:
    bad_tour = make_tour("bad")
    bad_tour["frames"][1]["pose"]["lat"] = 123.0
    lines = [
        json.dumps(make_tour("t1")),
        "",
        '{"format": "gnmap-tour/1", "tour_id": "broken"',  # truncated line
        json.dumps(bad_tour),
        "[1, 2, 3]",
        json.dumps(make_tour("t2")).replace('"score": 0.5', '"score": NaN'),  # Python's NaN token
        json.dumps(make_tour("t3")),
    ]
    results = list(iter_tour_file(_write_lines(tmp_path / "tours.jsonl", lines)))
    assert [type(r).__name__ for r in results] == [
        "Tour",
        "TourFormatError",
        "TourFormatError",
        "TourFormatError",
        "TourFormatError",
        "Tour",
    ]
    assert [r.tour_id for r in results if isinstance(r, Tour)] == ["t1", "t3"]
    errors = [r for r in results if isinstance(r, TourFormatError)]
    assert [e.line for e in errors] == [3, 4, 5, 6]
    assert errors[0].reason.startswith("not JSON")
    assert errors[1].tour_id == "bad" and errors[1].frame_index == 1 and "pose.lat" in errors[1].reason
    assert "got array" in errors[2].reason
    assert errors[3].tour_id == "t2" and "NaN" in errors[3].reason
    assert str(errors[0]).startswith(f"{tmp_path / 'tours.jsonl'}:3: not JSON")


def test_jsonl_first_lines_broken_still_streams(tmp_path: Path) -> None:
    lines = ['{"format": "gnm', "{oops", json.dumps(make_tour("t1")), json.dumps(make_tour("t2"))]
    results = list(iter_tour_file(_write_lines(tmp_path / "t.jsonl", lines)))
    assert [getattr(r, "line", None) for r in results[:2]] == [1, 2]
    assert [r.tour_id for r in results[2:]] == ["t1", "t2"]


def test_single_object_files(tmp_path: Path) -> None:
    pretty = tmp_path / "one.json"
    pretty.write_text(json.dumps(make_tour("p"), indent=2), encoding="utf-8")
    (tour,) = iter_tour_file(pretty)
    assert isinstance(tour, Tour) and tour.tour_id == "p"
    bom = tmp_path / "bom.json"
    bom.write_bytes(b"\xef\xbb\xbf" + json.dumps(make_tour("b")).encode())
    (tour,) = iter_tour_file(bom)
    assert isinstance(tour, Tour) and tour.tour_id == "b"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(make_tour("x"), indent=2).replace('"divider"', '"lane"', 1), encoding="utf-8")
    (err,) = iter_tour_file(bad)
    assert isinstance(err, TourFormatError) and err.line is None and err.frame_index == 0 and err.element_index == 0


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"", "empty file"),
        (b"  \n\n\t\n", "empty file"),
        (b"this is not json\nat all\n", "not JSON"),
        (b'{\n  "format": "gnmap-tour/1",\n', "not JSON"),
        (b"[\n1, 2\n]\n", "got array"),
        (b'{"tour_id": "caf\xe9"}\n', "not UTF-8"),
        (b'{"type": "Feature", "geometry": null, "properties": {}}\n', "must be a FeatureCollection"),
        (b'{"type": [1], "tour_id": "t"}\n', "missing field 'format'"),
    ],
)
def test_bad_files(tmp_path: Path, content: bytes, reason: str) -> None:
    path = tmp_path / "f.jsonl"
    path.write_bytes(content)
    results = list(iter_tour_file(path))
    assert len(results) == 1 and isinstance(results[0], TourFormatError)
    assert reason in results[0].reason
    assert results[0].file == str(path)


def test_missing_file_raises(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        list(iter_tour_file(tmp_path / "nope.jsonl"))


def test_duplicate_tour_id_in_file(tmp_path: Path) -> None:
    lines = [json.dumps(make_tour("t1")), json.dumps(make_tour("t2")), json.dumps(make_tour("t1"))]
    results = list(iter_tour_file(_write_lines(tmp_path / "d.jsonl", lines)))
    assert [type(r).__name__ for r in results] == ["Tour", "Tour", "TourFormatError"]
    assert results[2].reason == "duplicate tour_id (first at line 1)" and results[2].line == 3


def test_write_tours_jsonl_round_trip_and_atomic(tmp_path: Path) -> None:
    tours = [parse_tour(make_tour(f"t{i}", n_frames=2)) for i in range(3)]
    path = tmp_path / "out.jsonl"
    assert write_tours_jsonl(tours, path) == 3
    text = path.read_text(encoding="utf-8")
    assert text.count("\n") == 3 and " " not in text
    read = list(iter_tour_file(path))
    for a, b in zip(read, tours, strict=True):
        assert isinstance(a, Tour)
        assert_same_tour(a, b)
    # An invalid tour aborts the write and leaves the old file untouched, with no temp file behind.
    bad = parse_tour(make_tour("bad", n_frames=1))
    frame = bad.frames[0]
    broken = frame.elements[0].transformed(np.array([[0.0, 0.0]]))
    bad = Tour(bad.tour_id, bad.vehicle_id, bad.started_at, (type(frame)(frame.timestamp_ns, frame.pose, (broken,)),))
    with pytest.raises(TourFormatError, match="too few points"):
        write_tours_jsonl([tours[0], bad], path)
    assert path.read_text(encoding="utf-8") == text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.jsonl"]


def test_streaming_memory_is_bounded(tmp_path: Path) -> None:
    path = tmp_path / "many.jsonl"
    record = make_tour("x", n_frames=1)
    x = np.linspace(-50.0, 50.0, 500)
    record["frames"][0]["elements"][0]["points_ego_m"] = np.column_stack([x, np.sin(x)]).tolist()
    line = json.dumps(record)  # ~20 kB, cheap to parse
    with path.open("w", encoding="utf-8") as out:
        for i in range(60):
            out.write(line.replace('"x"', f'"t{i}"', 1) + "\n")
    size = path.stat().st_size
    tracemalloc.start()
    try:
        count = sum(isinstance(r, Tour) for r in iter_tour_file(path))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == 60
    assert peak < size / 3, (peak, size)  # bounded by one line; a whole-file read needs > size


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


# --------------------------------------------------------------------------- GeoJSON tours


def _feature(tour_id: str | None, category: str, geometry: dict[str, Any], **props: Any) -> dict[str, Any]:
    properties = {"category": category, **props}
    if tour_id is not None:
        properties["tour_id"] = tour_id
    return {"type": "Feature", "geometry": geometry, "properties": properties}


def _square(lon: float, lat: float, d: float) -> list[list[float]]:
    return [[lon, lat], [lon + d, lat], [lon + d, lat + d], [lon, lat + d], [lon, lat]]


LON, LAT = KARLSRUHE


def geo_collection() -> dict[str, Any]:
    line = {"type": "LineString", "coordinates": [[LON, LAT], [LON + 4e-4, LAT]]}
    multi = {
        "type": "MultiLineString",
        "coordinates": [
            [[LON, LAT + 1e-4], [LON + 4e-4, LAT + 1e-4]],
            [[LON, LAT + 2e-4, 109.0], [LON + 4e-4, LAT + 2e-4, 110.0]],
        ],
    }
    polys = {"type": "MultiPolygon", "coordinates": [[_square(LON, LAT, 5e-5)], [_square(LON + 2e-4, LAT, 5e-5)]]}
    bad_poly = {
        "type": "Polygon",
        "coordinates": [[[LON, LAT], [LON + 1e-4, LAT + 1e-4], [LON + 1e-4, LAT], [LON, LAT + 1e-4]]],
    }
    return {
        "type": "FeatureCollection",
        "features": [
            _feature("g1", "divider", line, score=0.9, vehicle_id="veh1"),
            _feature("g2", "boundary", line),
            _feature("g1", "boundary", multi, confidence=0.4),
            _feature("g1", "ped_crossing", polys),
            _feature("g2", "ped_crossing", bad_poly),
            _feature(None, "divider", line),
        ],
    }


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
        (_feature("t", "divider", {"type": "Polygon", "coordinates": [_square(LON, LAT, 1e-4)]}), "needs a LineString"),
        (
            _feature("t", "ped_crossing", {"type": "LineString", "coordinates": [[LON, LAT], [LON, LAT + 1e-4]]}),
            "needs a Polygon",
        ),
        (
            _feature("t", "lane", {"type": "LineString", "coordinates": [[LON, LAT], [LON, LAT + 1e-4]]}),
            "is not one of",
        ),
        (_feature("t", "divider", {"type": "LineString", "coordinates": [[LON, LAT], [LON, 91.0]]}), "outside lon"),
        (_feature("t", "divider", {"type": "LineString", "coordinates": [[LON, LAT], [LON, float("nan")]]}), "NaN"),
        (_feature("t", "divider", {"type": "LineString", "coordinates": [[LON, LAT]]}), "too few points"),
        (_feature("t", "divider", None), "missing field 'geometry'"),  # type: ignore[arg-type]
        (
            _feature(
                "t",
                "ped_crossing",
                {"type": "Polygon", "coordinates": [_square(LON, LAT, 1e-4), _square(LON, LAT, 1e-5)]},
            ),
            "no holes",
        ),
        (
            _feature("t", "divider", {"type": "LineString", "coordinates": [[LON, LAT], [LON, LAT + 1e-4]]}, score=2),
            "outside [0, 1]",
        ),
        (
            _feature(
                "t",
                "divider",
                {"type": "LineString", "coordinates": [[LON, LAT], [LON, LAT + 1e-4]]},
                score=0.5,
                confidence=0.6,
            ),
            "disagree",
        ),
        (
            _feature(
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


def test_project_geo_tour_footprint() -> None:
    (g1,) = [r for r in parse_geo_tours(geo_collection()) if isinstance(r, GeoTour)]
    projector = Projector.for_lonlat(LON, LAT)
    world = project_to_world(g1, projector)
    assert world.crs == projector.crs == "EPSG:32632"
    assert world.trajectory_xy_m.shape == (0, 2)
    for e, w in zip(g1.elements, world.elements, strict=True):
        np.testing.assert_allclose(w.xy_m, projector.xy_m_from_lonlat(e.lonlat_deg), atol=1e-9)
    footprint = shapely.union_all([shapely.Polygon(p) for p in world.footprints_xy_m])
    for w in world.elements:
        geom = shapely.Polygon(w.xy_m) if w.category.is_polygon else shapely.LineString(w.xy_m)
        assert footprint.contains(geom.buffer(14.9))  # 15 m buffer, tolerance 0.1 m for arc segments
        assert not footprint.contains(geom.buffer(16.0))


def test_project_empty_geo_tour() -> None:
    world = project_to_world(GeoTour("e", "", "", ()), Projector("EPSG:32632"))
    assert world.elements == [] and world.footprints_xy_m == []
