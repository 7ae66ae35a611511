"""A local Prefect server on loopback, started and stopped by its own PID.

Used by ``gnmap serve`` when no ``PREFECT_API_URL`` is configured, by ``--workers N`` (every
Dask worker must report to one real server instead of starting an ephemeral one each), and by
the tests and the performance benchmark.

The server runs under :mod:`runtime._server_guard`, which stops it (and whatever it spawns) when
the process that started it exits, even by SIGKILL.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path

import pipeline  # noqa: F401  (privacy defaults)

LOOPBACK = "127.0.0.1"
GUARD = Path(__file__).with_name("_server_guard.py")


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port that was free on ``host`` a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def api_healthy(api_url: str, timeout_s: float = 2.0) -> bool:
    """True when ``{api_url}/health`` answers ``true``."""
    try:
        with urllib.request.urlopen(f"{api_url.rstrip('/')}/health", timeout=timeout_s) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError):
        return False


@dataclass(slots=True)
class LocalPrefectServer:
    """A ``prefect server start`` bound to loopback, under a guard that stops it with this process.

    Attributes:
        home: the server's ``PREFECT_HOME`` (its SQLite database and logs live there).
        port: TCP port on 127.0.0.1.
        process: the child once started: the :mod:`runtime._server_guard` process, leader of the
            process group that holds the server and everything it spawns. SIGTERM to it stops
            the server.
    """

    home: Path
    port: int
    process: subprocess.Popen[bytes] | None = None
    grace_s: float = 15.0
    _lifeline: int | None = field(default=None, repr=False)

    @property
    def url(self) -> str:
        return f"http://{LOOPBACK}:{self.port}"

    @property
    def api_url(self) -> str:
        return f"{self.url}/api"

    @property
    def log_path(self) -> Path:
        return self.home / "server.log"

    def start(self, timeout_s: float = 120.0) -> None:
        """Start the server and wait until its API is healthy (raises ``TimeoutError`` otherwise)."""
        self.home.mkdir(parents=True, exist_ok=True)
        env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
        env.update(
            PREFECT_HOME=str(self.home),
            PREFECT_SERVER_ANALYTICS_ENABLED="false",
            PREFECT_UI_API_URL=self.api_url,
            PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT="false",  # no upgrade prompts / sign-up modal
            PREFECT_SERVER_API_HOST=LOOPBACK,
            PREFECT_SERVER_API_PORT=str(self.port),
            DO_NOT_TRACK="1",
        )
        log = self.log_path.open("ab")
        prefect = Path(sys.executable).with_name("prefect")
        cmd = [str(prefect), "server", "start", "--host", LOOPBACK, "--port", str(self.port)]
        # The guard reads EOF on `read_end` once this process is gone: the kernel closes our write
        # end however we exit. os.pipe() fds are close-on-exec, so no other child inherits it.
        read_end, self._lifeline = os.pipe()
        guard = [sys.executable, "-I", str(GUARD), str(os.getpid()), str(read_end), str(self.grace_s), "--"]
        try:
            self.process = subprocess.Popen(
                guard + cmd,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own group: Ctrl-C in a terminal does not reach it
                pass_fds=(read_end,),
            )
        except BaseException:
            self._close_lifeline()
            raise
        finally:
            os.close(read_end)
            log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                self._close_lifeline()
                raise RuntimeError(f"prefect server exited with {self.process.returncode}; see {self.log_path}")
            if api_healthy(self.api_url):
                return
            time.sleep(0.5)
        self.stop()
        raise TimeoutError(f"prefect server on {self.url} not healthy after {timeout_s:.0f} s; see {self.log_path}")

    def stop(self, timeout_s: float = 20.0) -> None:
        """Stop the server by the PID we started: SIGTERM to the guard, which stops the server's
        process group (SIGTERM, then SIGKILL after ``grace_s``); SIGKILL to that whole group if
        the guard has not exited after ``timeout_s``."""
        try:
            if self.process is None or self.process.poll() is not None:
                return
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=max(timeout_s, self.grace_s + 5.0))
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)  # the guard leads the group; not yet reaped
                self.process.wait(timeout=timeout_s)
        finally:
            self._close_lifeline()

    def _close_lifeline(self) -> None:
        if self._lifeline is not None:
            os.close(self._lifeline)
            self._lifeline = None


def _flush_logs() -> None:
    """Send the runs' buffered log lines to the server before it stops."""
    from prefect.logging.handlers import APILogWorker

    with suppress(Exception):  # best effort: the runs themselves have finished
        APILogWorker.drain_all(timeout=10)


@contextmanager
def local_prefect_server(home: Path, port: int | None = None) -> Iterator[LocalPrefectServer]:
    """Run a :class:`LocalPrefectServer` for the ``with`` block and point this process at it."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    server = LocalPrefectServer(home, port or free_port())
    server.start()
    previous = os.environ.get("PREFECT_API_URL")
    os.environ["PREFECT_API_URL"] = server.api_url  # for child processes (Dask workers, runners)
    try:
        with temporary_settings(updates={PREFECT_API_URL: server.api_url}):  # for this process
            try:
                yield server
            finally:
                _flush_logs()
    finally:
        if previous is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = previous
        server.stop()


@contextmanager
def configured_or_local_server(home: Path, port: int | None = None) -> Iterator[LocalPrefectServer | None]:
    """The Prefect server at ``PREFECT_API_URL`` if one is configured (yields ``None``), else a
    :func:`local_prefect_server` for the ``with`` block (yields it)."""
    if os.environ.get("PREFECT_API_URL"):
        yield None
        return
    with local_prefect_server(home, port) as server:
        yield server
