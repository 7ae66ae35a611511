"""A real Dask cluster on loopback for tests and benchmarks: ``dask scheduler`` and N
single-threaded ``dask worker`` processes, each started here and stopped by its own PID.

Workers run without nannies by default, so a worker process is the process that runs the tasks
(its VmHWM is theirs, and a killed one stays dead).

Everything listens on 127.0.0.1. ``--no-dashboard`` alone is not enough for that: the scheduler
and every worker still start an HTTP server, by default on all interfaces (the scheduler's on
port 8787, with its info pages); ``--dashboard-address 127.0.0.1:0`` puts it on a free loopback
port, and the scheduler serves ``/health`` only (:data:`flows.runners.NO_DASHBOARD_ROUTES`).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from flows.runners import NO_DASHBOARD_ROUTES
from runtime.prefect_server import LOOPBACK, free_port

BIN = Path(sys.executable).parent


@dataclass(slots=True)
class LocalDaskCluster:
    """Scheduler and workers as subprocesses; their output goes to ``logs``."""

    logs: Path
    n_workers: int = 2
    nanny: bool = False
    env: dict[str, str] = field(default_factory=dict)
    address: str = ""
    processes: list[subprocess.Popen[bytes]] = field(default_factory=list)

    @property
    def scheduler_pid(self) -> int:
        return self.processes[0].pid

    @property
    def worker_pids(self) -> list[int]:
        return [p.pid for p in self.processes[1:]]

    def start(self, timeout_s: float = 90.0) -> LocalDaskCluster:
        self.logs.mkdir(parents=True, exist_ok=True)
        port = free_port()
        self.address = f"tcp://{LOOPBACK}:{port}"
        env = {**os.environ, "GNMAP_THREADS": "1", **self.env}
        no_dashboard = ["--no-dashboard", "--dashboard-address", f"{LOOPBACK}:0"]
        self.processes.append(
            subprocess.Popen(
                [str(BIN / "dask"), "scheduler", "--host", LOOPBACK, "--port", str(port), *no_dashboard],
                stdout=(self.logs / "scheduler.log").open("wb"),
                stderr=subprocess.STDOUT,
                env={**env, "DASK_DISTRIBUTED__SCHEDULER__HTTP__ROUTES": repr(NO_DASHBOARD_ROUTES)},
                start_new_session=True,
            )
        )
        time.sleep(1.0)
        for i in range(self.n_workers):
            cmd = [str(BIN / "dask"), "worker", self.address, "--nthreads", "1", "--host", LOOPBACK, *no_dashboard]
            cmd += ["--nworkers", "1"] if self.nanny else ["--no-nanny"]
            self.processes.append(
                subprocess.Popen(
                    cmd,
                    stdout=(self.logs / f"worker-{i}.log").open("wb"),
                    stderr=subprocess.STDOUT,
                    env=env,
                    start_new_session=True,
                )
            )
        try:
            from distributed import Client

            with Client(self.address, timeout=timeout_s) as client:
                client.wait_for_workers(self.n_workers, timeout=timeout_s)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        for p in reversed(self.processes):
            if p.poll() is None:
                os.killpg(os.getpgid(p.pid), signal.SIGTERM)
        for p in self.processes:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(os.getpgid(p.pid), signal.SIGKILL)
                p.wait(timeout=10)


def vmhwm_mb(pid: int | str = "self") -> float:
    """Peak resident memory (VmHWM) of a live process, MB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmHWM for process {pid}")
