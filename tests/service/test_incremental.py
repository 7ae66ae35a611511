"""Incremental releases read only the parent's features near the re-fused tiles and copy the
rest inside the database: the result must equal re-stitching against the whole parent."""

from __future__ import annotations

from pathlib import Path

import shapely
from sqlalchemy import text

from db import queries as q
from db.migrate import downgrade, upgrade
from db.models import ReleaseKind
from db.session import make_engine, session_factory
from pipeline.core.elements import element_geometry
from pipeline.fusion.registry import fusion_key
from pipeline.fusion.vote import VoteFusion
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.raster.payloads import elements_from_payload, input_fingerprint
from pipeline.release.publish import plan_incremental_release
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from service.batching import batched
from service.fusion import fuse_tile_batch, plan_tiles, tile_inputs
from service.ingest import ingest_file
from service.regions import DEFAULT_REGION, freshness_of, grid_of
from service.releases import publish_features, start_release

CITY = generate_city(CityConfig(seed=17, size_m=(420.0, 420.0)))


def _build(sessions, incremental: bool) -> dict:  # type: ignore[no-untyped-def]
    jobs, changed = plan_tiles(sessions, DEFAULT_REGION, incremental)
    kind = ReleaseKind.INCREMENTAL if incremental else ReleaseKind.FULL
    rid = start_release(sessions, DEFAULT_REGION, kind, "vote", None)
    for batch in batched(jobs, 16):
        fuse_tile_batch(sessions, DEFAULT_REGION, batch, VoteFusion(), "vote")
    stats = publish_features(sessions, DEFAULT_REGION, rid, jobs, changed, "vote")
    return {"release_id": rid, "changed": changed, "stats": stats}


def test_incremental_release_equals_restitching_the_whole_parent(db_url: str, tmp_path: Path) -> None:
    engine = make_engine(db_url)
    upgrade(engine)
    sessions = session_factory(engine)
    night = tmp_path / "night.jsonl"
    write_tours_jsonl(simulate_tours(CITY, SimulatorConfig(route_length_m=(300.0, 600.0)), 14, seed=1), night)
    ingest_file(sessions, night)
    full = _build(sessions, incremental=False)
    extra = tmp_path / "extra.jsonl"
    write_tours_jsonl(
        simulate_tours(CITY, SimulatorConfig(route_length_m=(120.0, 120.0)), 1, seed=5, vehicle_prefix="x"), extra
    )
    ingest_file(sessions, extra)
    inc = _build(sessions, incremental=True)

    with sessions() as s:
        region = q.get_region(s, DEFAULT_REGION)
        assert region is not None
        grid = grid_of(region)
        parent = q.features_of_release(s, full["release_id"])
        obs = tile_inputs(s, [j.tile_id for j in inc["changed"]], grid.crs)
        fps = {tid: input_fingerprint((t, sha) for t, sha, _ in rows) for tid, rows in obs.items()}
        cached = q.cached_fusions(s, list(fps.items()), fusion_key("vote", freshness_of(region)))
        new_tiles = {j.key: elements_from_payload(cached[j.tile_id]) for j in inc["changed"]}
        got = {(f.feature_id, f.category, f.geometry_wkb) for f in q.features_of_release(s, inc["release_id"])}
    # reference: the same plan against the whole parent, nothing copied inside the database
    plan = plan_incremental_release(new_tiles, grid, parent)
    want = {(r.feature_id, r.category, r.geometry_wkb) for r in plan.kept}
    fresh_want = {(fid, f.element.category.value, shapely.to_wkb(element_geometry(f.element))) for fid, f in plan.fresh}
    assert got == want | fresh_want  # same ids, same categories, byte-identical geometry
    # most of the city was copied inside the database, not loaded
    assert inc["stats"].features_copied_in_db > 0.5 * full["stats"].n_features > len(plan.fresh)
    assert inc["stats"].n_features == len(got)
    engine.dispose()


def test_migration_0002_backfills_and_drops_the_boxes(db_url: str) -> None:
    engine = make_engine(db_url)
    upgrade(engine, "0001")
    wkb = shapely.to_wkb(shapely.LineString([(1.0, 2.0), (5.0, -3.0)]))
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO map_releases (kind, status, method, crs, created_at, stats)"
                " VALUES ('full', 'published', 'vote', 'EPSG:32632', CURRENT_TIMESTAMP, '{}')"
            )
        )
        rid = conn.execute(text("SELECT max(id) FROM map_releases")).scalar_one()
        conn.execute(
            text(
                "INSERT INTO map_features (release_id, feature_id, category, geometry_wkb, tile_ix, tile_iy,"
                " n_tours, confidence) VALUES (:r, 'f1', 'divider', :g, 0, 0, 1, 0.5)"
            ),
            {"r": rid, "g": wkb},
        )
    upgrade(engine)
    with engine.connect() as conn:
        box = conn.execute(text("SELECT min_x_m, min_y_m, max_x_m, max_y_m FROM map_features")).one()
    assert tuple(box) == (1.0, -3.0, 5.0, 2.0)
    downgrade(engine, "0001")
    with engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM map_features")).scalar_one() == 1
    engine.dispose()
