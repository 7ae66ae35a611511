"""Quality by coverage: the pixel metric per class on the tiles that 1, 2, 3, 4 and 5+ tours cover.

Where few tours cover a tile, a lone tour's ghost is drawn as a line; this table shows where
precision is lost (issue 14, "precision where coverage is thin"). A tile's coverage is the number
of tours that touch it (:func:`pipeline.raster.observations.tours_by_tile`). For ``single`` (each
tour's own map on the area it sensed), every (tour, tile) pair counts in the bucket of its tile.
AP and AR are means over the bucket's tiles, as in the quality table.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from pipeline.core.elements import CATEGORIES, Category
from pipeline.core.tiles import TileKey
from pipeline.eval.evaluate import EvaluationResult
from pipeline.eval.metric import PixelMetric

#: Coverage buckets: tiles with exactly 1, 2, 3, 4 tours, and the last one "5 or more".
COVERAGE_BUCKETS: tuple[int, ...] = (1, 2, 3, 4, 5)


@dataclass(frozen=True, slots=True)
class CoverageRow:
    """One method on one coverage bucket (fractions; ``NaN`` where undefined)."""

    method: str
    bucket: int
    n_tiles: int
    AP: dict[Category, float]
    AR: dict[Category, float]

    @property
    def label(self) -> str:
        return f"{self.bucket}+" if self.bucket == COVERAGE_BUCKETS[-1] else str(self.bucket)


def bucket_of(n_tours: int, buckets: Sequence[int] = COVERAGE_BUCKETS) -> int:
    """The bucket of a tile covered by ``n_tours`` (>= 1) tours."""
    return min(max(n_tours, buckets[0]), buckets[-1])


def by_coverage(
    method: str,
    result: EvaluationResult,
    coverage: Mapping[TileKey, int],
    buckets: Sequence[int] = COVERAGE_BUCKETS,
) -> list[CoverageRow]:
    """The method's per-class AP and AR on each bucket's tiles (tiles no tour covers are left out:
    their ground truth is not in any tour's scope)."""
    metrics = {b: PixelMetric() for b in buckets}  # the quality table's own tile means, per bucket
    for key, scores in zip(result.score_tiles, result.tile_scores, strict=True):
        n = coverage.get(key, 0)
        if n >= 1:
            metrics[bucket_of(n, buckets)].add(scores)
    reports = {b: m.report() for b, m in metrics.items()}
    return [CoverageRow(method, b, metrics[b].n_tiles, dict(reports[b].AP), dict(reports[b].AR)) for b in buckets]


def coverage_markdown(rows: Sequence[CoverageRow]) -> str:
    """A table: method, coverage, tiles, AP and AR per class (%)."""
    cats = [c.value for c in CATEGORIES]
    head = "| Method | tours/tile | tiles | " + " | ".join(f"AP {c}" for c in cats) + " | "
    head += " | ".join(f"AR {c}" for c in cats) + " |\n"
    head += "|---|---:|---:|" + "---:|" * (2 * len(cats)) + "\n"
    lines = []
    for r in rows:
        cells = [percent(r.AP[c]) for c in CATEGORIES] + [percent(r.AR[c]) for c in CATEGORIES]
        lines.append(f"| {r.method} | {r.label} | {r.n_tiles} | " + " | ".join(cells) + " |")
    return head + "\n".join(lines) + "\n"


def percent(value: float) -> str:
    """A share as a table cell: 0.123 -> '12.3', NaN -> '-'."""
    return "-" if math.isnan(value) else f"{100 * value:.1f}"
