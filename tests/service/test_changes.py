"""Changes of the world through the service's units of work (SQLite and PostgreSQL): a removed
crossing is listed as removed by the release whose tours show it, leaves the map, is exported as
a layer, stays listed (not new) in the next release, and ``gnmap diff`` attributes it to the world."""

from __future__ import annotations

import json
from pathlib import Path

import shapely

from db import queries as q
from db.models import ReleaseKind
from pipeline.fusion.vote import VoteFusion
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from service.batching import batched
from service.fusion import fuse_tile_batch, plan_tiles
from service.ingest import ingest_file
from service.reading import attributed_diff, export_release
from service.regions import DEFAULT_REGION
from service.releases import publish_features, start_release
from tests.conftest import RemovedCrossing


def _release(sessions, incremental: bool = False) -> tuple[int, set[tuple[int, int]]]:  # type: ignore[no-untyped-def]
    """A vote release of the default region: (its id, the tiles whose features it re-fused)."""
    jobs, changed = plan_tiles(sessions, DEFAULT_REGION, incremental=incremental)
    kind = ReleaseKind.INCREMENTAL if incremental else ReleaseKind.FULL
    rid = start_release(sessions, DEFAULT_REGION, kind, "vote", None)
    for batch in batched(jobs, 16):
        fuse_tile_batch(sessions, DEFAULT_REGION, batch, VoteFusion(), "vote")
    publish_features(sessions, DEFAULT_REGION, rid, jobs, changed, "vote")
    return rid, {(j.key.ix, j.key.iy) for j in changed}


def _full_release(sessions) -> int:  # type: ignore[no-untyped-def]
    return _release(sessions)[0]


def _area_release(sessions) -> int:  # type: ignore[no-untyped-def]
    """A vote full release published area by area, 2 x 2 tiles each (the nightly rebuild's path)."""
    from service.releases import finish_full_release, publish_area, release_areas

    jobs, _ = plan_tiles(sessions, DEFAULT_REGION, incremental=False)
    rid = start_release(sessions, DEFAULT_REGION, ReleaseKind.FULL, "vote", None)
    for batch in batched(jobs, 16):
        fuse_tile_batch(sessions, DEFAULT_REGION, batch, VoteFusion(), "vote")
    areas = release_areas(jobs, 2)
    for area in areas:
        publish_area(sessions, DEFAULT_REGION, rid, area, "vote")
    finish_full_release(sessions, DEFAULT_REGION, rid, jobs, None, 0.0, len(areas))
    return rid


def _tour_files(removed_crossing: RemovedCrossing, tmp_path: Path) -> tuple[Path, Path]:
    """The tours before and after the change, as two files."""
    n = removed_crossing.n_before
    before, after = tmp_path / "before.jsonl", tmp_path / "after.jsonl"
    write_tours_jsonl(removed_crossing.tours[:n], before)
    write_tours_jsonl(removed_crossing.tours[n:], after)
    return before, after


def test_a_removed_crossing_is_listed_leaves_the_map_and_is_attributed_to_the_world(  # type: ignore[no-untyped-def]
    sessions, removed_crossing: RemovedCrossing, tmp_path: Path
) -> None:
    before_file, after_file = _tour_files(removed_crossing, tmp_path)
    ingest_file(sessions, before_file)
    before = _full_release(sessions)
    ingest_file(sessions, after_file)
    after = _full_release(sessions)
    again = _full_release(sessions)  # nothing new: the change stays listed, not new
    place = removed_crossing.change.where_xy_m()

    with sessions() as s:
        assert not [r for r in q.changes_of_release(s, before) if r.category == "ped_crossing"]
        listed = [r for r in q.changes_of_release(s, after) if r.outline.intersects(place)]
        assert [(r.category, r.kind, r.first_release_id) for r in listed] == [("ped_crossing", "removed", after)]
        stats = q.get_release(s, after).stats  # type: ignore[union-attr]
        assert stats["new_changes"].get("removed", 0) >= 1 and stats["changes"] == q.change_counts(s, after)
        kept = [r for r in q.changes_of_release(s, again) if r.outline.intersects(place)]
        assert [(r.kind, r.first_release_id) for r in kept] == [("removed", after)]
        assert q.change_counts(s, again, new=True) == {}
        crossings = {
            rid: [
                f
                for f in q.features_of_release(s, rid)
                if f.category == "ped_crossing" and shapely.from_wkb(f.geometry_wkb).intersects(place)
            ]
            for rid in (before, after)
        }
    assert crossings[before] and not crossings[after]

    engine = sessions.kw["bind"]
    exported = export_release(engine, again, "geojson", tmp_path / "map.geojson")
    layer = json.loads(exported.changes_path.read_text())
    assert exported.changes_count == len(layer["features"]) >= 1
    props = [f["properties"] for f in layer["features"] if f["properties"]["category"] == "ped_crossing"]
    assert props and all(p["kind"] == "removed" and p["new"] is False and p["first_release"] == after for p in props)
    # a GeoPackage holds the same changes as a layer, and does not overwrite the GeoJSON's file
    from pipeline.export.geopackage import read_geopackage_changes

    packed = export_release(engine, again, "gpkg", tmp_path / "map.gpkg")
    assert packed.changes_path == tmp_path / "map.gpkg" and json.loads(exported.changes_path.read_text()) == layer
    rows = read_geopackage_changes(packed.path)
    assert len(rows) == packed.changes_count == exported.changes_count
    geo = [(f["properties"]["category"], f["properties"]["kind"], f["properties"]["since"]) for f in layer["features"]]
    assert sorted((r["category"], r["kind"], r["since"]) for r in rows) == sorted(geo)
    assert all(r["outline"].is_valid and r["outline"].area > 0 and r["release"] == again for r in rows)
    import pyogrio.raw  # GDAL reads the layer as a GeoPackage polygon layer with its attributes

    meta, _, geometry, fields = pyogrio.raw.read(packed.path, layer="changes")
    assert meta["geometry_type"] == "Polygon" and len(geometry) == len(rows)
    assert sorted(fields[list(meta["fields"]).index("kind")]) == sorted(r["kind"] for r in rows)
    assert packed.preview_path == exported.preview_path == tmp_path / "map.png" and packed.preview_path.is_file()

    attributed = attributed_diff(engine, before, after)
    gone = {f.feature_id for f in crossings[before]}
    assert gone <= set(attributed.world.removed) and not gone & set(attributed.refusion.removed)


def test_an_incremental_release_lists_the_change_and_keeps_the_other_tiles_changes(  # type: ignore[no-untyped-def]
    sessions, removed_crossing: RemovedCrossing, tmp_path: Path
) -> None:
    before_file, after_file = _tour_files(removed_crossing, tmp_path)
    ingest_file(sessions, before_file)
    full = _full_release(sessions)
    ingest_file(sessions, after_file)
    rid, updated = _release(sessions, incremental=True)
    place = removed_crossing.change.where_xy_m()
    with sessions() as s:
        listed = [r for r in q.changes_of_release(s, rid) if r.outline.intersects(place)]
        assert [(r.category, r.kind) for r in listed] == [("ped_crossing", "removed")]
        # the parent's changes of the tiles this release did not re-fuse are carried as they were
        kept = [r for r in q.changes_of_release(s, full) if r.tile not in updated]
        carried = [r for r in q.changes_of_release(s, rid) if r.tile not in updated]
        assert carried == kept


def test_mappers_confirm_and_reject_changes_and_the_decisions_follow_them(  # type: ignore[no-untyped-def]
    sessions, removed_crossing: RemovedCrossing, tmp_path: Path, capsys
) -> None:
    from cli import main
    from pipeline.release.reviews import Decision
    from service.changes import list_changes, open_changes, review_change

    before_file, after_file = _tour_files(removed_crossing, tmp_path)
    ingest_file(sessions, before_file)
    _full_release(sessions)
    ingest_file(sessions, after_file)
    after = _full_release(sessions)
    place = removed_crossing.change.where_xy_m()
    listed = list_changes(sessions, after)
    (crossing,) = [c for c in listed if c.row.category == "ped_crossing" and c.row.outline.intersects(place)]
    assert crossing.status == "open" and crossing in open_changes(sessions, after)
    others = [c for c in listed if c is not crossing]

    # rejected: gone from the list of this and of the next release (no new evidence), kept in --all
    rejected = review_change(sessions, crossing.change_id, Decision.REJECTED, "mapper-a", "still painted")
    assert rejected.status == "rejected" and rejected.review is not None and rejected.review.release_id == after
    again = _full_release(sessions)
    assert crossing.change_id not in {c.change_id for c in list_changes(sessions, after)}
    hidden = [c for c in list_changes(sessions, again, include_hidden=True) if c.row.outline.intersects(place)]
    assert [c.status for c in hidden if c.row.category == "ped_crossing"] == ["rejected"]
    assert len(list_changes(sessions, again)) == len(others)

    # confirmed on the next release: the latest decision counts, shown with who and why
    (same,) = [c for c in hidden if c.row.category == "ped_crossing"]
    review_change(sessions, same.change_id, Decision.CONFIRMED, "mapper-b", "gone, checked on site")
    (shown,) = [c for c in list_changes(sessions, again) if c.change_id == same.change_id]
    assert shown.status == "confirmed" and shown.as_dict()["reviewer"] == "mapper-b"

    # the same through the CLI, on the same database (a restart: nothing is kept in memory)
    db = str(sessions.kw["bind"].url.render_as_string(hide_password=False))
    assert main(["changes", "list", "--db", db, "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {r["id"]: r["status"] for r in rows}[same.change_id] == "confirmed"
    open_id = next((r["id"] for r in rows if r["status"] == "open"), None)
    if open_id is not None:
        assert main(["changes", "reject", str(open_id), "--by", "mapper-c", "--comment", "shadow", "--db", db]) == 0
        assert f"change {open_id}" in capsys.readouterr().out
        assert main(["changes", "list", "--db", db, "--json"]) == 0
        assert open_id not in {json.loads(line)["id"] for line in capsys.readouterr().out.splitlines()}
    assert main(["changes", "confirm", "999999", "--by", "x", "--db", db]) == 2
    assert "no change 999999" in capsys.readouterr().err


def test_a_rejected_removal_keeps_the_element_in_the_map_until_a_confirmation(  # type: ignore[no-untyped-def]
    sessions, removed_crossing: RemovedCrossing, tmp_path: Path
) -> None:
    """The mapper says the crossing is still there: the next releases, incremental and full,
    draw it as their parent did (same id and geometry), and the change stays found but unlisted;
    a later confirmation replaces the rejection and the crossing leaves the map again."""
    from pipeline.release.reviews import Decision
    from service.changes import list_changes, review_change

    before_file, after_file = _tour_files(removed_crossing, tmp_path)
    ingest_file(sessions, before_file)
    before = _full_release(sessions)
    ingest_file(sessions, after_file)
    after = _full_release(sessions)
    place = removed_crossing.change.where_xy_m()

    def crossings_at_the_place(release_id: int) -> dict[str, bytes]:
        with sessions() as s:
            return {
                f.feature_id: f.geometry_wkb
                for f in q.features_of_release(s, release_id)
                if f.category == "ped_crossing"
                and not f.provisional
                and shapely.from_wkb(f.geometry_wkb).intersects(place)
            }

    painted = crossings_at_the_place(before)
    assert painted and not crossings_at_the_place(after)
    listed = list_changes(sessions, after)
    (change,) = [c for c in listed if c.row.category == "ped_crossing" and c.row.outline.intersects(place)]
    review_change(sessions, change.change_id, Decision.REJECTED, "mapper-a", "still painted")
    incremental, updated = _release(sessions, incremental=True)  # the decision made its tile dirty
    assert change.row.tile in updated
    full = _full_release(sessions)
    by_area = _area_release(sessions)  # the nightly rebuild's path
    for rid in (incremental, full, by_area):
        assert crossings_at_the_place(rid) == painted, rid  # the parent's crossing, its id and geometry
        hidden = [c for c in list_changes(sessions, rid, include_hidden=True) if c.row.outline.intersects(place)]
        assert [c.status for c in hidden if c.row.category == "ped_crossing"] == ["rejected"]  # found, not listed

    (same,) = [c for c in hidden if c.row.category == "ped_crossing"]
    review_change(sessions, same.change_id, Decision.CONFIRMED, "mapper-b", "gone, checked on site")
    assert not crossings_at_the_place(_full_release(sessions))
