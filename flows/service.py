"""The map-production flows: ``ingest``, ``rebuild`` (nightly, full) and ``refuse`` (incremental).

Orchestration only: every task body calls one function of :mod:`db.operations`; retries on
transient database errors, batching and progress live here. ``rebuild`` and ``refuse`` work on
one region or, by default, on every region in turn, one release per region.
"""

from __future__ import annotations

import base64
import os
import socket
import time
from functools import lru_cache
from pathlib import Path
from typing import Any

from prefect import flow, task
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from prefect.events import emit_event
from prefect.futures import as_completed
from sqlalchemy.exc import DBAPIError, OperationalError

from db import operations as ops
from db.export import render_release_preview
from db.models import ReleaseKind
from db.session import data_dir, make_engine, session_factory
from flows.runners import tile_task_runner
from pipeline.core.timing import StageTimes, collect_stage_times
from pipeline.fusion.registry import cached_method

#: Tiles per fusion task (one ONNX Runtime batch each).
TILE_BATCH = 16
#: The Prefect event ``ingest`` emits, once per region whose tiles changed (resource
#: ``gnmap.region.<name>``, payload ``{"region", "tours", "dirty_tiles"}``); ``gnmap serve``'s
#: ``refuse`` deployment is triggered by it and re-fuses that region only.
TOURS_INGESTED_EVENT = "gnmap.tours.ingested"


def _transient(task: Any, task_run: Any, state: Any) -> bool:
    """Retry only transient database errors (lost connection, lock timeout, serialisation)."""
    try:
        state.result()
    except (OperationalError, DBAPIError) as exc:
        return bool(getattr(exc, "connection_invalidated", False) or isinstance(exc, OperationalError))
    except Exception:
        return False
    return False


@lru_cache(maxsize=16)
def _sessions(db_url: str | None) -> Any:
    """One engine (connection pool) per database per process, shared by every task it runs."""
    return session_factory(make_engine(db_url))


@task(name="ingest-file", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def ingest_file_task(db_url: str | None, path: str, replace: bool, crs: str | None) -> dict[str, Any]:
    report = ops.ingest_file(_sessions(db_url), Path(path), replace=replace, crs=crs)
    return {
        "file": path,
        "ingested": len(report.ingested),
        "unchanged": len(report.unchanged),
        "replaced": len(report.replaced),
        "rejected": len(report.rejected),
        "dirty_tiles": sum(len(keys) for keys in report.dirty_tiles.values()),
        "regions_created": report.regions_created,
        # per region whose tiles changed: tours added or replaced there, tiles made dirty
        "regions": {
            name: {"tours": report.changed_tours.get(name, 0), "dirty_tiles": len(keys)}
            for name, keys in sorted(report.dirty_tiles.items())
        },
    }


@flow(name="gnmap-ingest", log_prints=True)
def ingest_flow(
    paths: list[str], db_url: str | None = None, replace: bool = False, crs: str | None = None
) -> list[dict[str, Any]]:
    """Validate and store tour files, each tour in its region; bad files are recorded as rejected,
    good ones still go in. One :data:`TOURS_INGESTED_EVENT` per region whose tiles changed."""
    rows = [ingest_file_task(db_url, p, replace, crs) for p in paths]
    table = [r | {"regions": ", ".join(r["regions"]), "regions_created": ", ".join(r["regions_created"])} for r in rows]
    create_table_artifact(key="ingest-summary", table=table, description="Tours ingested per file")
    changed: dict[str, dict[str, int]] = {}
    for r in rows:
        counts = ", ".join(f"{r[k]} {k}" for k in ("ingested", "unchanged", "replaced", "rejected"))
        print(f"{r['file']}: {counts}; regions {', '.join(r['regions']) or '-'}")
        for name in r["regions_created"]:
            print(f"created region {name!r} (auto: a tour lay in no region)")
        for name, c in r["regions"].items():
            total = changed.setdefault(name, {"tours": 0, "dirty_tiles": 0})
            total["tours"] += c["tours"]
            total["dirty_tiles"] += c["dirty_tiles"]  # a tile dirtied by two files counts twice
    for name, c in sorted(changed.items()):
        emit_event(
            TOURS_INGESTED_EVENT,
            resource={"prefect.resource.id": f"gnmap.region.{name}", "prefect.resource.name": name},
            payload={"region": name, **c},
        )
    return rows


@task(name="regions", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def regions_task(db_url: str | None, region: str | None) -> list[str]:
    return ops.region_names(_sessions(db_url), region)


@task(name="align-tours", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def align_task(db_url: str | None, region: str) -> dict[str, Any]:
    return ops.align_region(_sessions(db_url), region)


@task(name="plan-tiles")
def plan_task(db_url: str | None, region: str, incremental: bool) -> tuple[list[ops.TileJob], list[ops.TileJob]]:
    return ops.plan_tiles(_sessions(db_url), region, incremental)


@task(name="start-release", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def start_release_task(db_url: str | None, region: str, kind: str, method_name: str) -> int:
    choice = cached_method(method_name)
    return ops.start_release(_sessions(db_url), region, ReleaseKind(kind), method_name, choice.model)


@task(name="fuse-tiles", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def fuse_batch_task(db_url: str | None, region: str, jobs: list[ops.TileJob], method_name: str) -> dict[str, Any]:
    choice = cached_method(method_name)
    with collect_stage_times() as stages:
        counts = ops.fuse_tile_batch(_sessions(db_url), region, jobs, choice.method, choice.key)
    return {**counts, "worker": f"{socket.gethostname()}:{os.getpid()}", "stages": stages.as_dict()}


@task(name="publish-release", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def publish_task(
    db_url: str | None,
    region: str,
    release_id: int,
    jobs: list[ops.TileJob],
    changed: list[ops.TileJob],
    method_name: str,
    stats: dict[str, Any],
) -> dict[str, Any]:
    choice = cached_method(method_name)
    return ops.publish_features(_sessions(db_url), region, release_id, jobs, changed, choice.key, stats)


@task(name="preview")
def preview_task(db_url: str | None, release_id: int, preview_dir: str | None) -> str:
    """Render the release and attach it to the run as a markdown artifact (inline PNG)."""
    folder = Path(preview_dir) if preview_dir else data_dir() / "previews"
    path = render_release_preview(make_engine(db_url), release_id, folder / f"release-{release_id}.png")
    encoded = base64.b64encode(path.read_bytes()).decode()
    create_markdown_artifact(
        key=f"release-{release_id}-preview",
        markdown=f"![release {release_id}](data:image/png;base64,{encoded})\n\nFile: `{path}`",
        description=f"Preview of release {release_id}",
    )
    return str(path)


def _build_release(
    db_url: str | None,
    region: str,
    method: str,
    incremental: bool,
    preview_dir: str | None = None,
    dask_address: str | None = None,
    workers: int | None = None,
) -> dict[str, Any]:
    t0 = time.perf_counter()
    jobs, changed = plan_task(db_url, region, incremental)
    if not changed:
        print(f"region {region}: nothing to do, no tiles with new observations")
        return {"region": region, "release_id": None, "tiles_changed": 0}
    release_id = start_release_task(db_url, region, "incremental" if incremental else "full", method)
    artifact = create_progress_artifact(progress=0.0, description=f"release {release_id} ({region}): tiles fused")
    fused = cached = 0
    worker_processes: set[str] = set()
    stages = StageTimes()
    batches = list(ops.batched(jobs, TILE_BATCH))
    t_fuse = time.perf_counter()
    with tile_task_runner(dask_address, workers) as runner:
        futures = [
            runner.submit(fuse_batch_task, {"db_url": db_url, "region": region, "jobs": b, "method_name": method})
            for b in batches
        ]
        for i, future in enumerate(as_completed(futures), start=1):
            r = future.result()
            fused += r["fused"]
            cached += r["cached"]
            worker_processes.add(r["worker"])
            stages.merge(r["stages"])
            update_progress_artifact(artifact_id=artifact, progress=100.0 * i / len(batches))
    stats = {
        "region": region,
        "method": method,
        "kind": "incremental" if incremental else "full",
        "tiles_fused": fused,
        "tiles_cached": cached,
        "seconds_plan": round(t_fuse - t0, 3),
        "seconds_fuse": round(time.perf_counter() - t_fuse, 3),
        "tile_workers": dask_address or (f"{workers} local Dask workers" if workers else "in process"),
        "tile_worker_processes": sorted(worker_processes),
        # summed over tile tasks (with several workers, more than the wall time)
        "seconds_fuse_by_stage": stages.as_dict()["seconds"],
    }
    stats = publish_task(db_url, region, release_id, jobs, changed, method, stats)
    stats["release_id"] = release_id
    stats["preview"] = preview_task(db_url, release_id, preview_dir)
    stats["seconds_total"] = round(time.perf_counter() - t0, 3)
    create_table_artifact(
        key=f"release-{release_id}-summary",
        table=[{"metric": k, "value": str(v)} for k, v in stats.items()],
        description=f"GNMap release {release_id} ({region}, {stats['kind']}, {method})",
    )
    per_category = ", ".join(f"{c} {n}" for c, n in sorted(stats.get("features", {}).items()))
    print(
        f"release {release_id} of region {region} published: {stats['kind']},"
        f" {stats.get('n_features', 0)} features ({per_category});"
        f" {fused} tiles fused, {cached} cached, {stats['seconds_total']} s"
    )
    create_markdown_artifact(
        key=f"release-{release_id}-features",
        markdown="| category | features |\n|---|---:|\n"
        + "".join(f"| {c} | {n} |\n" for c, n in sorted(stats.get("features", {}).items())),
        description="Features per category",
    )
    return stats


@flow(name="gnmap-rebuild", log_prints=True)
def rebuild_flow(
    db_url: str | None = None,
    method: str = "gnmap",
    preview_dir: str | None = None,
    align: bool = True,
    dask_address: str | None = None,
    workers: int | None = None,
    region: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Nightly rebuild of ``region`` (default: every region, in turn): (re-)align every tour of
    the region against the others and store the pose corrections, then every observed tile -> a
    new full release of the region, published atomically. Returns the stats per region name.

    Tile tasks run on the Dask scheduler at ``dask_address``, on ``workers`` local Dask worker
    processes, or (neither) in this process (:func:`flows.runners.tile_task_runner`)."""
    out: dict[str, dict[str, Any]] = {}
    for name in regions_task(db_url, region):
        alignment = align_task(db_url, name) if align else {"aligned": 0}
        stats = _build_release(db_url, name, method, False, preview_dir, dask_address, workers)
        stats["alignment"] = alignment
        out[name] = stats
    return out


@flow(name="gnmap-refuse", log_prints=True)
def refuse_flow(
    db_url: str | None = None,
    method: str = "gnmap",
    preview_dir: str | None = None,
    dask_address: str | None = None,
    workers: int | None = None,
    region: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Incremental re-fusion of the dirty tiles of ``region`` (default: every region, in turn)
    into a release derived from that region's previous one. Returns the stats per region name.

    Stored pose corrections are applied; tours ingested since the last nightly rebuild are used
    as reported until the next rebuild aligns them."""
    return {
        name: _build_release(db_url, name, method, True, preview_dir, dask_address, workers)
        for name in regions_task(db_url, region)
    }
