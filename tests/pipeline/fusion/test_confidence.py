"""Tests for pipeline.fusion.confidence: features, the logistic fit, the file and the thresholds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.elements import Category, MapElement
from pipeline.fusion.confidence import (
    FEATURES,
    ClassCalibration,
    ConfidenceModel,
    confidence_path,
    element_features,
    fit_logistic,
    load_confidence,
)


def divider(score: float, drawn: int, sensed: int, length_m: float = 10.0) -> MapElement:
    return MapElement(Category.DIVIDER, np.array([[0.0, 0.0], [length_m, 0.0]]), score, drawn, sensed)


def model(threshold: float = 0.3) -> ConfidenceModel:
    # more support, a higher score and a longer line: more likely real
    weights = (-2.0, 1.0, 2.0, 0.5, -0.2, 0.3)
    return ConfidenceModel("vote|vectorize/3", {Category.DIVIDER: ClassCalibration(weights, threshold)})


def test_element_features() -> None:
    crossing = MapElement(Category.PED_CROSSING, np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]), 0.5, 1, 4)
    f = element_features([divider(0.9, 3, 4, length_m=20.0), crossing])
    assert f.shape == (2, len(FEATURES))
    np.testing.assert_allclose(
        f[0], [1.0, np.log(9.0), 0.75, np.log(4.0), np.log(5.0), np.log(20.0)], rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(f[1, [1, 2, 5]], [0.0, 0.25, np.log(4.0)], rtol=0, atol=1e-12)  # sqrt(16 m^2)
    # a score of 1 and no tours stay finite
    assert np.isfinite(element_features([divider(1.0, 0, 0)])).all()


def test_fit_logistic_recovers_the_weights_of_simulated_labels() -> None:
    rng = np.random.default_rng(7)
    x = np.column_stack([np.ones(20_000), rng.normal(size=20_000), rng.normal(size=20_000)])
    truth = np.array([-0.5, 1.5, -1.0])
    real = rng.random(20_000) < 1.0 / (1.0 + np.exp(-x @ truth))
    w = fit_logistic(x, real, l2=0.0)
    np.testing.assert_allclose(w, truth, atol=0.08)  # about 4 standard errors at this size
    assert fit_logistic(np.zeros((0, 3)), np.zeros(0, dtype=bool)) == (0.0, 0.0, 0.0)


def test_the_fitted_intercept_makes_the_mean_confidence_the_fraction_real() -> None:
    rng = np.random.default_rng(3)
    x = np.column_stack([np.ones(500), rng.normal(size=500)])
    real = rng.random(500) < 0.3
    w = np.asarray(fit_logistic(x, real))
    p = 1.0 / (1.0 + np.exp(-x @ w))
    assert p.mean() == pytest.approx(real.mean(), abs=1e-6)


def test_confidence_follows_support_and_an_uncalibrated_class_keeps_its_score() -> None:
    m = model()
    weak, strong = m.confidence([divider(0.8, 1, 5), divider(0.8, 5, 5)])
    assert 0.0 < weak < strong < 1.0
    boundary = MapElement(Category.BOUNDARY, np.array([[0.0, 0.0], [5.0, 0.0]]), 0.42, 1, 1)
    (out,) = m.apply([boundary])
    assert out.score == 0.42 and (out.n_tours, out.n_sensed) == (1, 1)
    applied = m.apply([divider(0.8, 1, 5)])[0]
    assert applied.score == pytest.approx(weak, abs=1e-12) and (applied.n_tours, applied.n_sensed) == (1, 5)


def test_publish_threshold_per_category() -> None:
    m = model(threshold=0.5)
    low, high = m.apply([divider(0.1, 0, 5, 1.0), divider(0.99, 5, 5, 50.0)])
    assert not m.published(low) and m.published(high)
    assert m.thresholds() == {Category.DIVIDER: 0.5} and m.threshold(Category.BOUNDARY) == 0.0


def test_file_round_trip_digest_and_validation(tmp_path: Path) -> None:
    m = model()
    again = ConfidenceModel.from_json(m.to_json())
    assert again.classes == m.classes and again.calibrates == m.calibrates and again.digest == m.digest
    assert model(threshold=0.4).digest != m.digest  # a new threshold changes the outputs: a new cache key
    body = json.loads(m.to_json())
    for bad in (
        {**body, "format": "other/1"},
        {**body, "features": ["bias"]},
        {**body, "classes": {"divider": {"weights": [0.0] * 5, "publish_threshold": 0.2}}},
        {**body, "classes": {"divider": {"weights": [float("nan")] * 6, "publish_threshold": 0.2}}},
        {**body, "classes": {"divider": {"weights": [0.0] * 6, "publish_threshold": 1.5}}},
        {**body, "classes": {"lane": {"weights": [0.0] * 6, "publish_threshold": 0.2}}},
    ):
        with pytest.raises(ValueError):
            ConfidenceModel.from_json(json.dumps(bad))


def test_a_file_fitted_for_another_model_is_ignored(tmp_path: Path) -> None:
    onnx = tmp_path / "gnmap-x.onnx"
    path = confidence_path(onnx)
    assert path == tmp_path / "gnmap-x.confidence.json"
    assert load_confidence(path, "vote|vectorize/3") is None  # no file
    path.write_text(model().to_json())
    assert load_confidence(path, "vote|vectorize/3") is not None
    assert load_confidence(path, "vote|vectorize/2") is None
