"""Tests for pipeline.ingest.gnmap_tour: validation of gnmap-tour/1 records, the writer and their round trip."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.core.elements import Category
from pipeline.core.tours import Tour
from pipeline.ingest.errors import TourFormatError
from pipeline.ingest.gnmap_tour import parse_tour, tour_to_json, write_tours_jsonl
from pipeline.ingest.reader import iter_tour_file
from tests.pipeline.ingest.tour_samples import assert_same_tour, make_tour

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
