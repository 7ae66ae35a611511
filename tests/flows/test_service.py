"""How the flows split the alignment's block passes into tasks."""

from __future__ import annotations

from flows.runners import pinned_to_worker, worker_addresses
from flows.service import BLOCK_BATCH, MIN_BLOCK_TASKS, _block_parts


def test_block_parts_are_balanced_and_keep_every_block_once() -> None:
    for n in (0, 1, 3, 4, 5, 25, 64, 65, 300):
        keys = [(i % 7, i // 7) for i in range(n)]
        parts = _block_parts(keys)
        assert [k for p in parts for k in p] == keys
        sizes = [len(p) for p in parts]
        assert all(sizes) and (not sizes or max(sizes) - min(sizes) <= 1)
        assert not sizes or max(sizes) <= BLOCK_BATCH
        assert len(parts) == min(n, max(MIN_BLOCK_TASKS, -(-n // BLOCK_BATCH)))
    assert [len(p) for p in _block_parts([(i, 0) for i in range(25)])] == [7, 6, 6, 6]


def test_pinning_does_nothing_in_process() -> None:
    from prefect.task_runners import ThreadPoolTaskRunner

    assert worker_addresses(ThreadPoolTaskRunner(max_workers=1)) == []
    with pinned_to_worker([], 3):
        pass


def test_pinning_prefers_one_worker_and_lets_others_take_over() -> None:
    import dask

    with pinned_to_worker(["tcp://a:1", "tcp://b:2"], 3):
        assert dask.get_annotations() == {"workers": ["tcp://b:2"], "allow_other_workers": True}
    assert "workers" not in dask.get_annotations()


def test_a_failing_region_does_not_stop_the_others_and_fails_the_run(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import pytest

    from db import queries as q
    from db.migrate import upgrade
    from db.session import make_engine, session_factory
    from flows import service
    from pipeline.ingest.gnmap_tour import write_tours_jsonl
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.procedural import CityConfig, generate_city
    from pipeline.sim.simulate import simulate_tours
    from service.ingest import ingest_file
    from service.regions import DEFAULT_REGION, region_names

    url = f"sqlite:///{tmp_path / 'two.sqlite'}"
    engine = make_engine(url)
    upgrade(engine)
    sessions = session_factory(engine)
    sim = SimulatorConfig(route_length_m=(150.0, 300.0))
    for i, lonlat in enumerate(((8.40, 49.01), (13.40, 52.52))):  # UTM zones 32 and 33: two regions
        city = generate_city(CityConfig(seed=11 + i, size_m=(160.0, 160.0), origin_lonlat_deg=lonlat))
        write_tours_jsonl(simulate_tours(city, sim, 3, seed=i, vehicle_prefix=f"c{i}"), tmp_path / f"c{i}.jsonl")
        ingest_file(sessions, tmp_path / f"c{i}.jsonl")
    assert region_names(sessions) == [DEFAULT_REGION, "utm33n"]

    fuse = service.fuse_tile_batch

    def broken_default(sessions, region, *args):  # type: ignore[no-untyped-def]
        if region == DEFAULT_REGION:  # after its release started: the fusion fails
            raise RuntimeError("disk on fire")
        return fuse(sessions, region, *args)

    monkeypatch.setattr(service, "fuse_tile_batch", broken_default)
    with pytest.raises(
        service.RegionsFailedError, match=r"1 of 2 regions failed \(default: RuntimeError: disk on fire"
    ):
        service.rebuild_flow(url, "vote", str(tmp_path / "previews"), align=False)
    with sessions() as s:  # the region after the failed one was still rebuilt and published
        assert q.latest_published_release(s, q.get_region(s, "utm33n").id) is not None  # type: ignore[union-attr]
        assert q.latest_published_release(s, q.get_region(s, DEFAULT_REGION).id) is None  # type: ignore[union-attr]
        # the failed region's release is marked failed on the way out, not left "building" (#28 item 11)
        (failed,) = q.list_releases(s, q.get_region(s, DEFAULT_REGION).id)  # type: ignore[union-attr]
        assert failed.status.value == "failed" and "disk on fire" in failed.stats["error"]
    engine.dispose()
