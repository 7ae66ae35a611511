"""Migrations: empty -> head -> base with data in the tables, single head, both backends; 0002 ->
0004 (many regions) -> 0003 with data."""

from __future__ import annotations

import pytest
from sqlalchemy import inspect, text
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError

from db.migrate import downgrade, heads, upgrade
from db.models import Base
from db.session import make_engine

_REGION_ROW = (
    "INSERT INTO regions (id, name, crs, lon_min_deg, lat_min_deg, lon_max_deg, lat_max_deg,"
    " tile_size_m, resolution_m, halo_px, auto_created, created_at)"
    " VALUES (1, 'utm32n', 'EPSG:32632', 5, -1, 13, 85, 51.2, 0.2, 16, true, CURRENT_TIMESTAMP)"
)
_TOUR_ROW = (
    "INSERT INTO tours (tour_id, region_id, vehicle_id, started_at, content_sha256, raw_record, crs,"
    " n_frames, n_elements, source_file, ingested_at) VALUES ('t1', 1, 'v1', '2026-12-01T08:15:00Z',"
    " 'ab', :raw, 'EPSG:32632', 0, 0, 'x.json', CURRENT_TIMESTAMP)"
)


def test_single_head() -> None:
    assert len(heads()) == 1


def test_upgrade_then_downgrade_with_data(db_url: str) -> None:
    engine = make_engine(db_url)
    upgrade(engine)
    tables = set(inspect(engine).get_table_names())
    assert set(Base.metadata.tables) <= tables
    with engine.begin() as conn:
        conn.execute(text(_REGION_ROW))
        conn.execute(text(_TOUR_ROW), {"raw": "{}"})
        conn.execute(
            text(
                "INSERT INTO tiles (region_id, crs, ix, iy, state, input_fingerprint, updated_at)"
                " VALUES (1, 'EPSG:32632', 1, 2, 'dirty', '', CURRENT_TIMESTAMP)"
            )
        )
    downgrade(engine, "base")
    remaining = set(inspect(engine).get_table_names()) - {"alembic_version"}
    assert remaining == set()
    upgrade(engine)  # and back up again on the emptied database
    assert set(Base.metadata.tables) <= set(inspect(engine).get_table_names())
    engine.dispose()


def test_head_matches_models(db_url: str) -> None:
    """The migrated schema has every column and index the ORM declares (no drift between models
    and migrations)."""
    engine = make_engine(db_url)
    upgrade(engine)
    insp = inspect(engine)
    for name, table in Base.metadata.tables.items():
        cols = {c["name"] for c in insp.get_columns(name)}
        assert {c.name for c in table.columns} == cols, name
        indexes = {i["name"]: bool(i["unique"]) for i in insp.get_indexes(name)}
        for index in table.indexes:  # the unique feature ids (0005) among them
            assert indexes.get(index.name) == bool(index.unique), (name, index.name)
    engine.dispose()


# ------------------------------------------------------------------ 0004: many regions

# No explicit ids: PostgreSQL's sequences must stay in step for the inserts that follow.
_REGION_SQL = (
    "INSERT INTO regions (name, crs, lon_min_deg, lat_min_deg, lon_max_deg, lat_max_deg, tile_size_m,"
    " resolution_m, halo_px, created_at) VALUES (:name, :crs, 5, -1, 13, 85, 51.2, 0.2, 16, CURRENT_TIMESTAMP)"
)
_TOUR_SQL = (
    "INSERT INTO tours (tour_id, vehicle_id, started_at, content_sha256, raw_record, crs, n_frames, n_elements,"
    " source_file, ingested_at) VALUES (:tour_id, 'v1', '2026-12-01T08:15:00Z', 'ab', '{}', :crs, 1, 1,"
    " 'x.json', CURRENT_TIMESTAMP)"
)
_TILE_SQL = (
    "INSERT INTO tiles (crs, ix, iy, state, input_fingerprint, updated_at)"
    " VALUES (:crs, :ix, :iy, 'clean', 'fp', CURRENT_TIMESTAMP)"
)
_RELEASE_SQL = (
    "INSERT INTO map_releases (kind, parent_id, method, crs, status, stats, created_at)"
    " VALUES (:kind, (SELECT max(id) FROM map_releases), 'vote', :crs, 'published', '{}', CURRENT_TIMESTAMP)"
)
_TILE_ID = "(SELECT id FROM tiles WHERE crs = :crs AND ix = :ix AND iy = 0)"


def _fill_0002(engine: Engine) -> None:
    """A single-region 0002 database with a tour, its observations, a fusion and two releases
    (the second the first's child) with features; plus a tile of another CRS whose region row is
    missing."""
    with engine.begin() as conn:
        conn.execute(text(_REGION_SQL), {"name": "default", "crs": "EPSG:32632"})
        conn.execute(text(_TOUR_SQL), {"tour_id": "t1", "crs": "EPSG:32632"})
        for ix in (0, 1):
            conn.execute(text(_TILE_SQL), {"crs": "EPSG:32632", "ix": ix, "iy": 0})
            conn.execute(
                text(
                    "INSERT INTO tour_observations (tour_pk, tile_pk, n_elements, payload)"
                    f" VALUES ((SELECT id FROM tours), {_TILE_ID}, 1, '{{\"elements\": []}}')"
                ),
                {"crs": "EPSG:32632", "ix": ix},
            )
        conn.execute(text(_TILE_SQL), {"crs": "EPSG:32633", "ix": 0, "iy": 0})  # no region row
        conn.execute(
            text(
                "INSERT INTO tile_fusions (tile_pk, input_fingerprint, method_key, payload, created_at)"
                f" VALUES ({_TILE_ID}, 'fp', 'vote', '{{}}', CURRENT_TIMESTAMP)"
            ),
            {"crs": "EPSG:32632", "ix": 0},
        )
        for kind in ("full", "incremental"):
            conn.execute(text(_RELEASE_SQL), {"kind": kind, "crs": "EPSG:32632"})
            conn.execute(
                text(
                    "INSERT INTO map_features (release_id, feature_id, category, geometry_wkb, tile_ix, tile_iy,"
                    " n_tours, confidence) VALUES ((SELECT max(id) FROM map_releases), 'f1', 'divider', :wkb,"
                    " 0, 0, 1, 0.9)"
                ),
                {"wkb": bytes.fromhex("010200000002000000" + "00" * 32)},
            )


def _counts(engine: Engine) -> dict[str, int]:
    names = ("tours", "tiles", "tour_observations", "tile_fusions", "map_releases", "map_features")
    with engine.connect() as conn:
        return {n: int(conn.execute(text(f"SELECT count(*) FROM {n}")).scalar_one()) for n in names}


def test_0004_backfills_regions_and_downgrades_to_0003_with_data(db_url: str) -> None:
    engine = make_engine(db_url)
    upgrade(engine, "0003")
    _fill_0002(engine)
    before = _counts(engine)
    upgrade(engine, "0004")
    assert _counts(engine) == before, "no row lost by the table rebuilds (SQLite cascades)"
    with engine.connect() as conn:
        regions = conn.execute(text("SELECT id, name, crs, auto_created FROM regions ORDER BY id")).all()
        assert [(r.name, r.crs, bool(r.auto_created)) for r in regions] == [
            ("default", "EPSG:32632", True),
            ("default-EPSG:32633", "EPSG:32633", True),  # made for the orphan tile's CRS
        ]
        ids = {r.crs: r.id for r in regions}
        assert conn.execute(text("SELECT region_id FROM tours")).scalars().all() == [ids["EPSG:32632"]]
        tiles = conn.execute(text("SELECT crs, ix, region_id FROM tiles ORDER BY id")).all()
        assert [tuple(t) for t in tiles] == [
            ("EPSG:32632", 0, ids["EPSG:32632"]),
            ("EPSG:32632", 1, ids["EPSG:32632"]),
            ("EPSG:32633", 0, ids["EPSG:32633"]),
        ]
        assert set(conn.execute(text("SELECT region_id FROM map_releases")).scalars()) == {ids["EPSG:32632"]}
    insp = inspect(engine)
    for name in ("tours", "tiles", "map_releases"):
        col = next(c for c in insp.get_columns(name) if c["name"] == "region_id")
        assert col["nullable"] is False, name
        assert any(fk["referred_table"] == "regions" for fk in insp.get_foreign_keys(name)), name
    assert {u["name"] for u in insp.get_unique_constraints("tiles")} == {"uq_tiles_region_id_ix_iy"}

    # a second region of the same CRS gets its own tile (0, 0): uniqueness is per region now
    city_tile = (
        "INSERT INTO tiles (region_id, crs, ix, iy, state, input_fingerprint, updated_at) VALUES"
        " ((SELECT id FROM regions WHERE name = 'city'), 'EPSG:32632', 0, 0, 'dirty', '', CURRENT_TIMESTAMP)"
    )
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO regions (name, crs, lon_min_deg, lat_min_deg, lon_max_deg, lat_max_deg, tile_size_m,"
                " resolution_m, halo_px, auto_created, created_at)"
                " VALUES ('city', 'EPSG:32632', 8, 48, 9, 49, 51.2, 0.2, 16, false, CURRENT_TIMESTAMP)"
            )
        )
        conn.execute(text(city_tile))
    with pytest.raises(IntegrityError, match=r"(?i)unique"), engine.begin() as conn:
        conn.execute(text(city_tile))
    # ... which 0002 cannot represent: the downgrade refuses and leaves the schema as it was
    with pytest.raises(RuntimeError, match="sharing a CRS"):
        downgrade(engine, "0003")
    assert "region_id" in {c["name"] for c in inspect(engine).get_columns("tiles")}
    with engine.begin() as conn:
        conn.execute(text("DELETE FROM tiles WHERE region_id = (SELECT id FROM regions WHERE name = 'city')"))

    downgrade(engine, "0003")
    assert _counts(engine) == before
    insp = inspect(engine)
    for name in ("tours", "tiles", "map_releases"):
        assert "region_id" not in {c["name"] for c in insp.get_columns(name)}, name
    assert "auto_created" not in {c["name"] for c in insp.get_columns("regions")}
    assert "settings" not in insp.get_table_names()
    assert {u["name"] for u in insp.get_unique_constraints("tiles")} == {"uq_tiles_crs_ix_iy"}
    with pytest.raises(IntegrityError, match=r"(?i)unique"), engine.begin() as conn:  # 0002's key: (crs, ix, iy)
        conn.execute(text(_TILE_SQL), {"crs": "EPSG:32632", "ix": 0, "iy": 0})
    with engine.connect() as conn:  # the references survived the table rebuilds
        joined = "SELECT count(*) FROM tour_observations o JOIN tiles t ON t.id = o.tile_pk"
        assert conn.execute(text(joined + " JOIN tours r ON r.id = o.tour_pk")).scalar_one() == 2
    upgrade(engine)  # and up again, with the data
    assert _counts(engine) == before
    engine.dispose()


def test_0012_fills_the_observation_hash_of_stored_tours(db_url: str) -> None:
    import json

    from pipeline.ingest.records import observation_sha256
    from tests.pipeline.ingest.tour_samples import make_tour

    engine = make_engine(db_url)
    upgrade(engine, "0011")
    record = make_tour("t1")
    with engine.begin() as conn:
        conn.execute(text(_REGION_ROW))
        conn.execute(text(_TOUR_ROW), {"raw": json.dumps(record)})
    upgrade(engine)
    with engine.connect() as conn:
        stored = conn.execute(text("SELECT observation_sha256 FROM tours")).scalar_one()
    assert stored == observation_sha256(record) == observation_sha256(dict(record, tour_id="other"))
    downgrade(engine, "0011")
    assert "observation_sha256" not in {c["name"] for c in inspect(engine).get_columns("tours")}
    engine.dispose()
