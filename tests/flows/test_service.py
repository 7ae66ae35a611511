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
