"""Model cards: the JSON record next to every shipped ONNX model, and integrity-checked loading.

The card of ``models/shipped/gnmap.onnx`` is ``models/shipped/gnmap.card.json`` (the model's
suffix replaced by ``.card.json``). It records the config, what the model was trained on, the
seed, training duration, a quality table and the SHA-256 of the ONNX file. Production loads a
model only through :func:`load_verified_model`, which refuses a file whose hash differs from its
card's. No torch here.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any

from pipeline.core.files import atomic_write

CARD_FORMAT = "gnmap-model-card/1"
CARD_SUFFIX = ".card.json"


class ModelIntegrityError(RuntimeError):
    """A model file does not match its card (or has none): it must not be used."""

    def __init__(self, message: str, expected_sha256: str | None = None, actual_sha256: str | None = None) -> None:
        super().__init__(message)
        self.expected_sha256 = expected_sha256
        self.actual_sha256 = actual_sha256


@dataclass(frozen=True, slots=True)
class ModelCard:
    """What is known about one trained model file.

    Attributes:
        model_file: the model's file name (relative to the card's directory).
        sha256: hex SHA-256 of the model file's bytes.
        config: the model config as a JSON dict (``GNMapConfig.to_dict()``).
        training_data: free-form description of the training data (maps, tours, tiles, seeds).
        seed: the training seed.
        duration_s: wall-clock training time, seconds.
        quality: free-form quality table, e.g. ``{"val": {"f1": 0.74, "miou": 0.61}}``.
        created_at: ISO-8601 UTC time the card was written.
        format: card format tag.
        export: how the file was re-exported from an earlier one, if it was (``models/reexport.py``:
            the old file's sha256, the opset, the parity with the old file and when); empty for a
            file as training exported it.
    """

    model_file: str
    sha256: str
    config: dict[str, Any]
    training_data: dict[str, Any] | str
    seed: int
    duration_s: float
    quality: dict[str, Any] = field(default_factory=dict)
    created_at: str = ""
    format: str = CARD_FORMAT
    export: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> ModelCard:
        """Parse and validate a card; raises ``ValueError`` on a foreign format or bad fields."""
        data = json.loads(text)
        if not isinstance(data, dict) or data.get("format") != CARD_FORMAT:
            raise ValueError(f"not a {CARD_FORMAT} model card")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown model card fields: {sorted(unknown)}")
        try:
            card = cls(**data)
        except TypeError as exc:  # missing required fields
            raise ValueError(f"invalid model card: {exc}") from None
        sha = card.sha256
        if not isinstance(sha, str) or len(sha) != 64 or any(ch not in "0123456789abcdef" for ch in sha):
            raise ValueError("model card sha256 must be 64 lowercase hex digits")
        return card


def shipped_models_dir() -> Path:
    """``models/shipped`` inside the installed ``models`` package (its ``__init__`` imports nothing):
    the shipped models, their cards and confidence models."""
    return Path(str(resources.files("models"))) / "shipped"


def card_path(model_path: str | os.PathLike[str]) -> Path:
    """``<dir>/<stem>.card.json`` for ``<dir>/<stem>.onnx``."""
    p = Path(model_path)
    return p.with_name(p.stem + CARD_SUFFIX)


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def write_card(
    model_path: str | os.PathLike[str],
    config: dict[str, Any],
    training_data: dict[str, Any] | str,
    seed: int,
    duration_s: float,
    quality: dict[str, Any] | None = None,
    created_at: datetime | None = None,
) -> ModelCard:
    """Hash the model file and write its card atomically next to it; returns the card."""
    model = Path(model_path)
    when = (created_at or datetime.now(UTC)).astimezone(UTC)
    card = ModelCard(
        model_file=model.name,
        sha256=sha256_hex(model.read_bytes()),
        config=dict(config),
        training_data=training_data,
        seed=int(seed),
        duration_s=float(duration_s),
        quality=dict(quality or {}),
        created_at=when.isoformat(timespec="seconds"),
    )
    _write_atomically(card, card_path(model))
    return card


def update_card_quality(model_path: str | os.PathLike[str], quality: dict[str, Any]) -> ModelCard:
    """Record a model's measured quality table in its card (the model file, and so its sha256, is
    untouched; the card is rewritten atomically)."""
    card = dataclasses.replace(read_card(model_path), quality=dict(quality))
    _write_atomically(card, card_path(model_path))
    return card


def _write_atomically(card: ModelCard, target: Path) -> None:
    with atomic_write(target) as tmp:
        tmp.write_text(card.to_json() + "\n", encoding="utf-8")


def read_card(model_path: str | os.PathLike[str]) -> ModelCard:
    """The card next to a model; :class:`ModelIntegrityError` when it is missing or unreadable."""
    path = card_path(model_path)
    try:
        return ModelCard.from_json(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ModelIntegrityError(f"{model_path}: no model card at {path}; refusing an unverified model") from None
    except ValueError as exc:
        raise ModelIntegrityError(f"{path}: {exc}") from None


def load_verified_model(model_path: str | os.PathLike[str]) -> tuple[bytes, ModelCard]:
    """Read a model file and its card; refuse (:class:`ModelIntegrityError`) on a hash mismatch.

    The bytes returned are exactly the bytes hashed, so pass them (not the path) to the runtime.
    """
    card = read_card(model_path)
    data = Path(model_path).read_bytes()
    actual = sha256_hex(data)
    if actual != card.sha256:
        raise ModelIntegrityError(
            f"{model_path}: sha256 {actual} does not match its model card's {card.sha256}; refusing to load",
            expected_sha256=card.sha256,
            actual_sha256=actual,
        )
    return data, card
