"""Is one method's F1 really higher than another's? A paired block bootstrap over tiles.

Two maps scored by :func:`pipeline.eval.evaluate.evaluate_maps` on the same scenario are paired tile by
tile (``gnmap bench quality`` scores every method on one common tile list). Neighbouring tiles
share elements and tours, so they are not independent draws: the tiles are grouped into square
blocks of ``block_tiles`` x ``block_tiles`` tiles (2 x 2 = about 100 m by default), and each
resample draws blocks with replacement, the same draw for both maps. The pixel metric's F1 is
recomputed per resample exactly as :class:`pipeline.eval.metric.PixelMetric` does (per category the
mean of the defined per-tile P and R, then the mean over defined categories, then the harmonic
mean), with each tile weighted by how often its block was drawn. The percentiles of
``F1(a) - F1(b)`` give the interval.

A tile only one of the two results contains counts as empty (no predictions, no ground truth) for
the other; pass both results the same ``tiles`` to avoid that case.

This measures how much a verdict depends on *which streets* the scenario happened to contain. It
does not measure training noise (another seed); that needs another training run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pipeline.core.elements import CATEGORIES, Category
from pipeline.core.tiles import TileKey
from pipeline.eval.evaluate import EvaluationResult
from pipeline.eval.metric import TileScore, nan_to_none

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class F1Difference:
    """``F1(a) - F1(b)`` on the same tiles, with a percentile block-bootstrap interval (fractions).

    ``low``/``high`` are ``NaN`` when no resample had a defined F1 for both maps.
    """

    diff: float
    low: float
    high: float
    confidence: float
    n_tiles: int
    n_blocks: int
    n_resamples: int  #: resamples with a defined difference (of those drawn)

    @property
    def excludes_zero(self) -> bool:
        """The interval lies entirely above or below 0 (``False`` for an undefined interval)."""
        return self.low > 0.0 or self.high < 0.0

    def within(self, margin: float) -> bool:
        """The whole interval lies within ``[-margin, +margin]`` (``False`` when undefined)."""
        return -margin <= self.low and self.high <= margin

    def as_dict(self) -> dict[str, float | int | None]:
        """JSON-ready (``NaN`` as ``None``), fractions rounded to 1e-5."""
        return {
            "F1_diff": nan_to_none(round(self.diff, 5)),
            "low": nan_to_none(round(self.low, 5)),
            "high": nan_to_none(round(self.high, 5)),
            "confidence": self.confidence,
            "n_tiles": self.n_tiles,
            "n_blocks": self.n_blocks,
            "n_resamples": self.n_resamples,
        }


def score_matrices(
    keys: Sequence[TileKey], scores_by_tile: Mapping[TileKey, Mapping[Category, TileScore]]
) -> tuple[FloatArray, FloatArray]:
    """Per-tile precision and recall, (n_tiles, 3) each, ``NaN`` where undefined (or not evaluated)."""
    precision = np.full((len(keys), len(CATEGORIES)), np.nan)
    recall = np.full((len(keys), len(CATEGORIES)), np.nan)
    for i, key in enumerate(keys):
        for j, cat in enumerate(CATEGORIES):
            score = scores_by_tile.get(key, {}).get(cat)
            if score is not None:
                precision[i, j], recall[i, j] = score.precision, score.recall
    return precision, recall


def _weighted_mean_defined(values: FloatArray, weights: FloatArray) -> FloatArray:
    """values (n, 3) with NaN = undefined, weights (R, n) -> (R, 3) weighted means of the defined
    entries; NaN where no drawn tile defines the category."""
    defined = ~np.isnan(values)
    total = weights @ np.where(defined, values, 0.0)  # (R, 3)
    count = weights @ defined.astype(np.float64)
    return np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)


def _mean_over_categories(values: FloatArray) -> FloatArray:
    """(R, 3) -> (R,) mean of the defined (non-NaN) categories, NaN when none is."""
    defined = ~np.isnan(values)
    count = defined.sum(axis=1)
    total = np.where(defined, values, 0.0).sum(axis=1)
    return np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)


def f1_of_samples(precision: FloatArray, recall: FloatArray, weights: FloatArray) -> FloatArray:
    """F1 per resample: per-tile P and R (n_tiles, 3), tile weights (R, n_tiles) -> (R,).

    Weight 1 on every tile gives :meth:`PixelMetric.report`'s F1; 0 when mAP or mAR is 0, NaN
    when one is undefined and the other positive (as :func:`pipeline.eval.metric.f1_score`).
    """
    m_ap = _mean_over_categories(_weighted_mean_defined(precision, weights))  # (R,)
    m_ar = _mean_over_categories(_weighted_mean_defined(recall, weights))
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = 2.0 * m_ap * m_ar / (m_ap + m_ar)
    return np.where((m_ap == 0.0) | (m_ar == 0.0), 0.0, f1)


def tile_blocks(keys: Sequence[TileKey], block_tiles: int) -> npt.NDArray[np.intp]:
    """Block index (0..n_blocks-1) of each tile: square groups of ``block_tiles`` tiles per edge."""
    if block_tiles < 1:
        raise ValueError("block_tiles must be >= 1")
    cells = [(k.ix // block_tiles, k.iy // block_tiles) for k in keys]
    _, index = np.unique(np.array(cells, dtype=np.int64).reshape(-1, 2), axis=0, return_inverse=True)
    return index.reshape(-1).astype(np.intp)


def paired_f1_difference(
    a: EvaluationResult,
    b: EvaluationResult,
    n_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    block_tiles: int = 2,
) -> F1Difference:
    """Paired percentile block bootstrap of ``F1(a) - F1(b)`` over the union of both tile sets.

    Both results must come from :func:`pipeline.eval.evaluate.evaluate_maps` (one score per tile).
    """
    for result in (a, b):
        if len(result.tile_scores) != len(result.tiles):
            raise ValueError("paired bootstrap needs per-tile scores of evaluate_maps (one per tile)")
    if not 0.0 < confidence < 1.0 or n_resamples < 1:
        raise ValueError("confidence must be in (0, 1) and n_resamples >= 1")
    keys = sorted(set(a.tiles) | set(b.tiles))
    pa, ra = score_matrices(keys, dict(zip(a.tiles, a.tile_scores, strict=True)))
    pb, rb = score_matrices(keys, dict(zip(b.tiles, b.tile_scores, strict=True)))
    ones = np.ones((1, len(keys)))
    full = float((f1_of_samples(pa, ra, ones) - f1_of_samples(pb, rb, ones))[0])
    if not keys:
        return F1Difference(full, math.nan, math.nan, confidence, 0, 0, 0)
    block = tile_blocks(keys, block_tiles)
    n_blocks = int(block.max()) + 1
    draws = np.random.default_rng(seed).integers(0, n_blocks, size=(n_resamples, n_blocks))  # (R, n_blocks)
    counts = np.zeros((n_resamples, n_blocks))
    np.add.at(counts, (np.arange(n_resamples)[:, None], draws), 1.0)
    weights = counts[:, block]  # (R, n_tiles): how often each tile's block was drawn
    diffs = f1_of_samples(pa, ra, weights) - f1_of_samples(pb, rb, weights)
    diffs = diffs[~np.isnan(diffs)]
    if diffs.size == 0:
        return F1Difference(full, math.nan, math.nan, confidence, len(keys), n_blocks, 0)
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(diffs, [tail, 100.0 - tail])
    return F1Difference(full, float(low), float(high), confidence, len(keys), n_blocks, int(diffs.size))
