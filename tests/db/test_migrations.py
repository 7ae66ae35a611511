"""Migrations: empty -> head -> base with data in the tables, single head, both backends."""

from __future__ import annotations

from sqlalchemy import inspect, text

from db.migrate import downgrade, heads, upgrade
from db.models import Base
from db.session import make_engine


def test_single_head() -> None:
    assert len(heads()) == 1


def test_upgrade_then_downgrade_with_data(db_url: str) -> None:
    engine = make_engine(db_url)
    upgrade(engine)
    tables = set(inspect(engine).get_table_names())
    assert set(Base.metadata.tables) <= tables
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO tours (tour_id, vehicle_id, started_at, content_sha256, raw_record, crs, n_frames,"
                " n_elements, source_file, ingested_at) VALUES ('t1', 'v1', '2026-12-01T08:15:00Z', 'ab', '{}',"
                " 'EPSG:32632', 0, 0, 'x.json', CURRENT_TIMESTAMP)"
            )
        )
        conn.execute(
            text(
                "INSERT INTO tiles (crs, ix, iy, state, input_fingerprint, updated_at)"
                " VALUES ('EPSG:32632', 1, 2, 'dirty', '', CURRENT_TIMESTAMP)"
            )
        )
    downgrade(engine, "base")
    remaining = set(inspect(engine).get_table_names()) - {"alembic_version"}
    assert remaining == set()
    upgrade(engine)  # and back up again on the emptied database
    assert set(Base.metadata.tables) <= set(inspect(engine).get_table_names())
    engine.dispose()


def test_head_matches_models(db_url: str) -> None:
    """The migrated schema has every column the ORM declares (no drift between models and migrations)."""
    engine = make_engine(db_url)
    upgrade(engine)
    insp = inspect(engine)
    for name, table in Base.metadata.tables.items():
        cols = {c["name"] for c in insp.get_columns(name)}
        assert {c.name for c in table.columns} == cols, name
    engine.dispose()
