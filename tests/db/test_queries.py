"""Queries (db/queries.py) on SQLite and PostgreSQL: each one against a small hand-made database."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import shapely
from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from db.migrate import upgrade
from db.models import ReleaseKind, ReleaseStatus, TileState, Tour
from db.session import make_engine, session_factory
from pipeline.release.publish import FeatureRow

CRS = "EPSG:32632"
BUILDER = {"host": "builder-host", "pid": 4242}


@pytest.fixture()
def sessions(db_url: str) -> Iterator[sessionmaker[Session]]:
    engine = make_engine(db_url)
    upgrade(engine)
    yield session_factory(engine)
    engine.dispose()


def _tour(session: Session, tour_id: str, sha: str = "a" * 64) -> Tour:
    return q.add_tour(
        session,
        tour_id=tour_id,
        vehicle_id="v1",
        started_at="2024-05-01T02:00:00Z",
        content_sha256=sha,
        raw_record="{}",
        crs=CRS,
        n_frames=1,
        n_elements=2,
        source_file="night.jsonl",
    )


def _row(feature_id: str, x0_m: float, x1_m: float, category: str = "divider") -> FeatureRow:
    """A horizontal line from x0 to x1 at y = 0 (CRS metres)."""
    wkb = shapely.to_wkb(shapely.LineString([(x0_m, 0.0), (x1_m, 0.0)]))
    return FeatureRow(feature_id, category, wkb, 0, 0, 2, 0.5, x0_m, 0.0, x1_m, 0.0)


def test_regions(sessions: sessionmaker[Session]) -> None:
    with sessions.begin() as s:
        made = q.create_region(s, "karlsruhe", CRS, (8.3, 48.9, 8.5, 49.1), 51.2, 0.2, 16)
        assert made.id is not None
    with sessions.begin() as s:
        region = q.get_region(s, "karlsruhe", lock=True)
        assert region is not None and region.crs == CRS and region.halo_px == 16
        assert (region.lon_min_deg, region.lat_max_deg) == (8.3, 49.1)
        assert q.get_region(s, "elsewhere") is None


def test_tours_and_rejections(sessions: sessionmaker[Session]) -> None:
    with sessions.begin() as s:
        tour = _tour(s, "t1")
        tile = q.upsert_tiles(s, CRS, [(0, 0)])[(0, 0)]
        q.add_observation(s, tour, tile, 2, {"elements": []})
        q.record_rejection(s, "bad.jsonl", "no frames", "t9", 3, 1)
        q.record_rejection(s, "junk.json", "cannot read file")
    with sessions.begin() as s:
        found = q.find_tour(s, "t1")
        assert found is not None and q.count_tours(s) == 1 and q.find_tour(s, "t2") is None
        assert [t.tour_id for t in q.all_tours(s, CRS)] == ["t1"] and q.all_tours(s, "EPSG:32633") == []
        assert q.delete_tour(s, found) == [tile.id]  # the tiles it had observed
    with sessions() as s:
        assert q.count_tours(s) == 0 and q.observation_counts(s, [tile.id]) == {}
        got = [(r.source_file, r.reason, r.tour_id, r.frame_index, r.element_index) for r in q.rejections(s)]
    assert got == [("bad.jsonl", "no frames", "t9", 3, 1), ("junk.json", "cannot read file", None, None, None)]


def test_tiles_and_observations(sessions: sessionmaker[Session]) -> None:
    with sessions.begin() as s:
        t1, t2 = _tour(s, "t1", "1" * 64), _tour(s, "t2", "2" * 64)
        tiles = q.upsert_tiles(s, CRS, [(0, 0), (1, 0), (0, 1)])
        assert q.upsert_tiles(s, CRS, [(1, 0)])[(1, 0)].id == tiles[(1, 0)].id  # existing: not duplicated
        assert q.upsert_tiles(s, CRS, []) == {}
        q.upsert_tiles(s, "EPSG:32633", [(0, 0)])  # another CRS: never returned below
        a, b = tiles[(0, 0)].id, tiles[(1, 0)].id
        q.add_observation(s, t2, tiles[(0, 0)], 1, {"elements": ["x"]})
        q.add_observation(s, t1, tiles[(0, 0)], 2, {"elements": ["y"]})
        q.add_observation(s, t1, tiles[(1, 0)], 3, {"elements": []})
        q.set_pose_correction(s, "t1", {"format": "gnmap-pose-correction/1"})
        q.set_fingerprint(s, a, "fp-a")
        q.mark_clean(s, [a, b])
        q.mark_dirty(s, [b, b])
    with sessions() as s:
        assert [(t.ix, t.iy) for t in q.tiles_with_observations(s, CRS)] == [(0, 0), (1, 0)]
        assert [(t.ix, t.iy) for t in q.dirty_tiles(s, CRS)] == [(0, 1), (1, 0)]
        assert [(t.ix, t.iy) for t in q.tiles_by_keys(s, CRS, [(1, 0), (0, 0), (5, 5)])] == [(0, 0), (1, 0)]
        assert q.tiles_by_keys(s, CRS, []) == []
        clean = q.tiles_by_keys(s, CRS, [(0, 0)])[0]
        assert clean.state is TileState.CLEAN and clean.input_fingerprint == "fp-a"
        correction = {"format": "gnmap-pose-correction/1"}
        assert q.observations_of_tiles(s, [a, b]) == {
            a: [("t1", "1" * 64, {"elements": ["y"]}, correction), ("t2", "2" * 64, {"elements": ["x"]}, None)],
            b: [("t1", "1" * 64, {"elements": []}, correction)],
        }
        assert q.observation_keys_of_tiles(s, [a, b]) == {
            a: [("t1", "1" * 64, correction), ("t2", "2" * 64, None)],
            b: [("t1", "1" * 64, correction)],
        }
        assert q.observations_of_tiles(s, []) == {} and q.observation_keys_of_tiles(s, []) == {}
        assert q.observation_counts(s, [a, b, tiles[(0, 1)].id]) == {a: 2, b: 1}
        assert q.observation_counts(s, []) == {}


def test_fusion_cache(sessions: sessionmaker[Session]) -> None:
    with sessions.begin() as s:
        tiles = q.upsert_tiles(s, CRS, [(0, 0), (1, 0)])
        a, b = tiles[(0, 0)].id, tiles[(1, 0)].id
        q.store_fusion(s, a, "fp-a", "vote", {"elements": [1]})
        q.store_fusion(s, a, "fp-a", "vote", {"elements": [2]})  # a concurrent run's copy: ignored
        q.store_fusion(s, b, "fp-b-old", "vote", {"elements": [3]})
    with sessions() as s:
        wanted = [(a, "fp-a"), (b, "fp-b")]
        assert q.cached_fusions(s, wanted, "vote") == {a: {"elements": [1]}}  # b's inputs changed
        assert q.cached_fusion_tiles(s, wanted, "vote") == {a}
        assert q.cached_fusions(s, wanted, "gmm") == {} and q.cached_fusion_tiles(s, wanted, "gmm") == set()
        assert q.cached_fusions(s, [], "vote") == {} and q.cached_fusion_tiles(s, [], "vote") == set()


def test_model_versions_are_registered_once(sessions: sessionmaker[Session]) -> None:
    with sessions.begin() as s:
        first = q.register_model_version(s, "f" * 64, "mae", {"epochs": 3})
        again = q.register_model_version(s, "f" * 64, "other name", {})
        assert again.id == first.id and again.name == "mae"


def test_release_lifecycle(sessions: sessionmaker[Session]) -> None:
    with sessions.begin() as s:
        first = q.create_release(s, ReleaseKind.FULL, "vote", CRS, builder=BUILDER)
        assert first.status is ReleaseStatus.BUILDING and first.stats == {"builder": BUILDER}
        q.publish_release(s, first, {"n_features": 0})
        second = q.create_release(s, ReleaseKind.INCREMENTAL, "vote", CRS, first.id, builder=BUILDER)
        doomed = q.create_release(s, ReleaseKind.FULL, "gmm", CRS, builder={"host": "h", "pid": 1})
        other_region = q.create_release(s, ReleaseKind.FULL, "vote", "EPSG:32633", builder=BUILDER)
        ids = (first.id, second.id, doomed.id, other_region.id)
    with sessions.begin() as s:
        assert [r.id for r in q.building_releases(s, CRS)] == [ids[1], ids[2]]
        q.mark_failed(s, ids[2], "abandoned")
        q.mark_failed(s, ids[0], "too late")  # only a building release can fail
    with sessions.begin() as s:
        assert [r.id for r in q.building_releases(s, CRS)] == [ids[1]]
        failed = q.get_release(s, ids[2])
        assert failed is not None and failed.status is ReleaseStatus.FAILED and failed.stats == {"error": "abandoned"}
        published = q.get_release(s, ids[0])
        assert published is not None and published.status is ReleaseStatus.PUBLISHED
        assert published.stats == {"builder": BUILDER, "n_features": 0} and published.published_at is not None
        with pytest.raises(RuntimeError, match="not building"):
            q.publish_release(s, published, {})
        latest = q.latest_published_release(s, CRS)
        assert latest is not None and latest.id == ids[0]
        assert q.latest_published_release(s, "EPSG:32633") is None
        second_row = q.get_release(s, ids[1])
        assert second_row is not None and second_row.parent_id == ids[0]
        q.publish_release(s, second_row, {})
    with sessions() as s:
        latest = q.latest_published_release(s)
        assert latest is not None and latest.id == ids[1]  # published last
        assert [r.id for r in q.list_releases(s)] == sorted(ids) and q.get_release(s, 10_000) is None


def test_features_are_written_read_and_copied_by_box(sessions: sessionmaker[Session]) -> None:
    rows = [_row("b-mid", 40.0, 60.0), _row("a-west", 0.0, 10.0), _row("c-east", 90.0, 100.0, "boundary")]
    legacy = FeatureRow("d-nobox", "ped_crossing", rows[0].geometry_wkb, 1, 0, 1, 0.9, None, None, None, None)
    with sessions.begin() as s:
        parent = q.create_release(s, ReleaseKind.FULL, "vote", CRS, builder=BUILDER)
        child = q.create_release(s, ReleaseKind.INCREMENTAL, "vote", CRS, parent.id, builder=BUILDER)
        assert q.add_features(s, parent.id, [*rows, legacy]) == 4
        parent_id, child_id = parent.id, child.id
    box_m = (35.0, -1.0, 65.0, 1.0)
    with sessions.begin() as s:
        assert q.features_of_release(s, parent_id) == sorted([*rows, legacy], key=lambda r: r.feature_id)
        near = q.features_near(s, parent_id, box_m)
        assert [r.feature_id for r in near] == ["b-mid", "d-nobox"]  # a row without a box is always near
        assert near[0] == rows[0]  # every column back as written
        assert q.copy_features_not_near(s, parent_id, child_id, box_m) == 2
        assert q.feature_counts(s, parent_id) == {"divider": 2, "boundary": 1, "ped_crossing": 1}
    with sessions() as s:
        assert q.features_of_release(s, child_id) == [rows[1], rows[2]]  # same ids, same geometry bytes
        assert q.feature_counts(s, child_id) == {"divider": 1, "boundary": 1}
        assert q.features_of_release(s, 10_000) == [] and q.feature_counts(s, 10_000) == {}
