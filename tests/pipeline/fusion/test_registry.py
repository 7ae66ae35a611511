"""Fusion methods by name (pipeline/fusion/registry.py): the service's tile-fusion cache keys."""

from __future__ import annotations

import pytest

from pipeline.fusion.model_card import read_card
from pipeline.fusion.neural import default_model_path
from pipeline.fusion.registry import make_method
from pipeline.vectorize.config import VECTORIZER_VERSION

#: ``tile_fusions.method_key`` is a VARCHAR(120) (db/models.py).
KEY_COLUMN_LENGTH = 120


def test_classic_keys_carry_the_vectorizer_version_and_their_confidence_model() -> None:
    for name in ("vote", "gmm"):
        choice = make_method(name)
        confidence = choice.method.confidence
        suffix = "" if confidence is None else f"|confidence:{confidence.digest}"
        assert choice.key == f"{name}|{VECTORIZER_VERSION}{suffix}"
        assert len(choice.key) <= KEY_COLUMN_LENGTH


def test_model_key_carries_its_sha256_and_the_vectorizer_version() -> None:
    path = default_model_path()
    if path is None:
        pytest.skip("no model shipped")
    choice = make_method("gnmap", path)
    base = f"gnmap:{read_card(path).sha256}|{VECTORIZER_VERSION}"
    confidence = choice.method.confidence
    # a new confidence model (weights or thresholds) changes every tile's output: a new key
    assert choice.key == (base if confidence is None else f"{base}|confidence:{confidence.digest}")
    assert len(choice.key) <= KEY_COLUMN_LENGTH
    assert choice.model is not None and choice.model["sha256"] == read_card(path).sha256


def test_unknown_method_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown method"):
        make_method("kriging")


def test_a_classic_method_takes_its_shipped_confidence_model(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from pipeline.core.elements import Category
    from pipeline.fusion import registry
    from pipeline.fusion.confidence import FEATURES, ClassCalibration, ConfidenceModel

    weights = tuple(1.0 if f == "logit_score" else 0.0 for f in FEATURES)
    fitted = ConfidenceModel(f"vote|{VECTORIZER_VERSION}", {Category.DIVIDER: ClassCalibration(weights, 0.4)})
    monkeypatch.setattr(registry, "classic_confidence_path", lambda name: tmp_path / f"{name}.confidence.json")
    assert registry.make_method("vote").method.confidence is None  # no file: raw scores
    (tmp_path / "vote.confidence.json").write_text(fitted.to_json())
    choice = registry.make_method("vote")
    assert choice.method.confidence is not None and choice.publish_thresholds() == {Category.DIVIDER: 0.4}
    assert choice.key == f"vote|{VECTORIZER_VERSION}|confidence:{fitted.digest}"
    assert registry.classic_method("vote", calibrated=False).confidence is None
    assert registry.make_method("gmm").method.confidence is None  # fitted for vote only
