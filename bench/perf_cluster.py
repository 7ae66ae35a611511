"""``gnmap bench perf --cluster``: the nightly rebuild as production runs it, on a real local Dask
cluster and a real Prefect server, per city size and number of workers.

Per city size (km^2): a procedural city with ~5 tours per tile (as :mod:`bench.perf`), ingested
into a fresh database; then, for each worker count, a rebuild of the same database (alignment
cold-started and fusion cache cleared, so each run does all the work) through
:func:`flows.service.rebuild_flow` on ``dask scheduler`` + N single-threaded ``dask worker``
processes (:class:`runtime.local_cluster.LocalDaskCluster`). Measured: wall time per stage, time
per tile, and the peak resident memory (VmHWM) of every process: the flow process (a fresh
child per run), the scheduler and each worker. Scale-out compares 1 x 1 thread with 2 x 1
thread (like with like). The Prefect server's own memory is not counted (it is shared by all
flows of a deployment).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.perf import PG_ADMIN_URL, _fresh_pg_database, _in_child, _simulate


def _ingest(db_url: str, folder: str) -> dict[str, Any]:
    from db.migrate import upgrade
    from db.session import make_engine, session_factory
    from service.ingest import ingest_file

    engine = make_engine(db_url)
    upgrade(engine)
    t0 = time.perf_counter()
    ingest_file(session_factory(engine), Path(folder) / "tours.jsonl")
    engine.dispose()
    return {"ingest_s": time.perf_counter() - t0}


def _reset(db_url: str) -> None:
    """Forget the previous run's results, so that each run does all the work: corrections,
    prepared alignment models and chunks (a nightly run reuses those of unchanged tours),
    fusion cache and releases."""
    from sqlalchemy import delete, update

    from db.models import AlignmentChunk, AlignmentTour, MapFeature, MapRelease, TileFusion, Tour
    from db.session import make_engine, session_factory

    engine = make_engine(db_url)
    with session_factory(engine).begin() as session:
        session.execute(delete(TileFusion))
        session.execute(delete(MapFeature))
        session.execute(update(MapRelease).values(parent_id=None))
        session.execute(delete(MapRelease))
        session.execute(update(Tour).values(pose_correction=None))
        session.execute(delete(AlignmentTour))
        session.execute(delete(AlignmentChunk))
    engine.dispose()


def _rebuild_on_cluster(db_url: str, folder: str, n_workers: int, api_url: str) -> dict[str, Any]:
    """One rebuild on a fresh cluster of ``n_workers``; runs in a fresh child process."""
    os.environ["PREFECT_API_URL"] = api_url
    from flows.service import rebuild_flow
    from runtime.local_cluster import LocalDaskCluster, vmhwm_mb

    cluster = LocalDaskCluster(Path(folder) / f"dask-{n_workers}", n_workers=n_workers)
    cluster.start()
    try:
        t0 = time.perf_counter()
        previews = str(Path(folder) / "previews")
        (stats,) = rebuild_flow(db_url, "gnmap", previews, dask_address=cluster.address, warm_start=False).values()
        wall_s = time.perf_counter() - t0
        memory = {
            "flow_mb": vmhwm_mb(),
            "scheduler_mb": vmhwm_mb(cluster.scheduler_pid),
            "workers_mb": [vmhwm_mb(pid) for pid in cluster.worker_pids],
        }
    finally:
        cluster.stop()
    a, fusion, published = stats.alignment, stats.fusion, stats.publication
    assert a is not None and fusion is not None and published is not None, "the rebuild aligned and published"
    return {
        "workers": n_workers,
        "wall_s": round(wall_s, 2),
        "tiles": fusion.tiles_fused + fusion.tiles_cached,
        "tours": a.run.tours,
        "blocks": a.run.blocks,
        "passes": a.run.passes,
        "stages_s": {
            "alignment": a.seconds_align,
            "alignment reduce (serial)": a.run.seconds_reduce,
            "fusion": fusion.seconds_fuse,
            "publication": published.seconds_stitch_publish,
            "publication finish (serial)": published.seconds_publish_finish,
            "plan (serial)": fusion.seconds_plan,
        },
        "memory": {k: (round(v, 1) if isinstance(v, float) else [round(x, 1) for x in v]) for k, v in memory.items()},
        "n_features": published.n_features,
        "publication_areas": published.publication_areas,
        "publication_waves": published.publication_waves,
        # the block passes' wall time against the time inside their tasks (all workers together)
        "alignment_passes_s": a.seconds_block_passes,
        "alignment_in_block_tasks_s": a.seconds_in_block_tasks,
        "alignment_cell_cache_mb": a.cell_cache_mb,
    }


def run_cluster_perf(
    sizes_km2: tuple[float, ...] = (1.0, 4.0),
    workers: tuple[int, ...] = (1, 2),
    seed: int = 21,
    log: Any = print,
    out_dir: Path | None = None,
    earlier_runs: tuple[dict[str, Any], ...] = (),
) -> dict[str, Any]:
    """Measure (module docstring); with ``out_dir``, the report is rewritten after every run, so
    an interrupted benchmark keeps what it measured. ``earlier_runs`` (``--merge``: those of the
    report in ``out_dir``) stay in the report unless this call measures the same size and
    worker count again."""
    from db.session import server_reachable
    from runtime.prefect_server import local_prefect_server

    backend = "postgresql" if server_reachable(PG_ADMIN_URL) else "sqlite"
    runs: list[dict[str, Any]] = []
    measured = {(float(z), int(n)) for z in sizes_km2 for n in workers}
    kept = [r for r in earlier_runs if (float(r["size_km2"]), int(r["workers"])) not in measured]

    def report() -> dict[str, Any]:
        both = sorted([*kept, *runs], key=lambda r: (r["size_km2"], r["workers"]))
        return {"backend": backend, "runs": both}

    with (
        tempfile.TemporaryDirectory(prefix="gnmap-perf-cluster-") as tmp,
        local_prefect_server(Path(tmp) / "prefect") as server,
    ):
        for size in sizes_km2:
            folder = Path(tmp) / f"city-{size:g}"
            folder.mkdir()
            sim = _in_child(_simulate, size, seed, str(folder))
            url, drop = (
                _fresh_pg_database() if backend == "postgresql" else (f"sqlite:///{folder / 'db.sqlite'}", lambda: None)
            )
            try:
                ingest = _in_child(_ingest, url, str(folder))
                for n in workers:
                    _in_child(_reset, url)
                    r = _in_child(_rebuild_on_cluster, url, str(folder), n, server.api_url)
                    r |= {"size_km2": size, "backend": backend, "ingest_s": round(ingest["ingest_s"], 1), **sim}
                    r["s_per_tile"] = round(r["wall_s"] / max(1, r["tiles"]), 3)
                    runs.append(r)
                    if out_dir is not None:
                        write_cluster_perf(report(), out_dir)
                    peak = max([r["memory"]["flow_mb"], *r["memory"]["workers_mb"]])
                    log(
                        f"{size:g} km^2, {n} worker(s): {r['wall_s']:.0f} s, {r['s_per_tile']:.2f} s/tile,"
                        f" peak {peak:.0f} MB"
                    )
            finally:
                drop()
    return report()


def markdown(report: dict[str, Any]) -> str:
    lines = [
        f"Nightly rebuild on a local Dask cluster ({report['backend']}; `gnmap bench perf --cluster`):",
        "",
        "| km^2 | tours | tiles | workers | rebuild s | s per tile | alignment s (passes) | fusion s |"
        " publication s (areas) | serial s (reduce, publication finish, plan) | VmHWM flow MB |"
        " VmHWM workers MB |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in report["runs"]:
        s = _stages(r)
        serial = s["alignment reduce (serial)"] + s["publication finish (serial)"] + s["plan (serial)"]
        areas = f" ({r['publication_areas']})" if "publication_areas" in r else ""
        lines.append(
            f"| {r['size_km2']:g} | {r['tours']} | {r['tiles']} | {r['workers']} | {r['wall_s']:.0f} |"
            f" {r['s_per_tile']:.2f} | {s['alignment']:.0f} ({r['passes']}) | {s['fusion']:.0f} |"
            f" {s['publication']:.0f}{areas} |"
            f" {serial:.0f} ({s['alignment reduce (serial)']:.0f}, {s['publication finish (serial)']:.0f},"
            f" {s['plan (serial)']:.0f}) | {r['memory']['flow_mb']:.0f} |"
            f" {', '.join(f'{m:.0f}' for m in r['memory']['workers_mb'])} |"
        )
    by = {(r["size_km2"], r["workers"]): r for r in report["runs"]}
    for size in sorted({r["size_km2"] for r in report["runs"]}):
        one, two = by.get((size, 1)), by.get((size, 2))
        if one and two:
            lines.append(f"\n{size:g} km^2: 2 x 1 thread vs 1 x 1 thread: {one['wall_s'] / two['wall_s']:.2f}x.")
    e = workers_estimate(report)
    if e:
        need = (
            "cannot fit: the serial part alone exceeds 2 h" if math.isinf(e["workers"]) else f"{e['workers']} workers"
        )
        lines.append(
            f"\n1,000 km^2 nightly in 2 h, scaled from the {e['from_size_km2']:g} km^2 run on one worker: task work"
            f" {e['parallel_s'] / 3600:.0f} worker-hours (alignment blocks and preparation, fusion, publication"
            f" areas), serial {e['serial_s'] / 3600:.1f} h (alignment reduce {e['reduce_s'] / 3600:.1f} h,"
            f" publication finish and planning): {need}."
        )
    return "\n".join(lines) + "\n"


def workers_estimate(report: dict[str, Any], area_km2: float = 1000.0, hours: float = 2.0) -> dict[str, Any]:
    """Workers (single-threaded, like these) for a nightly rebuild of ``area_km2`` in ``hours``,
    from the largest city measured on one worker, every stage scaled linearly with the area.

    Task work (alignment minus its reduce, fusion, the publication areas) divides over the
    workers; the alignment reduce, the publication's finishing transaction and planning run once,
    in sequence. (The four waves of areas and the passes are barriers; with thousands of tasks
    per wave at that size, their tails are ignored.)"""
    ones = [r for r in report["runs"] if r["workers"] == 1]
    if not ones:
        return {}
    r = max(ones, key=lambda r: r["size_km2"])
    s = _stages(r)
    scale = area_km2 / r["size_km2"]
    parallel_s = (s["alignment"] - s["alignment reduce (serial)"] + s["fusion"] + s["publication"]) * scale - s[
        "publication finish (serial)"
    ] * scale
    reduce_s = s["alignment reduce (serial)"] * scale
    serial_s = reduce_s + (s["publication finish (serial)"] + s["plan (serial)"]) * scale
    budget_s = hours * 3600.0
    workers = math.inf if serial_s >= budget_s else math.ceil(parallel_s / (budget_s - serial_s))
    return {
        "from_size_km2": r["size_km2"],
        "parallel_s": parallel_s,
        "serial_s": serial_s,
        "reduce_s": reduce_s,
        "workers": workers,
    }


def _stages(run: dict[str, Any]) -> dict[str, float]:
    """A run's stage seconds; reports from before the publication areas ran in waves (one area
    after another) count their publication as serial."""
    s = dict(run["stages_s"])
    if "stitch + publish (serial)" in s:
        s["publication"] = s["publication finish (serial)"] = s.pop("stitch + publish (serial)")
    return s


def write_cluster_perf(report: dict[str, Any], out_dir: Path) -> None:
    """perf_cluster.json and perf_cluster.md in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "perf_cluster.json").write_text(json.dumps(report, indent=2) + "\n")
    (out_dir / "perf_cluster.md").write_text(markdown(report))
