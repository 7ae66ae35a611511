"""Tests for pipeline.ingest.reader: file layouts, streaming, errors per line, duplicate tour ids."""

from __future__ import annotations

import gc
import json
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.tours import Tour
from pipeline.ingest.errors import TourFormatError
from pipeline.ingest.reader import iter_tour_file
from tests.pipeline.ingest.tour_samples import make_tour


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


def test_streaming_memory_is_bounded(tmp_path: Path) -> None:
    N_LINES = 200  # ~4 MB: large against the collector's slack (60 lines failed under the full suite)
    path = tmp_path / "many.jsonl"
    record = make_tour("x", n_frames=1)
    x = np.linspace(-50.0, 50.0, 500)
    record["frames"][0]["elements"][0]["points_ego_m"] = np.column_stack([x, np.sin(x)]).tolist()
    line = json.dumps(record)  # ~20 kB, cheap to parse
    with path.open("w", encoding="utf-8") as out:
        for i in range(N_LINES):
            out.write(line.replace('"x"', f'"t{i}"', 1) + "\n")
    size = path.stat().st_size
    gc.collect()  # garbage left by earlier tests must not count against this file
    tracemalloc.start()
    try:
        count = sum(isinstance(r, Tour) for r in iter_tour_file(path))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == N_LINES
    # bounded by a line plus what the cyclic collector has not reclaimed yet (a few dozen records
    # under a full suite), not by the file: a whole-file read needs > size
    assert peak < size / 3, (peak, size)


def test_a_record_over_the_size_limit_is_rejected_unparsed_and_the_rest_is_read(tmp_path: Path) -> None:
    # one 160 MB line lost the rest of the batch to a MemoryError (#28 item 2); here the limit is
    # lowered so that the test stays small, and tracemalloc shows the long line is never held whole
    from pipeline.ingest.limits import InputLimits

    limits = InputLimits(max_record_bytes=10_000)
    huge = '{"format":"gnmap-tour/1","tour_id":"huge","x":[' + ",".join(['{"a":0}'] * 1_000_000) + "]}"
    path = tmp_path / "t.jsonl"
    path.write_text("\n".join([json.dumps(make_tour("t1")), huge, json.dumps(make_tour("t3"))]) + "\n")
    tracemalloc.start()
    out = list(iter_tour_file(path, limits))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert [r.tour_id for r in out if isinstance(r, Tour)] == ["t1", "t3"]
    (error,) = [r for r in out if isinstance(r, TourFormatError)]
    assert "record over 10000 bytes" in str(error) and error.line == 2
    assert peak < len(huge) / 2  # the 8 MB line was skipped in chunks of at most 1 MiB
    # a single-object file over the limit: one rejection, not parsed
    single = tmp_path / "one.json"
    single.write_text(json.dumps(make_tour("t4"), indent=2) + " " * 20_000)
    (only,) = list(iter_tour_file(single, limits))
    assert isinstance(only, TourFormatError) and "record over" in str(only)
    # a first line over the limit: still JSON Lines, the next line is read
    first = tmp_path / "first.jsonl"
    first.write_text(huge + "\n" + json.dumps(make_tour("t5")) + "\n")
    assert [type(r).__name__ for r in iter_tour_file(first, limits)] == ["TourFormatError", "Tour"]
