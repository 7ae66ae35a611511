"""A local Prefect server on loopback, started and stopped by its own PID.

Two lifetimes, both under :mod:`runtime._server_guard`, the leader of the server's process group:

* the **background server** (:func:`ensure_background_server`): one per data directory, started
  by the first command that needs one when no ``PREFECT_API_URL`` is configured, reused by later
  commands and ``gnmap serve``, stopped by ``gnmap server stop`` (its guard's PID is in its record);
  its run history is the dashboard's;
* a server **for one ``with`` block** (:func:`local_prefect_server`): the tests, the benchmarks,
  and commands run with ``GNMAP_PREFECT_SERVER=temporary``. Its guard stops it when the process
  that started it exits, even by SIGKILL.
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
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import asdict, dataclass, field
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


class _OnLoopback:
    """The addresses of a server on 127.0.0.1 at ``port``."""

    __slots__ = ()
    port: int

    @property
    def url(self) -> str:
        return f"http://{LOOPBACK}:{self.port}"

    @property
    def api_url(self) -> str:
        return f"{self.url}/api"


@dataclass(slots=True)
class LocalPrefectServer(_OnLoopback):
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
    def log_path(self) -> Path:
        return self.home / "server.log"

    def start(self, timeout_s: float = 120.0) -> None:
        """Start the server and wait until its API is healthy (raises ``TimeoutError`` otherwise)."""
        self.home.mkdir(parents=True, exist_ok=True)
        env = _server_env(self.home, self.port)
        log = self.log_path.open("ab")
        cmd = _server_command(self.port)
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
        try:
            _wait_healthy(self.api_url, lambda: self.process is not None and self.process.poll() is None, timeout_s)
        except RuntimeError:
            self._close_lifeline()
            raise RuntimeError(f"prefect server exited with {self.process.returncode}; see {self.log_path}") from None
        except TimeoutError:
            self.stop()
            raise TimeoutError(
                f"prefect server on {self.url} not healthy after {timeout_s:.0f} s; see {self.log_path}"
            ) from None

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


def _server_env(home: Path, port: int) -> dict[str, str]:
    """The environment of ``prefect server start``: its own home (database, logs), loopback,
    nothing that phones home or advertises."""
    # not the map database's password: the server never connects to it, and it may run for days
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "GNMAP_DB_PASSWORD")}
    env.update(
        PREFECT_HOME=str(home),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        PREFECT_UI_API_URL=f"http://{LOOPBACK}:{port}/api",
        PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT="false",  # no upgrade prompts / sign-up modal
        PREFECT_SERVER_API_HOST=LOOPBACK,
        PREFECT_SERVER_API_PORT=str(port),
        DO_NOT_TRACK="1",
    )
    return env


def _server_command(port: int) -> list[str]:
    prefect = Path(sys.executable).with_name("prefect")
    return [str(prefect), "server", "start", "--host", LOOPBACK, "--port", str(port)]


def _wait_healthy(api_url: str, running: Callable[[], bool], timeout_s: float) -> None:
    """Until ``api_url`` is healthy; ``RuntimeError`` once ``running()`` is false, ``TimeoutError``
    after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not running():
            raise RuntimeError(f"the prefect server for {api_url} exited")
        if api_healthy(api_url):
            return
        time.sleep(0.25)
    raise TimeoutError(f"prefect server {api_url} not healthy after {timeout_s:.0f} s")


def _flush_logs() -> None:
    """Send the runs' buffered log lines to the server before it stops."""
    from prefect.logging.handlers import APILogWorker

    with suppress(Exception):  # best effort: the runs themselves have finished
        APILogWorker.drain_all(timeout=10)


@contextmanager
def local_prefect_server(home: Path, port: int | None = None) -> Iterator[LocalPrefectServer]:
    """Run a :class:`LocalPrefectServer` for the ``with`` block and point this process at it."""
    server = LocalPrefectServer(home, port or free_port())
    server.start()
    try:
        with pointed_at(server.api_url):
            yield server
    finally:
        server.stop()


# ------------------------------------------------------------------------ the background server
# One server per data directory that outlives the command that started it: later commands reuse it
# (no start-up wait: 14.4 s in `gnmap bench overhead`), and the run history, which the dashboard
# shows, stays. Its record (``server.json``) says where it listens and which PID leads its process
# group; ``server.lock`` makes two commands that start at once start one server.

RECORD_FILE = "server.json"
LOCK_FILE = "server.lock"
#: The port a background server asks for first (Prefect's own default): a stable dashboard address.
DEFAULT_PORT = 4200


@dataclass(frozen=True, slots=True)
class ServerRecord(_OnLoopback):
    """A background server as its record file states it.

    Attributes:
        pid: the guard's PID, leader of the process group that holds the server.
        port: TCP port on 127.0.0.1.
        home: its ``PREFECT_HOME`` (database ``prefect.db``, ``server.log``).
        started_utc: when it was started, ISO 8601.
    """

    pid: int
    port: int
    home: str
    started_utc: str


def read_record(home: Path) -> ServerRecord | None:
    """The record in ``home``, or ``None`` when there is none or it cannot be read."""
    import json

    try:
        raw = json.loads((home / RECORD_FILE).read_text())
        return ServerRecord(int(raw["pid"]), int(raw["port"]), str(raw["home"]), str(raw["started_utc"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _is_guard(pid: int) -> bool:
    """Whether ``pid`` is a live server guard that leads its own process group: a PID the kernel
    gave to another process since the record was written is not taken for the server."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        return os.getpgid(pid) == pid and any(arg.endswith(GUARD.name.encode()) for arg in cmdline)
    except (OSError, ProcessLookupError):
        return False


def running_server(home: Path) -> ServerRecord | None:
    """The background server of ``home`` when its guard lives and its API answers."""
    record = read_record(home)
    if record is None or not _is_guard(record.pid) or not api_healthy(record.api_url, timeout_s=2.0):
        return None
    return record


@contextmanager
def _locked(home: Path) -> Iterator[None]:
    import fcntl

    home.mkdir(parents=True, exist_ok=True)
    with (home / LOCK_FILE).open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the process dies
        yield


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((LOOPBACK, port))
        except OSError:
            return False
        return True


def ensure_background_server(
    home: Path, port: int | None = None, timeout_s: float = 120.0
) -> tuple[ServerRecord, bool]:
    """The background server of ``home``, started if none runs; ``(record, started)``.

    ``port``: the port to start it on (default :data:`DEFAULT_PORT`; any free port when it is
    taken, or for 0); a server already running keeps its own. Raises ``RuntimeError`` or
    ``TimeoutError`` (with the log's path) when a server it starts does not come up.
    """
    import json
    from datetime import UTC, datetime

    with _locked(home):
        record = read_record(home)
        if record is not None and _is_guard(record.pid):
            # started by another command (healthy), or still starting when that command died
            _wait_healthy(record.api_url, lambda: _is_guard(record.pid), timeout_s)
            return record, False
        wanted = DEFAULT_PORT if port is None else port
        chosen = wanted if wanted and _port_free(wanted) else free_port()
        log = (home / "server.log").open("ab")
        # PARENT_PID 0: the guard follows no parent; `gnmap server stop` signals it by its PID.
        guard = [sys.executable, "-I", str(GUARD), "0", "-1", "15", "--"]
        try:
            process = subprocess.Popen(
                guard + _server_command(chosen),
                env=_server_env(home, chosen),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own session and group: no terminal signal reaches it
            )
        finally:
            log.close()
        record = ServerRecord(process.pid, chosen, str(home), datetime.now(UTC).isoformat(timespec="seconds"))
        (home / RECORD_FILE).write_text(json.dumps(asdict(record)))
        try:
            _wait_healthy(record.api_url, lambda: process.poll() is None, timeout_s)
        except (RuntimeError, TimeoutError) as exc:
            _stop_group(record.pid, 20.0)
            (home / RECORD_FILE).unlink(missing_ok=True)
            raise type(exc)(f"{exc}; see {home / 'server.log'}") from None
        return record, True


def _stop_group(pid: int, timeout_s: float) -> None:
    """SIGTERM to the guard (it stops its group: SIGTERM, SIGKILL after its grace), then SIGKILL
    to the group if the guard is still there after ``timeout_s``."""
    with suppress(ProcessLookupError):
        os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with suppress(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)  # reap it when this process started it
        if not _is_guard(pid):
            return
        time.sleep(0.1)
    with suppress(ProcessLookupError):
        os.killpg(pid, signal.SIGKILL)


def stop_background_server(home: Path, timeout_s: float = 30.0) -> ServerRecord | None:
    """Stop the background server of ``home`` by its guard's PID; the record it had, or ``None``
    when none was running. The record goes either way."""
    with _locked(home):
        record = read_record(home)
        (home / RECORD_FILE).unlink(missing_ok=True)
        if record is None or not _is_guard(record.pid):
            return None
        _stop_group(record.pid, timeout_s)
        return record


@contextmanager
def pointed_at(api_url: str) -> Iterator[None]:
    """This process (its settings) and its children (``PREFECT_API_URL``) report to ``api_url``
    for the ``with`` block; buffered run logs are sent before it ends."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    previous = os.environ.get("PREFECT_API_URL")
    os.environ["PREFECT_API_URL"] = api_url
    try:
        with temporary_settings(updates={PREFECT_API_URL: api_url}):
            try:
                yield
            finally:
                _flush_logs()
    finally:
        if previous is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = previous
