"""Fixtures of the database tests: a migrated database on each backend (``db_url``)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sqlalchemy.orm import Session, sessionmaker

from db.migrate import upgrade
from db.session import make_engine, session_factory


@pytest.fixture()
def sessions(db_url: str) -> Iterator[sessionmaker[Session]]:
    """Sessions on an empty database migrated to the head, on SQLite and on PostgreSQL."""
    engine = make_engine(db_url)
    upgrade(engine)
    yield session_factory(engine)
    engine.dispose()
