"""Kill `gnmap rebuild` mid-way (a real SIGKILL): the published release is untouched, and the rerun
resumes from the tile-fusion cache and yields the same features as an uninterrupted run; killed
at a random moment of an aligned rebuild, the rerun publishes the uninterrupted run's map."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from sqlalchemy import func, select

from db import queries as q
from db.migrate import upgrade
from db.models import AlignmentRun, ReleaseKind, TileFusion
from db.session import make_engine, session_factory
from pipeline.fusion.gmm import GMMFusion
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from service.batching import batched
from service.fusion import fuse_tile_batch, plan_tiles
from service.ingest import ingest_file
from service.regions import DEFAULT_REGION
from service.releases import publish_features, start_release
from tests.conftest import REPO_ROOT

CITY = generate_city(CityConfig(seed=21, size_m=(260.0, 260.0)))


def _rebuild_in_process(url: str) -> int:
    sessions = session_factory(make_engine(url))
    jobs, changed = plan_tiles(sessions, DEFAULT_REGION, False)
    rid = start_release(sessions, DEFAULT_REGION, ReleaseKind.FULL, "gmm", None)
    for batch in batched(jobs, 16):
        fuse_tile_batch(sessions, DEFAULT_REGION, batch, GMMFusion(), "gmm")
    publish_features(sessions, DEFAULT_REGION, rid, jobs, changed, "gmm")
    return rid


def _features(url: str, release_id: int) -> set[tuple[str, bytes]]:
    with session_factory(make_engine(url))() as s:
        return {(f.feature_id, f.geometry_wkb) for f in q.features_of_release(s, release_id)}


def test_killed_rebuild_leaves_the_published_release_and_resumes(tmp_path: Path) -> None:
    db_file = tmp_path / "gnmap.sqlite"
    url = f"sqlite:///{db_file}"
    engine = make_engine(url)
    upgrade(engine)
    sessions = session_factory(engine)
    sim = SimulatorConfig(route_length_m=(300.0, 600.0))
    tours = simulate_tours(CITY, sim, 8, seed=3)
    write_tours_jsonl(tours[:3], tmp_path / "night1.jsonl")
    write_tours_jsonl(tours[3:], tmp_path / "night2.jsonl")
    ingest_file(sessions, tmp_path / "night1.jsonl")
    first = _rebuild_in_process(url)
    published_before = _features(url, first)
    ingest_file(sessions, tmp_path / "night2.jsonl")
    with sessions() as s:
        n_tiles = len(q.tiles_with_observations(s, q.get_region(s, DEFAULT_REGION).id))  # type: ignore[union-attr]
        cached_before = s.scalar(select(func.count()).select_from(TileFusion))
    with sqlite3.connect(db_file) as src, sqlite3.connect(tmp_path / "reference.sqlite") as dst:
        src.backup(dst)  # a consistent copy (WAL included) for the uninterrupted run

    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "rebuild", "--method", "gmm", "--no-align", "--db", url],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            with sessions() as s:
                done = (s.scalar(select(func.count()).select_from(TileFusion)) or 0) - (cached_before or 0)
            if done >= 16:  # at least one batch fused and committed, more to go
                break
            assert proc.poll() is None, "the rebuild finished before it could be killed"
            time.sleep(0.2)
        else:
            raise AssertionError("the rebuild made no progress within 300 s")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert done < n_tiles, "killed too late to be mid-way"
    with sessions() as s:
        latest = q.latest_published_release(s)
        assert latest is not None and latest.id == first
    assert _features(url, first) == published_before

    resumed = _rebuild_in_process(url)
    with sessions() as s:
        assert q.latest_published_release(s).id == resumed  # type: ignore[union-attr]
        statuses = [r.status.value for r in q.list_releases(s)]
    assert statuses.count("failed") == 1  # the killed run's release
    reference = _rebuild_in_process(f"sqlite:///{tmp_path / 'reference.sqlite'}")
    assert _features(url, resumed) == _features(f"sqlite:///{tmp_path / 'reference.sqlite'}", reference)


def _cli_rebuild(url: str, data_dir: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "GNMAP_DATA_DIR": str(data_dir)}  # previews there
    return subprocess.Popen(
        [sys.executable, "-m", "cli", "rebuild", "--method", "gmm", "--db", url],  # aligned, as every night
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _work_started(url: str, proc: subprocess.Popen[bytes]) -> float:
    """When the rebuild's flow began its work (its alignment run appeared), by the monotonic clock."""
    sessions = session_factory(make_engine(url))
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        with sessions() as s:
            if s.scalar(select(func.count()).select_from(AlignmentRun)):
                return time.monotonic()
        assert proc.poll() is None, "the rebuild ended before it began"
        time.sleep(0.05)
    raise AssertionError("the rebuild did not start within 300 s")


def _latest_map(url: str) -> set[tuple[str, bytes]]:
    with session_factory(make_engine(url))() as s:
        latest = q.latest_published_release(s)
        assert latest is not None
        return _features(url, latest.id)


def test_a_rebuild_killed_at_a_random_point_and_run_again_publishes_the_uninterrupted_map(tmp_path: Path) -> None:
    """Issue 28, item 15: the nightly rebuild killed at a seeded random moment of its run (during
    the alignment, the fusion or the publication, whichever that is on this machine) and run
    again publishes exactly what a run that was never killed publishes (ids and geometry)."""
    import random

    db_file = tmp_path / "gnmap.sqlite"
    url = f"sqlite:///{db_file}"
    upgrade(make_engine(url))
    sessions = session_factory(make_engine(url))
    write_tours_jsonl(
        simulate_tours(CITY, SimulatorConfig(route_length_m=(300.0, 600.0)), 6, seed=4), tmp_path / "t.jsonl"
    )
    ingest_file(sessions, tmp_path / "t.jsonl")
    for name in ("reference.sqlite", "killed.sqlite"):
        with sqlite3.connect(db_file) as src, sqlite3.connect(tmp_path / name) as dst:
            src.backup(dst)
    reference_url = f"sqlite:///{tmp_path / 'reference.sqlite'}"
    reference = _cli_rebuild(reference_url, tmp_path)
    started = _work_started(reference_url, reference)  # the command's own start-up is not the run
    assert reference.wait() == 0
    run_s = time.monotonic() - started
    killed_url = f"sqlite:///{tmp_path / 'killed.sqlite'}"
    at_s = random.Random("kill-point").uniform(0.1, 0.9) * run_s
    proc = _cli_rebuild(killed_url, tmp_path)
    time.sleep(max(0.0, at_s - (time.monotonic() - _work_started(killed_url, proc))))
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert _cli_rebuild(killed_url, tmp_path).wait() == 0
    assert _latest_map(killed_url) == _latest_map(reference_url), f"killed after {at_s:.1f} of {run_s:.1f} s"
