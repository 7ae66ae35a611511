"""Engines and sessions. The embedded default is a SQLite file in the data directory.

Resolution order of the database URL: explicit argument (``--db``), ``GNMAP_DB_URL``, then
``sqlite:///<data dir>/gnmap.sqlite`` with the data dir from ``GNMAP_DATA_DIR`` (default
``./data``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker


def data_dir() -> Path:
    """The service's data directory (database file, caches, exports)."""
    return Path(os.environ.get("GNMAP_DATA_DIR", "data")).resolve()


def database_url(explicit: str | None = None) -> str:
    """The database URL to use (see module docstring)."""
    if explicit:
        return explicit
    if url := os.environ.get("GNMAP_DB_URL"):
        return url
    path = data_dir() / "gnmap.sqlite"
    path.parent.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{path}"


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.close()


def make_engine(url: str | None = None) -> Engine:
    """An engine for the URL; SQLite gets foreign keys, WAL and a busy timeout."""
    url = database_url(url)
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"timeout": 30})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(url, pool_pre_ping=True)


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)
