"""The product's own process environment: privacy defaults and thread counts.

Every entry point imports :mod:`pipeline` first, which calls :func:`configure_environment`,
so these defaults hold for the CLI, the flows, the tests and the benchmarks alike.
"""

from __future__ import annotations

import os

#: Variables that switch off telemetry of the libraries we ship with. ``setdefault`` semantics:
#: an operator can still override them explicitly.
PRIVACY_DEFAULTS: dict[str, str] = {
    "ORT_DISABLE_TELEMETRY": "1",
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "DO_NOT_TRACK": "1",
    # An ephemeral Prefect server needs longer than the default 10 s on a loaded 2-core machine.
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
}


def configure_environment() -> None:
    """Apply :data:`PRIVACY_DEFAULTS` to ``os.environ`` without overriding explicit settings."""
    for key, value in PRIVACY_DEFAULTS.items():
        os.environ.setdefault(key, value)


def cpu_threads() -> int:
    """Number of CPU threads this process may use (respects affinity / cgroup cpusets)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)
