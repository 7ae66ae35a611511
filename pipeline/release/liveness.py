"""Whether the run that started a ``building`` release is still alive.

A release records its builder (host name and pid, :func:`this_process`) when it starts; the next
run marks it failed when that builder is gone (:func:`builder_gone`), so a killed run never leaves a
release ``building`` for ever, while a live concurrent builder is left alone.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping
from datetime import UTC, datetime
from typing import Any

#: A builder on another host counts as gone this long after its release was created (no heartbeat
#: reaches across hosts; a nightly rebuild takes well under this).
STALE_AFTER_S = 6 * 3600.0


def this_process() -> dict[str, Any]:
    """The builder record of the calling process: ``{"host": hostname, "pid": pid}``."""
    return {"host": socket.gethostname(), "pid": os.getpid()}


def builder_gone(
    builder: Mapping[str, Any], created_at: datetime, now: datetime, stale_after_s: float = STALE_AFTER_S
) -> bool:
    """True when the builder of a release created at ``created_at`` is no longer running.

    On this host: when its pid is gone (a record without a pid counts as gone). On another host
    (or without a host): only once ``now - created_at`` exceeds ``stale_after_s``. A naive
    ``created_at`` (SQLite drops the zone) is taken as UTC; ``now`` must be aware.
    """
    if builder.get("host") == socket.gethostname():
        return not pid_alive(int(builder.get("pid", -1)))
    created = created_at if created_at.tzinfo else created_at.replace(tzinfo=UTC)
    return (now - created).total_seconds() > stale_after_s


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists on this host (one of another user counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
