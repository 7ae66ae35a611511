"""Service units of work on SQLite and PostgreSQL (service/), without Prefect."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import shapely
from sqlalchemy import func, select

from db import queries as q
from db.migrate import upgrade
from db.models import MapFeature, RejectedInput, ReleaseKind, ReleaseStatus, Tour
from db.session import make_engine, session_factory
from pipeline.fusion.vote import VoteFusion
from pipeline.ingest.gnmap_tour import tour_to_json, write_tours_jsonl
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from service.batching import batched
from service.fusion import fuse_tile_batch, plan_tiles
from service.ingest import ingest_file
from service.regions import DEFAULT_REGION
from service.releases import publish_features, start_release
from tests.service.alignment_steps import align_region

CITY = generate_city(CityConfig(seed=11, size_m=(160.0, 160.0)))


def _tours_file(path: Path, n: int, seed: int = 1) -> Path:
    write_tours_jsonl(simulate_tours(CITY, SimulatorConfig(route_length_m=(150.0, 300.0)), n, seed), path)
    return path


def _length_by_category(rows: list[MapFeature]) -> dict[str, float]:
    out: dict[str, float] = {}
    for f in rows:
        out[f.category] = out.get(f.category, 0.0) + shapely.from_wkb(f.geometry_wkb).length
    return out


def _build(sessions, incremental: bool) -> dict:  # type: ignore[no-untyped-def]
    jobs, changed = plan_tiles(sessions, DEFAULT_REGION, incremental)
    rid = start_release(
        sessions, DEFAULT_REGION, ReleaseKind.INCREMENTAL if incremental else ReleaseKind.FULL, "vote", None
    )
    for batch in batched(jobs, 8):
        fuse_tile_batch(sessions, DEFAULT_REGION, batch, VoteFusion(), "vote")
    stats = publish_features(sessions, DEFAULT_REGION, rid, jobs, changed, "vote")
    return {"release_id": rid, **stats.record()}


def test_ingest_is_idempotent_and_rejects_changed_content(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    f = _tours_file(tmp_path / "a.jsonl", 3)
    first = ingest_file(sessions, f)
    assert len(first.ingested) == 3 and first.dirty_tiles
    again = ingest_file(sessions, f)
    assert again.ingested == [] and len(again.unchanged) == 3
    # same tour ids, different content
    lines = [json.loads(line) for line in f.read_text().splitlines()]
    lines[0]["vehicle_id"] = "someone-else"
    g = tmp_path / "b.jsonl"
    g.write_text("\n".join(json.dumps(r) for r in lines) + "\n")
    changed = ingest_file(sessions, g)
    assert changed.rejected == [lines[0]["tour_id"]] and len(changed.unchanged) == 2
    replaced = ingest_file(sessions, g, replace=True)
    assert replaced.replaced == [lines[0]["tour_id"]]
    with sessions() as s:
        assert q.count_tours(s) == 3
        assert s.scalar(select(Tour.vehicle_id).where(Tour.tour_id == lines[0]["tour_id"])) == "someone-else"


def test_bad_files_are_recorded_and_good_tours_still_go_in(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    good = tour_to_json(simulate_tours(CITY, SimulatorConfig(route_length_m=(150.0, 300.0)), 1, 5)[0])
    bad = json.loads(json.dumps(good))
    bad["tour_id"] = "broken"
    bad["frames"][0]["elements"][0]["category"] = "lane"
    mixed = tmp_path / "mixed.jsonl"
    mixed.write_text(json.dumps(bad) + "\n" + json.dumps(good) + "\n")
    (tmp_path / "empty.json").write_text("")
    (tmp_path / "junk.json").write_text("this is not json")
    far = json.loads(json.dumps(good))
    far["tour_id"] = "far-away"
    for fr in far["frames"]:
        fr["pose"]["lon"] = -122.4  # San Francisco: outside the first region's UTM zone
    (tmp_path / "far.json").write_text(json.dumps(far))
    report = ingest_file(sessions, mixed)
    assert report.ingested == [good["tour_id"]] and report.rejected == ["broken"]
    assert report.regions_created == [DEFAULT_REGION]  # the database's first region
    for name in ("empty.json", "junk.json"):
        r = ingest_file(sessions, tmp_path / name)
        assert r.ingested == [] and len(r.rejected) == 1
    # a tour in no region gets a region of its own (auto-created regions are on by default)
    r = ingest_file(sessions, tmp_path / "far.json")
    assert r.ingested == ["far-away"] and r.regions_created == ["utm10n"]
    with sessions() as s:
        reasons = [row.reason for row in s.scalars(select(RejectedInput).order_by(RejectedInput.id))]
        assert q.count_tours(s) == 2
        assert q.get_region(s, "utm10n").crs == "EPSG:32610"  # type: ignore[union-attr]
    assert "lane" in reasons[0]
    assert len(reasons) == 3


def test_rebuild_publishes_atomically_and_refuse_keeps_untouched_features(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ingest_file(sessions, _tours_file(tmp_path / "a.jsonl", 4))
    full = _build(sessions, incremental=False)
    with sessions() as s:
        release = q.get_release(s, full["release_id"])
        assert release is not None and release.status is ReleaseStatus.PUBLISHED
        before = {f.feature_id: (f.geometry_wkb, f.tile_ix, f.tile_iy) for f in q.features_of_release(s, release.id)}
        assert before and q.dirty_tiles(s, release.region_id) == []
    # a rerun with nothing new fuses nothing and reuses the cache
    jobs, _ = plan_tiles(sessions, DEFAULT_REGION, False)
    assert fuse_tile_batch(sessions, DEFAULT_REGION, jobs, VoteFusion(), "vote") == 0
    # one new tour -> incremental release: untouched tiles keep ids and geometry exactly
    report = ingest_file(sessions, _tours_file(tmp_path / "b.jsonl", 1, seed=99))
    inc = _build(sessions, incremental=True)
    with sessions() as s:
        after = {
            f.feature_id: (f.geometry_wkb, f.tile_ix, f.tile_iy) for f in q.features_of_release(s, inc["release_id"])
        }
        parent = q.get_release(s, inc["release_id"])
        assert parent is not None and parent.parent_id == full["release_id"] and parent.kind is ReleaseKind.INCREMENTAL
    dirty = report.dirty_tiles[DEFAULT_REGION]
    untouched = {fid: v for fid, v in before.items() if (v[1], v[2]) not in dirty}
    assert untouched and all(after.get(fid) == v for fid, v in untouched.items())
    assert inc["tiles_changed"] == len(dirty)


def test_a_release_left_building_never_shows_and_is_marked_failed(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ingest_file(sessions, _tours_file(tmp_path / "a.jsonl", 2))
    full = _build(sessions, incremental=False)
    stale = start_release(sessions, DEFAULT_REGION, ReleaseKind.FULL, "vote", None)
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    with sessions.begin() as s:  # its builder died: a process that has exited
        release = q.get_release(s, stale)
        release.stats = {"builder": {"host": socket.gethostname(), "pid": int(gone.stdout)}}  # type: ignore[union-attr]
    live = start_release(sessions, DEFAULT_REGION, ReleaseKind.FULL, "vote", None)  # a live builder (us)
    with sessions() as s:
        assert q.latest_published_release(s).id == full["release_id"]  # type: ignore[union-attr]
        assert s.scalar(select(func.count()).select_from(MapFeature).where(MapFeature.release_id == stale)) == 0
    newer = _build(sessions, incremental=False)
    with sessions() as s:
        assert q.get_release(s, stale).status is ReleaseStatus.FAILED  # type: ignore[union-attr]
        assert q.get_release(s, live).status is ReleaseStatus.BUILDING  # type: ignore[union-attr]
        assert q.latest_published_release(s).id == newer["release_id"]  # type: ignore[union-attr]


def test_two_concurrent_refuse_runs_lose_nothing_and_duplicate_nothing(pg_url: str, tmp_path: Path) -> None:
    """PostgreSQL: two incremental runs over overlapping dirty tiles, started at the same moment."""
    import threading

    engine = make_engine(pg_url)
    upgrade(engine)
    sessions = session_factory(engine)
    ingest_file(sessions, _tours_file(tmp_path / "a.jsonl", 3))
    _build(sessions, incremental=False)
    report = ingest_file(sessions, _tours_file(tmp_path / "b.jsonl", 2, seed=7))
    barrier = threading.Barrier(2)
    results: list[dict] = []
    errors: list[BaseException] = []

    def run() -> None:
        try:
            barrier.wait()
            results.append(_build(session_factory(make_engine(pg_url)), incremental=True))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=run) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    with sessions() as s:
        latest = q.latest_published_release(s)
        assert latest is not None
        rows = q.features_of_release(s, latest.id)
        ids = [f.feature_id for f in rows]
        assert len(ids) == len(set(ids)), "duplicated features"
        tiles_with_features = {(f.tile_ix, f.tile_iy) for f in rows}
        statuses = sorted(r.status.value for r in q.list_releases(s))
    # against a fresh full rebuild of the same inputs: nothing lost (a tile left at its old state
    # would drop length) and nothing doubled (a duplicated feature would add its length), per
    # category within 3 % (incremental re-stitching differs from a full one by centimetres)
    reference = _build(sessions, incremental=False)
    with sessions() as s:
        ref_rows = q.features_of_release(s, reference["release_id"])
    got, want = _length_by_category(rows), _length_by_category(ref_rows)
    assert got.keys() == want.keys()
    for cat in want:
        assert abs(got[cat] - want[cat]) <= 0.03 * want[cat], (cat, got[cat], want[cat])
    assert report.dirty_tiles[DEFAULT_REGION] & tiles_with_features
    assert statuses.count("published") == 3  # the full one and both incremental runs
    engine.dispose()


def test_alignment_stores_corrections_and_they_change_the_fusion_inputs(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ingest_file(sessions, _tours_file(tmp_path / "a.jsonl", 5, seed=12))
    _build(sessions, incremental=False)
    stats = align_region(sessions, DEFAULT_REGION)
    assert stats["tours"] == 5 and stats["aligned"] >= 1
    with sessions() as s:
        stored = [t.pose_correction for t in q.all_tours(s, q.get_region(s, DEFAULT_REGION).id)]  # type: ignore[union-attr]
    assert any(c is not None and c["format"] == "gnmap-pose-correction/1" for c in stored)
    # corrected tours have new fingerprints: the next rebuild re-fuses their tiles
    jobs, _ = plan_tiles(sessions, DEFAULT_REGION, False)
    assert fuse_tile_batch(sessions, DEFAULT_REGION, jobs, VoteFusion(), "vote") > 0


def test_a_release_does_not_start_with_a_model_neither_pinned_nor_approved(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A run started through the Prefect API can put any model file and sha256 in its method
    spec; the release refuses to start unless the database approved that hash."""
    from pipeline.fusion.registry import UntrustedModelError

    ingest_file(sessions, _tours_file(tmp_path / "a.jsonl", 1))
    forged = {"sha256": "f" * 64, "name": "forged", "card": {}}
    with pytest.raises(UntrustedModelError, match="neither pinned"):
        start_release(sessions, DEFAULT_REGION, ReleaseKind.FULL, "gnmap", forged)
    with sessions() as s:
        assert q.list_releases(s) == []
    with sessions.begin() as s:
        q.approve_model_version(s, forged["sha256"], "forged", {}, None)
    assert start_release(sessions, DEFAULT_REGION, ReleaseKind.FULL, "gnmap", forged) > 0
    # the approval covers the model without a confidence model: one beside it is not approved
    with pytest.raises(UntrustedModelError, match="confidence model abcd"):
        start_release(sessions, DEFAULT_REGION, ReleaseKind.FULL, "gnmap", forged | {"confidence": "abcd"})


def test_an_approval_records_the_confidence_model_beside_the_model(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import shutil

    from pipeline.fusion.confidence import confidence_path
    from pipeline.fusion.neural import default_model_path
    from pipeline.fusion.registry import PINNED_CONFIDENCE_DIGEST, PINNED_MODEL_SHA256
    from service.models import approve_model, approved_models

    shipped = default_model_path()
    if shipped is None:
        pytest.skip("no model shipped")
    copy = tmp_path / shipped.name
    for src in (shipped, shipped.with_name(shipped.stem + ".card.json"), confidence_path(shipped)):
        shutil.copy(src, tmp_path / src.name)
    approve_model(sessions, copy)
    sha = PINNED_MODEL_SHA256[shipped.stem]
    assert approved_models(sessions) == {sha: PINNED_CONFIDENCE_DIGEST[shipped.stem]}
    confidence_path(copy).unlink()
    approve_model(sessions, copy)  # approved again, now without one: the approval follows the files
    assert approved_models(sessions) == {sha: None}


def test_features_below_the_publish_threshold_go_to_the_provisional_layer_and_its_own_file(
    sessions, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    from pipeline.core.elements import Category
    from pipeline.export.geopackage import read_geopackage
    from service.reading import export_release, provisional_path

    ingest_file(sessions, _tours_file(tmp_path / "a.jsonl", 4))
    jobs, changed = plan_tiles(sessions, DEFAULT_REGION, False)
    rid = start_release(sessions, DEFAULT_REGION, ReleaseKind.FULL, "vote", None)
    for batch in batched(jobs, 8):
        fuse_tile_batch(sessions, DEFAULT_REGION, batch, VoteFusion(), "vote")
    # vote's raw scores: every divider below 1.01 is provisional, the other classes all go in the map
    stats = publish_features(sessions, DEFAULT_REGION, rid, jobs, changed, "vote", None, {Category.DIVIDER: 1.01})
    with sessions() as s:
        rows = q.features_of_release(s, rid)
    provisional = [r for r in rows if r.provisional]
    assert provisional and {r.category for r in provisional} == {"divider"}
    assert "divider" not in stats.features and stats.provisional == {"divider": len(provisional)}
    assert stats.n_provisional == len(provisional) and stats.n_features == len(rows) - len(provisional)
    # every fresh feature carries its support: drawn by at least one tour, passed by at least as many
    assert all(1 <= r.n_tours <= r.n_sensed <= 4 for r in rows)

    out = tmp_path / "map.gpkg"
    exported = export_release(sessions.kw["bind"], rid, "gpkg", out)
    assert exported.provisional_path == provisional_path(out) == tmp_path / "map.provisional.gpkg"
    assert (exported.count, exported.provisional_count) == (len(rows) - len(provisional), len(provisional))
    in_map, in_side = read_geopackage(out), read_geopackage(exported.provisional_path)
    assert not in_map[Category.DIVIDER] and len(in_side[Category.DIVIDER]) == len(provisional)
    assert {f.feature_id for f in in_side[Category.DIVIDER]} == {r.feature_id for r in provisional}
    assert all(f.n_sensed >= f.n_tours >= 1 for f in in_side[Category.DIVIDER])
