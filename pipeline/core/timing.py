"""Wall time per pipeline stage, collected only when someone asks (benchmarks, release stats).

Stages: ``parse``, ``projection``, ``tiling`` (ingest); ``database`` (reads and writes);
``rasterization``, ``model``, ``vectorization`` (fusion); ``stitching`` (publication). Code marks
a stage with ``with timed("model"):``; outside :func:`collect_stage_times` that costs one context
variable lookup. Counters (``count``) record work done, e.g. tiles and tour rasters through the
model, for the FLOP floor.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field


@dataclass(slots=True)
class StageTimes:
    """Accumulated seconds and counters per stage name."""

    seconds: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def add(self, stage: str, seconds: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + seconds

    def count(self, name: str, n: int) -> None:
        self.counts[name] = self.counts.get(name, 0) + n

    def merge(self, other: StageTimes | dict[str, dict[str, float]]) -> None:
        data = other.as_dict() if isinstance(other, StageTimes) else other
        for k, v in data.get("seconds", {}).items():
            self.add(k, float(v))
        for k, v in data.get("counts", {}).items():
            self.count(k, int(v))

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {"seconds": {k: round(v, 4) for k, v in self.seconds.items()}, "counts": dict(self.counts)}


_current: ContextVar[StageTimes | None] = ContextVar("gnmap_stage_times", default=None)


@contextmanager
def collect_stage_times() -> Iterator[StageTimes]:
    """Collect the stages timed inside the ``with`` block (this thread / context only)."""
    times = StageTimes()
    token = _current.set(times)
    try:
        yield times
    finally:
        _current.reset(token)


@contextmanager
def timed(stage: str) -> Iterator[None]:
    """Add the block's wall time to ``stage`` if stage times are being collected."""
    times = _current.get()
    if times is None:
        yield
        return
    t0 = time.perf_counter()
    try:
        yield
    finally:
        times.add(stage, time.perf_counter() - t0)


def count(name: str, n: int) -> None:
    """Add ``n`` to counter ``name`` if stage times are being collected."""
    times = _current.get()
    if times is not None:
        times.count(name, n)
