"""Issue 13, items 7 and 8, on SQLite and PostgreSQL: publishers serialise on the region (every
release's parent is the release published just before it), and a tour ingested while a refuse
runs neither fails the refuse nor is lost (its tiles stay dirty for the next release)."""

from __future__ import annotations

import threading
import time
from itertools import pairwise
from pathlib import Path

from db import queries as q
from db.models import ReleaseKind, ReleaseStatus
from pipeline.fusion.vote import VoteFusion
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from service.batching import batched
from service.fusion import TileJob, fuse_tile_batch, plan_tiles
from service.ingest import ingest_file
from service.regions import DEFAULT_REGION
from service.releases import publish_features, start_release
from service.stats import PublicationStats

CITY = generate_city(CityConfig(seed=11, size_m=(160.0, 160.0)))
SIM = SimulatorConfig(route_length_m=(150.0, 300.0))


def _tours(tmp_path: Path, name: str, n: int, seed: int) -> Path:
    path = tmp_path / name
    write_tours_jsonl(simulate_tours(CITY, SIM, n, seed, vehicle_prefix=name[:3]), path)
    return path


def _fuse(sessions, incremental: bool) -> tuple[int, list[TileJob], list[TileJob]]:  # type: ignore[no-untyped-def]
    jobs, changed = plan_tiles(sessions, DEFAULT_REGION, incremental)
    kind = ReleaseKind.INCREMENTAL if incremental else ReleaseKind.FULL
    rid = start_release(sessions, DEFAULT_REGION, kind, "vote", None)
    for batch in batched(jobs, 8):
        fuse_tile_batch(sessions, DEFAULT_REGION, batch, VoteFusion(), "vote")
    return rid, jobs, changed


def _publish(sessions, rid: int, jobs: list[TileJob], changed: list[TileJob]) -> PublicationStats:  # type: ignore[no-untyped-def]
    return publish_features(sessions, DEFAULT_REGION, rid, jobs, changed, "vote")


def _assert_each_parent_is_the_release_published_before(sessions) -> None:  # type: ignore[no-untyped-def]
    with sessions() as s:
        published = sorted(
            (r for r in q.list_releases(s) if r.status is ReleaseStatus.PUBLISHED),
            key=lambda r: r.published_at,
        )
    for before, after in pairwise(published):
        assert after.parent_id == before.id, [(r.id, r.parent_id) for r in published]


def test_two_concurrent_publishers_take_the_latest_parent(sessions, tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The issue's case: two refuses at once on SQLite gave release 6 the parent 4 although 5
    was published 0.3 s earlier. Publisher A is held for 0.5 s after it read its parent; B must
    wait for A's commit and then take A's release as its parent."""
    ingest_file(sessions, _tours(tmp_path, "a.jsonl", 3, 1))
    rid0, jobs0, changed0 = _fuse(sessions, incremental=False)
    _publish(sessions, rid0, jobs0, changed0)
    ingest_file(sessions, _tours(tmp_path, "b.jsonl", 2, 7))
    planned = [_fuse(sessions, incremental=True) for _ in range(2)]

    real = q.latest_published_release
    first = threading.Event()

    def slow_for_the_first_publisher(session, region_id=None):  # type: ignore[no-untyped-def]
        parent = real(session, region_id)
        if not first.is_set():
            first.set()
            time.sleep(0.5)  # B starts meanwhile; without a lock it reads the same parent
        return parent

    monkeypatch.setattr(q, "latest_published_release", slow_for_the_first_publisher)
    errors: list[BaseException] = []

    def publish(i: int) -> None:
        try:
            if i == 1:
                first.wait(5)
            _publish(sessions, *planned[i])
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=publish, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    _assert_each_parent_is_the_release_published_before(sessions)


def test_a_tour_ingested_during_a_refuse_goes_in_the_next_release(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Before: 'RuntimeError: 22 tiles were not fused for their current inputs', release left
    building. Now the refuse publishes what it fused, and the new tour's tiles stay dirty."""
    ingest_file(sessions, _tours(tmp_path, "a.jsonl", 3, 1))
    _publish(sessions, *_fuse(sessions, incremental=False))
    ingest_file(sessions, _tours(tmp_path, "b.jsonl", 2, 7))
    rid, jobs, changed = _fuse(sessions, incremental=True)
    late = ingest_file(sessions, _tours(tmp_path, "c.jsonl", 2, 9))  # after fusion, before publication
    late_keys = late.dirty_tiles[DEFAULT_REGION]
    assert late_keys & {(j.key.ix, j.key.iy) for j in changed}  # the late tour touches tiles being refused
    _publish(sessions, rid, jobs, changed)
    with sessions() as s:
        assert q.get_release(s, rid).status is ReleaseStatus.PUBLISHED  # type: ignore[union-attr]
        region = q.get_region(s, DEFAULT_REGION)
        dirty = {(t.ix, t.iy) for t in q.dirty_tiles(s, region.id)}  # type: ignore[union-attr]
    assert dirty == late_keys  # exactly the late tour's tiles wait for the next release
    rid2, jobs2, changed2 = _fuse(sessions, incremental=True)
    assert {(j.key.ix, j.key.iy) for j in changed2} == late_keys
    _publish(sessions, rid2, jobs2, changed2)
    with sessions() as s:
        assert q.dirty_tiles(s, region.id) == []  # type: ignore[union-attr]
    _assert_each_parent_is_the_release_published_before(sessions)


def test_a_full_release_takes_the_release_published_while_it_was_built_as_its_parent(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A rebuild starts, a refuse publishes meanwhile, then the rebuild publishes: its parent is
    the refuse's release, not the one that was latest when it started (seen once under load in
    the three-thread test below)."""
    ingest_file(sessions, _tours(tmp_path, "a.jsonl", 3, 1))
    _publish(sessions, *_fuse(sessions, incremental=False))
    full = _fuse(sessions, incremental=False)  # started: the latest release is the first one
    ingest_file(sessions, _tours(tmp_path, "b.jsonl", 1, 5))
    refuse = _fuse(sessions, incremental=True)
    _publish(sessions, *refuse)
    _publish(sessions, *full)
    with sessions() as s:
        assert q.get_release(s, full[0]).parent_id == refuse[0]  # type: ignore[union-attr]
    _assert_each_parent_is_the_release_published_before(sessions)


def test_ingest_refuse_and_rebuild_interleaved_lose_no_tour(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Three threads at once: an ingester (three files), a refuser (two incremental releases)
    and a rebuilder (one full release). Every release publishes, each one's parent is the
    release published just before it, every tour is stored, and one more refuse leaves no tile
    dirty."""
    ingest_file(sessions, _tours(tmp_path, "a.jsonl", 3, 1))
    _publish(sessions, *_fuse(sessions, incremental=False))
    files = [_tours(tmp_path, f"n{i}.jsonl", 1, 20 + i) for i in range(3)]
    errors: list[BaseException] = []

    def guarded(work):  # type: ignore[no-untyped-def]
        def run() -> None:
            try:
                work()
            except BaseException as exc:
                errors.append(exc)

        return threading.Thread(target=run)

    def ingester() -> None:
        for f in files:
            ingest_file(sessions, f)

    def refuser() -> None:
        for _ in range(2):
            if plan_tiles(sessions, DEFAULT_REGION, True)[1]:  # as the flow: nothing dirty, no release
                _publish(sessions, *_fuse(sessions, incremental=True))

    def rebuilder() -> None:
        _publish(sessions, *_fuse(sessions, incremental=False))

    threads = [guarded(w) for w in (ingester, refuser, rebuilder)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    if plan_tiles(sessions, DEFAULT_REGION, True)[1]:  # the threads may have left nothing dirty
        _publish(sessions, *_fuse(sessions, incremental=True))
    with sessions() as s:
        assert q.count_tours(s) == 6
        assert q.dirty_tiles(s, q.get_region(s, DEFAULT_REGION).id) == []  # type: ignore[union-attr]
        assert all(r.status is ReleaseStatus.PUBLISHED for r in q.list_releases(s))
    _assert_each_parent_is_the_release_published_before(sessions)
