"""The models allowed to run in a database: pinned in the package, or approved by an operator
(:mod:`pipeline.fusion.registry` says why both are needed)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from pipeline.fusion.model_card import ModelCard, load_verified_model
from pipeline.fusion.registry import PINNED_MODEL_SHA256


@dataclass(frozen=True, slots=True)
class ModelListing:
    """One model as ``gnmap models`` lists it; ``approved_at`` is None for a pinned one."""

    sha256: str
    name: str
    pinned: bool
    approved_at: datetime | None


def approved_hashes(sessions: sessionmaker[Session]) -> set[str]:
    """The sha256 of every model an operator approved in this database."""
    with sessions() as session:
        return q.approved_model_hashes(session)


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
    """Approve the ONNX model at ``path``, whose card must match the file. Returns its card."""
    _, card = load_verified_model(path)
    with sessions.begin() as session:
        q.approve_model_version(session, card.sha256, path.stem[:200], json.loads(card.to_json()))
    return card
