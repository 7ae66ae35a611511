"""Tile work on a real Dask cluster (scheduler + two worker processes on loopback) through
prefect-dask: the release equals the single-process one, feature for feature."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from sqlalchemy import select

from db.migrate import upgrade
from db.models import MapFeature, Tour
from db.session import make_engine, session_factory
from flows.runners import cluster_task_runner
from flows.service import rebuild_flow
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from service.ingest import ingest_file
from service.regions import DEFAULT_REGION

CITY = generate_city(CityConfig(seed=5, size_m=(260.0, 260.0)))


def _database(tmp_path: Path, name: str, tours: Path) -> str:
    url = f"sqlite:///{tmp_path / name}"
    engine = make_engine(url)
    upgrade(engine)
    ingest_file(session_factory(engine), tours)
    engine.dispose()
    return url


def _features(url: str, release_id: int) -> set[tuple[str, str, bytes]]:
    engine = make_engine(url)
    with session_factory(engine)() as session:
        rows = session.scalars(select(MapFeature).where(MapFeature.release_id == release_id)).all()
        out = {(f.feature_id, f.category, f.geometry_wkb) for f in rows}
    engine.dispose()
    return out


def _corrections(url: str) -> list[tuple[str, object]]:
    engine = make_engine(url)
    with session_factory(engine)() as session:
        out = [(t.tour_id, t.pose_correction) for t in session.scalars(select(Tour).order_by(Tour.tour_id))]
    engine.dispose()
    return out


@pytest.mark.slow
def test_rebuild_on_two_dask_workers_equals_the_single_process_run(tmp_path: Path, prefect_api, dask_cluster) -> None:  # type: ignore[no-untyped-def]
    tours = tmp_path / "tours.jsonl"
    write_tours_jsonl(simulate_tours(CITY, SimulatorConfig(route_length_m=(200.0, 400.0)), 10, seed=2), tours)
    local_url = _database(tmp_path, "local.sqlite", tours)
    dask_url = _database(tmp_path, "dask.sqlite", tours)

    local = rebuild_flow(local_url, "gnmap", str(tmp_path / "previews"))[DEFAULT_REGION]
    dist = rebuild_flow(dask_url, "gnmap", str(tmp_path / "previews-dask"), dask_address=dask_cluster.address)[
        DEFAULT_REGION
    ]

    assert local.fusion and dist.fusion and local.alignment and dist.alignment
    assert local.fusion.tile_workers == "in process"
    assert local.fusion.tile_worker_processes == (f"{os.uname().nodename}:{os.getpid()}",)
    assert dist.fusion.tile_workers == dask_cluster.address
    assert len(dist.fusion.tile_worker_processes) == 2, "both Dask workers got tile batches"
    assert f"{os.uname().nodename}:{os.getpid()}" not in dist.fusion.tile_worker_processes
    assert dist.fusion.tiles_fused == local.fusion.tiles_fused > 2 * 16  # more batches than workers
    assert _features(dask_url, dist.release_id) == _features(local_url, local.release_id)
    # the alignment's preparation and block passes ran on the workers too, with the same result
    assert len(dist.alignment.worker_processes) == 2
    assert dist.alignment.run.passes == local.alignment.run.passes > 1
    assert _corrections(dask_url) == _corrections(local_url)
    # each worker kept its cells between passes (a cache pickled with the task would stay empty)
    assert dist.alignment.cell_cache_mb > 0 and local.alignment.cell_cache_mb > 0


def test_the_tile_runner_needs_a_real_prefect_server_for_dask(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with pytest.raises(ValueError, match="PREFECT_API_URL"):
        cluster_task_runner(dask_address="tcp://127.0.0.1:1")
    with pytest.raises(ValueError, match="either"):
        cluster_task_runner(dask_address="tcp://127.0.0.1:1", workers=2)
    assert type(cluster_task_runner()).__name__ == "ThreadPoolTaskRunner"


@pytest.mark.slow
def test_rebuild_cli_on_a_local_dask_cluster(tmp_path: Path, prefect_api, capsys: pytest.CaptureFixture[str]) -> None:  # type: ignore[no-untyped-def]
    import json

    from cli import main

    tours = tmp_path / "tours.jsonl"
    write_tours_jsonl(simulate_tours(CITY, SimulatorConfig(route_length_m=(200.0, 400.0)), 6, seed=3), tours)
    url = _database(tmp_path, "cli.sqlite", tours)
    assert main(["rebuild", "--workers", "2", "--method", "vote", "--no-align", "--json", "--db", url]) == 0
    out = capsys.readouterr().out
    stats = json.loads(out[("\n" + out).rindex("\n{") :])[DEFAULT_REGION]  # per region: the one region
    assert stats["tile_workers"] == "2 local Dask workers"
    assert stats["n_features"] > 0 and len(stats["tile_worker_processes"]) >= 1
