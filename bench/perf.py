"""``gnmap bench perf``: the service's performance on procedural cities of growing size.

Per city size (km^2) and database backend (SQLite, PostgreSQL), in a fresh process each (so its
peak RSS is the pipeline's own): the service's flows as ``gnmap`` runs them, with their tasks in
that process: ingest of ~5 tours per tile (tours/s, elements/s), the nightly rebuild (alignment,
fusion with the shipped model, stitching, publication by area) with the wall time per stage,
then one new tour of fixed length and the incremental re-fusion it triggers. Then the
rebuild's fusion on 1 vs 2 local Dask workers through Prefect (a real local server), and the model
stage against its FLOP floor (FLOPs of the tiles actually fused / this machine's matmul rate).

Tours are simulated beforehand in a separate process; their simulation is not measured.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import resource
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

#: Stages shown per rebuild (seconds summed over tile batches; ``database`` = reads + writes).
STAGES = ("alignment", "database", "rasterization", "model", "vectorization", "stitching")
PG_ADMIN_URL = os.environ.get("GNMAP_BENCH_PG_ADMIN_URL", "postgresql+psycopg2://postgres@127.0.0.1:5432/postgres")


@dataclass(frozen=True, slots=True)
class CityRun:
    """One measured (city size, backend) pair."""

    size_km2: float
    backend: str
    tours: int
    elements: int
    tiles: int
    ingest_s: float
    rebuild_s: float
    stages_s: dict[str, float]
    model_tiles: int
    model_tour_rasters: int
    incremental_s: float
    incremental_ingest_s: float
    incremental_tiles: int
    peak_rss_mb: float

    @property
    def tiles_per_s(self) -> float:
        return self.tiles / self.rebuild_s


# ---------------------------------------------------------------------------- child processes


def _simulate(size_km2: float, seed: int, out_dir: str) -> dict[str, Any]:
    from pipeline.ingest.gnmap_tour import write_tours_jsonl
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.procedural import CityConfig, generate_city
    from pipeline.sim.routes import routes_covering
    from pipeline.sim.simulate import simulate_tours

    edge_m = 1000.0 * math.sqrt(size_km2)
    city = generate_city(CityConfig(seed=seed, size_m=(edge_m, edge_m)))
    sim = SimulatorConfig()
    n = routes_covering(city, 5.0, sim)
    tours = simulate_tours(city, sim, n, seed=seed)
    extra = simulate_tours(city, replace(sim, route_length_m=(1000.0, 1000.0)), 1, seed, vehicle_prefix="extra")
    folder = Path(out_dir)
    write_tours_jsonl(tours, folder / "tours.jsonl")
    write_tours_jsonl(extra, folder / "extra.jsonl")
    n_elements = sum(len(f.elements) for t in tours for f in t.frames)
    return {"tours": len(tours), "elements": n_elements}


def _timed(fn: Any, *args: Any) -> tuple[Any, float]:
    """``fn(*args)`` and its wall time, seconds."""
    t0 = time.perf_counter()
    return fn(*args), time.perf_counter() - t0


def _measure(db_url: str, folder: str, prefect_home: str) -> dict[str, Any]:
    """Ingest, the nightly rebuild, one more tour and its refuse, through the service's own flows
    (``ingest_flow``, ``rebuild_flow``, ``update_flow``: a local Prefect server, tasks in this
    process), so what is timed is what ships. Stages come from the release's stats: the
    alignment, the fusion tasks' stages summed, publication (stitching and writes)."""
    from db.migrate import upgrade
    from db.session import make_engine
    from flows.service import ingest_flow, rebuild_flow, update_flow
    from runtime.prefect_server import local_prefect_server
    from service.regions import DEFAULT_REGION

    engine = make_engine(db_url)
    upgrade(engine)
    engine.dispose()
    previews = str(Path(folder) / "previews")
    with local_prefect_server(Path(prefect_home)):
        _, ingest_s = _timed(ingest_flow, [str(Path(folder) / "tours.jsonl")], db_url)
        full, rebuild_s = _timed(rebuild_flow, db_url, "gnmap", previews)
        _, inc_ingest_s = _timed(ingest_flow, [str(Path(folder) / "extra.jsonl")], db_url)
        inc, inc_s = _timed(update_flow, db_url, "gnmap", previews)
    full, inc = full[DEFAULT_REGION], inc[DEFAULT_REGION]
    assert full.fusion and full.publication and full.alignment and inc.fusion, "both runs published a release"
    seconds = dict(full.fusion.seconds_by_stage)
    seconds["alignment"] = full.alignment.seconds_align
    seconds["stitching"] = full.publication.seconds_stitch_publish
    known = sum(v for k, v in seconds.items() if k in STAGES)
    seconds["other"] = max(0.0, rebuild_s - known)
    counts = full.fusion.counts  # a counter no tile reached is absent
    return {
        "tiles": full.fusion.tiles_fused + full.fusion.tiles_cached,
        "ingest_s": ingest_s,
        "rebuild_s": rebuild_s,
        "stages_s": seconds,
        "model_tiles": counts.get("model.tiles", 0),
        "model_tour_rasters": counts.get("model.tour_rasters", 0),
        "incremental_ingest_s": inc_ingest_s,
        "incremental_s": inc_s,
        "incremental_tiles": inc.fusion.tiles_fused + inc.fusion.tiles_cached,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def _dask_compare(db_url: str, folder: str, prefect_home: str) -> dict[str, Any]:
    """Fusion wall time of one rebuild on 1 and on 2 local Dask workers (fusion cache cleared)."""
    from sqlalchemy import delete

    from db.migrate import upgrade
    from db.models import TileFusion
    from db.session import make_engine, session_factory
    from flows.service import rebuild_flow
    from runtime.prefect_server import local_prefect_server
    from service.ingest import ingest_file
    from service.regions import DEFAULT_REGION

    engine = make_engine(db_url)
    upgrade(engine)
    sessions = session_factory(engine)
    ingest_file(sessions, Path(folder) / "tours.jsonl")
    out: dict[str, Any] = {}
    with local_prefect_server(Path(prefect_home)):
        for workers in (1, 2):
            with sessions.begin() as session:
                session.execute(delete(TileFusion))
            stats = rebuild_flow(db_url, "gnmap", str(Path(folder) / "previews"), align=False, workers=workers)[
                DEFAULT_REGION
            ]
            assert stats.fusion is not None, "the rebuild published a release"
            out[str(workers)] = {"fuse_s": stats.fusion.seconds_fuse, "tiles": stats.fusion.tiles_fused}
    engine.dispose()
    return out


def _child_main(conn: Any, fn: Any, args: tuple[Any, ...]) -> None:
    try:
        conn.send(("ok", fn(*args)))
    except BaseException as exc:  # report, then fail the child
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        raise
    finally:
        conn.close()


def _in_child(fn: Any, *args: Any) -> Any:
    """Run ``fn(*args)`` in a fresh spawned (non-daemonic: it may start Dask workers) process."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(child, fn, args))
    proc.start()
    child.close()
    try:
        status, value = parent.recv()
    except EOFError as exc:
        raise RuntimeError(f"benchmark child {fn.__name__} died (exit code {proc.exitcode})") from exc
    finally:
        proc.join()
    if status != "ok":
        raise RuntimeError(f"benchmark child {fn.__name__} failed: {value}")
    return value


# ---------------------------------------------------------------------------- databases


def _fresh_pg_database() -> tuple[str, Any]:
    from db.session import create_scratch_database, drop_scratch_database

    url = create_scratch_database(PG_ADMIN_URL, "gnmap_bench")
    return url, lambda: drop_scratch_database(PG_ADMIN_URL, url)


# ---------------------------------------------------------------------------- the benchmark


def run_perf(
    sizes_km2: tuple[float, ...] = (1.0, 4.0, 16.0),
    backends: tuple[str, ...] = ("sqlite", "postgresql"),
    dask_size_km2: float | None = 1.0,
    seed: int = 21,
    log: Any = print,
) -> dict[str, Any]:
    """Measure everything (see module docstring); returns the JSON-able report."""
    from db.session import server_reachable
    from pipeline.core.environment import cpu_threads

    if "postgresql" in backends and not server_reachable(PG_ADMIN_URL):
        log(f"PostgreSQL not reachable at {PG_ADMIN_URL}: SQLite only")
        backends = tuple(b for b in backends if b != "postgresql")
    from bench.model_speed import model_flop_floor  # the FLOP count needs the training extra

    floor = model_flop_floor()
    runs: list[dict[str, Any]] = []
    dask: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="gnmap-perf-") as tmp:
        for size in sizes_km2:
            folder = Path(tmp) / f"city-{size:g}"
            folder.mkdir()
            t0 = time.perf_counter()
            sim = _in_child(_simulate, size, seed, str(folder))
            log(f"{size:g} km^2: {sim['tours']} tours simulated in {time.perf_counter() - t0:.0f} s")
            for backend in backends:
                if backend == "sqlite":
                    url, drop = f"sqlite:///{folder / 'gnmap.sqlite'}", (lambda: None)
                else:
                    url, drop = _fresh_pg_database()
                try:
                    m = _in_child(_measure, url, str(folder), str(Path(tmp) / f"prefect-{size:g}-{backend}"))
                finally:
                    drop()
                    if backend == "sqlite":
                        (folder / "gnmap.sqlite").unlink(missing_ok=True)
                run = CityRun(size, backend, sim["tours"], sim["elements"], **{
                    k: m[k] for k in (
                        "tiles", "ingest_s", "rebuild_s", "stages_s", "model_tiles", "model_tour_rasters",
                        "incremental_s", "incremental_ingest_s", "incremental_tiles", "peak_rss_mb",
                    )
                })  # fmt: skip
                runs.append(_run_dict(run, floor))
                log(
                    f"  {backend}: ingest {run.tours / run.ingest_s:.1f} tours/s, rebuild {run.tiles} tiles in"
                    f" {run.rebuild_s:.0f} s ({run.tiles_per_s:.1f} tiles/s), incremental {run.incremental_s:.1f} s,"
                    f" peak {run.peak_rss_mb:.0f} MB"
                )
            if dask_size_km2 is not None and math.isclose(size, dask_size_km2):
                if "postgresql" in backends:
                    url, drop = _fresh_pg_database()
                else:
                    url, drop = f"sqlite:///{folder / 'dask.sqlite'}", (lambda: None)
                try:
                    dask = _in_child(_dask_compare, url, str(folder), str(Path(tmp) / "prefect"))
                finally:
                    drop()
                dask["size_km2"] = size
                dask["backend"] = "postgresql" if "postgresql" in backends else "sqlite"
                log(f"  dask: 1 worker {dask['1']['fuse_s']:.1f} s, 2 workers {dask['2']['fuse_s']:.1f} s")
    return {"cpu_threads": cpu_threads(), "floor": floor, "runs": runs, "dask": dask}


def _run_dict(run: CityRun, floor: dict[str, float]) -> dict[str, Any]:
    flops = run.model_tiles * floor["flops_base"] + run.model_tour_rasters * floor["flops_per_tour"]
    floor_s = flops / (floor["matmul_gflops_per_s"] * 1e9)
    model_s = run.stages_s.get("model", 0.0)
    return {
        "size_km2": run.size_km2,
        "backend": run.backend,
        "tours": run.tours,
        "elements": run.elements,
        "tiles": run.tiles,
        "ingest_s": round(run.ingest_s, 2),
        "ingest_tours_per_s": round(run.tours / run.ingest_s, 2),
        "ingest_elements_per_s": round(run.elements / run.ingest_s, 1),
        "rebuild_s": round(run.rebuild_s, 2),
        "rebuild_tiles_per_s": round(run.tiles_per_s, 2),
        "release_tiles_per_s": round(run.tiles / max(1e-9, run.rebuild_s - run.stages_s.get("alignment", 0.0)), 2),
        "stages_s": {k: round(v, 2) for k, v in run.stages_s.items()},
        "model_share": round(model_s / run.rebuild_s, 3),
        "model_floor_s": round(floor_s, 2),
        "model_vs_floor": round(model_s / floor_s, 2) if floor_s > 0 else None,
        "mean_tours_per_fused_tile": round(run.model_tour_rasters / max(1, run.model_tiles), 2),
        "incremental_ingest_s": round(run.incremental_ingest_s, 2),
        "incremental_s": round(run.incremental_s, 2),
        "incremental_tiles": run.incremental_tiles,
        "peak_rss_mb": round(run.peak_rss_mb, 1),
    }


# ---------------------------------------------------------------------------- report


def markdown(report: dict[str, Any]) -> str:
    """The README tables."""
    f = report["floor"]
    lines = [
        f"Machine: {report['cpu_threads']} CPU threads; matmul {f['matmul_gflops_per_s']:.0f} GFLOP/s (float32);"
        f" model {f['flops_base'] / 1e9:.2f} + {f['flops_per_tour'] / 1e9:.2f} x tours GFLOP per tile.",
        "",
        "| km^2 | db | tours | tiles | ingest tours/s | ingest elements/s | rebuild s | tiles/s |"
        " tiles/s w/o alignment | model share | model / floor | incremental s (tiles) | peak RSS MB |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in report["runs"]:
        lines.append(
            f"| {r['size_km2']:g} | {r['backend']} | {r['tours']} | {r['tiles']} | {r['ingest_tours_per_s']:.1f} |"
            f" {r['ingest_elements_per_s']:.0f} | {r['rebuild_s']:.0f} | {r['rebuild_tiles_per_s']:.1f} |"
            f" {r['release_tiles_per_s']:.1f} |"
            f" {100 * r['model_share']:.0f} % | {r['model_vs_floor']:.1f}x |"
            f" {r['incremental_s']:.1f} ({r['incremental_tiles']}) | {r['peak_rss_mb']:.0f} |"
        )
    lines += ["", "Rebuild wall time per stage, seconds:", ""]
    lines.append("| km^2 | db | " + " | ".join(STAGES) + " | other |")
    lines.append("|---:|---|" + "---:|" * (len(STAGES) + 1))
    for r in report["runs"]:
        s = r["stages_s"]
        cells = " | ".join(f"{s.get(k, 0.0):.1f}" for k in (*STAGES, "other"))
        lines.append(f"| {r['size_km2']:g} | {r['backend']} | {cells} |")
    d = report.get("dask") or {}
    if d:
        one, two = d["1"]["fuse_s"], d["2"]["fuse_s"]
        lines += [
            "",
            f"Dask ({d['size_km2']:g} km^2, {d['backend']}, {d['1']['tiles']} tiles, fusion stage through Prefect):"
            f" 1 worker x {report['cpu_threads']} threads {one:.1f} s, 2 workers x 1 thread {two:.1f} s:"
            f" speed-up {one / two:.2f}x.",
        ]
    if report["runs"]:
        e = workers_estimate(report)
        need = (
            "cannot fit (the serial part alone exceeds 2 h)" if math.isinf(e["workers"]) else f"{e['workers']} workers"
        )
        lines += [
            "",
            f"1,000 km^2 nightly in 2 h, scaled from the {e['from_size_km2']:g} km^2 {e['backend']} run:"
            f" ~{e['tiles']:,.0f} tiles; tile-task stages {e['parallel_s'] / 3600:.1f} worker-hours (split over the"
            f" workers), once-per-rebuild stages {e['serial_s'] / 3600:.1f} h (of which alignment"
            f" {e['alignment_s'] / 3600:.1f} h): {need}; without the alignment stage"
            f" {e['workers_without_alignment']} workers.",
        ]
    return "\n".join(lines) + "\n"


#: Stages the tile tasks run (spread over Dask workers); the others run once, in the flow process.
PARALLEL_STAGES = ("database", "rasterization", "model", "vectorization")


def workers_estimate(report: dict[str, Any], area_km2: float = 1000.0, hours: float = 2.0) -> dict[str, float]:
    """Workers (each like this machine) for a nightly rebuild of ``area_km2`` in ``hours``.

    From the largest measured city (PostgreSQL if measured): tiles and tours per km^2; per-tile cost
    of the tile-task stages (split over N workers) and the cost of the stages that run once in
    the flow process (alignment, stitching, the rest), each scaled linearly with the area.
    """
    runs = report["runs"]
    pg = [r for r in runs if r["backend"] == "postgresql"] or runs
    r = max(pg, key=lambda r: r["size_km2"])
    scale = area_km2 / r["size_km2"]
    parallel_s = sum(r["stages_s"].get(k, 0.0) for k in PARALLEL_STAGES) * scale
    serial_s = (r["rebuild_s"] * scale) - parallel_s
    budget_s = hours * 3600.0
    workers = math.inf if serial_s >= budget_s else math.ceil(parallel_s / (budget_s - serial_s))
    return {
        "from_size_km2": r["size_km2"],
        "backend": r["backend"],
        "tiles": r["tiles"] * scale,
        "parallel_s": parallel_s,
        "serial_s": serial_s,
        "alignment_s": r["stages_s"].get("alignment", 0.0) * scale,
        "workers": workers,
        "workers_without_alignment": math.ceil(
            parallel_s / max(1.0, budget_s - (serial_s - r["stages_s"].get("alignment", 0.0) * scale))
        ),
    }


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for backend in sorted({r["backend"] for r in report["runs"]}):
        rs = [r for r in report["runs"] if r["backend"] == backend]
        x = [r["size_km2"] for r in rs]
        line = axes[0].plot(x, [r["rebuild_tiles_per_s"] for r in rs], "o-", label=f"{backend}, with alignment")
        axes[0].plot(
            x, [r["release_tiles_per_s"] for r in rs], "s--", color=line[0].get_color(), label=f"{backend}, w/o"
        )
        axes[1].plot(x, [r["incremental_s"] for r in rs], "o-", label=backend)
        axes[2].plot(x, [r["peak_rss_mb"] for r in rs], "o-", label=backend)
    for ax, title in zip(
        axes, ("rebuild throughput, tiles/s", "incremental re-fusion of one tour, s", "peak RSS, MB"), strict=True
    ):
        ax.set_xscale("log")
        ax.set_xlabel("city size, km^2")
        ax.set_title(title, fontsize=10)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].axhline(10.0, color="grey", ls=":", lw=1)
    axes[0].text(axes[0].get_xlim()[0], 10.1, " target 10 tiles/s", fontsize=7, color="grey", va="bottom")
    axes[0].set_ylim(0, max(11.0, axes[0].get_ylim()[1]))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_perf(report: dict[str, Any], out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "perf.json").write_text(json.dumps(report, indent=2) + "\n")
    (out_dir / "perf.md").write_text(markdown(report))
    plot(report, out_dir / "perf.png")
