"""The background Prefect server: one per data directory, reused, stopped by its own PID.

Most tests stand a tiny HTTP server that answers ``/api/health`` in for ``prefect server start``
(a real one takes 15-20 s to start here); the last one runs the real server through the CLI.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from contextlib import suppress
from dataclasses import asdict
from pathlib import Path

import pytest

from runtime import prefect_server
from runtime.prefect_server import (
    RECORD_FILE,
    ServerRecord,
    ensure_background_server,
    read_record,
    running_server,
    stop_background_server,
)
from tests.conftest import REPO_ROOT
from tests.runtime.test_prefect_server import _alive, _group, _wait_gone

FAKE_SERVER = """
import http.server, sys
class Health(http.server.BaseHTTPRequestHandler):
    def do_GET(self):
        ok = self.path == "/api/health"
        self.send_response(200 if ok else 404)
        self.end_headers()
        self.wfile.write(b"true" if ok else b"")
    def log_message(self, *args):
        pass
http.server.HTTPServer(("127.0.0.1", int(sys.argv[1])), Health).serve_forever()
"""


@pytest.fixture()
def fake_prefect(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """``prefect server start`` replaced by the health-only server; the ports it was started on."""
    ports: list[int] = []

    def command(port: int) -> list[str]:
        ports.append(port)
        return [sys.executable, "-c", FAKE_SERVER, str(port)]

    monkeypatch.setattr(prefect_server, "_server_command", command)
    return ports


@pytest.fixture()
def home(tmp_path: Path) -> Iterator[Path]:
    """A server home; whatever server the test left there is stopped (its group SIGKILLed)."""
    path = tmp_path / "prefect"
    yield path
    if (record := read_record(path)) is not None and _group(record.pid):
        with suppress(ProcessLookupError):
            os.killpg(record.pid, signal.SIGKILL)


def test_the_first_call_starts_a_server_and_later_ones_reuse_it(fake_prefect: list[int], home: Path) -> None:
    record, started = ensure_background_server(home, port=0)
    assert started and len(fake_prefect) == 1
    assert read_record(home) == record
    assert running_server(home) == record
    again, started_again = ensure_background_server(home, port=0)
    assert (again, started_again) == (record, False) and len(fake_prefect) == 1


def test_two_commands_at_once_start_one_server(fake_prefect: list[int], home: Path) -> None:
    results: list[tuple[ServerRecord, bool]] = []
    threads = [threading.Thread(target=lambda: results.append(ensure_background_server(home, port=0))) for _ in "ab"]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(results) == 2 and len(fake_prefect) == 1
    assert results[0][0] == results[1][0] and sorted(s for _, s in results) == [False, True]


def test_stop_ends_the_whole_group_and_removes_the_record(fake_prefect: list[int], home: Path) -> None:
    record, _ = ensure_background_server(home, port=0)
    members = _group(record.pid)
    assert record.pid in members and len(members) == 2  # the guard and the server
    assert stop_background_server(home) == record
    left, _ = _wait_gone(members, record.pid, 10.0)
    assert not left and not (home / RECORD_FILE).exists()
    assert running_server(home) is None
    assert stop_background_server(home) is None  # nothing to stop: no error


def test_a_server_that_died_is_started_again(fake_prefect: list[int], home: Path) -> None:
    first, _ = ensure_background_server(home, port=0)
    os.killpg(first.pid, signal.SIGKILL)
    _wait_gone(set(), first.pid, 10.0)
    assert running_server(home) is None
    second, started = ensure_background_server(home, port=0)
    assert started and second.pid != first.pid and running_server(home) == second


def test_a_recorded_pid_that_is_not_a_guard_is_not_taken_for_the_server(fake_prefect: list[int], home: Path) -> None:
    """A PID reused by another process (here: this test's own) is neither reused nor signalled."""
    home.mkdir(parents=True)
    stale = ServerRecord(os.getpid(), 9, str(home), "2026-01-01T00:00:00+00:00")
    (home / RECORD_FILE).write_text(json.dumps(asdict(stale)))
    assert running_server(home) is None
    assert stop_background_server(home) is None and _alive(os.getpid())
    record, started = ensure_background_server(home, port=0)
    assert started and record.pid != os.getpid()


@pytest.mark.parametrize("content", ["", "{", '{"pid": "x"}', "[]"])
def test_an_unreadable_record_reads_as_none(home: Path, content: str) -> None:
    home.mkdir(parents=True)
    (home / RECORD_FILE).write_text(content)
    assert read_record(home) is None


def test_a_taken_port_gives_another_one(fake_prefect: list[int], home: Path) -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        record, _ = ensure_background_server(home, port=port)
    assert record.port != port and fake_prefect == [record.port]


def test_a_server_that_exits_at_once_is_an_error_with_its_log(monkeypatch: pytest.MonkeyPatch, home: Path) -> None:
    monkeypatch.setattr(prefect_server, "_server_command", lambda port: [sys.executable, "-c", "raise SystemExit(3)"])
    with pytest.raises(RuntimeError, match=r"server\.log"):
        ensure_background_server(home, port=0, timeout_s=20)
    assert read_record(home) is None


def _gnmap(args: list[str], env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess[str]:
    gnmap = Path(sys.executable).with_name("gnmap")
    return subprocess.run([str(gnmap), *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=300)


def _flow_runs(api_url: str) -> list[dict[str, object]]:
    request = urllib.request.Request(
        f"{api_url}/flow_runs/filter", data=b"{}", headers={"Content-Type": "application/json"}, method="POST"
    )
    with urllib.request.urlopen(request, timeout=10) as r:
        return list(json.loads(r.read()))


@pytest.mark.slow
def test_flow_commands_start_the_server_once_and_its_history_outlives_them(tmp_path: Path) -> None:
    """Issue 26: each command started a throw-away server (40-50 s) and its dashboard link was
    dead when the command ended. Now the first command starts one in the background; the next
    reuses it (no start-up), its runs stay on the dashboard, and ``gnmap server stop`` ends it."""
    from tests.pipeline.ingest.tour_samples import make_tour

    tours = tmp_path / "t.jsonl"
    tours.write_text(json.dumps(make_tour("t1")) + "\n")
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "GNMAP_DATA_DIR": str(tmp_path / "data")}
    env["PREFECT_LOGGING_LEVEL"] = "INFO"  # as a user has it (the suite's WARNING hides what is checked)
    for name in ("PREFECT_API_URL", "GNMAP_PREFECT_SERVER", "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL"):
        env.pop(name, None)
    home = tmp_path / "data" / "prefect"
    try:
        assert _gnmap(["server", "status"], env, tmp_path).returncode == 1
        first = _gnmap(["ingest", str(tours)], env, tmp_path)
        assert first.returncode == 0, first.stderr[-2000:]
        assert "started a Prefect server in the background" in first.stderr
        record = read_record(home)
        assert record is not None and running_server(home) == record

        t0 = time.monotonic()
        second = _gnmap(["ingest", str(tours)], env, tmp_path)
        reuse_s = time.monotonic() - t0
        assert second.returncode == 0 and "started a Prefect server" not in second.stderr
        # the terminal: the stage's count, the summary line, the run's dashboard link; no task logs
        assert "gnmap: ingest: files 1/1 in " in second.stderr and "Task run" not in second.stderr
        assert second.stdout.startswith(f"{tours}: 0 ingested, 1 unchanged")
        assert f"gnmap: the run on the dashboard: {record.url}/v2/runs/flow-run/" in second.stderr
        assert read_record(home) == record
        runs = _flow_runs(record.api_url)  # after both commands ended
        assert [r["state_type"] for r in runs] == ["COMPLETED", "COMPLETED"], runs
        assert reuse_s < 30.0  # no server start (tolerance for a loaded machine; measured in bench)

        status = _gnmap(["server", "status"], env, tmp_path)
        assert status.returncode == 0 and record.url in status.stdout
        members = _group(record.pid)
        stop = _gnmap(["server", "stop"], env, tmp_path)
        assert stop.returncode == 0 and f"PID {record.pid}" in stop.stdout
        left, waited = _wait_gone(members, record.pid, 30.0)
        assert not left, f"server processes {left} still run {waited:.0f} s after `gnmap server stop`"
        assert _gnmap(["server", "status"], env, tmp_path).returncode == 1
    finally:
        if (record := read_record(home)) is not None and _group(record.pid):
            os.killpg(record.pid, signal.SIGKILL)


def test_the_server_gets_neither_the_api_url_nor_the_database_password(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GNMAP_DB_PASSWORD", "secret")
    monkeypatch.setenv("PREFECT_API_URL", "http://elsewhere/api")
    env = prefect_server._server_env(Path("/tmp/home"), 4200)
    assert "GNMAP_DB_PASSWORD" not in env and "PREFECT_API_URL" not in env
    assert env["PREFECT_SERVER_API_HOST"] == "127.0.0.1" and env["PREFECT_SERVER_ANALYTICS_ENABLED"] == "false"
