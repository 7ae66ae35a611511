"""Decoded sample chunks of one alignment run, kept by a worker process between passes.

A run's chunks do not change once its tours are prepared, but every pass reads them again:
at 1 km^2 the reads and the decoding were half of a block task (a one-off cProfile of four
passes: 6.6 s of queries and 2.8 s of decoding in 19.6 s), and on a small cluster the
database server competes with the workers for the same cores. The flow gives a block task to
the same worker each pass (:func:`flows.runners.pinned_to_worker`), so a worker sees the
same cells again.

The cache admits cells until it is full and then admits none: the passes scan the blocks in
the same order, and an LRU cache smaller than that scan would evict every cell just before it
is needed again (a hit rate of 0); this way the first ``max_bytes`` of a worker's cells hit.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
from collections.abc import Sequence

from pipeline.align.blocks import SampleChunk

#: (tour index in the run, chunk) of one cell: what :func:`pipeline.align.blocks.assemble_block` takes.
CellChunks = list[tuple[int, SampleChunk]]

#: Default budget per process: a worker's share of a 4 km^2 city on 2 workers (~250 MB of
#: decoded chunks, 1 km^2 holds ~100 MB), well inside the 2 GB a worker may use.
DEFAULT_MAX_BYTES = 384 * 2**20

_FIELDS = ("index", "xy", "tangent", "pivot", "category", "score", "knot", "frac", "is_query")


def chunk_nbytes(chunk: SampleChunk) -> int:
    return sum(getattr(chunk, f).nbytes for f in _FIELDS)


class CellCache:
    """Cells of one run (``run_key``: any hashable, e.g. database and run id); a new run empties it."""

    def __init__(self, max_bytes: int) -> None:
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = max_bytes
        self.nbytes = 0
        self.hits = self.misses = 0
        self._run: object = None
        self._cells: dict[tuple[int, int], CellChunks] = {}

    def for_run(self, run_key: object) -> CellCache:
        """This cache, emptied first if it held another run's cells."""
        if run_key != self._run:
            self.clear()
            self._run = run_key
        return self

    def clear(self) -> None:
        """Forget every cell and hand the freed memory back to the operating system.

        Chunks are many small arrays from the C heap, which ``free`` keeps mapped: without the
        trim, the next stage's peak (the fusion's) would sit on top of the cache's high-water
        mark instead of reusing it."""
        held = self.nbytes
        self._cells.clear()
        self.nbytes = 0
        self._run = None
        if held:
            gc.collect()
            _malloc_trim()

    def get(self, cell: tuple[int, int]) -> CellChunks | None:
        found = self._cells.get(cell)
        if found is None:
            self.misses += 1
        else:
            self.hits += 1
        return found

    def put(self, cell: tuple[int, int], chunks: Sequence[tuple[int, SampleChunk]]) -> bool:
        """Keep ``cell`` if there is room; returns whether it was kept."""
        if cell in self._cells:
            return True
        size = sum(chunk_nbytes(c) for _, c in chunks) + 64  # an empty cell costs its entry
        if self.nbytes + size > self.max_bytes:
            return False
        self._cells[cell] = list(chunks)
        self.nbytes += size
        return True

    def __len__(self) -> int:
        return len(self._cells)


def _malloc_trim() -> None:
    """glibc's ``malloc_trim(0)``: return free heap pages to the OS (a no-op elsewhere)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        trim = getattr(libc, "malloc_trim", None)
    except OSError:
        return
    if trim is not None:
        trim(0)
