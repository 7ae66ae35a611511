"""Calibration of element scores: do elements published at score p turn out real in a fraction p?

An element is *real* when the Chamfer AP matches it to a ground truth of its category within a
threshold (:meth:`pipeline.eval.chamfer.ChamferAP.matches`, MapTR's rule). The reliability
diagram bins the elements by score; the expected calibration error (ECE) is the count-weighted
mean, over the bins, of ``|fraction real - mean score|`` (Guo et al. 2017, equal-width bins).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pipeline.core.elements import FloatArray

#: Equal-width score bins of the reliability diagram.
N_BINS = 10


@dataclass(frozen=True, slots=True)
class ReliabilityBin:
    """Elements with a score in ``[lo, hi)`` (the last bin includes 1.0)."""

    lo: float
    hi: float
    n: int
    mean_score: float
    fraction_real: float


def _bin_index(scores: FloatArray, n_bins: int) -> npt.NDArray[np.intp]:
    """The equal-width bin of each score in [0, 1] (the last bin includes 1.0)."""
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    return np.clip(np.searchsorted(edges, scores, side="right") - 1, 0, n_bins - 1)


def reliability_bins(scores: FloatArray, real: npt.NDArray[np.bool_], n_bins: int = N_BINS) -> list[ReliabilityBin]:
    """The reliability diagram of (N,) scores in [0, 1] and their (N,) real flags."""
    scores = np.asarray(scores, dtype=np.float64)
    real = np.asarray(real, dtype=bool)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    index = _bin_index(scores, n_bins)
    out = []
    for b in range(n_bins):
        in_bin = index == b
        n = int(in_bin.sum())
        out.append(
            ReliabilityBin(
                float(edges[b]),
                float(edges[b + 1]),
                n,
                float(scores[in_bin].mean()) if n else math.nan,
                float(real[in_bin].mean()) if n else math.nan,
            )
        )
    return out


def expected_calibration_error(scores: FloatArray, real: npt.NDArray[np.bool_], n_bins: int = N_BINS) -> float:
    """ECE of the scores (``NaN`` without elements). The count-weighted mean of ``|fraction real
    - mean score|`` over the bins is ``sum |real in bin - score sum in bin| / N``: two bin sums."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.size == 0:
        return math.nan
    return float(_bin_gaps(scores, np.asarray(real, dtype=np.float64)[None], n_bins)[0])


def ece_noise_floor(scores: FloatArray, n_bins: int = N_BINS, n_draws: int = 200, seed: int = 0) -> float:
    """The median ECE of a *perfectly calibrated* predictor with these scores: labels drawn as
    Bernoulli(score), ``n_draws`` times (seeded). With a few hundred elements, bins hold a few
    dozen each and their fraction real scatters by several points even when every score is
    right, so an ECE is only evidence of miscalibration well above this floor (``NaN`` without
    elements). Every evaluation reports it, so all draws are binned at once."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.size == 0:
        return math.nan
    labels = np.random.default_rng(seed).random((n_draws, scores.size)) < scores
    return float(np.median(_bin_gaps(scores, labels.astype(np.float64), n_bins)))


def _bin_gaps(scores: FloatArray, real: FloatArray, n_bins: int) -> FloatArray:
    """(D,) ECE of the (N,) scores against each of the (D, N) label rows."""
    onehot = np.zeros((scores.size, n_bins))
    onehot[np.arange(scores.size), _bin_index(scores, n_bins)] = 1.0
    return np.abs(real @ onehot - scores @ onehot).sum(axis=1) / scores.size
