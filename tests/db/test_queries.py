"""Queries (db/queries.py) on SQLite and PostgreSQL: each one against a small hand-made database."""

from __future__ import annotations

import pytest
import shapely
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from db.models import Region, ReleaseKind, ReleaseStatus, TileState, Tour, TourObservation
from pipeline.release.publish import FeatureRow

CRS = "EPSG:32632"
BUILDER = {"host": "builder-host", "pid": 4242}


def _region(session: Session, name: str = "ka") -> Region:
    """A region; every test's "other" region has the same CRS: rows are keyed by region, not CRS."""
    return q.get_region(session, name) or q.create_region(session, name, CRS, (8.3, 48.9, 8.5, 49.1), 51.2, 0.2, 16)


def _tour(session: Session, tour_id: str, sha: str = "a" * 64, region: str = "ka") -> Tour:
    return q.add_tour(
        session,
        tour_id=tour_id,
        region_id=_region(session, region).id,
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
        zone = q.create_region(s, "utm32n", CRS, (5.0, -1.0, 13.0, 85.0), 51.2, 0.2, 16, auto_created=True)
        assert made.id is not None and made.auto_created is False and zone.auto_created is True
    with sessions.begin() as s:
        region = q.get_region(s, "karlsruhe", lock=True)
        assert region is not None and region.crs == CRS and region.halo_px == 16
        assert (region.lon_min_deg, region.lat_max_deg) == (8.3, 49.1)
        assert q.get_region(s, "elsewhere") is None
        assert [r.name for r in q.list_regions(s)] == ["karlsruhe", "utm32n"]  # creation order
        assert q.get_region_by_id(s, region.id) is region


def test_settings(sessions: sessionmaker[Session]) -> None:
    with sessions.begin() as s:
        assert q.get_setting(s, "auto_create_regions", True) is True  # absent: the default
        q.set_setting(s, "auto_create_regions", False)
    with sessions.begin() as s:
        assert q.get_setting(s, "auto_create_regions", True) is False
        q.set_setting(s, "auto_create_regions", True)
    with sessions() as s:
        assert q.get_setting(s, "auto_create_regions") is True


def test_tours_and_rejections(sessions: sessionmaker[Session]) -> None:
    with sessions.begin() as s:
        tour = _tour(s, "t1")
        tile = q.upsert_tiles(s, _region(s), [(0, 0)])[(0, 0)]
        _tour(s, "t-other", region="other")
        q.add_observation(s, tour, tile, 2, {"elements": []})
        q.record_rejection(s, "bad.jsonl", "no frames", "t9", 3, 1)
        q.record_rejection(s, "junk.json", "cannot read file")
    with sessions.begin() as s:
        found = q.find_tour(s, "t1")
        ka, other = _region(s).id, _region(s, "other").id
        assert found is not None and q.count_tours(s) == 2 and q.find_tour(s, "t2") is None
        assert q.count_tours(s, ka) == 1 and q.count_tours(s, other) == 1
        assert [t.tour_id for t in q.all_tours(s, ka)] == ["t1"] and [t.tour_id for t in q.all_tours(s, other)] == [
            "t-other"
        ]
        assert q.delete_tour(s, found) == [tile.id]  # the tiles it had observed
    with sessions() as s:
        left = s.scalar(select(func.count()).select_from(TourObservation).where(TourObservation.tile_pk == tile.id))
        assert q.count_tours(s, ka) == 0 and left == 0  # its observation rows went with it
        got = [(r.source_file, r.reason, r.tour_id, r.frame_index, r.element_index) for r in q.rejections(s)]
    assert got == [("bad.jsonl", "no frames", "t9", 3, 1), ("junk.json", "cannot read file", None, None, None)]


def test_tiles_and_observations(sessions: sessionmaker[Session]) -> None:
    with sessions.begin() as s:
        t1, t2 = _tour(s, "t1", "1" * 64), _tour(s, "t2", "2" * 64)
        ka, other = _region(s), _region(s, "other")
        tiles = q.upsert_tiles(s, ka, [(0, 0), (1, 0), (0, 1)])
        assert q.upsert_tiles(s, ka, [(1, 0)])[(1, 0)].id == tiles[(1, 0)].id  # existing: not duplicated
        assert q.upsert_tiles(s, ka, []) == {}
        theirs = q.upsert_tiles(s, other, [(0, 0), (1, 0)])  # another region, same CRS: never returned below
        assert theirs[(0, 0)].id != tiles[(0, 0)].id and theirs[(0, 0)].crs == CRS
        a, b = tiles[(0, 0)].id, tiles[(1, 0)].id
        q.add_observation(s, t2, tiles[(0, 0)], 1, {"elements": ["x"]})
        q.add_observation(s, t1, tiles[(0, 0)], 2, {"elements": ["y"]})
        q.add_observation(s, t1, tiles[(1, 0)], 3, {"elements": []})
        q.set_pose_correction(s, "t1", {"format": "gnmap-pose-correction/1"})
        q.set_fingerprint(s, a, "fp-a")
        q.mark_clean(s, [(a, 0), (b, 0)])  # stale: the correction of t1 raised both to version 1
        assert {t.id for t in q.dirty_tiles(s, ka.id)} >= {a, b}
        q.mark_clean(s, [(a, 1), (b, 1)])
        q.mark_dirty(s, [b, b])
        q.add_observation(s, _tour(s, "t3", "3" * 64, "other"), theirs[(1, 0)], 1, {"elements": []})
        ka_id, theirs_ids = ka.id, {t.id for t in theirs.values()}
    with sessions() as s:
        assert [(t.ix, t.iy) for t in q.tiles_with_observations(s, ka_id)] == [(0, 0), (1, 0)]
        assert [(t.ix, t.iy) for t in q.dirty_tiles(s, ka_id)] == [(0, 1), (1, 0)]
        assert [(t.ix, t.iy) for t in q.tiles_by_keys(s, ka_id, [(1, 0), (0, 0), (5, 5)])] == [(0, 0), (1, 0)]
        assert {t.id for t in q.tiles_by_keys(s, ka_id, [(0, 0), (1, 0)])}.isdisjoint(theirs_ids)
        assert q.tiles_by_keys(s, ka_id, []) == []
        assert sorted(t.id for t in q.tiles_by_ids(s, [a, b, a])) == sorted([a, b]) and q.tiles_by_ids(s, []) == []
        clean = q.tiles_by_keys(s, ka_id, [(0, 0)])[0]
        assert clean.state is TileState.CLEAN and clean.input_fingerprint == "fp-a"
        correction = {"format": "gnmap-pose-correction/1"}
        assert q.observations_of_tiles(s, [a, b]) == {
            a: [
                ("t1", "1" * 64, {"elements": ["y"]}, correction, "2024-05-01T02:00:00Z"),
                ("t2", "2" * 64, {"elements": ["x"]}, None, "2024-05-01T02:00:00Z"),
            ],
            b: [("t1", "1" * 64, {"elements": []}, correction, "2024-05-01T02:00:00Z")],
        }
        assert q.observation_keys_of_tiles(s, [a, b]) == {
            a: [("t1", "1" * 64, correction), ("t2", "2" * 64, None)],
            b: [("t1", "1" * 64, correction)],
        }
        assert q.observations_of_tiles(s, []) == {} and q.observation_keys_of_tiles(s, []) == {}


def test_fusion_cache(sessions: sessionmaker[Session]) -> None:
    with sessions.begin() as s:
        tiles = q.upsert_tiles(s, _region(s), [(0, 0), (1, 0)])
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
        ka, other = _region(s), _region(s, "other")
        ka_id, other_id = ka.id, other.id
        first = q.create_release(s, ReleaseKind.FULL, "vote", ka, builder=BUILDER)
        assert first.status is ReleaseStatus.BUILDING and first.stats == {"builder": BUILDER}
        assert (first.region_id, first.crs) == (ka_id, CRS)
        q.publish_release(s, first, {"n_features": 0})
        second = q.create_release(s, ReleaseKind.INCREMENTAL, "vote", ka, first.id, builder=BUILDER)
        doomed = q.create_release(s, ReleaseKind.FULL, "gmm", ka, builder={"host": "h", "pid": 1})
        other_region = q.create_release(s, ReleaseKind.FULL, "vote", other, builder=BUILDER)
        ids = (first.id, second.id, doomed.id, other_region.id)
    with sessions.begin() as s:
        assert [r.id for r in q.building_releases(s, ka_id)] == [ids[1], ids[2]]
        assert [r.id for r in q.building_releases(s, other_id)] == [ids[3]]
        q.mark_failed(s, ids[2], "abandoned")
        q.mark_failed(s, ids[0], "too late")  # only a building release can fail
    with sessions.begin() as s:
        assert [r.id for r in q.building_releases(s, ka_id)] == [ids[1]]
        failed = q.get_release(s, ids[2])
        assert failed is not None and failed.status is ReleaseStatus.FAILED and failed.stats == {"error": "abandoned"}
        published = q.get_release(s, ids[0])
        assert published is not None and published.status is ReleaseStatus.PUBLISHED
        assert published.stats == {"builder": BUILDER, "n_features": 0} and published.published_at is not None
        with pytest.raises(RuntimeError, match="not building"):
            q.publish_release(s, published, {})
        latest = q.latest_published_release(s, ka_id)
        assert latest is not None and latest.id == ids[0]
        assert q.latest_published_release(s, other_id) is None  # same CRS, another region
        assert q.regions_with_published_releases(s) == [ka_id]
        second_row = q.get_release(s, ids[1])
        assert second_row is not None and second_row.parent_id == ids[0]
        q.publish_release(s, second_row, {})
    with sessions() as s:
        latest = q.latest_published_release(s)
        assert latest is not None and latest.id == ids[1]  # published last
        assert [r.id for r in q.list_releases(s)] == sorted(ids) and q.get_release(s, 10_000) is None
        assert [r.id for r in q.list_releases(s, other_id)] == [ids[3]]


def test_features_are_written_read_and_copied_by_box(sessions: sessionmaker[Session]) -> None:
    rows = [_row("b-mid", 40.0, 60.0), _row("a-west", 0.0, 10.0), _row("c-east", 90.0, 100.0, "boundary")]
    legacy = FeatureRow("d-nobox", "ped_crossing", rows[0].geometry_wkb, 1, 0, 1, 0.9, None, None, None, None)
    with sessions.begin() as s:
        parent = q.create_release(s, ReleaseKind.FULL, "vote", _region(s), builder=BUILDER)
        child = q.create_release(s, ReleaseKind.INCREMENTAL, "vote", _region(s), parent.id, builder=BUILDER)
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
