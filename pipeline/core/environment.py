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
    # OpenTelemetry (pulled in by FastAPI under the Prefect server): no SDK, no exporter.
    "OTEL_SDK_DISABLED": "true",
    # An ephemeral Prefect server needs longer than the default 10 s on a loaded 2-core machine.
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
}


def configure_environment() -> None:
    """Apply :data:`PRIVACY_DEFAULTS` to ``os.environ`` without overriding explicit settings."""
    for key, value in PRIVACY_DEFAULTS.items():
        os.environ.setdefault(key, value)


#: Caps the threads one process uses (set per Dask worker so N workers share the cores).
THREADS_VARIABLE = "GNMAP_THREADS"


def cpu_threads() -> int:
    """Number of CPU threads this process may use: ``GNMAP_THREADS`` if set, else the CPUs it
    may run on (respects affinity / cgroup cpusets)."""
    explicit = os.environ.get(THREADS_VARIABLE, "").strip()
    if explicit:
        value = int(explicit)
        if value < 1:
            raise ValueError(f"{THREADS_VARIABLE} must be >= 1, got {explicit!r}")
        return value
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)
