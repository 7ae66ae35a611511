"""Is one method's F1 really higher than another's? A paired bootstrap over tiles.

Two maps evaluated by :func:`pipeline.evaluate.evaluate_maps` on the same scenario share their
tiles (every tile with ground truth, plus the tiles either map put something on). Resampling the
tiles with replacement, the same draw for both maps, and recomputing the pixel metric's F1
exactly as :class:`pipeline.metric.PixelMetric` does (per category the mean of the defined
per-tile P and R, then the mean over defined categories, then the harmonic mean) gives the
sampling distribution of ``F1(a) - F1(b)``. A tile one map was not evaluated on counts as empty
for it (no predictions there, and the ground truth is the same for both, so it had none).

This measures how much the verdict depends on *which tiles* the scenario happened to contain. It
does not measure training noise (another seed); that needs another training run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pipeline.elements import CATEGORIES, Category
from pipeline.evaluate import EvaluationResult
from pipeline.metric import TileScore
from pipeline.tiles import TileKey

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class F1Difference:
    """``F1(a) - F1(b)`` on the same tiles, with a percentile bootstrap interval (fractions)."""

    diff: float
    low: float
    high: float
    confidence: float
    n_tiles: int
    n_resamples: int

    @property
    def excludes_zero(self) -> bool:
        """The interval lies entirely above or below 0: the difference is not tile-sampling noise."""
        return self.low > 0.0 or self.high < 0.0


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


def _mean_defined(values: FloatArray, axis: int) -> FloatArray:
    """Mean over ``axis`` of the non-NaN entries; NaN where there are none (no warnings)."""
    defined = ~np.isnan(values)
    count = defined.sum(axis=axis)
    total = np.where(defined, values, 0.0).sum(axis=axis)
    return np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)


def f1_of_samples(precision: FloatArray, recall: FloatArray) -> FloatArray:
    """F1 of each resample: inputs (R, n_tiles, 3) per-tile P and R -> (R,) F1 (NaN if undefined)."""
    m_ap = _mean_defined(_mean_defined(precision, axis=1), axis=1)  # (R,)
    m_ar = _mean_defined(_mean_defined(recall, axis=1), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = 2.0 * m_ap * m_ar / (m_ap + m_ar)
    return np.where((m_ap == 0.0) | (m_ar == 0.0), 0.0, f1)


def paired_f1_difference(
    a: EvaluationResult,
    b: EvaluationResult,
    n_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> F1Difference:
    """Paired percentile bootstrap of ``F1(a) - F1(b)`` over the union of both results' tiles.

    Both results must come from :func:`pipeline.evaluate.evaluate_maps` (one score per tile).
    """
    for result in (a, b):
        if len(result.tile_scores) != len(result.tiles):
            raise ValueError("paired bootstrap needs per-tile scores of evaluate_maps (one per tile)")
    if not 0.0 < confidence < 1.0 or n_resamples < 1:
        raise ValueError("confidence must be in (0, 1) and n_resamples >= 1")
    keys = sorted(set(a.tiles) | set(b.tiles))
    pa, ra = score_matrices(keys, dict(zip(a.tiles, a.tile_scores, strict=True)))
    pb, rb = score_matrices(keys, dict(zip(b.tiles, b.tile_scores, strict=True)))
    full = f1_of_samples(pa[None], ra[None]) - f1_of_samples(pb[None], rb[None])
    if not keys:
        return F1Difference(float(full[0]), float("nan"), float("nan"), confidence, 0, n_resamples)
    idx = np.random.default_rng(seed).integers(0, len(keys), size=(n_resamples, len(keys)))  # (R, n)
    diffs = f1_of_samples(pa[idx], ra[idx]) - f1_of_samples(pb[idx], rb[idx])  # (R,)
    diffs = diffs[~np.isnan(diffs)]
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(diffs, [tail, 100.0 - tail]) if diffs.size else (np.nan, np.nan)
    return F1Difference(float(full[0]), float(low), float(high), confidence, len(keys), n_resamples)
