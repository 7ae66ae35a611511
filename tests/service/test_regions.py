"""Many regions in one database (service/), on SQLite and PostgreSQL: each city gets its
own region, tile grid and releases; ingest assigns tours by position (pipeline/ingest/regions.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from db.models import RejectedInput, ReleaseKind, Tile, Tour
from pipeline.fusion.vote import VoteFusion
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.ingest.reader import iter_tour_file
from pipeline.ingest.regions import tour_positions_deg
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from service.batching import batched
from service.fusion import fuse_tile_batch, plan_tiles
from service.ingest import ingest_file
from service.regions import DEFAULT_REGION, add_region, auto_create_regions, set_auto_create_regions
from service.releases import publish_features, start_release

SIM = SimulatorConfig(route_length_m=(150.0, 300.0))
KARLSRUHE = generate_city(CityConfig(seed=11, size_m=(160.0, 160.0), origin_lonlat_deg=(8.40, 49.01)))
STUTTGART = generate_city(CityConfig(seed=12, size_m=(160.0, 160.0), origin_lonlat_deg=(9.18, 48.78)))  # zone 32N
BERLIN = generate_city(CityConfig(seed=13, size_m=(160.0, 160.0), origin_lonlat_deg=(13.40, 52.52)))  # zone 33N
#: lon/lat boxes of about 2 km around the two zone-32 cities
KARLSRUHE_BOX = (8.38, 49.00, 8.42, 49.02)
STUTTGART_BOX = (9.16, 48.77, 9.20, 48.79)


def _tours(city, path: Path, n: int, seed: int, prefix: str) -> Path:  # type: ignore[no-untyped-def]
    write_tours_jsonl(simulate_tours(city, SIM, n, seed, vehicle_prefix=prefix), path)
    return path


def _build(sessions: sessionmaker[Session], region: str) -> int:
    jobs, changed = plan_tiles(sessions, region, False)
    rid = start_release(sessions, region, ReleaseKind.FULL, "vote", None)
    for batch in batched(jobs, 8):
        fuse_tile_batch(sessions, region, batch, VoteFusion(), "vote")
    publish_features(sessions, region, rid, jobs, changed, "vote")
    return rid


def _tours_by_region(session: Session) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for region in q.list_regions(session):
        out[region.name] = {t.tour_id for t in q.all_tours(session, region.id)}
    return out


def test_two_cities_in_two_utm_zones_get_their_own_region_grid_and_release(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ka = ingest_file(sessions, _tours(KARLSRUHE, tmp_path / "ka.jsonl", 3, 1, "ka"))
    be = ingest_file(sessions, _tours(BERLIN, tmp_path / "be.jsonl", 3, 2, "be"))
    assert ka.regions_created == [DEFAULT_REGION] and be.regions_created == ["utm33n"]
    assert set(ka.dirty_tiles) == {DEFAULT_REGION} and set(be.dirty_tiles) == {"utm33n"}
    assert ka.changed_tours == {DEFAULT_REGION: 3} and be.changed_tours == {"utm33n": 3}
    with sessions() as s:
        default, berlin = q.get_region(s, DEFAULT_REGION), q.get_region(s, "utm33n")
        assert default is not None and berlin is not None
        assert (default.crs, berlin.crs) == ("EPSG:32632", "EPSG:32633") and berlin.auto_created
        assert _tours_by_region(s) == {DEFAULT_REGION: set(ka.ingested), "utm33n": set(be.ingested)}
        # each region's tiles and tours are in its own CRS
        for region in (default, berlin):
            tiles = q.tiles_with_observations(s, region.id)
            assert tiles and {t.crs for t in tiles} == {region.crs}
            assert {t.crs for t in q.all_tours(s, region.id)} == {region.crs}
    releases = {name: _build(sessions, name) for name in (DEFAULT_REGION, "utm33n")}
    again = _build(sessions, DEFAULT_REGION)
    with sessions() as s:
        for name, rid in releases.items():
            release = q.get_release(s, rid)
            region = q.get_region(s, name)
            assert release is not None and region is not None
            assert (release.region_id, release.crs, release.parent_id) == (region.id, region.crs, None)
            assert q.features_of_release(s, rid)
        # the parent of a region's release is that region's latest, not the other region's newer one
        assert q.get_release(s, again).parent_id == releases[DEFAULT_REGION]  # type: ignore[union-attr]
        assert q.latest_published_release(s, q.get_region(s, "utm33n").id).id == releases["utm33n"]  # type: ignore[union-attr]


def test_two_configured_cities_in_one_zone_get_separate_regions_and_releases(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    add_region(sessions, "karlsruhe", KARLSRUHE_BOX)
    add_region(sessions, "stuttgart", STUTTGART_BOX)
    with pytest.raises(ValueError, match="already exists"):
        add_region(sessions, "karlsruhe", KARLSRUHE_BOX)
    ka = ingest_file(sessions, _tours(KARLSRUHE, tmp_path / "ka.jsonl", 3, 1, "ka"))
    st = ingest_file(sessions, _tours(STUTTGART, tmp_path / "st.jsonl", 3, 2, "st"))
    assert ka.regions_created == [] and st.regions_created == []  # both cities are configured
    with sessions() as s:
        regions = {r.name: r for r in q.list_regions(s)}
        assert list(regions) == ["karlsruhe", "stuttgart"]
        assert regions["karlsruhe"].crs == regions["stuttgart"].crs == "EPSG:32632"
        assert not regions["karlsruhe"].auto_created
        assert _tours_by_region(s) == {"karlsruhe": set(ka.ingested), "stuttgart": set(st.ingested)}
        tile_regions = set(s.scalars(select(Tile.region_id)))
        assert tile_regions == {regions["karlsruhe"].id, regions["stuttgart"].id}
    rk, rs = _build(sessions, "karlsruhe"), _build(sessions, "stuttgart")
    with sessions() as s:
        assert q.get_release(s, rk).region_id == regions["karlsruhe"].id  # type: ignore[union-attr]
        assert q.get_release(s, rs).region_id == regions["stuttgart"].id  # type: ignore[union-attr]
        assert [r.id for r in q.list_releases(s, regions["stuttgart"].id)] == [rs]
        # the features of each release lie in its own city (tiles 60 km apart)
        ka_tiles = {(f.tile_ix, f.tile_iy) for f in q.features_of_release(s, rk)}
        st_tiles = {(f.tile_ix, f.tile_iy) for f in q.features_of_release(s, rs)}
        assert ka_tiles and st_tiles and ka_tiles.isdisjoint(st_tiles)
    # a release of one region cannot be published with another region's tiles
    jobs, changed = plan_tiles(sessions, "karlsruhe", False)
    other = start_release(sessions, "stuttgart", ReleaseKind.FULL, "vote", None)
    with pytest.raises(ValueError, match="not a release of region 'karlsruhe'"):
        publish_features(sessions, "karlsruhe", other, jobs, changed, "vote")


def test_a_tour_crossing_two_cities_goes_to_the_one_with_most_of_its_positions(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path = _tours(KARLSRUHE, tmp_path / "ka.jsonl", 4, 3, "ka")
    tours = [t for t in iter_tour_file(path) if not isinstance(t, Exception)]
    # split the city at the median longitude of the first tour's poses, just off a pose: both
    # cities hold part of every tour, and the counts decide
    lons = np.sort(tour_positions_deg(tours[0])[:, 0])
    split = float((lons[len(lons) // 2 - 1] + lons[len(lons) // 2]) / 2) + 1e-9
    add_region(sessions, "west", (8.0, 48.0, split, 50.0))
    add_region(sessions, "east", (split, 48.0, 9.0, 50.0))
    report = ingest_file(sessions, path)
    assert len(report.ingested) == 4 and report.regions_created == []
    expected: dict[str, set[str]] = {"west": set(), "east": set()}
    crossing = 0
    for tour in tours:
        lon = tour_positions_deg(tour)[:, 0]
        n_west, n_east = int((lon <= split).sum()), int((lon > split).sum())
        crossing += n_west > 0 and n_east > 0
        expected["west" if n_west >= n_east else "east"].add(tour.tour_id)  # a tie: west, created first
    assert crossing >= 1, "the test needs a tour that crosses the border"
    with sessions() as s:
        assert _tours_by_region(s) == expected
        # a tour is never split: all its observations are in its region's grid
        for name, ids in expected.items():
            region = q.get_region(s, name)
            for tour_id in ids:
                row = q.find_tour(s, tour_id)
                assert row is not None and row.region_id == region.id  # type: ignore[union-attr]
                assert {o.tile.region_id for o in row.observations} == {region.id}  # type: ignore[union-attr]


def test_a_tour_in_no_region_is_rejected_when_auto_creation_is_off(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    assert auto_create_regions(sessions) is True  # the default
    add_region(sessions, "karlsruhe", KARLSRUHE_BOX)
    set_auto_create_regions(sessions, False)
    assert auto_create_regions(sessions) is False
    ka = ingest_file(sessions, _tours(KARLSRUHE, tmp_path / "ka.jsonl", 2, 1, "ka"))
    be = ingest_file(sessions, _tours(BERLIN, tmp_path / "be.jsonl", 2, 2, "be"))
    assert len(ka.ingested) == 2 and be.ingested == [] and len(be.rejected) == 2
    with sessions() as s:
        assert [r.name for r in q.list_regions(s)] == ["karlsruhe"]
        rows = list(s.scalars(select(RejectedInput).order_by(RejectedInput.id)))
        assert sorted(r.tour_id for r in rows) == sorted(be.rejected)
        assert all("no position of the tour lies in a region" in r.reason and "'karlsruhe'" in r.reason for r in rows)
        assert all(r.source_file.endswith("be.jsonl") for r in rows)
        assert s.scalar(select(Tour).where(Tour.tour_id.in_(be.rejected))) is None
    set_auto_create_regions(sessions, True)  # on again: the same tours get a region
    again = ingest_file(sessions, tmp_path / "be.jsonl")
    assert len(again.ingested) == 2 and again.regions_created == ["utm33n"]


def test_replacing_a_tour_that_moved_region_dirties_its_old_tiles(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import json

    path = _tours(KARLSRUHE, tmp_path / "ka.jsonl", 1, 1, "ka")
    ingest_file(sessions, path)
    _build(sessions, DEFAULT_REGION)
    record = json.loads(path.read_text().splitlines()[0])
    for frame in record["frames"]:  # the same tour id, now driven in Berlin
        frame["pose"]["lon"] += 13.40 - 8.40
        frame["pose"]["lat"] += 52.52 - 49.01
    moved = tmp_path / "moved.jsonl"
    moved.write_text(json.dumps(record) + "\n")
    report = ingest_file(sessions, moved, replace=True)
    assert report.replaced == [record["tour_id"]] and report.regions_created == ["utm33n"]
    assert set(report.dirty_tiles) == {DEFAULT_REGION, "utm33n"}  # both regions must be re-fused
    with sessions() as s:
        default = q.get_region(s, DEFAULT_REGION)
        assert {(t.ix, t.iy) for t in q.dirty_tiles(s, default.id)} == report.dirty_tiles[DEFAULT_REGION]  # type: ignore[union-attr]
        assert q.count_tours(s, default.id) == 0  # type: ignore[union-attr]
