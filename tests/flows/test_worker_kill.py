"""A real ``kill -9`` of one ``dask worker`` process while it runs one of the rebuild's alignment
block tasks: the rebuild completes on the other worker (Dask reschedules the lost task, which
rewrites its rows) and publishes the same release, with the same corrections, as an
uninterrupted run."""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select

from db.migrate import upgrade
from db.models import AlignmentRun, MapFeature, Tour
from db.session import make_engine, session_factory
from flows.service import rebuild_flow
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from runtime.local_cluster import LocalDaskCluster
from service.ingest import ingest_file
from service.regions import DEFAULT_REGION

CITY = generate_city(CityConfig(seed=8, size_m=(600.0, 600.0)))


def _release(url: str, release_id: int) -> tuple[set[tuple[str, str, bytes]], list[tuple[str, object]]]:
    engine = make_engine(url)
    with session_factory(engine)() as s:
        features = {
            (f.feature_id, f.category, f.geometry_wkb)
            for f in s.scalars(select(MapFeature).where(MapFeature.release_id == release_id))
        }
        corrections = [(t.tour_id, t.pose_correction) for t in s.scalars(select(Tour).order_by(Tour.tour_id))]
    engine.dispose()
    return features, corrections


@pytest.mark.slow
def test_a_worker_killed_mid_alignment_leaves_the_rebuild_complete_and_equal(tmp_path: Path, prefect_api) -> None:  # type: ignore[no-untyped-def]
    tours = tmp_path / "tours.jsonl"
    # 600 m: ~9 blocks of 256 m, two block tasks per pass
    write_tours_jsonl(simulate_tours(CITY, SimulatorConfig(route_length_m=(600.0, 1200.0)), 14, seed=6), tours)
    url = f"sqlite:///{tmp_path / 'killed.sqlite'}"
    engine = make_engine(url)
    upgrade(engine)
    ingest_file(session_factory(engine), tours)
    engine.dispose()
    shutil.copy(tmp_path / "killed.sqlite", tmp_path / "reference.sqlite")
    reference_url = f"sqlite:///{tmp_path / 'reference.sqlite'}"
    reference = rebuild_flow(reference_url, "vote", str(tmp_path / "previews-reference"))[DEFAULT_REGION]

    # scheduler + two single-threaded workers without nannies: a killed worker stays dead
    cluster = LocalDaskCluster(tmp_path / "dask", n_workers=2, env={"PREFECT_HOME": str(tmp_path / "worker-home")})
    address = cluster.start().address
    procs = cluster.processes
    killed: dict[str, object] = {}

    def kill_a_worker_running_a_block_task() -> None:
        """Once the block passes run, kill -9 the worker process that holds a task right now."""
        from distributed import Client

        watch = make_engine(url)
        with Client(address, timeout=30) as client:
            pids = client.run(os.getpid)  # worker address -> process id
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline and "pid" not in killed:
                with session_factory(watch)() as s:
                    running = s.scalar(select(func.count()).where(AlignmentRun.status == "running")) or 0
                busy = {w: list(tasks) for w, tasks in client.processing().items() if tasks} if running else {}
                if busy:
                    # read the victim's tasks before the kill: once it is dead the scheduler drops it
                    worker, tasks = next(iter(busy.items()))
                    os.kill(pids[worker], signal.SIGKILL)
                    killed.update(pid=pids[worker], tasks=tasks)
                time.sleep(0.02)
        watch.dispose()

    try:
        killer = threading.Thread(target=kill_a_worker_running_a_block_task, daemon=True)
        killer.start()
        stats = rebuild_flow(url, "vote", str(tmp_path / "previews"), dask_address=address)[DEFAULT_REGION]
        killer.join(timeout=5)
        dead = [p for p in procs[1:] if p.poll() is not None]
        assert [p.pid for p in dead] == [killed["pid"]] and dead[0].returncode == -signal.SIGKILL
    finally:
        cluster.stop()
    assert any("align_blocks" in str(t) or "align-blocks" in str(t) for t in killed["tasks"]), killed
    assert stats.alignment and reference.alignment and stats.publication and reference.publication
    assert stats.alignment.run.converged is not None  # the run finished
    assert stats.alignment.run.passes == reference.alignment.run.passes
    assert stats.publication.n_features == reference.publication.n_features > 0
    assert _release(url, stats.release_id) == _release(reference_url, reference.release_id)
