"""Tests for pipeline.release.liveness: is the owner of a ``building`` release still running?"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from datetime import UTC, datetime, timedelta

from pipeline.release.liveness import STALE_AFTER_S, builder_gone, pid_alive, this_process

NOW = datetime(2024, 5, 1, 3, 0, tzinfo=UTC)


def _exited_pid() -> int:
    """The pid of a process that has exited (pids are not reused that fast)."""
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return int(done.stdout)


def test_this_process_is_alive() -> None:
    me = this_process()
    assert me == {"host": socket.gethostname(), "pid": os.getpid()}
    assert pid_alive(os.getpid())
    assert not builder_gone(me, NOW - timedelta(days=30), NOW)  # age does not matter on this host


def test_an_exited_or_invalid_pid_is_gone() -> None:
    host = socket.gethostname()
    assert not pid_alive(_exited_pid())
    assert builder_gone({"host": host, "pid": _exited_pid()}, NOW, NOW)
    assert not pid_alive(0) and not pid_alive(-1)
    assert builder_gone({"host": host}, NOW, NOW)  # no pid recorded


def test_a_builder_on_another_host_is_gone_only_once_stale() -> None:
    other = {"host": socket.gethostname() + "-elsewhere", "pid": os.getpid()}
    assert not builder_gone(other, NOW - timedelta(seconds=STALE_AFTER_S), NOW)
    assert builder_gone(other, NOW - timedelta(seconds=STALE_AFTER_S + 1), NOW)
    assert builder_gone(other, NOW - timedelta(seconds=11), NOW, stale_after_s=10.0)
    assert builder_gone({}, NOW - timedelta(seconds=STALE_AFTER_S + 1), NOW)  # no builder record


def test_a_naive_creation_time_is_utc() -> None:
    """SQLite returns naive datetimes: they are read as UTC."""
    other = {"host": socket.gethostname() + "-elsewhere"}
    naive = (NOW - timedelta(seconds=STALE_AFTER_S + 60)).replace(tzinfo=None)
    assert builder_gone(other, naive, NOW)
    assert not builder_gone(other, NOW.replace(tzinfo=None), NOW)
