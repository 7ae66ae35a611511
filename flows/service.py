"""The map-production flows: ``ingest``, ``rebuild`` (nightly, full) and the incremental update
(:func:`update_flow`; Prefect flow ``gnmap-refuse`` and the ``gnmap refuse`` command, for re-fuse).

Orchestration only: every task body calls one function of :mod:`service`; retries on
transient database errors, batching and progress live here. ``rebuild`` and ``refuse`` work on
one region or, by default, on every region in turn, one release per region.

About 550 lines because the three flows share their tasks (``rebuild`` and ``refuse`` fuse and
publish through the same ones); every task body stays a few lines.
"""

from __future__ import annotations

import base64
import dataclasses
import os
import socket
import time
from collections import Counter
from functools import lru_cache
from itertools import pairwise
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import (
    create_markdown_artifact,
    create_table_artifact,
)
from prefect.events import emit_event
from prefect.futures import as_completed
from sqlalchemy.exc import DBAPIError, OperationalError

from db.models import ReleaseKind
from db.session import data_dir, make_engine, session_factory
from flows.progress import StageProgress
from flows.runners import cluster_task_runner, pinned_to_worker, worker_addresses
from pipeline.align.cell_cache import DEFAULT_MAX_BYTES, CellCache
from pipeline.core.timing import StageTimes, collect_stage_times
from pipeline.fusion.registry import cached_method, method_name
from pipeline.ingest.limits import DEFAULT_LIMITS
from pipeline.release.builder import TILE_BATCH  # tiles per fusion task (one ONNX Runtime batch each)
from service import alignment
from service.batching import batched
from service.changes import open_changes
from service.fusion import TileJob, fuse_tile_batch, plan_tiles
from service.ingest import ingest_file
from service.reading import render_change_previews, render_release_preview
from service.regions import region_names
from service.releases import (
    AreaConflictError,
    fail_release,
    finish_full_release,
    new_changes,
    publish_area,
    publish_features,
    release_waves,
    start_release,
)
from service.stats import (
    AlignmentRunStats,
    AlignmentStats,
    AlignmentStep,
    AreaStats,
    BlockPass,
    ChangesReport,
    FusedBatch,
    FusionStats,
    IngestStats,
    PublicationStats,
    RegionIngest,
    ReleaseStats,
)

#: Tours per alignment-preparation task; blocks per alignment-pass task at most, and the tasks a
#: pass is split into at least (so that a small city's few blocks still spread over the workers).
PREPARE_BATCH = 16
BLOCK_BATCH = 16
MIN_BLOCK_TASKS = 4
#: Decoded alignment chunks a worker keeps between passes (MB; 0 turns the cache off).
CELL_CACHE_MB_VARIABLE = "GNMAP_ALIGN_CACHE_MB"
#: The Prefect event ``ingest`` emits, once per region whose tiles changed (resource
#: ``gnmap.region.<name>``, payload ``{"region", "tours", "dirty_tiles"}``); ``gnmap serve``'s
#: ``refuse`` deployment is triggered by it and re-fuses that region only.
TOURS_INGESTED_EVENT = "gnmap.tours.ingested"
#: The Prefect event a release emits when it lists changes of the world that no release before it
#: listed (resource ``gnmap.region.<name>``, payload ``{"region", "release_id", "new_changes":
#: {kind: n}}``): a downstream deployment (re-routing, a map review) listens.
MAP_CHANGED_EVENT = "gnmap.map.changed"


def _transient(task: Any, task_run: Any, state: Any) -> bool:
    """Retry only transient database errors (lost connection, lock timeout, serialisation) and
    a publication area that a concurrent one changed the rows of."""
    try:
        state.result()
    except AreaConflictError:
        return True
    except (OperationalError, DBAPIError) as exc:
        return bool(getattr(exc, "connection_invalidated", False) or isinstance(exc, OperationalError))
    except Exception:
        return False
    return False


@lru_cache(maxsize=1)
def _cell_cache() -> CellCache:
    """This process's alignment chunk cache. A function, not a module-level object: Prefect
    pickles a task's function by value with the globals it uses, so a global cache would arrive
    as a fresh copy with every task (measured: a new object per task, no hits)."""
    mb = float(os.environ.get(CELL_CACHE_MB_VARIABLE, DEFAULT_MAX_BYTES / 2**20))
    return CellCache(int(mb * 2**20))


@lru_cache(maxsize=16)
def _sessions(db_url: str | None) -> Any:
    """One engine (connection pool) per database per process, shared by every task it runs."""
    return session_factory(make_engine(db_url))


@task(name="ingest-file", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def ingest_file_task(
    db_url: str | None, path: str, replace: bool, crs: str | None, limits: list[str] | None = None
) -> IngestStats:
    limited = DEFAULT_LIMITS.with_overrides(limits or [])
    report = ingest_file(_sessions(db_url), Path(path), replace=replace, crs=crs, limits=limited)
    return IngestStats(
        file=path,
        ingested=len(report.ingested),
        unchanged=len(report.unchanged),
        replaced=len(report.replaced),
        rejected=len(report.rejected),
        dirty_tiles=sum(len(keys) for keys in report.dirty_tiles.values()),
        regions_created=tuple(report.regions_created),
        regions={
            name: RegionIngest(report.changed_tours.get(name, 0), len(keys))
            for name, keys in sorted(report.dirty_tiles.items())
        },
    )


@flow(name="gnmap-ingest", log_prints=True)
def ingest_flow(
    paths: list[str],
    db_url: str | None = None,
    replace: bool = False,
    crs: str | None = None,
    limits: list[str] | None = None,
) -> list[IngestStats]:
    """Validate and store tour files, each tour in its region; bad tours are recorded as rejected,
    good ones still go in. ``limits``: ``NAME=VALUE`` overrides of the plausibility limits
    (:class:`pipeline.ingest.limits.InputLimits`). One :data:`TOURS_INGESTED_EVENT` per region
    whose tiles changed."""
    DEFAULT_LIMITS.with_overrides(limits or [])  # a bad override fails the run before any file
    progress = StageProgress("ingest", "files", len(paths))
    rows = []
    for p in paths:
        rows.append(ingest_file_task(db_url, p, replace, crs, limits))
        progress.advance()
    progress.finish()
    create_table_artifact(key="ingest-summary", table=[r.row() for r in rows], description="Tours ingested per file")
    changed: dict[str, dict[str, int]] = {}
    for r in rows:
        for line in r.lines():
            print(line)
        for name, c in r.regions.items():
            total = changed.setdefault(name, {"tours": 0, "dirty_tiles": 0})
            total["tours"] += c.tours
            total["dirty_tiles"] += c.dirty_tiles  # a tile dirtied by two files counts twice
    for name, c in sorted(changed.items()):
        emit_event(
            TOURS_INGESTED_EVENT,
            resource={"prefect.resource.id": f"gnmap.region.{name}", "prefect.resource.name": name},
            payload={"region": name, **c},
        )
    return rows


@task(name="regions", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def regions_task(db_url: str | None, region: str | None) -> list[str]:
    return region_names(_sessions(db_url), region)


@task(name="plan-alignment", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def plan_alignment_task(db_url: str | None, region: str) -> alignment.AlignmentPlan | None:
    return alignment.plan_alignment(_sessions(db_url), region, alignment.SERVICE_ALIGNMENT)


@task(name="prepare-tours", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def prepare_tours_task(db_url: str | None, run_id: int, tour_pks: list[int]) -> str:
    """Prepare the tours' samples; returns the worker that did."""
    alignment.prepare_tours(_sessions(db_url), run_id, tour_pks)
    return _worker()


@task(name="start-alignment", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def start_alignment_task(db_url: str | None, run_id: int, warm_start: bool, incremental: bool) -> list[tuple[int, int]]:
    return alignment.start_run(_sessions(db_url), run_id, warm_start=warm_start, incremental=incremental)


@task(name="align-blocks", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def align_blocks_task(db_url: str | None, run_id: int, reduction: int, keys: list[tuple[int, int]]) -> BlockPass:
    t0 = time.perf_counter()
    cache = _cell_cache()
    n = alignment.align_blocks(_sessions(db_url), run_id, reduction, keys, cache)
    return BlockPass(n, _worker(), time.perf_counter() - t0, cache.nbytes / 2**20)


@task(name="advance-alignment", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def advance_alignment_task(db_url: str | None, run_id: int) -> AlignmentStep:
    return alignment.advance_run(_sessions(db_url), run_id)


@task(name="alignment-stats", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def alignment_run_stats_task(db_url: str | None, run_id: int) -> AlignmentRunStats:
    return alignment.run_stats(_sessions(db_url), run_id)


def _worker() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _run_all(runner: Any, task_fn: Any, calls: list[dict[str, Any]]) -> list[Any]:
    """Submit every call to the runner and wait for all (a failure raises once all settled)."""
    futures = [runner.submit(task_fn, params) for params in calls]
    return [f.result() for f in futures]


def _block_parts(keys: list[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    """The blocks in at least MIN_BLOCK_TASKS tasks of at most BLOCK_BATCH, sizes differing by
    at most one (4 tasks of 6, 6, 6, 7 blocks balance 2 workers; 5 of 6, 6, 6, 6, 1 did not)."""
    n = min(len(keys), max(MIN_BLOCK_TASKS, -(-len(keys) // BLOCK_BATCH)))
    size, extra = divmod(len(keys), n) if n else (0, 0)
    bounds = [i * size + min(i, extra) for i in range(n + 1)]
    return [keys[a:b] for a, b in pairwise(bounds)]


def _align(
    db_url: str | None, region: str, runner: Any, warm_start: bool, incremental: bool = False
) -> AlignmentStats | None:
    """The alignment as tasks: prepare the new tours, then passes over the blocks, each pass
    followed by the reduce (in this process: it holds the per-tour totals, never samples).
    ``incremental``: only the tours new since the last alignment, against the others. None: the
    region has no tours."""
    t0 = time.perf_counter()
    plan = plan_alignment_task(db_url, region)
    if plan is None:
        return None
    workers: set[str] = set()
    calls = [{"db_url": db_url, "run_id": plan.run_id, "tour_pks": b} for b in batched(plan.to_prepare, PREPARE_BATCH)]
    workers.update(_run_all(runner, prepare_tours_task, calls))
    keys = start_alignment_task(db_url, plan.run_id, warm_start, incremental)
    done, reduction = not keys, 0
    max_passes = alignment.SERVICE_ALIGNMENT.max_rounds + 1
    progress = StageProgress(f"alignment ({region})", "passes", max_passes)  # fewer once it converges
    parts = _block_parts(keys)
    in_tasks_s = passes_s = cache_mb = 0.0
    while not done:
        t_pass = time.perf_counter()
        addresses = worker_addresses(runner)  # again each pass: workers may have died or joined
        futures = []
        for i, part in enumerate(parts):  # part i on worker i every pass: its cells are cached there
            with pinned_to_worker(addresses, i):
                call = {"db_url": db_url, "run_id": plan.run_id, "reduction": reduction, "keys": part}
                futures.append(runner.submit(align_blocks_task, call))
        results = [f.result() for f in futures]
        passes_s += time.perf_counter() - t_pass
        in_tasks_s += sum(r.seconds for r in results)
        cache_mb = max([cache_mb, *(r.cache_mb for r in results)])
        workers.update(r.worker for r in results)
        step = advance_alignment_task(db_url, plan.run_id)
        done, reduction = step.done, step.reduction
        progress.advance(min(reduction + 1, max_passes))
    progress.finish()
    return AlignmentStats(
        run_id=plan.run_id,
        run=alignment_run_stats_task(db_url, plan.run_id),
        prepared=len(plan.to_prepare),
        worker_processes=tuple(sorted(workers)),
        seconds_align=round(time.perf_counter() - t0, 3),
        seconds_block_passes=round(passes_s, 3),
        seconds_in_block_tasks=round(in_tasks_s, 3),
        cell_cache_mb=round(cache_mb, 1),
    )


@task(name="plan-tiles")
def plan_task(db_url: str | None, region: str, incremental: bool) -> tuple[list[TileJob], list[TileJob]]:
    return plan_tiles(_sessions(db_url), region, incremental)


@task(name="start-release", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def start_release_task(db_url: str | None, region: str, kind: str, method_spec: str) -> int:
    choice = cached_method(method_spec)  # the release records the method's name and its model
    return start_release(_sessions(db_url), region, ReleaseKind(kind), method_name(method_spec), choice.model)


@task(name="fuse-tiles", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def fuse_batch_task(db_url: str | None, region: str, jobs: list[TileJob], method_spec: str) -> FusedBatch:
    _cell_cache().clear()  # the alignment is over: its memory is the fusion's now
    choice = cached_method(method_spec)
    with collect_stage_times() as stages:
        fused = fuse_tile_batch(_sessions(db_url), region, jobs, choice.method, choice.key)
    return FusedBatch(fused, len(jobs) - fused, _worker(), stages)


@task(name="publish-release", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def publish_task(
    db_url: str | None,
    region: str,
    release_id: int,
    jobs: list[TileJob],
    changed: list[TileJob],
    method_spec: str,
    fusion: FusionStats,
) -> PublicationStats:
    choice = cached_method(method_spec)
    return publish_features(
        _sessions(db_url), region, release_id, jobs, changed, choice.key, fusion, choice.publish_thresholds()
    )


@task(name="publish-area", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def publish_area_task(
    db_url: str | None, region: str, release_id: int, area: list[TileJob], method_spec: str
) -> AreaStats:
    choice = cached_method(method_spec)
    return publish_area(_sessions(db_url), region, release_id, area, choice.key, choice.publish_thresholds())


@task(name="finish-release", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def finish_release_task(
    db_url: str | None,
    region: str,
    release_id: int,
    jobs: list[TileJob],
    fusion: FusionStats,
    seconds: float,
    areas: int,
    waves: int,
    method_spec: str,
) -> PublicationStats:
    thresholds = cached_method(method_spec).publish_thresholds()
    return finish_full_release(_sessions(db_url), region, release_id, jobs, fusion, seconds, areas, waves, thresholds)


def _publish_by_area(
    db_url: str | None,
    region: str,
    release_id: int,
    jobs: list[TileJob],
    method: str,
    runner: Any,
    fusion: FusionStats,
) -> PublicationStats:
    """A full release by area on the runner, wave after wave (the areas of a wave concurrently,
    each seeing the waves before it), then published in one transaction."""
    t0 = time.perf_counter()
    waves = release_waves(_sessions(db_url), jobs)
    n_areas = sum(map(len, waves))
    progress = StageProgress(f"release {release_id} ({region})", "areas published", n_areas)
    for wave in waves:
        futures = [
            runner.submit(
                publish_area_task,
                {"db_url": db_url, "region": region, "release_id": release_id, "area": area, "method_spec": method},
            )
            for area in wave
        ]
        for future in futures:
            future.result()
            progress.advance()
    progress.finish()
    seconds = time.perf_counter() - t0
    return finish_release_task(db_url, region, release_id, jobs, fusion, seconds, n_areas, len(waves), method)


@task(name="changes-report")
def changes_report_task(db_url: str | None, region: str, release_id: int, preview_dir: str | None) -> ChangesReport:
    """The changes the release is the first to list: a table and a before/after picture on the
    run's dashboard, and :data:`MAP_CHANGED_EVENT`; and a table of its changes still open (no
    mapper's decision yet, :mod:`service.changes`)."""
    open_rows = [c.as_dict() for c in open_changes(_sessions(db_url), release_id)]
    if open_rows:
        create_table_artifact(
            key=f"release-{release_id}-open-changes",
            table=open_rows,
            description=f"Changes listed by release {release_id} that no mapper has confirmed or rejected yet",
        )
    rows = new_changes(_sessions(db_url), release_id)
    if not rows:
        return ChangesReport(0, len(open_rows))
    folder = Path(preview_dir) if preview_dir else data_dir() / "previews"
    path, drawn = render_change_previews(make_engine(db_url), release_id, folder / f"release-{release_id}-changes.png")
    create_table_artifact(
        key=f"release-{release_id}-changes",
        table=rows,
        description=f"Changes of the world first listed by release {release_id}",
    )
    encoded = base64.b64encode(path.read_bytes()).decode()
    create_markdown_artifact(
        key=f"release-{release_id}-changes-picture",
        markdown=f"Before (parent release) | after (release {release_id}), {drawn} of {len(rows)} places;"
        f" the change in magenta.\n\n![changes](data:image/png;base64,{encoded})",
        description=f"Where the world changed, release {release_id}",
    )
    emit_event(
        MAP_CHANGED_EVENT,
        resource={"prefect.resource.id": f"gnmap.region.{region}", "prefect.resource.name": region},
        payload={"region": region, "release_id": release_id, "new_changes": dict(Counter(r["kind"] for r in rows))},
    )
    return ChangesReport(len(rows), len(open_rows), str(path))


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


def _fuse_and_publish(
    db_url: str | None,
    region: str,
    method: str,
    incremental: bool,
    runner: Any,
    runner_label: str,
    jobs: list[TileJob],
    changed: list[TileJob],
    release_id: int,
    t0: float,
) -> tuple[FusionStats, PublicationStats]:
    """Fuse the release's tiles on the runner, then publish it (by area, or incrementally)."""
    progress = StageProgress(f"release {release_id} ({region})", "tiles fused", len(jobs))
    fused = cached = 0
    worker_processes: set[str] = set()
    stages = StageTimes()
    batches = list(batched(jobs, TILE_BATCH))
    t_fuse = time.perf_counter()
    futures = [
        runner.submit(fuse_batch_task, {"db_url": db_url, "region": region, "jobs": b, "method_spec": method})
        for b in batches
    ]
    for future in as_completed(futures):
        batch: FusedBatch = future.result()
        fused += batch.fused
        cached += batch.cached
        worker_processes.add(batch.worker)
        stages.merge(batch.stages)
        progress.advance(fused + cached)
    progress.finish()
    totals = stages.as_dict()
    fusion = FusionStats(
        tiles_fused=fused,
        tiles_cached=cached,
        seconds_plan=round(t_fuse - t0, 3),
        seconds_fuse=round(time.perf_counter() - t_fuse, 3),
        tile_workers=runner_label,
        tile_worker_processes=tuple(sorted(worker_processes)),
        seconds_by_stage=dict(totals["seconds"]),
        counts={k: int(v) for k, v in totals["counts"].items()},
    )
    if incremental:
        return fusion, publish_task(db_url, region, release_id, jobs, changed, method, fusion)
    return fusion, _publish_by_area(db_url, region, release_id, jobs, method, runner, fusion)


@task(name="fail-release", retries=3, retry_delay_seconds=2, retry_condition_fn=_transient)
def fail_release_task(db_url: str | None, release_id: int, reason: str) -> None:
    fail_release(_sessions(db_url), release_id, reason)


def _build_release(
    db_url: str | None,
    region: str,
    method: str,
    incremental: bool,
    preview_dir: str | None,
    runner: Any,
    runner_label: str,
) -> ReleaseStats:
    t0 = time.perf_counter()
    kind = "incremental" if incremental else "full"
    jobs, changed = plan_task(db_url, region, incremental)
    if not changed:
        print(f"region {region}: nothing to do, no tiles with new observations")
        return ReleaseStats(region, kind, method_name(method))
    release_id = start_release_task(db_url, region, kind, method)
    try:
        fusion, published = _fuse_and_publish(
            db_url, region, method, incremental, runner, runner_label, jobs, changed, release_id, t0
        )
    except BaseException as exc:  # the release must not stay "building" until the next run
        fail_release_task(db_url, release_id, f"{type(exc).__name__}: {exc}")
        raise
    stats = ReleaseStats(
        region,
        kind,
        method_name(method),
        release_id,
        fusion,
        published,
        preview=preview_task(db_url, release_id, preview_dir),
        changes_report=changes_report_task(db_url, region, release_id, preview_dir),
        seconds_total=round(time.perf_counter() - t0, 3),
    )
    create_table_artifact(
        key=f"release-{release_id}-summary",
        table=[{"metric": k, "value": str(v)} for k, v in stats.record().items()],
        description=f"GNMap release {release_id} ({region}, {kind}, {method})",
    )
    per_category = ", ".join(f"{c} {n}" for c, n in sorted(published.features.items()))
    print(
        f"release {release_id} of region {region} published: {kind},"
        f" {published.n_features} features ({per_category}), {published.n_provisional} provisional;"
        f" {fusion.tiles_fused} tiles fused, {fusion.tiles_cached} cached, {stats.seconds_total} s"
    )
    create_markdown_artifact(
        key=f"release-{release_id}-features",
        markdown="| category | in the map | provisional |\n|---|---:|---:|\n"
        + "".join(
            f"| {c} | {published.features.get(c, 0)} | {published.provisional.get(c, 0)} |\n"
            for c in sorted({*published.features, *published.provisional})
        ),
        description="Features per category: in the map, and below the publish threshold (provisional layer)",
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
    warm_start: bool = True,
    region: str | None = None,
) -> dict[str, ReleaseStats]:
    """Nightly rebuild of ``region`` (default: every region, in turn): (re-)align every tour of
    the region against the others and store the pose corrections, then every observed tile -> a
    new full release of the region, published atomically. Returns the stats per region name.

    The alignment's preparation and block passes and the tile fusion run on the Dask scheduler
    at ``dask_address``, on ``workers`` local Dask worker processes, or (neither) in this
    process (:func:`flows.runners.cluster_task_runner`). ``warm_start`` starts the alignment
    from the stored corrections (fewer passes); tours are prepared once and reused."""

    def rebuild_one(name: str, runner: Any) -> ReleaseStats:
        aligned = _align(db_url, name, runner, warm_start) if align else None
        stats = _build_release(db_url, name, method, False, preview_dir, runner, _label(dask_address, workers))
        return dataclasses.replace(stats, alignment=aligned)

    with cluster_task_runner(dask_address, workers) as runner:
        return _each_region(regions_task(db_url, region), lambda name: rebuild_one(name, runner))


class RegionsFailedError(RuntimeError):
    """Some regions of a run failed; the others were published (``published``: their stats)."""

    def __init__(self, failed: dict[str, BaseException], published: dict[str, ReleaseStats]) -> None:
        self.failed, self.published = failed, published
        detail = "; ".join(f"{name}: {type(e).__name__}: {e}" for name, e in failed.items())
        super().__init__(f"{len(failed)} of {len(failed) + len(published)} regions failed ({detail})")


def _each_region(names: list[str], run_one: Any) -> dict[str, ReleaseStats]:
    """``run_one(name)`` for every region in turn; a region that fails does not stop the others
    (a bad city must not cost the other cities their night), and the run fails at the end,
    naming each failed region, so that the dashboard shows it."""
    out: dict[str, ReleaseStats] = {}
    failed: dict[str, BaseException] = {}
    for name in names:
        try:
            out[name] = run_one(name)
        except Exception as exc:  # reported per region below; the run fails at the end
            get_run_logger().exception("region %s failed; going on with the other regions", name)
            failed[name] = exc
    if failed:
        raise RegionsFailedError(failed, out)
    return out


def _label(dask_address: str | None, workers: int | None) -> str:
    return dask_address or (f"{workers} local Dask workers" if workers else "in process")


@flow(name="gnmap-refuse", log_prints=True)
def update_flow(
    db_url: str | None = None,
    method: str = "gnmap",
    preview_dir: str | None = None,
    dask_address: str | None = None,
    workers: int | None = None,
    align: bool = True,
    region: str | None = None,
) -> dict[str, ReleaseStats]:
    """Incremental re-fusion of the dirty tiles of ``region`` (default: every region, in turn)
    into a release derived from that region's previous one. Returns the stats per region name.

    With ``align``, the tours ingested since the last alignment are first aligned against the
    aligned ones (held fixed, so no published geometry elsewhere moves); stored corrections are
    applied to every tour. The next nightly rebuild re-aligns everything jointly."""

    def update_one(name: str, runner: Any) -> ReleaseStats:
        aligned = _align(db_url, name, runner, True, incremental=True) if align else None
        stats = _build_release(db_url, name, method, True, preview_dir, runner, _label(dask_address, workers))
        return dataclasses.replace(stats, alignment=aligned)

    with cluster_task_runner(dask_address, workers) as runner:
        return _each_region(regions_task(db_url, region), lambda name: update_one(name, runner))
