"""Calibrated confidence of fused elements, and the publish threshold of a release.

A fusion method's raw element score (the mean class probability along the element) is not a
probability that the element is real: the model is as sure of a ghost that one tour drew as of
a line five tours drew. :class:`ConfidenceModel` maps what a fused element carries to the
probability that it is real, per category, by logistic regression on:

* ``logit_score``: the logit of the raw score;
* ``support``: ``n_tours / n_sensed``, the share of the tours passing it that drew it;
* ``log_tours`` and ``log_sensed``: ``log(1 + n)`` of both counts;
* ``log_size``: the log of its length (lines) or of the square root of its area (crossings), m.

It is fitted on validation tiles (:mod:`bench.calibrate`), where an element is real
when MapTR's Chamfer rule matches it within 1.0 m, as the calibration error is measured
(:mod:`pipeline.eval.calibration`). Logistic regression rather than isotonic binning: five
smooth features per class need no bins, and its fitted intercept makes the mean confidence
equal the fraction real on the fitting data.

Each category also has a *publish threshold*, chosen on the validation tiles to maximise that
category's pixel F1: features below it go to the release's ``provisional`` layer, not the map.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import shapely

from pipeline.core.elements import CATEGORIES, Category, FloatArray, MapElement
from pipeline.core.geometry import polyline_length
from pipeline.fusion.model_card import shipped_models_dir

FORMAT = "gnmap-confidence/1"
FEATURES: tuple[str, ...] = ("bias", "logit_score", "support", "log_tours", "log_sensed", "log_size")
#: Raw scores are clipped to [EPS, 1 - EPS] before the logit.
_EPS = 1e-3


def element_features(elements: Sequence[MapElement]) -> FloatArray:
    """(N, len(FEATURES)) features of fused elements (module docstring)."""
    out = np.zeros((len(elements), len(FEATURES)))
    for i, e in enumerate(elements):
        s = min(max(float(e.score), _EPS), 1.0 - _EPS)
        if e.category.is_polygon:
            size = math.sqrt(max(float(shapely.Polygon(e.xy_m).area), 0.0)) if len(e.xy_m) >= 3 else 0.0
        else:
            size = polyline_length(e.xy_m)
        out[i] = (
            1.0,
            math.log(s / (1.0 - s)),
            e.n_tours / max(e.n_sensed, 1),
            math.log1p(e.n_tours),
            math.log1p(e.n_sensed),
            math.log(max(size, 0.1)),
        )
    return out


def category_indices(elements: Sequence[MapElement]) -> npt.NDArray[np.intp]:
    """(N,) index of each element's category in :data:`CATEGORIES`."""
    return np.array([CATEGORIES.index(e.category) for e in elements], dtype=np.intp)


#: Where a release has a publish rule (a confidence model's thresholds, so its scores are calibrated
#: probabilities), a feature whose confidence is below this is published in neither layer. The
#: provisional layer is a list of candidates for mappers: below 0.1, nine in ten would be
#: rejections, and such features come and go from night to night (on the Argoverse 2 map 13 of the
#: 19 diff entries of three unchanged nights were features under 0.1, none of them real). 0.1 is
#: the first non-zero step of the publish-threshold grid (:mod:`bench.calibrate`).
MIN_CONFIDENCE = 0.1


def is_kept(confidence: float, thresholds: Mapping[Category, float]) -> bool:
    """Whether a release publishes a feature of this confidence at all (in the map or the
    provisional layer): with a publish rule (``thresholds`` not empty), when it is at least
    :data:`MIN_CONFIDENCE`; without one (raw scores) always."""
    return not thresholds or confidence >= MIN_CONFIDENCE


def is_published(element: MapElement, thresholds: Mapping[Category, float]) -> bool:
    """The publish rule: an element goes into the map when its confidence is at least its
    category's threshold (a category missing from ``thresholds`` publishes everything), else
    into the provisional layer."""
    return element.score >= thresholds.get(element.category, 0.0)


@dataclass(frozen=True, slots=True)
class ClassCalibration:
    """One category's logistic weights (over :data:`FEATURES`) and its publish threshold."""

    weights: tuple[float, ...]
    publish_threshold: float = 0.0

    def probability(self, features: FloatArray) -> FloatArray:
        z = features @ np.asarray(self.weights)
        return 1.0 / (1.0 + np.exp(-np.clip(z, -30.0, 30.0)))


@dataclass(frozen=True, slots=True)
class ConfidenceModel:
    """Per category calibration of one fusion method's element scores.

    Attributes:
        calibrates: the method it was fitted for (its cache key: name, model sha256, vectorizer).
        classes: category -> its weights and publish threshold.
        fitted_on: how it was fitted (scenarios, element counts, the command), for the record.
    """

    calibrates: str
    classes: Mapping[Category, ClassCalibration]
    fitted_on: Mapping[str, Any] = field(default_factory=dict)

    def confidence(self, elements: Sequence[MapElement]) -> FloatArray:
        """(N,) calibrated probability that each element is real (a category without a
        calibration keeps its raw score)."""
        raw = np.array([float(e.score) for e in elements], dtype=np.float64)
        if not elements:
            return raw
        return self.confidence_of(element_features(elements), category_indices(elements), raw)

    def confidence_of(self, features: FloatArray, cats: npt.NDArray[np.intp], raw: FloatArray) -> FloatArray:
        """:meth:`confidence` from (N, F) :func:`element_features`, (N,) :func:`category_indices`
        and (N,) raw scores (kept for a category without a calibration)."""
        out = np.array(raw, dtype=np.float64)
        for ci, cat in enumerate(CATEGORIES):
            rows = cats == ci
            cal = self.classes.get(cat)
            if rows.any() and cal is not None:
                out[rows] = cal.probability(features[rows])
        return out

    def apply(self, elements: Sequence[MapElement]) -> list[MapElement]:
        """The elements with their score replaced by the calibrated confidence."""
        p = self.confidence(elements)
        return [e.with_evidence(float(pi), e.n_tours, e.n_sensed) for e, pi in zip(elements, p, strict=True)]

    def threshold(self, category: Category) -> float:
        cal = self.classes.get(category)
        return cal.publish_threshold if cal is not None else 0.0

    def thresholds(self) -> dict[Category, float]:
        """Every category's publish threshold (what a release's rows are split by)."""
        return {c: cal.publish_threshold for c, cal in self.classes.items()}

    def published(self, element: MapElement) -> bool:
        """Whether a (calibrated) element goes into the map rather than the provisional layer."""
        return is_published(element, self.thresholds())

    def to_json(self) -> str:
        return json.dumps(
            {
                "format": FORMAT,
                "calibrates": self.calibrates,
                "features": list(FEATURES),
                "classes": {
                    c.value: {"weights": list(cal.weights), "publish_threshold": cal.publish_threshold}
                    for c, cal in self.classes.items()
                },
                "fitted_on": dict(self.fitted_on),
            },
            indent=2,
        )

    @property
    def digest(self) -> str:
        """Short hash of the weights and thresholds: part of a tile fusion's cache key."""
        body = {c.value: [list(cal.weights), cal.publish_threshold] for c, cal in self.classes.items()}
        return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def from_json(cls, text: str) -> ConfidenceModel:
        """Parse (and validate) :meth:`to_json` output. Raises ``ValueError`` on a bad file."""
        obj = json.loads(text)
        if not isinstance(obj, dict) or obj.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} file")
        if tuple(obj.get("features", ())) != FEATURES:
            raise ValueError(f"features {obj.get('features')} differ from {list(FEATURES)}")
        classes: dict[Category, ClassCalibration] = {}
        for name, body in obj["classes"].items():
            weights = tuple(float(w) for w in body["weights"])
            threshold = float(body["publish_threshold"])
            if len(weights) != len(FEATURES) or not all(math.isfinite(w) for w in weights):
                raise ValueError(f"{name}: weights must be {len(FEATURES)} finite numbers")
            if not 0.0 <= threshold <= 1.0:
                raise ValueError(f"{name}: publish_threshold must be in [0, 1], got {threshold}")
            classes[Category(name)] = ClassCalibration(weights, threshold)
        return cls(str(obj["calibrates"]), classes, obj.get("fitted_on", {}))


def confidence_path(model_path: str | Path) -> Path:
    """Where a model's confidence model lies: beside it, ``NAME.confidence.json``."""
    p = Path(model_path)
    return p.with_name(p.stem + ".confidence.json")


def classic_confidence_path(method: str) -> Path:
    """Where the shipped confidence model of a classic method (``vote``, ``gmm``) lies:
    ``models/shipped/METHOD.confidence.json``."""
    return shipped_models_dir() / f"{method}.confidence.json"


def load_confidence(path: str | Path, calibrates: str) -> ConfidenceModel | None:
    """The confidence model at ``path`` if it exists and was fitted for ``calibrates`` (a file
    fitted for another model or vectorizer is ignored: its weights mean nothing for this one)."""
    p = Path(path)
    if not p.is_file():
        return None
    model = ConfidenceModel.from_json(p.read_text())
    return model if model.calibrates == calibrates else None


def fit_logistic(
    features: FloatArray, real: npt.NDArray[np.bool_], l2: float = 1e-3, iterations: int = 50
) -> tuple[float, ...]:
    """Weights of a logistic regression (Newton's method; ``l2`` on every weight but the bias,
    per sample) of ``real`` on the (N, F) ``features`` (first column the bias)."""
    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(real, dtype=np.float64)
    n, f = x.shape
    if n == 0:
        return tuple([0.0] * f)
    penalty = np.full(f, l2 * n)
    penalty[0] = 0.0
    w = np.zeros(f)
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(x @ w, -30.0, 30.0)))
        grad = x.T @ (p - y) + penalty * w
        hess = (x * (p * (1.0 - p))[:, None]).T @ x + np.diag(penalty) + 1e-9 * np.eye(f)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return tuple(float(v) for v in w)
