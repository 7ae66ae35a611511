"""Model cards (pipeline/fusion/model_card.py): written next to the model, read back, and the sha256 gate."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import pytest

from pipeline.fusion.model_card import (
    CARD_FORMAT,
    ModelCard,
    ModelIntegrityError,
    card_path,
    load_verified_model,
    read_card,
    sha256_hex,
    update_card_quality,
    write_card,
)

MODEL_BYTES = b"\x08\x07onnx-ish bytes"


@pytest.fixture
def model(tmp_path: Path) -> Path:
    path = tmp_path / "gnmap-test.onnx"
    path.write_bytes(MODEL_BYTES)
    return path


def test_card_path_replaces_the_suffix() -> None:
    assert card_path("models/shipped/gnmap.onnx") == Path("models/shipped/gnmap.card.json")


def test_write_read_round_trip_and_verified_load(model: Path) -> None:
    when = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
    card = write_card(model, {"preset": "tiny"}, {"maps": ["procedural"]}, seed=3, duration_s=1.5, created_at=when)
    assert card.sha256 == sha256_hex(MODEL_BYTES) and card.model_file == model.name
    assert card.created_at == "2026-01-02T03:04:05+00:00" and card.format == CARD_FORMAT
    assert read_card(model) == card
    data, loaded = load_verified_model(model)
    assert data == MODEL_BYTES and loaded == card
    assert sorted(p.name for p in model.parent.iterdir()) == ["gnmap-test.card.json", "gnmap-test.onnx"]


def test_update_quality_keeps_the_hash(model: Path) -> None:
    write_card(model, {}, "procedural", seed=0, duration_s=0.0)
    card = update_card_quality(model, {"karlsruhe-A": {"F1": 74.3}})
    assert read_card(model).quality == {"karlsruhe-A": {"F1": 74.3}} and card.sha256 == sha256_hex(MODEL_BYTES)


def test_a_changed_model_file_is_refused(model: Path) -> None:
    write_card(model, {}, "procedural", seed=0, duration_s=0.0)
    model.write_bytes(MODEL_BYTES + b"!")
    with pytest.raises(ModelIntegrityError, match="does not match") as info:
        load_verified_model(model)
    assert info.value.expected_sha256 == sha256_hex(MODEL_BYTES)
    assert info.value.actual_sha256 == sha256_hex(MODEL_BYTES + b"!")


def test_a_missing_card_is_refused(model: Path) -> None:
    with pytest.raises(ModelIntegrityError, match="no model card"):
        load_verified_model(model)


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        ({"format": "other/1"}, "not a gnmap-model-card/1"),
        ({"surprise": 1}, "unknown model card fields"),
        ({"sha256": "ABC"}, "64 lowercase hex"),
        ({"seed": None}, "invalid model card"),  # None: the field is removed
    ],
)
def test_a_bad_card_is_refused(model: Path, edit: dict[str, object], reason: str) -> None:
    write_card(model, {}, "procedural", seed=0, duration_s=0.0)
    data = json.loads(card_path(model).read_text())
    data.update(edit)
    data = {k: v for k, v in data.items() if v is not None}
    card_path(model).write_text(json.dumps(data))
    with pytest.raises(ModelIntegrityError, match=reason):
        read_card(model)
    with pytest.raises(ValueError, match=reason):
        ModelCard.from_json(json.dumps(data))
