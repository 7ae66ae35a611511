"""The per-process cache of decoded alignment chunks: one run at a time, bounded, admits until full."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.align.blocks import SampleChunk
from pipeline.align.cell_cache import CellCache, chunk_nbytes


def _chunk(n: int) -> SampleChunk:
    f, i = np.zeros(n), np.zeros(n, dtype=np.int64)
    xy = np.zeros((n, 2))
    return SampleChunk((0, 0), i, xy, xy, xy, i, f, i, f, np.zeros(n, dtype=bool))


def test_a_new_run_empties_the_cache() -> None:
    cache = CellCache(10**6)
    cells = cache.for_run(("db", 1))
    assert cells.get((0, 0)) is None and cells.misses == 1
    assert cells.put((0, 0), [(3, _chunk(10))]) and len(cells.get((0, 0)) or []) == 1
    assert cache.for_run(("db", 1)).get((0, 0)) is not None  # the same run: kept
    assert cache.for_run(("db", 2)).get((0, 0)) is None and cache.nbytes == 0  # another run: gone
    assert cache.put((5, 5), []) and cache.get((5, 5)) == []  # an empty cell is cached as empty


def test_a_full_cache_admits_no_more_cells_and_keeps_the_first() -> None:
    size = chunk_nbytes(_chunk(100)) + 64
    cache = CellCache(2 * size).for_run("run")
    assert cache.put((0, 0), [(0, _chunk(100))]) and cache.put((0, 1), [(0, _chunk(100))])
    assert not cache.put((0, 2), [(0, _chunk(100))])  # no eviction: a scan in the same order hits
    assert cache.get((0, 0)) is not None and cache.get((0, 2)) is None
    assert cache.nbytes == 2 * size <= cache.max_bytes
    assert len(CellCache(0).for_run("r")) == 0 and not CellCache(0).put((0, 0), [])
    with pytest.raises(ValueError, match="max_bytes"):
        CellCache(-1)


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/statm"), reason="Linux /proc")
def test_clearing_hands_the_memory_back() -> None:
    """~65 MB of small chunks (like a worker's cells): after clear() the process's resident
    memory drops by most of it (tolerance: at least 60 % returned; without the trim, a plain
    free returns almost nothing of such small arrays), so the next stage does not peak on top of
    it."""
    cache = CellCache(10**9).for_run("run")
    before = _rss_mb()
    for i in range(4000):
        cache.put((i, 0), [(0, _chunk(500))])  # small arrays, as decoded chunks are
    held = _rss_mb() - before
    assert held > 50
    cache.clear()
    assert _rss_mb() - before < 0.4 * held
