"""The models allowed to run in a database: pinned in the package, or approved by an operator
(:mod:`pipeline.fusion.registry` says why both are needed)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from pipeline.fusion.model_card import ModelCard
from pipeline.fusion.registry import PINNED_MODEL_SHA256, make_method


@dataclass(frozen=True, slots=True)
class ModelListing:
    """One model as ``gnmap models`` lists it; ``approved_at`` is None for a pinned one."""

    sha256: str
    name: str
    pinned: bool
    approved_at: datetime | None


def approved_models(sessions: sessionmaker[Session]) -> dict[str, str | None]:
    """Every model an operator approved in this database: sha256 -> the digest of the confidence
    model approved with it (None: approved without one)."""
    with sessions() as session:
        return q.approved_models(session)


def model_listing(sessions: sessionmaker[Session]) -> list[ModelListing]:
    """The pinned models, then every other model this database has seen (approved or not)."""
    pinned = [ModelListing(sha, name, True, None) for name, sha in PINNED_MODEL_SHA256.items()]
    with sessions() as session:
        rows = q.list_model_versions(session)
    seen = [
        ModelListing(r.sha256, r.name, False, r.approved_at)
        for r in rows
        if r.sha256 not in PINNED_MODEL_SHA256.values()
    ]
    return pinned + seen


def approve_model(sessions: sessionmaker[Session], path: Path) -> ModelCard:
    """Approve the ONNX model at ``path``, whose card must match the file, together with the
    confidence model beside it (what decides which features are published). Returns its card."""
    from pipeline.fusion.neural import OnnxFusion

    choice = make_method("gnmap", path)  # hash-checked against its card; its confidence model as a run loads it
    assert isinstance(choice.method, OnnxFusion) and choice.model is not None
    card = choice.method.card
    with sessions.begin() as session:
        q.approve_model_version(
            session, card.sha256, path.stem[:200], choice.model["card"], choice.model.get("confidence")
        )
    return card
