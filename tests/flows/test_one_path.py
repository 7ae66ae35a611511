"""One path from tours to a release: the in-memory release builder that the benchmarks run
(:func:`pipeline.release.builder.build_full_release`) and the service (``ingest`` -> ``rebuild``)
publish the same features, with the same ids, and list the same changes of the world, on both
backends. Two nights: the first release, then one with a removed crossing and a parent."""

from __future__ import annotations

from pathlib import Path

import pytest

from cli import main
from db import queries as q
from db.session import make_engine, session_factory
from pipeline.change.config import FreshnessConfig
from pipeline.core.projection import Projector, project_to_world
from pipeline.core.tiles import TileGrid
from pipeline.fusion.registry import classic_method
from pipeline.ingest.gnmap_tour import parse_tour, tour_to_json, write_tours_jsonl
from pipeline.release.builder import Release, build_full_release, tile_inputs
from tests.conftest import RemovedCrossing

pytestmark = pytest.mark.usefixtures("prefect_api")


def _service_release(url: str) -> Release:
    with session_factory(make_engine(url))() as s:
        (region,) = q.list_regions(s)
        latest = q.latest_published_release(s, region.id)
        assert latest is not None
        return Release(latest.id, region.crs, q.features_of_release(s, latest.id), q.changes_of_release(s, latest.id))


def test_the_service_publishes_what_the_release_builder_builds(
    db_url: str, tmp_path: Path, removed_crossing: RemovedCrossing, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("GNMAP_DATA_DIR", str(tmp_path))
    n = removed_crossing.n_before
    nights = [removed_crossing.tours[:n], removed_crossing.tours[n:]]
    method = classic_method("vote")
    served: list[Release] = []
    for i, tours in enumerate(nights):
        write_tours_jsonl(tours, tmp_path / f"night{i}.jsonl")
        assert main(["ingest", str(tmp_path / f"night{i}.jsonl"), "--db", db_url]) == 0
        assert main(["rebuild", "--method", "vote", "--no-align", "--db", db_url]) == 0
        served.append(_service_release(db_url))

    grid = TileGrid(served[0].crs)  # the region ingest created: its CRS, the default grid
    projector = Projector(grid.crs)
    world = [project_to_world(parse_tour(tour_to_json(t), file="<test>"), projector) for t in removed_crossing.tours]
    built: list[Release] = []
    for end in (n, len(world)):
        parent = built[-1] if built else None
        built.append(
            build_full_release(tile_inputs(world[:end], grid), grid, method, parent=parent, freshness=FreshnessConfig())
        )

    for ours, theirs in zip(built, served, strict=True):
        assert ours.release_id == theirs.release_id
        assert len(ours.features) > 50
        assert ours.features == theirs.features  # ids, geometry (WKB), counts, confidence, layer
        assert ours.changes == theirs.changes
    assert any(c.kind == "removed" and c.category == "ped_crossing" for c in built[1].new_changes())
    # ids follow the parent (how many survive the night is the freshness issue's measure)
    assert {r.feature_id for r in built[0].features} & {r.feature_id for r in built[1].features}


def test_a_nightly_rebuild_of_the_same_data_publishes_the_same_map(
    db_url: str, tmp_path: Path, removed_crossing: RemovedCrossing, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No new tour since the last night: the alignment keeps its corrections, every tile's
    fusion is cached, and the release is its parent's features with their ids, bit for bit."""
    monkeypatch.setenv("GNMAP_DATA_DIR", str(tmp_path))
    write_tours_jsonl(removed_crossing.tours[: removed_crossing.n_before], tmp_path / "tours.jsonl")
    assert main(["ingest", str(tmp_path / "tours.jsonl"), "--db", db_url]) == 0
    releases = []
    for _ in range(2):
        assert main(["rebuild", "--method", "vote", "--db", db_url]) == 0  # aligned, as every night
        releases.append(_service_release(db_url))
    first, second = releases
    assert second.release_id == first.release_id + 1 and len(first.features) > 50
    assert second.features == first.features
