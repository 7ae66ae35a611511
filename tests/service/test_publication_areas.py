"""A full release published area by area (service.releases.publish_area) against the same release
stitched in one piece (publish_features), from the same fusion cache.

On PostgreSQL the areas of a wave are published concurrently (service.releases.release_waves), and
an area whose rows a concurrent one rebuilt must notice it (AreaConflictError) instead of writing a
feature twice.

A 420 m procedural city (~9 x 9 tiles of 51.2 m) in areas of 4 x 4 tiles (12 areas: the tiles
do not start at a multiple of 4), so many features cross area borders and are rebuilt when the
next area is stitched. Tolerance: the same number of features per category, each within 5 cm
(Hausdorff) of a same-category feature of the other release, both ways, and at least 90 % of
them identical. Where a join competes across an area border, the greedy order can differ from
the one-piece stitch (measured: at most 2.4 cm with 4 x 4 tiles, 6 mm with the service's
16 x 16, one feature by 0.96 m with 2 x 2; in the waves' checkerboard order 9.2 cm with
4 x 4). New feature ids hash the geometry, so a feature that moved by a millimetre has another
id here; with a parent release, ids follow the parent's.
"""

from __future__ import annotations

import shutil
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import shapely
from sqlalchemy import update

from db import queries as q
from db.migrate import upgrade
from db.models import MapFeature, ReleaseKind, ReleaseStatus
from db.session import make_engine, session_factory
from pipeline.core.elements import Category, element_geometry
from pipeline.fusion.confidence import MIN_CONFIDENCE
from pipeline.fusion.vote import VoteFusion
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.release.diff import diff_releases
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from service.batching import batched
from service.fusion import TileJob, fuse_tile_batch, plan_tiles
from service.ingest import ingest_file
from service.regions import DEFAULT_REGION
from service.releases import (
    AreaConflictError,
    area_update,
    finish_full_release,
    publish_area,
    publish_features,
    release_areas,
    release_waves,
    start_release,
)
from service.stats import PublicationStats

CITY = generate_city(CityConfig(seed=17, size_m=(420.0, 420.0)))
REGION = DEFAULT_REGION


def _fused(url: str, tours: Path) -> list[TileJob]:
    engine = make_engine(url)
    upgrade(engine)
    sessions = session_factory(engine)
    ingest_file(sessions, tours)
    jobs, _ = plan_tiles(sessions, REGION, False)
    for batch in batched(jobs, 16):
        fuse_tile_batch(sessions, REGION, batch, VoteFusion(), "vote")
    engine.dispose()
    return jobs


def _by_area(url: str, jobs: list[TileJob], area_tiles: int) -> tuple[int, PublicationStats]:
    sessions = session_factory(make_engine(url))
    rid = start_release(sessions, REGION, ReleaseKind.FULL, "vote", None)
    areas = release_areas(jobs, area_tiles)
    for area in areas:
        publish_area(sessions, REGION, rid, area, "vote")
    with sessions() as s:
        assert q.get_release(s, rid).status is ReleaseStatus.BUILDING  # type: ignore[union-attr]
        latest = q.latest_published_release(s, q.get_region(s, REGION).id)  # type: ignore[union-attr]
        assert latest is None or latest.id != rid  # readers do not see it yet
    return rid, finish_full_release(sessions, REGION, rid, jobs, None, 0.0, len(areas))


def _nearest_m(a: list, b: list) -> np.ndarray:  # type: ignore[type-arg]
    """Per feature of ``a``: Hausdorff distance (m) to the nearest same-category feature of ``b``."""
    gb = [(e.category, element_geometry(e)) for _, e in b]
    return np.array(
        [min(shapely.hausdorff_distance(element_geometry(e), g) for c, g in gb if c is e.category) for _, e in a]
    )


def _elements(url: str, rid: int) -> list:  # type: ignore[type-arg]
    with session_factory(make_engine(url))() as s:
        return [(r.feature_id, r.element()) for r in q.features_of_release(s, rid)]


def _tours(folder: Path) -> Path:
    tours = folder / "tours.jsonl"
    write_tours_jsonl(simulate_tours(CITY, SimulatorConfig(route_length_m=(300.0, 600.0)), 14, seed=1), tours)
    return tours


def _assert_within(a: list, b: list, tolerance_m: float = 0.05, identical: float = 0.9) -> None:  # type: ignore[type-arg]
    ab, ba = _nearest_m(a, b), _nearest_m(b, a)
    assert ab.max() < tolerance_m and ba.max() < tolerance_m, (ab.max(), ba.max())
    assert (ab == 0.0).mean() >= identical


@pytest.fixture(scope="module")
def databases(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str, list[TileJob]]:
    folder = tmp_path_factory.mktemp("areas")
    jobs = _fused(f"sqlite:///{folder / 'whole.sqlite'}", _tours(folder))
    shutil.copy(folder / "whole.sqlite", folder / "areas.sqlite")
    return f"sqlite:///{folder / 'whole.sqlite'}", f"sqlite:///{folder / 'areas.sqlite'}", jobs


def test_release_by_area_equals_the_release_in_one_piece(databases: tuple[str, str, list[TileJob]]) -> None:
    whole_url, areas_url, jobs = databases
    sessions = session_factory(make_engine(whole_url))
    rid_whole = start_release(sessions, REGION, ReleaseKind.FULL, "vote", None)
    whole = publish_features(sessions, REGION, rid_whole, jobs, jobs, "vote")
    rid_areas, by_area = _by_area(areas_url, jobs, 4)
    assert by_area.publication_areas >= 9 and by_area.n_features == whole.n_features > 20
    assert by_area.features == whole.features
    _assert_within(_elements(whole_url, rid_whole), _elements(areas_url, rid_areas))


def test_a_rerun_area_is_rebuilt_not_doubled(databases: tuple[str, str, list[TileJob]], tmp_path: Path) -> None:
    """An area published twice (a task that Dask ran again) leaves the same release."""
    _, areas_url, jobs = databases
    shutil.copy(areas_url.removeprefix("sqlite:///"), tmp_path / "again.sqlite")
    url = f"sqlite:///{tmp_path / 'again.sqlite'}"
    sessions = session_factory(make_engine(url))
    rid = start_release(sessions, REGION, ReleaseKind.FULL, "vote", None)
    areas = release_areas(jobs, 4)
    for i, area in enumerate(areas):
        publish_area(sessions, REGION, rid, area, "vote")
        if i == 4:
            publish_area(sessions, REGION, rid, area, "vote")
    finish_full_release(sessions, REGION, rid, jobs, None, 0.0)
    reference, _ = _by_area(url, jobs, 4)
    d = diff_releases(_elements(url, reference), _elements(url, rid), tolerance_m=0.05)
    assert not d.added and not d.removed and not d.moved


def test_finishing_a_release_drops_the_features_below_the_confidence_floor(
    databases: tuple[str, str, list[TileJob]], tmp_path: Path
) -> None:
    """Only when every area is written (later areas stitch against the rows), and only under a
    publish rule: without one the scores are raw and every feature stays."""
    _, areas_url, jobs = databases
    counts = {}
    for rule in ({}, {Category.BOUNDARY: 0.5}):
        path = tmp_path / f"floor{len(rule)}.sqlite"
        shutil.copy(areas_url.removeprefix("sqlite:///"), path)
        sessions = session_factory(make_engine(f"sqlite:///{path}"))
        rid = start_release(sessions, REGION, ReleaseKind.FULL, "vote", None)
        for area in release_areas(jobs, 4):
            publish_area(sessions, REGION, rid, area, "vote", rule)
        with sessions.begin() as s:  # three weak features (vote scores are >= 0.5)
            weak = [r.feature_id for r in q.features_of_release(s, rid)][:3]
            s.execute(update(MapFeature).where(MapFeature.feature_id.in_(weak)).values(confidence=MIN_CONFIDENCE / 2))
        stats = finish_full_release(sessions, REGION, rid, jobs, None, 0.0, thresholds=rule)
        with sessions() as s:
            left = {r.feature_id for r in q.features_of_release(s, rid)}
        counts[len(rule)] = (stats.n_features + stats.n_provisional, len(left), bool(set(weak) & left))
    (n_raw, left_raw, weak_raw), (n_rule, left_rule, weak_rule) = counts[0], counts[1]
    assert n_raw == left_raw and weak_raw
    assert n_rule == left_rule == left_raw - 3 and not weak_rule


def _publish_retrying(sessions, rid: int, area: list[TileJob]) -> int:  # type: ignore[no-untyped-def]
    """publish_area as the flow's task runs it: again after an AreaConflictError. Returns the conflicts."""
    for attempt in range(4):
        try:
            publish_area(sessions, REGION, rid, area, "vote")
            return attempt
        except AreaConflictError:
            continue
    raise AssertionError("an area conflicted four times")


def test_concurrent_waves_on_postgresql_equal_the_release_in_one_piece(pg_url: str, tmp_path: Path) -> None:
    jobs = _fused(pg_url, _tours(tmp_path))
    sessions = session_factory(make_engine(pg_url))
    rid_whole = start_release(sessions, REGION, ReleaseKind.FULL, "vote", None)
    publish_features(sessions, REGION, rid_whole, jobs, jobs, "vote")

    waves = release_waves(sessions, jobs, 4)
    assert len(waves) == 4 and max(map(len, waves)) >= 2  # really concurrent
    rid = start_release(sessions, REGION, ReleaseKind.FULL, "vote", None)
    with ThreadPoolExecutor(2) as pool:
        for wave in waves:
            list(pool.map(lambda area: _publish_retrying(sessions, rid, area), wave))
    finish_full_release(sessions, REGION, rid, jobs, None, 0.0)
    # the checkerboard order joins an area to up to four stitched neighbours at once, another
    # greedy order than the sweep's: measured 9.2 cm on one feature and 89.3 % identical with
    # 4 x 4 tiles (the same with the waves run one by one), equal to the sweep with 8 x 8 and
    # 16 x 16 (2.4 cm, 6 mm); the paper's metric matches within 50 cm
    _assert_within(_elements(pg_url, rid_whole), _elements(pg_url, rid), tolerance_m=0.1, identical=0.85)
    with sessions() as s:
        ids = [r.feature_id for r in q.features_of_release(s, rid)]
    assert len(ids) == len(set(ids))


def test_an_area_whose_rows_a_concurrent_area_rebuilt_conflicts_and_retries(
    pg_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The same area published twice at once (a task Dask ran twice): the second transaction
    read the rows before the first one replaced them; it must roll back, not add its copies."""
    jobs = _fused(pg_url, _tours(tmp_path))
    sessions = session_factory(make_engine(pg_url))
    rid = start_release(sessions, REGION, ReleaseKind.FULL, "vote", None)
    areas = release_areas(jobs, 4)
    for area in areas[:4]:
        publish_area(sessions, REGION, rid, area, "vote")
    target = areas[4]
    plan = area_update
    interleaved = threading.Event()

    def plan_then_let_the_other_commit(*args, **kwargs):  # type: ignore[no-untyped-def]
        result = plan(*args, **kwargs)
        if not interleaved.is_set() and result.replaced:
            interleaved.set()  # the other copy of the task runs and commits in between
            with ThreadPoolExecutor(1) as other:
                other.submit(publish_area, sessions, REGION, rid, target, "vote").result()
        return result

    monkeypatch.setattr("service.releases.area_update", plan_then_let_the_other_commit)
    with pytest.raises(AreaConflictError):
        publish_area(sessions, REGION, rid, target, "vote")
    assert interleaved.is_set()
    assert _publish_retrying(sessions, rid, target) == 0  # the retry sees what the other wrote
    for area in areas[5:]:
        publish_area(sessions, REGION, rid, area, "vote")
    finish_full_release(sessions, REGION, rid, jobs, None, 0.0)
    reference, _ = _by_area(pg_url, jobs, 4)
    d = diff_releases(_elements(pg_url, reference), _elements(pg_url, rid), tolerance_m=0.05)
    assert not d.added and not d.removed and not d.moved
