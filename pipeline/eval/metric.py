"""The GNMap pixel metric (Fan et al., arXiv 2409.03445, Sec. IV-A and Fig. 5).

Per tile and category, prediction and ground truth are rasterised as 1-pixel-wide lines on the
tile's raster *without* halo (crossings by their outline only, see
:func:`pipeline.raster.draw.rasterize_tile` with ``line_width_px=1, filled_crossings=False``). A
predicted pixel is a true positive when it lies within ``tolerance_m`` (0.5 m) of a ground-truth
pixel of the same category, one-to-one: every ground-truth pixel accepts at most one predicted
pixel and every predicted pixel is accepted at most once; TP is the size of a *maximum* such
matching. It is computed in two steps: vectorised proposal rounds (every unmatched ground-truth
pixel proposes to its nearest free predicted pixel within the tolerance, each predicted pixel
accepts its closest proposer), then augmenting paths from the few ground-truth pixels left
unmatched while a predicted pixel is in reach. The same TP gives both
``P = TP / predicted pixels`` and ``R = TP / ground-truth pixels``.

Why not the single-shot "each ground-truth pixel takes its nearest predicted pixel": a diagonal
line predicted 0.2 m (one pixel) off then scores P = R = 0.59, because neighbouring ground-truth
pixels pick the same nearest predicted pixel of the shifted staircase, while the matching scores it
1.0, as the 0.5 m tolerance intends; both agree whenever the single shot has no collisions (the
paper's Fig. 5 case). (scipy's ``maximum_bipartite_matching`` was tried first: it stalls for
minutes on a pair of crossing 3-pixel lines.)

Aggregation (:class:`PixelMetric`):
    * ``AP[c]`` is the mean of the per-tile P over the tiles that have predicted pixels of ``c``;
      ``AR[c]`` the mean of the per-tile R over the tiles that have ground-truth pixels of ``c``.
    * A category with no such tile has an *undefined* AP (or AR): it is reported as ``NaN``
      (``null`` in JSON) and left out of ``mAP`` (``mAR``), which average the categories that
      are defined; ``mAP``/``mAR`` are ``NaN`` when no category is.
    * ``F1 = 2 mAP mAR / (mAP + mAR)``; it is 0 when either mean is 0 (the harmonic mean's limit,
      whatever the other is) and ``NaN`` when one is ``NaN`` and the other positive.

Frames: masks and rasters are in the tile pixel frame of :mod:`pipeline.core.tiles` (row, col);
distances are converted from metres with the raster's ``resolution_m`` (metres per pixel).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from pipeline.core.elements import CATEGORIES, Category

#: Matching tolerance of the paper, metres.
DEFAULT_TOLERANCE_M = 0.5
#: Relative slack that makes the tolerance inclusive (``cKDTree``'s upper bound is strict).
_INCLUSIVE = 1.0 + 1e-9

BoolArray = npt.NDArray[np.bool_]


class TileScore(NamedTuple):
    """Pixel counts of one category on one tile."""

    tp: int
    n_pred: int
    n_gt: int

    @property
    def precision(self) -> float:
        """TP / predicted pixels; ``NaN`` without predictions."""
        return self.tp / self.n_pred if self.n_pred else math.nan

    @property
    def recall(self) -> float:
        """TP / ground-truth pixels; ``NaN`` without ground truth."""
        return self.tp / self.n_gt if self.n_gt else math.nan


def match_pixels(pred_mask: npt.ArrayLike, gt_mask: npt.ArrayLike, tolerance_px: float) -> int:
    """True positives between two (H, W) masks of one category, one-to-one.

    A predicted and a ground-truth pixel may match when their centres are within ``tolerance_px``
    (inclusive, Euclidean, pixels); TP is the size of a maximum one-to-one matching (module
    docstring), so two predicted pixels near one ground-truth pixel count once, and so do two
    ground-truth pixels that only one predicted pixel is near.

    Raises ``ValueError`` on mismatched shapes, non-2-D masks or a negative tolerance.
    """
    pred = np.asarray(pred_mask).astype(bool, copy=False)
    gt = np.asarray(gt_mask).astype(bool, copy=False)
    if pred.ndim != 2 or pred.shape != gt.shape:
        raise ValueError(f"masks must be 2-D with equal shapes, got {pred.shape} and {gt.shape}")
    if not tolerance_px >= 0.0:
        raise ValueError(f"tolerance_px must be >= 0, got {tolerance_px}")
    return _match_points(np.argwhere(pred), np.argwhere(gt), tolerance_px)


def _match_points(pred_rc: npt.NDArray[np.intp], gt_rc: npt.NDArray[np.intp], tolerance_px: float) -> int:
    """:func:`match_pixels` on (N, 2) and (M, 2) (row, col) pixel coordinates."""
    if len(pred_rc) == 0 or len(gt_rc) == 0:
        return 0
    radius = tolerance_px * _INCLUSIVE + 1e-12
    pred_tree = cKDTree(pred_rc)
    gt_match, pred_match = _greedy_rounds(pred_rc, gt_rc, radius)
    _augment(pred_tree, gt_rc, radius, gt_match, pred_match)
    return int((gt_match >= 0).sum())


def _greedy_rounds(
    pred_rc: npt.NDArray[np.intp], gt_rc: npt.NDArray[np.intp], radius: float
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Vectorised proposal rounds: every unmatched ground-truth pixel proposes to its nearest free
    predicted pixel; each predicted pixel accepts its closest proposer. Returns (gt -> pred,
    pred -> gt), -1 where unmatched."""
    gt_match = np.full(len(gt_rc), -1, dtype=np.intp)
    pred_match = np.full(len(pred_rc), -1, dtype=np.intp)
    gt_left = np.arange(len(gt_rc))
    while len(gt_left) and (pred_match < 0).any():
        free_idx = np.flatnonzero(pred_match < 0)
        dist, nn = cKDTree(pred_rc[free_idx]).query(gt_rc[gt_left], k=1, distance_upper_bound=radius)
        ok = np.isfinite(dist)
        if not ok.any():
            break
        prop_gt, prop_pred, prop_d = gt_left[ok], free_idx[nn[ok]], dist[ok]
        order = np.lexsort((prop_gt, prop_d, prop_pred))  # per pred: the closest proposer first
        first = np.ones(len(order), dtype=bool)
        first[1:] = prop_pred[order][1:] != prop_pred[order][:-1]
        won_gt, won_pred = prop_gt[order][first], prop_pred[order][first]
        gt_match[won_gt] = won_pred
        pred_match[won_pred] = won_gt
        gt_left = prop_gt[gt_match[prop_gt] < 0]  # losers retry; those with nothing in reach drop out
    return gt_match, pred_match


def _augment(
    pred_tree: cKDTree,
    gt_rc: npt.NDArray[np.intp],
    radius: float,
    gt_match: npt.NDArray[np.intp],
    pred_match: npt.NDArray[np.intp],
) -> None:
    """Complete the greedy matching to a maximum one with augmenting paths (BFS per unmatched
    ground-truth pixel that has a predicted pixel in reach; after the greedy rounds these are few,
    so the Python loop runs over a small residual, not over the pixels)."""
    unmatched = np.flatnonzero(gt_match < 0)
    if len(unmatched) == 0 or (pred_match >= 0).all():
        return
    neighbours: dict[int, list[int]] = {}

    def near(g: int) -> list[int]:
        if g not in neighbours:
            neighbours[g] = pred_tree.query_ball_point(gt_rc[g], radius)
        return neighbours[g]

    for g0 in unmatched.tolist():
        if not near(g0):
            continue
        parent_gt: dict[int, int] = {}  # pred -> the gt it was reached from
        frontier = [g0]
        found = -1
        while frontier and found < 0:
            nxt: list[int] = []
            for g in frontier:
                for p in near(g):
                    if p in parent_gt:
                        continue
                    parent_gt[p] = g
                    if pred_match[p] < 0:
                        found = p
                        break
                    nxt.append(int(pred_match[p]))
                if found >= 0:
                    break
            frontier = nxt
        p = found
        while p >= 0:  # flip the alternating path
            g = parent_gt[p]
            prev = int(gt_match[g])
            gt_match[g] = p
            pred_match[p] = g
            p = prev


def tile_scores(
    pred_raster: npt.ArrayLike,
    gt_raster: npt.ArrayLike,
    resolution_m: float,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    scope_mask: npt.ArrayLike | None = None,
) -> dict[Category, TileScore]:
    """Per-category pixel counts of one tile.

    Args:
        pred_raster: (3, H, W) prediction raster, channels in :data:`pipeline.core.elements.CATEGORIES`
            order, non-zero = line pixel (tile pixel frame, no halo).
        gt_raster: (3, H, W) ground-truth raster, same frame.
        resolution_m: metres per pixel of both rasters.
        tolerance_m: matching distance, metres (inclusive).
        scope_mask: optional (H, W) mask; pixels where it is false are dropped from *both*
            prediction and ground truth before matching.

    Raises ``ValueError`` on inconsistent shapes or a non-positive resolution.
    """
    pred = np.asarray(pred_raster)
    gt = np.asarray(gt_raster)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[0] != len(CATEGORIES):
        raise ValueError(f"rasters must both be ({len(CATEGORIES)}, H, W), got {pred.shape} and {gt.shape}")
    if not resolution_m > 0.0:
        raise ValueError(f"resolution_m must be > 0, got {resolution_m}")
    pred_b = pred != 0
    gt_b = gt != 0
    if scope_mask is not None:
        scope = np.asarray(scope_mask).astype(bool, copy=False)
        if scope.shape != pred.shape[1:]:
            raise ValueError(f"scope_mask must be {pred.shape[1:]}, got {scope.shape}")
        pred_b = pred_b & scope
        gt_b = gt_b & scope
    tolerance_px = tolerance_m / resolution_m
    if not tolerance_px >= 0.0:
        raise ValueError(f"tolerance_m must be >= 0, got {tolerance_m}")
    # One nonzero pass per raster; pixels come out sorted by channel.
    pred_idx = np.argwhere(pred_b)
    gt_idx = np.argwhere(gt_b)
    pred_cuts = np.searchsorted(pred_idx[:, 0], np.arange(len(CATEGORIES) + 1))
    gt_cuts = np.searchsorted(gt_idx[:, 0], np.arange(len(CATEGORIES) + 1))
    out: dict[Category, TileScore] = {}
    for ch, cat in enumerate(CATEGORIES):
        pred_rc = pred_idx[pred_cuts[ch] : pred_cuts[ch + 1], 1:]
        gt_rc = gt_idx[gt_cuts[ch] : gt_cuts[ch + 1], 1:]
        out[cat] = TileScore(tp=_match_points(pred_rc, gt_rc, tolerance_px), n_pred=len(pred_rc), n_gt=len(gt_rc))
    return out


def nan_to_none(value: float) -> float | None:
    """A float for JSON: ``NaN`` (undefined) becomes ``None``."""
    return None if math.isnan(value) else float(value)


def _mean_defined(values: list[float]) -> float:
    """Mean of the non-NaN values; ``NaN`` when there are none."""
    finite = [v for v in values if not math.isnan(v)]
    return math.fsum(finite) / len(finite) if finite else math.nan


def f1_score(precision: float, recall: float) -> float:
    """Harmonic mean; 0 when either is 0, ``NaN`` when one is ``NaN`` and the other positive."""
    if precision == 0.0 or recall == 0.0:
        return 0.0
    if math.isnan(precision) or math.isnan(recall):
        return math.nan
    return 2.0 * precision * recall / (precision + recall)


@dataclass(frozen=True, slots=True)
class MetricReport:
    """The pixel metric over a set of tiles (fractions in [0, 1], ``NaN`` = undefined).

    Attributes:
        AP: per category, mean per-tile precision over tiles with predictions of it.
        AR: per category, mean per-tile recall over tiles with ground truth of it.
        mAP: mean of the defined ``AP`` values.
        mAR: mean of the defined ``AR`` values.
        F1: harmonic mean of ``mAP`` and ``mAR``.
        n_tiles: tiles added to the accumulator (including tiles with nothing on them).
    """

    AP: dict[Category, float]
    AR: dict[Category, float]
    mAP: float  # noqa: N815 (the metric's published name)
    mAR: float  # noqa: N815
    F1: float
    n_tiles: int

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: category string values as keys, ``NaN`` as ``None``."""
        return {
            "AP": {c.value: nan_to_none(v) for c, v in self.AP.items()},
            "AR": {c.value: nan_to_none(v) for c, v in self.AR.items()},
            "mAP": nan_to_none(self.mAP),
            "mAR": nan_to_none(self.mAR),
            "F1": nan_to_none(self.F1),
            "n_tiles": self.n_tiles,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MetricReport:
        """The inverse of :meth:`as_dict` (other keys are ignored)."""

        def value(v: float | None) -> float:
            return math.nan if v is None else float(v)

        return cls(
            AP={Category(k): value(v) for k, v in data["AP"].items()},
            AR={Category(k): value(v) for k, v in data["AR"].items()},
            mAP=value(data["mAP"]),
            mAR=value(data["mAR"]),
            F1=value(data["F1"]),
            n_tiles=int(data["n_tiles"]),
        )


class PixelMetric:
    """Accumulates per-tile scores and reports :class:`MetricReport`."""

    def __init__(self) -> None:
        self._precisions: dict[Category, list[float]] = {c: [] for c in CATEGORIES}
        self._recalls: dict[Category, list[float]] = {c: [] for c in CATEGORIES}
        self.n_tiles = 0
        #: Every added tile's scores, in the order added (for paired resampling).
        self.tile_scores: list[Mapping[Category, TileScore]] = []

    def add(self, scores: Mapping[Category, TileScore]) -> None:
        """Add one tile's scores (a category missing from ``scores`` counts as empty)."""
        self.n_tiles += 1
        self.tile_scores.append(scores)
        for cat, score in scores.items():
            if score.n_pred:
                self._precisions[cat].append(score.precision)
            if score.n_gt:
                self._recalls[cat].append(score.recall)

    def add_rasters(
        self,
        pred_raster: npt.ArrayLike,
        gt_raster: npt.ArrayLike,
        resolution_m: float,
        tolerance_m: float = DEFAULT_TOLERANCE_M,
        scope_mask: npt.ArrayLike | None = None,
    ) -> dict[Category, TileScore]:
        """Score one tile with :func:`tile_scores`, add it and return its scores."""
        scores = tile_scores(pred_raster, gt_raster, resolution_m, tolerance_m, scope_mask)
        self.add(scores)
        return scores

    def report(self) -> MetricReport:
        """AP, AR per category, their means and F1 over the tiles added so far."""
        ap = {c: _mean_defined(self._precisions[c]) for c in CATEGORIES}
        ar = {c: _mean_defined(self._recalls[c]) for c in CATEGORIES}
        m_ap = _mean_defined(list(ap.values()))
        m_ar = _mean_defined(list(ar.values()))
        return MetricReport(AP=ap, AR=ar, mAP=m_ap, mAR=m_ar, F1=f1_score(m_ap, m_ar), n_tiles=self.n_tiles)
