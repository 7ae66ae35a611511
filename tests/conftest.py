"""Shared fixtures: temporary PREFECT_HOME, database engines for SQLite and PostgreSQL, and real
servers on loopback (a Prefect server, a Dask cluster)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

os.environ.setdefault("PREFECT_HOME", tempfile.mkdtemp(prefix="gnmap-prefect-"))
# Prefect's INFO lines at interpreter exit ("Stopping temporary server") hit pytest's closed streams.
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
# A flow command a test runs without a server of its own (``prefect_api``) gets one that stops with
# it, not a background server that outlives the suite (tests/runtime/test_background_server.py).
os.environ.setdefault("GNMAP_PREFECT_SERVER", "temporary")

import pipeline  # noqa: F401  (privacy defaults for everything the tests import)
from db.session import create_scratch_database, drop_scratch_database, server_reachable

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker

    from runtime.local_cluster import LocalDaskCluster
    from runtime.prefect_server import LocalPrefectServer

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


def _numpy_parameters(parameters: Any) -> list[str]:
    """The numpy scalars among a statement's parameters (a dict, a sequence, or a list of either
    for executemany), as ``"name: type"``."""
    import numpy as np

    batches = parameters if isinstance(parameters, list) else [parameters]
    found = []
    for batch in batches:
        items = batch.items() if isinstance(batch, dict) else enumerate(batch or ())
        found += [f"{k}: {type(v).__name__}" for k, v in items if isinstance(v, np.generic)]
    return found


def no_numpy_check(conn: Any, cursor: Any, statement: str, parameters: Any, context: Any, executemany: bool) -> None:
    """A ``before_cursor_execute`` listener that fails a query given a numpy scalar."""
    if found := _numpy_parameters(parameters):
        raise TypeError(f"numpy scalars reach a query ({', '.join(found[:5])}): {statement[:200]}")


@pytest.fixture(autouse=True, scope="session")
def _no_numpy_in_queries() -> Iterator[None]:
    """No numpy scalar reaches a query, on either backend: psycopg2 renders ``np.float64(1.5)``
    as its repr (PostgreSQL then looks for a schema "np"), sqlite3 rejects ``np.int64``. Values
    are converted where they enter ``db/``; this makes any path that forgets it fail every test
    that takes it, whichever backend the test runs on."""
    from sqlalchemy import event
    from sqlalchemy.engine import Engine

    event.listen(Engine, "before_cursor_execute", no_numpy_check)
    yield
    event.remove(Engine, "before_cursor_execute", no_numpy_check)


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


@pytest.fixture()
def sessions(db_url: str) -> Iterator[sessionmaker[Session]]:
    """Sessions on an empty database migrated to the head, on SQLite and on PostgreSQL."""
    from db.migrate import upgrade
    from db.session import make_engine, session_factory

    engine = make_engine(db_url)
    upgrade(engine)
    yield session_factory(engine)
    engine.dispose()


@dataclass(frozen=True)
class RemovedCrossing:
    """A small city with one crossing (planned for the seed) removed between tour ``n_before - 1``
    and tour ``n_before``: the tours (``gnmap-tour/1``, each simulated from its world), the change."""

    road_map: Any
    change: Any
    tours: list[Any]
    n_before: int


@pytest.fixture(scope="session")
def removed_crossing() -> RemovedCrossing:
    from pipeline.sim.changes import ChangeKind, change_time_between, plan_changes, simulate_tours_over_time
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.procedural import CityConfig, generate_city

    city = generate_city(CityConfig(seed=11, size_m=(300.0, 300.0)))
    config = SimulatorConfig(route_length_m=(300.0, 800.0))
    # 72 after: about 24 passes of the crossing, what a removal needs where places differ
    n_before, n_after = 40, 72
    at_ns = change_time_between(config, 5, n_before)
    (change,) = plan_changes(city, 5, at_ns, [ChangeKind.CROSSING_REMOVED])
    tours = [s.tour for s in simulate_tours_over_time(city, [change], config, n_before + n_after, 5)]
    return RemovedCrossing(city, change, tours, n_before)


# ----------------------------------------------------------------- real servers on loopback
# A Prefect server and a Dask cluster for the operations tests (flows, CLI, benchmarks), each
# started once per test session by the first test that asks, and stopped by its own PID. A test
# that needs the Prefect API asks for ``prefect_api``: only then do this process and its children
# point at the server (other tests keep their temporary in-process server).


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalPrefectServer]:
    from runtime.prefect_server import LocalPrefectServer, free_port

    server = LocalPrefectServer(tmp_path_factory.mktemp("prefect-server"), free_port())
    server.start()
    yield server
    server.stop()


@pytest.fixture()
def prefect_api(prefect_server: LocalPrefectServer, monkeypatch: pytest.MonkeyPatch) -> Iterator[LocalPrefectServer]:
    from prefect.settings import PREFECT_API_URL, temporary_settings

    monkeypatch.setenv("PREFECT_API_URL", prefect_server.api_url)
    with temporary_settings(updates={PREFECT_API_URL: prefect_server.api_url}):
        yield prefect_server


@pytest.fixture(scope="session")
def dask_cluster(
    prefect_server: LocalPrefectServer, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[LocalDaskCluster]:
    """``dask scheduler`` + two single-threaded ``dask worker`` processes, reporting to the server."""
    logs = tmp_path_factory.mktemp("dask")
    env = {"PREFECT_API_URL": prefect_server.api_url, "PREFECT_HOME": str(logs / "prefect-home")}
    from runtime.local_cluster import LocalDaskCluster

    cluster = LocalDaskCluster(logs, n_workers=2, nanny=True, env=env).start()
    try:
        yield cluster
    finally:
        cluster.stop()


# ------------------------------------------------------------------ the review page and Chromium


@pytest.fixture()
def built_page() -> None:
    """The bundled page (scripts/build_web.sh): required in CI, else the test is skipped."""
    from review import server as view_server

    if not (view_server.STATIC_DIR / "index.html").is_file():
        if os.environ.get("CI"):
            pytest.fail(f"the review page must be built in CI: {view_server.BUILD_COMMAND} (make env runs it)")
        pytest.skip(f"the review page is not built: run {view_server.BUILD_COMMAND}")


@pytest.fixture()
def chromium() -> None:
    """Chromium and ChromeDriver: required in CI, else the test is skipped."""
    from review.browser import chromium_available

    if not chromium_available():
        if os.environ.get("CI"):
            pytest.fail("Chromium and ChromeDriver must be installed in CI (.ci/run installs them)")
        pytest.skip("Debian's chromium / chromium-driver are not installed")
