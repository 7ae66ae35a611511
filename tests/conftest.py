"""Shared fixtures: temporary PREFECT_HOME, database engines for SQLite and PostgreSQL."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("PREFECT_HOME", tempfile.mkdtemp(prefix="gnmap-prefect-"))
# Prefect's INFO lines at interpreter exit ("Stopping temporary server") hit pytest's closed streams.
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

import pipeline  # noqa: F401  (privacy defaults for everything the tests import)
from db.session import create_scratch_database, drop_scratch_database, server_reachable

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
PG_ADMIN_URL = os.environ.get("GNMAP_TEST_PG_ADMIN_URL", "postgresql+psycopg2://postgres@127.0.0.1:5432/postgres")


@pytest.fixture(autouse=True)
def _restore_environment() -> Iterator[None]:
    """No test leaks environment variables into later ones: Dask's in-process LocalCluster sets
    MALLOC_TRIM_THRESHOLD_, OMP_NUM_THREADS=1 and others in ``os.environ``, which every later
    child process (and thread count) would inherit."""
    saved = dict(os.environ)
    yield
    if os.environ != saved:
        os.environ.clear()
        os.environ.update(saved)


@pytest.fixture(scope="session")
def pg_server() -> bool:
    return server_reachable(PG_ADMIN_URL)


@pytest.fixture()
def pg_url(pg_server: bool) -> Iterator[str]:
    """A fresh, empty PostgreSQL database for one test, dropped afterwards."""
    if not pg_server:
        if os.environ.get("CI"):
            pytest.fail("PostgreSQL must be reachable in CI (scripts/ensure_postgres.sh)")
        pytest.skip("PostgreSQL is not reachable on 127.0.0.1:5432")
    url = create_scratch_database(PG_ADMIN_URL, "gnmap_test")
    yield url
    drop_scratch_database(PG_ADMIN_URL, url)


@pytest.fixture()
def sqlite_url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'gnmap.sqlite'}"


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest) -> str:
    """Each database test runs on both backends."""
    if request.param == "sqlite":
        return request.getfixturevalue("sqlite_url")
    return request.getfixturevalue("pg_url")
