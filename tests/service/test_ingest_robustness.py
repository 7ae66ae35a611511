"""Issue 13, items 1 and 2: every bad input of a batch becomes one recorded rejection and the
rest still goes in; the schema takes exactly what the validator takes, on both backends."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select

from db import queries as q
from db.models import RejectedInput, Tour
from pipeline.ingest.element_checks import MAX_ID_LENGTH, MAX_TIMESTAMP_LENGTH
from pipeline.ingest.errors import MAX_REASON_LENGTH
from service.ingest import ingest_file, project_to_world
from service.regions import DEFAULT_REGION
from tests.pipeline.ingest.tour_samples import make_tour


def _jsonl(path: Path, *records: Any) -> Path:
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in records))
    return path


def _rejections(sessions) -> list[RejectedInput]:  # type: ignore[no-untyped-def]
    with sessions() as s:
        rows = list(s.scalars(select(RejectedInput).order_by(RejectedInput.id)))
        s.expunge_all()
        return rows


def test_a_deeply_nested_file_is_one_rejection_and_the_next_file_still_goes_in(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    deep = tmp_path / "b.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    assert ingest_file(sessions, deep).rejected == [str(deep)]
    good = _jsonl(tmp_path / "good.jsonl", make_tour("t-good"))
    assert ingest_file(sessions, good).ingested == ["t-good"]
    [row] = _rejections(sessions)
    assert "nested too deeply" in row.reason


def test_a_deeply_nested_line_costs_only_its_own_line(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path = _jsonl(tmp_path / "t.jsonl", make_tour("t1"), '{"a": ' + "[" * 50_000 + "]" * 50_000 + "}", make_tour("t3"))
    report = ingest_file(sessions, path)
    assert report.ingested == ["t1", "t3"] and len(report.rejected) == 1


def test_a_nul_in_a_tour_id_is_recorded_escaped(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path = _jsonl(tmp_path / "t.jsonl", make_tour("bad\x00id"), make_tour("t2"))
    report = ingest_file(sessions, path)
    assert report.ingested == ["t2"] and len(report.rejected) == 1
    [row] = _rejections(sessions)
    assert row.tour_id == "bad\\x00id" and "\x00" not in row.reason


def test_a_first_tour_beyond_the_utm_zones_is_rejected_and_the_rest_goes_in(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    arctic = make_tour("t-arctic")
    for frame in arctic["frames"]:
        frame["pose"]["lat"] = 85.0
    path = _jsonl(tmp_path / "t.jsonl", arctic, make_tour("t2"))
    report = ingest_file(sessions, path)
    assert report.ingested == ["t2"] and report.rejected == ["t-arctic"]
    [row] = _rejections(sessions)
    assert row.tour_id == "t-arctic" and "CRS" in row.reason


def test_a_huge_tour_id_is_stored_cut_in_its_rejection(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path = _jsonl(tmp_path / "t.jsonl", make_tour("x" * 5_000_000), make_tour("t2"))
    report = ingest_file(sessions, path)
    assert report.ingested == ["t2"]
    [row] = _rejections(sessions)
    assert len(row.tour_id or "") <= MAX_ID_LENGTH and len(row.reason) <= MAX_REASON_LENGTH
    assert "5000000" in row.reason  # it says how long the id was


def test_the_longest_valid_fields_fit_on_both_backends(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    record = make_tour("t" * MAX_ID_LENGTH)
    record["vehicle_id"] = "v" * MAX_ID_LENGTH
    # a valid ISO 8601 time stamp of 42 characters (VARCHAR(40) before migration 0006)
    record["started_at"] = "2026-12-01T08:15:00.1234567890123456+05:30"
    assert len(record["started_at"]) == 42 <= MAX_TIMESTAMP_LENGTH
    deep_dir = tmp_path.joinpath(*["d" * 200] * 6)  # a 1,200-character path (VARCHAR(1000) before)
    deep_dir.mkdir(parents=True)
    path = _jsonl(deep_dir / "t.jsonl", record)
    report = ingest_file(sessions, path)
    assert report.ingested == [record["tour_id"]], _rejections(sessions)
    with sessions() as s:
        row = s.scalars(select(Tour)).one()
        assert (row.vehicle_id, row.started_at, row.source_file) == (
            record["vehicle_id"],
            record["started_at"],
            str(path),
        )


def test_one_character_too_many_is_a_rejection_on_both_backends(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    long_id = make_tour("t" * (MAX_ID_LENGTH + 1))
    long_vehicle = make_tour("t2")
    long_vehicle["vehicle_id"] = "v" * (MAX_ID_LENGTH + 1)
    long_time = make_tour("t3")
    long_time["started_at"] = "2026-12-01T08:15:00." + "1" * 40 + "+00:00"
    path = _jsonl(tmp_path / "t.jsonl", long_id, long_vehicle, long_time, make_tour("t4"))
    report = ingest_file(sessions, path)
    assert report.ingested == ["t4"] and len(report.rejected) == 3
    reasons = [r.reason for r in _rejections(sessions)]
    assert "tour_id" in reasons[0] and "vehicle_id" in reasons[1] and "started_at" in reasons[2]


def test_a_tour_committed_meanwhile_by_another_ingest_is_unchanged_not_a_crash(
    sessions, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    path = _jsonl(tmp_path / "t.jsonl", make_tour("t1"), make_tour("t2"))
    assert ingest_file(sessions, _jsonl(tmp_path / "other.jsonl", make_tour("t1"))).ingested == ["t1"]
    real_find = q.find_tour
    calls = {"n": 0}

    def find_before_the_other_commit(session, tour_id):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        return None if calls["n"] == 1 else real_find(session, tour_id)  # the first read misses t1

    monkeypatch.setattr(q, "find_tour", find_before_the_other_commit)
    report = ingest_file(sessions, path)
    assert report.unchanged == ["t1"] and report.ingested == ["t2"] and report.rejected == []
    with sessions() as s:
        assert q.count_tours(s) == 2


def test_fuzzed_files_cost_no_good_tour_on_either_backend(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """The reader fuzz (tests/pipeline/ingest/test_reader_fuzz.py) through ingest and the
    database: every mutated record is a rejection the database can store, never a crash."""
    import random

    from tests.pipeline.ingest.test_reader_fuzz import MUTATIONS

    rng = random.Random("fuzz-db")
    victim = json.dumps(make_tour("victim", n_frames=2)).encode()
    n_cases = 36
    for case in range(n_cases):
        bad = MUTATIONS[case % len(MUTATIONS)](rng, victim)
        path = tmp_path / f"case{case}.jsonl"
        path.write_bytes(json.dumps(make_tour(f"good-{case}", n_frames=2)).encode() + b"\n" + bad + b"\n")
        report = ingest_file(sessions, path)
        assert report.ingested[:1] == [f"good-{case}"], (case, report)
    with sessions() as s:
        assert q.count_tours(s) >= n_cases  # every good tour (and the rare mutation that is still valid)


def test_a_tour_over_the_tile_limit_is_rejected_and_a_replaced_tour_survives(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from pipeline.ingest.limits import InputLimits

    path = _jsonl(tmp_path / "t.jsonl", make_tour("t1"))
    assert ingest_file(sessions, path).ingested == ["t1"]
    changed = make_tour("t1", n_frames=6)
    tight = InputLimits(max_tiles_per_tour=1)
    report = ingest_file(sessions, _jsonl(tmp_path / "u.jsonl", changed), replace=True, limits=tight)
    assert report.rejected == ["t1"] and report.replaced == []
    [row] = _rejections(sessions)
    assert "max_tiles_per_tour = 1" in row.reason
    with sessions() as s:  # the refused replacement rolled back: the stored tour is the first one
        assert s.scalars(select(Tour)).one().n_frames == 4


def test_a_bad_crs_is_refused_before_any_tour(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path = _jsonl(tmp_path / "t.jsonl", make_tour("t1"))
    for crs in ("EPSG:999999", "+proj=utm +zone=32 +ellps=WGS84 +datum=WGS84 +units=m +no_defs"):  # unknown; too long
        with pytest.raises(ValueError, match="CRS"):
            ingest_file(sessions, path, crs=crs)
    with sessions() as s:
        assert q.count_tours(s) == 0 and q.list_regions(s) == []


def test_an_unexpected_error_in_one_tour_costs_that_tour_only(
    sessions, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    real = project_to_world

    def project(tour, projector):  # type: ignore[no-untyped-def]
        if tour.tour_id == "t1":
            raise RuntimeError("cannot project")  # e.g. pyproj's CRSError is a RuntimeError
        return real(tour, projector)

    monkeypatch.setattr("service.ingest.project_to_world", project)
    report = ingest_file(sessions, _jsonl(tmp_path / "t.jsonl", make_tour("t1"), make_tour("t2")))
    assert report.ingested == ["t2"] and report.rejected == ["t1"]
    [row] = _rejections(sessions)
    assert "RuntimeError: cannot project" in row.reason


def test_a_region_made_for_a_refused_first_tour_is_dropped_again(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from pipeline.ingest.limits import InputLimits

    tight = InputLimits(max_tiles_per_tour=1)
    report = ingest_file(sessions, _jsonl(tmp_path / "t.jsonl", make_tour("t1")), limits=tight)
    assert report.rejected == ["t1"] and report.regions_created == []
    with sessions() as s:
        assert q.list_regions(s) == []
    report = ingest_file(sessions, _jsonl(tmp_path / "u.jsonl", make_tour("t1"), make_tour("t2")))
    assert report.ingested == ["t1", "t2"] and report.regions_created == [DEFAULT_REGION]


def test_a_tour_resubmitted_under_new_ids_counts_once(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    # the same tours resubmitted under new ids made "changes of the world" of an unchanged city (#28 item 16)
    original = make_tour("t-original")
    copies = [dict(original, tour_id=f"t-copy-{i}") for i in range(3)]
    report = ingest_file(sessions, _jsonl(tmp_path / "t.jsonl", original, *copies, make_tour("t-other")))
    assert report.ingested == ["t-original", "t-other"] and report.rejected == [f"t-copy-{i}" for i in range(3)]
    reasons = [r.reason for r in _rejections(sessions)]
    assert len(reasons) == 3 and all("duplicate of tour 't-original'" in r for r in reasons)
    # the original itself again is unchanged, not a duplicate of itself
    assert ingest_file(sessions, _jsonl(tmp_path / "again.jsonl", original)).unchanged == ["t-original"]


def _fuzzed_name(rng: Any, case: int) -> str:
    """A file name a careless operator or another system might produce: any Unicode but the path
    separator and NUL (the kernel refuses those), spaces, quotes, a leading dash, dots, control
    characters, right-to-left marks, up to the 255-byte limit of a name."""
    pools = [
        "abc xyz-_.",
        "\"'`$%&*?[]{}|;<>!#~^=+,@",
        "äöüßéèçñøåæœ",
        "数据地图東京서울",
        "\u200f\u202e\u00a0\u2028",  # marks, a no-break space, a line separator
        "\t\x01\x1b\x7f",
        "🗺🚗✓",
    ]
    chars = "".join(pools)
    name = "".join(rng.choice(chars) for _ in range(rng.randint(1, 60)))
    name = {0: "-" + name, 1: ".." + name, 2: name + " ", 3: name * 20}.get(case % 6, name)
    while len(name.encode()) > 240:  # room for the suffix under NAME_MAX (255 bytes)
        name = name[:-1]
    return f"{name}.jsonl" if name not in (".", "..") else f"x{name}.jsonl"


def test_fuzzed_file_names_cost_nothing_and_are_recorded_as_given_on_either_backend(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Issue 28: the fuzz grows to file names. Each file holds a good tour and a bad one; the good
    one goes in, the bad one is a rejection that names the file as given, control characters
    escaped (``escaped_text``: storable on both backends, printable in a terminal)."""
    import random

    from pipeline.ingest.errors import MAX_SOURCE_LENGTH, escaped_text

    rng = random.Random("fuzz-names")
    n_cases = 24
    paths = []
    for case in range(n_cases):
        path = tmp_path / _fuzzed_name(rng, case)
        bad = make_tour(f"bad-{case}", n_frames=1)
        bad["frames"][0]["elements"][0]["category"] = "lane"
        _jsonl(path, make_tour(f"good-{case}", n_frames=2), bad)
        report = ingest_file(sessions, path)
        assert report.ingested == [f"good-{case}"] and report.rejected == [f"bad-{case}"], (case, path.name)
        paths.append(path)
    assert [r.source_file for r in _rejections(sessions)] == [escaped_text(str(p), MAX_SOURCE_LENGTH) for p in paths]
