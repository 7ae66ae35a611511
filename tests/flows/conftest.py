"""Real servers for the operations tests: a Prefect server and a Dask cluster on loopback.

Each is started once per test session, by the test, and stopped by its own PID. A test that
needs the Prefect API asks for ``prefect_api``: only then do this process and its children point
at the server (other tests keep their temporary in-process server).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from runtime.local_cluster import LocalDaskCluster
from runtime.prefect_server import LocalPrefectServer, free_port


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalPrefectServer]:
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
    cluster = LocalDaskCluster(logs, n_workers=2, nanny=True, env=env).start()
    try:
        yield cluster
    finally:
        cluster.stop()
