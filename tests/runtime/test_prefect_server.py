"""A temporary Prefect server (a ``with`` block's, ``GNMAP_PREFECT_SERVER=temporary``) dies with
the process that started it, even by SIGKILL.

The server runs under ``runtime/_server_guard.py``: the guard tests use ``sleep`` as the command
(fast); the last test starts a real server through :func:`local_prefect_server` in a child
process and SIGKILLs that child (a Prefect server takes 10-30 s to start on this machine).
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import pytest

from runtime.prefect_server import GUARD, api_healthy
from tests.conftest import REPO_ROOT

#: Seconds the processes may take to go once their parent is gone: the guard polls every 0.5 s,
#: the server shuts down in ~2 s and is SIGKILLed after its 15 s grace at the latest.
GONE_WITHIN_S = 30.0


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, dead but not yet reaped by its new parent, is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _group(pgid: int) -> set[int]:
    """The live processes of process group ``pgid``."""
    members = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with suppress(OSError, IndexError):
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                if int(fields[2]) == pgid and fields[0] != "Z":
                    members.add(int(entry.name))
    return members


def _wait_gone(pids: set[int], pgid: int, timeout_s: float) -> tuple[set[int], float]:
    """The pids (and members of ``pgid``) still alive after ``timeout_s``, and the seconds waited."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        left = {p for p in pids if _alive(p)} | _group(pgid)
        if not left:
            break
        time.sleep(0.1)
    return left, time.monotonic() - t0


@contextmanager
def _killing_group_after(pgid_of: list[int]) -> Iterator[None]:
    """Whatever happens in the test, SIGKILL the process groups it started (by their ids)."""
    try:
        yield
    finally:
        for pgid in pgid_of:
            if _group(pgid):
                with suppress(ProcessLookupError):
                    os.killpg(pgid, signal.SIGKILL)


def _guarded(command: list[str], grace_s: float = 5.0) -> tuple[subprocess.Popen[bytes], int]:
    """Start ``command`` under the guard as LocalPrefectServer does; returns it and the write end."""
    read_end, write_end = os.pipe()
    guard = [sys.executable, "-I", str(GUARD), str(os.getpid()), str(read_end), str(grace_s), "--"]
    proc = subprocess.Popen(guard + command, pass_fds=(read_end,), start_new_session=True)
    os.close(read_end)
    return proc, write_end


def _wait_members(pgid: int, n: int, timeout_s: float = 10.0) -> set[int]:
    deadline = time.monotonic() + timeout_s
    while len(members := _group(pgid)) < n and time.monotonic() < deadline:
        time.sleep(0.05)
    return members


def test_guard_stops_the_command_and_its_descendants_when_the_pipe_closes() -> None:
    proc, write_end = _guarded(["sh", "-c", "sleep 300 & sleep 300; wait"])
    with _killing_group_after([proc.pid]):
        members = _wait_members(proc.pid, 4)  # guard, sh, two sleeps
        assert len(members) == 4, members
        os.close(write_end)  # what the kernel does when the parent dies
        left, waited = _wait_gone(members, proc.pid, 5.0)
        assert not left, f"still running {waited:.1f} s after the lifeline closed: {left}"
        assert proc.wait(timeout=5) == 128 + signal.SIGTERM  # sh was terminated


def test_guard_stops_on_sigterm_and_kills_a_command_that_ignores_it() -> None:
    proc, write_end = _guarded(["sh", "-c", "trap '' TERM; sleep 300"], grace_s=1.0)
    with _killing_group_after([proc.pid]):
        members = _wait_members(proc.pid, 2)  # the guard and sleep (and sh, unless it exec'd sleep)
        assert len(members) >= 2, members
        proc.send_signal(signal.SIGTERM)
        left, waited = _wait_gone(members, proc.pid, 5.0)
        assert not left, f"still running {waited:.1f} s after SIGTERM: {left}"
        assert proc.wait(timeout=5) == -signal.SIGKILL  # the grace ran out: the whole group, guard too
        os.close(write_end)


def test_guard_kills_a_descendant_that_ignores_sigterm_and_outlives_the_command() -> None:
    """The command ends at once, but its child ignores SIGTERM: the group is SIGKILLed after the grace."""
    proc, write_end = _guarded(["sh", "-c", "(trap '' TERM; sleep 300) & sleep 0.5; exit 0"], grace_s=1.0)
    with _killing_group_after([proc.pid]):
        members = _wait_members(proc.pid, 3)
        left, waited = _wait_gone(members, proc.pid, 6.0)
        assert not left, f"a descendant still runs {waited:.1f} s after the command ended: {left}"
        os.close(write_end)


def test_guard_exits_with_the_status_of_a_command_that_ends() -> None:
    proc, write_end = _guarded(["sh", "-c", "exit 3"])
    with _killing_group_after([proc.pid]):
        assert proc.wait(timeout=10) == 3
        os.close(write_end)


_START_AND_REPORT = """
import json, sys, time
from pathlib import Path
from runtime.prefect_server import local_prefect_server

with local_prefect_server(Path(sys.argv[1])) as server:
    print(json.dumps({"guard": server.process.pid, "api": server.api_url}), flush=True)
    time.sleep(600)
"""


def _read_line(proc: subprocess.Popen[bytes], timeout_s: float) -> bytes:
    assert proc.stdout is not None
    readable, _, _ = select.select([proc.stdout], [], [], timeout_s)
    return proc.stdout.readline() if readable else b""


@pytest.mark.slow
def test_sigkilled_parent_leaves_no_prefect_server_running(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    env.pop("PREFECT_API_URL", None)
    parent = subprocess.Popen(
        [sys.executable, "-c", _START_AND_REPORT, str(tmp_path / "prefect")],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.PIPE,
        start_new_session=True,
    )
    started: list[int] = []
    try:
        with _killing_group_after(started):
            line = _read_line(parent, 180.0)
            assert line, f"no server reported within 180 s (exit {parent.poll()}); see {tmp_path / 'prefect'}"
            report = json.loads(line)
            started.append(report["guard"])
            pids = _group(report["guard"])  # the guard, `prefect server start` and whatever it spawned
            assert report["guard"] in pids and len(pids) >= 2, (report, pids)
            assert api_healthy(report["api"])

            parent.send_signal(signal.SIGKILL)
            parent.wait(timeout=10)
            left, waited = _wait_gone(pids, report["guard"], GONE_WITHIN_S)
            assert not left, f"server processes {left} still running {waited:.1f} s after the SIGKILL"
            assert not api_healthy(report["api"], timeout_s=1.0)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(timeout=10)
        if parent.stdout is not None:
            parent.stdout.close()


def _descendants(pid: int) -> set[int]:
    """Live descendants of ``pid`` (through /proc's parent links)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with suppress(OSError, IndexError):
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                if fields[0] != "Z":
                    parents[int(entry.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


@pytest.mark.slow
def test_a_sigkilled_command_leaves_no_prefect_server(tmp_path: Path) -> None:
    """Issue 13: SIGKILL of a `gnmap` command left its temporary Prefect server running (it was
    Prefect's own). The command is killed while its server is starting: nothing it started stays."""
    from tests.pipeline.ingest.tour_samples import make_tour

    tours = tmp_path / "t.jsonl"
    tours.write_text(json.dumps(make_tour("t1")) + "\n")
    env = {
        **os.environ,
        "PYTHONPATH": str(REPO_ROOT),
        "GNMAP_DATA_DIR": str(tmp_path / "data"),
        "GNMAP_PREFECT_SERVER": "temporary",  # a background server outlives its command by design
    }
    env.pop("PREFECT_API_URL", None)
    gnmap = Path(sys.executable).with_name("gnmap")
    command = subprocess.Popen(
        [str(gnmap), "ingest", str(tours), "--db", f"sqlite:///{tmp_path / 'db.sqlite'}"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    started: set[int] = set()
    try:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and command.poll() is None:
            started = _descendants(command.pid)  # the command starts no process but its server's
            if started:
                time.sleep(1.0)  # and whatever the server starts
                started |= _descendants(command.pid)
                break
            time.sleep(0.1)
        assert command.poll() is None and started, "the command ended before its server started"
        command.send_signal(signal.SIGKILL)
        command.wait(timeout=10)
        left, waited = _wait_gone(started, -1, GONE_WITHIN_S)
        assert not left, f"processes {left} of the killed command still run {waited:.1f} s later"
    finally:
        if command.poll() is None:
            command.kill()
            command.wait(timeout=10)
        for pid in {p for p in started if _alive(p)}:
            with suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
