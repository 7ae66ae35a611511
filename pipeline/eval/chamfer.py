"""MapTR's Chamfer-distance average precision for vectorized map elements.

Protocol (MapTR, ``projects/mmdet3d_plugin/datasets/map_utils``):
    * every instance is resampled to :data:`N_SAMPLE_POINTS` points evenly spaced by arc length
      (crossings along their closed outline, without repeating the first point);
    * the Chamfer distance of a prediction ``A`` and a ground truth ``B`` is
      ``(mean_a min_b |a-b| + mean_b min_a |a-b|) / 2``, metres;
    * per category and sample (a tile or a frame), predictions are taken in descending score
      order. MapTR's rule (``custom_tpfp_gen``): a prediction looks at the ground truth at the
      smallest Chamfer distance among *all* of its category in the sample; it is a TP if that
      distance is ``<= threshold`` and that ground truth is not matched yet, else a FP (it does
      not fall back to the next-nearest free one; where same-category instances crowd, that
      costs up to 0.5 AP against a rule that would);
    * over all samples, predictions are ranked by score and AP is the area under the
      precision-recall curve with precision made monotone non-increasing (VOC "area" mode,
      every point integrated);
    * thresholds 0.5, 1.0, 1.5 m; per category the mean AP over thresholds, and the Chamfer mAP is
      the mean of those over the categories.

Ties. Equal scores are ordered as the predictions were added (a stable sort), within a sample
and over all samples. MapTR sorts with numpy's default (unstable) sort, so its order among
equal scores is not defined; the reference cases (``../shared/data/maptr_chamfer_reference``)
avoid ties that change the result, and ``tests/pipeline/eval/test_chamfer.py`` equals them to
1e-6 per cell and in mAP.

Categories without ground truth. MapTR's reported mAP is the mean over every category, one
without ground truth in any sample counting as AP 0 (its predictions are all false positives),
and so is this one's. A category with ground truth but no predictions has AP 0; with no sample at
all, everything is ``NaN``.

Frame: whatever metric frame the elements share (ego or CRS metres); distances in metres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from pipeline.core.elements import CATEGORIES, Category, FloatArray, MapElement
from pipeline.core.geometry import resample_polyline
from pipeline.eval.calibration import ReliabilityBin, ece_noise_floor, expected_calibration_error, reliability_bins
from pipeline.eval.metric import nan_to_none

#: MapTR's evaluation thresholds on the Chamfer distance, metres.
CHAMFER_THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 1.5)
#: Points per resampled instance (MapTR: ``num_fixed_sample_pts = 100``).
N_SAMPLE_POINTS = 100
#: Candidate pairs evaluated per broadcast chunk (bounds memory at ~chunk * n^2 * 8 bytes).
_PAIR_CHUNK = 64


def element_samples(element: MapElement, n_points: int = N_SAMPLE_POINTS) -> FloatArray:
    """(n_points, 2) resampled points of an element: crossings along their closed outline."""
    return resample_polyline(element.xy_m, n_points, closed=element.category.is_polygon)


def _bbox_gap_m(a: FloatArray, b: FloatArray) -> FloatArray:
    """(P, G) distance between the bounding boxes of (P, n, 2) and (G, m, 2) point sets."""
    a_lo, a_hi = a.min(axis=1), a.max(axis=1)
    b_lo, b_hi = b.min(axis=1), b.max(axis=1)
    gap = np.maximum(0.0, np.maximum(a_lo[:, None] - b_hi[None], b_lo[None] - a_hi[:, None]))
    return np.hypot(gap[..., 0], gap[..., 1])


def chamfer_matrix(pred_pts: FloatArray, gt_pts: FloatArray, max_distance_m: float = math.inf) -> FloatArray:
    """(P, G) symmetric Chamfer distances, metres, between (P, n, 2) and (G, m, 2) point sets.

    Pairs whose bounding boxes are farther apart than ``max_distance_m`` cannot be closer than
    that (every point pair is at least the box gap apart) and get ``inf`` without being computed.
    """
    pred = np.asarray(pred_pts, dtype=np.float64)
    gt = np.asarray(gt_pts, dtype=np.float64)
    out = np.full((len(pred), len(gt)), np.inf)
    if len(pred) == 0 or len(gt) == 0:
        return out
    candidates = np.argwhere(_bbox_gap_m(pred, gt) <= max_distance_m)
    for start in range(0, len(candidates), _PAIR_CHUNK):
        pi, gi = candidates[start : start + _PAIR_CHUNK].T
        # Centre each pair on its prediction's mean so that |a|^2 + |b|^2 - 2 a.b stays accurate
        # in large CRS coordinates (error ~ 1e-16 * extent^2).
        origin = pred[pi].mean(axis=1, keepdims=True)
        a = pred[pi] - origin  # (K, n, 2)
        b = gt[gi] - origin  # (K, m, 2)
        # (K, n, m) squared pairwise distances of the K candidate pairs.
        d2 = (a * a).sum(-1)[:, :, None] + (b * b).sum(-1)[:, None, :] - 2.0 * (a @ b.transpose(0, 2, 1))
        a_to_b = np.sqrt(np.maximum(d2.min(axis=2), 0.0)).mean(axis=1)
        b_to_a = np.sqrt(np.maximum(d2.min(axis=1), 0.0)).mean(axis=1)
        out[pi, gi] = 0.5 * (a_to_b + b_to_a)
    return out


def match_nearest(distance_m: FloatArray, order: npt.NDArray[np.intp], threshold_m: float) -> npt.NDArray[np.bool_]:
    """(P,) TP flags by MapTR's rule: predictions in ``order`` each look at their nearest GT
    overall (the first on a tie, as ``argmax``); TP if within threshold and not yet matched.

    Args:
        distance_m: (P, G) Chamfer distances, metres.
        order: the prediction indices by descending score.
        threshold_m: inclusive matching threshold, metres.
    """
    n_pred, n_gt = distance_m.shape
    tp = np.zeros(n_pred, dtype=bool)
    if n_gt == 0:
        return tp
    nearest = np.argmin(distance_m, axis=1)
    within = distance_m[np.arange(n_pred), nearest] <= threshold_m
    covered = np.zeros(n_gt, dtype=bool)
    for i in order:  # sequential: a match covers its GT for the predictions after it
        if within[i] and not covered[nearest[i]]:
            covered[nearest[i]] = True
            tp[i] = True
    return tp


def average_precision(tp_ranked: npt.ArrayLike, n_gt: int) -> float:
    """VOC "area" AP of TP flags ranked by descending score against ``n_gt`` ground truths.

    Precision is made monotone non-increasing from the right and integrated over every recall
    step. ``NaN`` when ``n_gt == 0``; 0 without predictions.
    """
    if n_gt <= 0:
        return math.nan
    tp = np.asarray(tp_ranked, dtype=bool)
    if tp.size == 0:
        return 0.0
    ctp = np.cumsum(tp)
    recall = ctp / n_gt
    precision = ctp / np.arange(1, tp.size + 1)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


@dataclass(frozen=True, slots=True)
class ChamferReport:
    """Chamfer AP (fractions in [0, 1], ``NaN`` = undefined).

    Attributes:
        thresholds_m: the Chamfer thresholds, metres.
        AP: per category, AP per threshold (keyed by the threshold in metres).
        AP_mean: per category, the mean over thresholds.
        mAP: mean of the defined ``AP_mean`` values.
        n_gt: per category, ground-truth instances over all samples.
        n_pred: per category, predicted instances over all samples.
        n_samples: samples added.
        ece: expected calibration error of the prediction scores against their matches at the
            middle threshold (1.0 m by default; :mod:`pipeline.eval.calibration`).
        reliability: the reliability diagram behind ``ece``.
        ece_floor: the ECE a perfectly calibrated predictor with these scores would show by
            chance (:func:`pipeline.eval.calibration.ece_noise_floor`).
    """

    thresholds_m: tuple[float, ...]
    AP: dict[Category, dict[float, float]]
    AP_mean: dict[Category, float]
    mAP: float  # noqa: N815 (the metric's published name)
    n_gt: dict[Category, int]
    n_pred: dict[Category, int]
    n_samples: int
    ece: float = math.nan
    reliability: tuple[ReliabilityBin, ...] = ()
    ece_floor: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: category string values and thresholds as ``str(float)`` keys, ``NaN`` as ``None``."""
        return {
            "thresholds_m": list(self.thresholds_m),
            "AP": {c.value: {str(t): nan_to_none(v) for t, v in per_t.items()} for c, per_t in self.AP.items()},
            "AP_mean": {c.value: nan_to_none(v) for c, v in self.AP_mean.items()},
            "mAP": nan_to_none(self.mAP),
            "n_gt": {c.value: n for c, n in self.n_gt.items()},
            "n_pred": {c.value: n for c, n in self.n_pred.items()},
            "n_samples": self.n_samples,
            "ece": nan_to_none(self.ece),
            "ece_floor": nan_to_none(self.ece_floor),
            "reliability": [
                {
                    "lo": b.lo,
                    "hi": b.hi,
                    "n": b.n,
                    "mean_score": nan_to_none(b.mean_score),
                    "fraction_real": nan_to_none(b.fraction_real),
                }
                for b in self.reliability
            ],
        }


class ChamferAP:
    """Accumulates samples (tiles or frames) and reports :class:`ChamferReport`.

    Args:
        thresholds_m: Chamfer thresholds, metres (positive).
        n_points: points per resampled instance.
        keep_predictions: keep every prediction, for :meth:`labelled_predictions`.
    """

    def __init__(
        self,
        thresholds_m: Sequence[float] = CHAMFER_THRESHOLDS_M,
        n_points: int = N_SAMPLE_POINTS,
        keep_predictions: bool = False,
    ) -> None:
        self.thresholds_m = tuple(float(t) for t in thresholds_m)
        if not self.thresholds_m or min(self.thresholds_m) <= 0.0:
            raise ValueError(f"thresholds_m must be non-empty and positive, got {thresholds_m}")
        if n_points < 2:
            raise ValueError(f"n_points must be >= 2, got {n_points}")
        self.n_points = n_points
        self.n_samples = 0
        self._n_gt: dict[Category, int] = dict.fromkeys(CATEGORIES, 0)
        self._scores: dict[Category, list[FloatArray]] = {c: [] for c in CATEGORIES}
        # per category, per threshold index: TP flags aligned with ``_scores``.
        self._tp: dict[Category, list[list[npt.NDArray[np.bool_]]]] = {
            c: [[] for _ in self.thresholds_m] for c in CATEGORIES
        }
        self._keep = keep_predictions
        self._preds: dict[Category, list[MapElement]] = {c: [] for c in CATEGORIES}

    def _samples(self, elements: Sequence[MapElement]) -> FloatArray:
        if not elements:
            return np.zeros((0, self.n_points, 2))
        return np.stack([element_samples(e, self.n_points) for e in elements])

    def add(self, pred_elements: Sequence[MapElement], gt_elements: Sequence[MapElement]) -> None:
        """Add one sample: its predictions (with scores) and ground truth, in one shared frame."""
        self.n_samples += 1
        for cat in CATEGORIES:
            preds = [e for e in pred_elements if e.category is cat]
            gts = [e for e in gt_elements if e.category is cat]
            self._n_gt[cat] += len(gts)
            if not preds:
                continue
            scores = np.array([e.score for e in preds], dtype=np.float64)
            distance_m = chamfer_matrix(self._samples(preds), self._samples(gts), max(self.thresholds_m))
            order = np.argsort(-scores, kind="stable")
            self._scores[cat].append(scores)
            if self._keep:
                self._preds[cat].extend(preds)
            for k, thr in enumerate(self.thresholds_m):
                self._tp[cat][k].append(match_nearest(distance_m, order, thr))

    def matches(self, threshold_m: float) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """Every prediction's score and whether it matched a ground truth within ``threshold_m``
        (one of the thresholds), over all categories and samples: the data of a reliability
        diagram (:mod:`pipeline.eval.calibration`)."""
        k = self.thresholds_m.index(float(threshold_m))
        scores = [s for c in CATEGORIES for s in self._scores[c]]
        tps = [t for c in CATEGORIES for t in self._tp[c][k]]
        if not scores:
            return np.zeros(0), np.zeros(0, dtype=bool)
        return np.concatenate(scores), np.concatenate(tps)

    def labelled_predictions(self, threshold_m: float) -> tuple[list[MapElement], npt.NDArray[np.bool_]]:
        """Every prediction (as added: a clipped part, with its support) and whether it matched
        within ``threshold_m``, in the order of :meth:`matches`; needs ``keep_predictions``."""
        if not self._keep:
            raise ValueError("labelled_predictions needs ChamferAP(keep_predictions=True)")
        _, real = self.matches(threshold_m)
        return [e for c in CATEGORIES for e in self._preds[c]], real

    def report(self) -> ChamferReport:
        """AP per category and threshold, means over thresholds and the Chamfer mAP."""
        ap: dict[Category, dict[float, float]] = {}
        n_pred: dict[Category, int] = {}
        for cat in CATEGORIES:
            scores = np.concatenate(self._scores[cat]) if self._scores[cat] else np.zeros(0)
            n_pred[cat] = int(scores.size)
            rank = np.argsort(-scores, kind="stable")
            ap[cat] = {}
            for k, thr in enumerate(self.thresholds_m):
                tp = np.concatenate(self._tp[cat][k]) if self._tp[cat][k] else np.zeros(0, dtype=bool)
                ap[cat][thr] = average_precision(tp[rank], self._n_gt[cat])
                if self.n_samples and self._n_gt[cat] == 0:
                    ap[cat][thr] = 0.0  # MapTR: recall over max(n_gt, eps) is 0, and so is the AP
        ap_mean = {c: float(np.mean(list(ap[c].values()))) for c in CATEGORIES}
        matched_scores, real = self.matches(self._middle)  # calibration: at the middle threshold
        defined = [v for v in ap_mean.values() if not math.isnan(v)]
        return ChamferReport(
            thresholds_m=self.thresholds_m,
            AP=ap,
            AP_mean=ap_mean,
            mAP=float(np.mean(defined)) if defined else math.nan,
            n_gt=dict(self._n_gt),
            n_pred=n_pred,
            n_samples=self.n_samples,
            ece=expected_calibration_error(matched_scores, real),
            reliability=tuple(reliability_bins(matched_scores, real)),
            ece_floor=ece_noise_floor(matched_scores),
        )

    @property
    def _middle(self) -> float:
        """The threshold calibration is measured at: the middle one (1.0 m by default)."""
        return self.thresholds_m[len(self.thresholds_m) // 2]
