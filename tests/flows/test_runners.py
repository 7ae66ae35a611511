"""What the local Dask clusters listen on: 127.0.0.1 only, and no dashboard unless asked.

``distributed`` starts a scheduler HTTP server whatever the dashboard setting, on port 8787 by
default (on all interfaces for ``dask scheduler``), with info pages that list workers, tasks and
logs. Both local clusters (prefect-dask's in-process one for ``--workers N`` and
:class:`runtime.local_cluster.LocalDaskCluster`) move it to a free loopback port serving
``/health`` only.
"""

from __future__ import annotations

import os
import urllib.error
import urllib.request
from pathlib import Path

import psutil
import pytest

from flows.runners import cluster_task_runner
from runtime.local_cluster import LocalDaskCluster

DASK_DASHBOARD_PORT = 8787


def _listening(pids: list[int]) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket the processes listen on."""
    return {
        (c.laddr.ip, c.laddr.port)
        for pid in pids
        for c in psutil.Process(pid).net_connections(kind="tcp")
        if c.status == psutil.CONN_LISTEN
    }


def _status(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status
    except urllib.error.HTTPError as exc:
        return exc.code


def _assert_loopback_without_dashboard(pids: list[int], http_port: int) -> None:
    sockets = _listening(pids)
    assert sockets and {ip for ip, _ in sockets} == {"127.0.0.1"}, sockets
    assert DASK_DASHBOARD_PORT not in {port for _, port in sockets}, sockets
    assert http_port != DASK_DASHBOARD_PORT
    base = f"http://127.0.0.1:{http_port}"
    assert _status(f"{base}/health") == 200
    for page in ("/status", "/info/main/workers.html", "/json/counts.json", "/metrics"):
        assert _status(base + page) == 404, page


@pytest.fixture()
def fake_prefect_api(monkeypatch: pytest.MonkeyPatch) -> None:
    """cluster_task_runner insists on a Prefect server; starting the cluster does not reach it."""
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:9/api")


def test_workers_runner_listens_on_loopback_without_dashboard(fake_prefect_api: None) -> None:
    with cluster_task_runner(workers=1) as runner:
        client = runner.client
        info = client.scheduler_info()
        workers = list(client.run(os.getpid).values())
        # this process: the scheduler and the nanny; the worker processes
        _assert_loopback_without_dashboard([os.getpid(), *workers], info["services"]["dashboard"])


def test_local_dask_cluster_listens_on_loopback_without_dashboard(tmp_path: Path) -> None:
    from distributed import Client

    cluster = LocalDaskCluster(tmp_path, n_workers=1).start()
    try:
        with Client(cluster.address, timeout=30) as client:
            port = client.scheduler_info()["services"]["dashboard"]
        _assert_loopback_without_dashboard([cluster.scheduler_pid, *cluster.worker_pids], port)
    finally:
        cluster.stop()
