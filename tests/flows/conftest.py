"""Real servers for the operations tests: a Prefect server and a Dask cluster on loopback.

Each is started once per test session, by the test, and stopped by its own PID. A test that
needs the Prefect API asks for ``prefect_api``: only then do this process and its children point
at the server (other tests keep their temporary in-process server).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from flows.prefect_server import LOOPBACK, LocalPrefectServer, free_port

BIN = Path(sys.executable).parent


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


@dataclass(slots=True)
class DaskCluster:
    address: str
    processes: list[subprocess.Popen[bytes]]

    @property
    def worker_pids(self) -> list[int]:
        return [p.pid for p in self.processes[1:]]


def _stop(processes: list[subprocess.Popen[bytes]]) -> None:
    for p in reversed(processes):
        if p.poll() is None:
            os.killpg(os.getpgid(p.pid), signal.SIGTERM)
    for p in processes:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(os.getpgid(p.pid), signal.SIGKILL)
            p.wait(timeout=10)


def _wait_for_workers(address: str, n: int, timeout_s: float = 90.0) -> None:
    from distributed import Client

    with Client(address, timeout=timeout_s) as client:
        client.wait_for_workers(n, timeout=timeout_s)


@pytest.fixture(scope="session")
def dask_cluster(prefect_server: LocalPrefectServer, tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaskCluster]:
    """``dask scheduler`` + two single-threaded ``dask worker`` processes, reporting to the server."""
    logs = tmp_path_factory.mktemp("dask")
    port = free_port()
    address = f"tcp://{LOOPBACK}:{port}"
    env = {
        **os.environ,
        "PREFECT_API_URL": prefect_server.api_url,
        "GNMAP_THREADS": "1",
        "PREFECT_HOME": str(logs / "prefect-home"),
    }
    common = {"env": env, "stderr": subprocess.STDOUT, "start_new_session": True}
    processes = [
        subprocess.Popen(
            [str(BIN / "dask"), "scheduler", "--host", LOOPBACK, "--port", str(port), "--no-dashboard"],
            stdout=(logs / "scheduler.log").open("wb"),
            **common,
        )
    ]
    time.sleep(1.0)
    for i in range(2):
        cmd = [str(BIN / "dask"), "worker", address, "--nthreads", "1", "--nworkers", "1", "--host", LOOPBACK]
        processes.append(
            subprocess.Popen(cmd + ["--no-dashboard"], stdout=(logs / f"worker-{i}.log").open("wb"), **common)
        )
    try:
        _wait_for_workers(address, 2)
        yield DaskCluster(address, processes)
    finally:
        _stop(processes)
