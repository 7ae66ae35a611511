"""Where the heavy tasks run (alignment preparation and block passes, tile fusion): in this
process, or on a Dask cluster through prefect-dask.

Design: the database stays the single source of truth. A task receives only ids (tours, blocks,
tiles, a run); it reads its inputs from the database and writes its result there
(:mod:`service.alignment`, :func:`service.fusion.fuse_tile_batch`), so the scheduler moves ids, not
data. Workers therefore need the database URL and the model (the worker image ships it),
nothing else; a worker lost mid-task loses nothing but that task, which Dask reschedules, and
the fusion cache lets a rerun skip everything already fused.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import dask
from prefect.task_runners import ThreadPoolTaskRunner

from pipeline.core.environment import THREADS_VARIABLE, cpu_threads
from runtime.prefect_server import LOOPBACK

#: The only HTTP route a Dask scheduler without a dashboard serves. ``distributed`` starts the
#: scheduler's HTTP server whatever the dashboard setting (on port 8787 unless told otherwise),
#: with its info pages (workers, tasks, logs, call stacks), JSON and Prometheus routes.
NO_DASHBOARD_ROUTES = ["distributed.http.health"]


def local_dask_cluster(**cluster_kwargs: Any) -> Any:
    """A ``distributed.LocalCluster`` whose scheduler serves no dashboard.

    ``LocalCluster(dashboard_address=None)`` turns off only the Bokeh dashboard: the scheduler
    still listens on 8787 (the HTTP server's default port) with the info pages. Here that server
    listens on a free loopback port and serves ``/health`` only. Workers' HTTP servers
    (``/health``, ``/metrics``) stay on loopback ports of their own, as ``host`` is loopback; the
    operators' view of a run is the Prefect dashboard."""
    import distributed

    routes = {"distributed.scheduler.http.routes": NO_DASHBOARD_ROUTES}
    scheduler_kwargs = {"dashboard": False, "dashboard_address": f"{LOOPBACK}:0"}
    with dask.config.set(routes):  # read when the scheduler starts, i.e. in LocalCluster()
        return distributed.LocalCluster(
            dashboard_address=None,
            scheduler_kwargs={**scheduler_kwargs, **cluster_kwargs.pop("scheduler_kwargs", {})},
            **cluster_kwargs,
        )


def cluster_task_runner(dask_address: str | None = None, workers: int | None = None) -> Any:
    """The task runner for the heavy tasks.

    Args:
        dask_address: ``tcp://HOST:PORT`` of an existing Dask scheduler; its workers must have
            ``PREFECT_API_URL`` set to the same Prefect server as this process.
        workers: start a local Dask cluster of this many single-threaded worker processes; each
            gets ``GNMAP_THREADS`` = cores / workers for ONNX Runtime. It listens on 127.0.0.1 only.

    Neither: one task at a time in this process (ONNX Runtime uses all cores).
    """
    if dask_address and workers:
        raise ValueError("give either a Dask scheduler address or a number of local workers, not both")
    if not dask_address and not workers:
        return ThreadPoolTaskRunner(max_workers=1)
    from prefect_dask import DaskTaskRunner

    if not os.environ.get("PREFECT_API_URL"):
        raise ValueError(
            "tile work on Dask needs a real Prefect server: set PREFECT_API_URL (otherwise every worker"
            " would start its own temporary server)"
        )
    if dask_address:
        return DaskTaskRunner(address=dask_address)
    assert workers is not None
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    threads = os.environ.get(THREADS_VARIABLE) or str(max(1, cpu_threads() // workers))
    return DaskTaskRunner(
        cluster_class=local_dask_cluster,
        cluster_kwargs={
            "n_workers": workers,
            "threads_per_worker": 1,
            "processes": True,
            "host": LOOPBACK,
            "env": {THREADS_VARIABLE: threads},  # passed to each worker's nanny
        },
    )


def worker_addresses(runner: Any) -> list[str]:
    """The addresses of the runner's Dask workers now, sorted; empty in process."""
    from prefect_dask import DaskTaskRunner

    if not isinstance(runner, DaskTaskRunner):
        return []
    return sorted(runner.client.scheduler_info(n_workers=-1)["workers"])


@contextmanager
def pinned_to_worker(workers: Sequence[str], i: int) -> Iterator[None]:
    """Tasks submitted in this context prefer worker ``i`` (mod the count) of ``workers``.

    The same task given to the same worker every pass finds its inputs in that worker's cache
    (:class:`pipeline.align.cell_cache.CellCache`). The restriction is loose: a busy worker's
    tasks may still be stolen by an idle one, and a dead worker's run elsewhere."""
    if not workers:
        yield
        return
    with dask.annotate(workers=[workers[i % len(workers)]], allow_other_workers=True):
        yield
