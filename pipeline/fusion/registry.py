"""Fusion methods by name, for the service: ``gnmap`` (the shipped ONNX model), ``gmm``, ``vote``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from pipeline.fusion.base import FusionMethod
from pipeline.fusion.gmm import GMMFusion
from pipeline.fusion.vote import VoteFusion
from pipeline.vectorize.config import VECTORIZER_VERSION

METHODS = ("gnmap", "gmm", "vote")


@dataclass(frozen=True, slots=True)
class MethodChoice:
    method: FusionMethod
    key: str  #: cache key: name, model sha256 (neural), vectorizer version
    model: dict[str, Any] | None  #: {"sha256", "name", "card"} for the neural method


def make_method(name: str, model_path: Path | None = None) -> MethodChoice:
    """The named method; ``gnmap`` loads (and hash-checks) the given or shipped default model."""
    if name == "vote":
        return MethodChoice(VoteFusion(), f"vote|{VECTORIZER_VERSION}", None)
    if name == "gmm":
        return MethodChoice(GMMFusion(), f"gmm|{VECTORIZER_VERSION}", None)
    if name == "gnmap":
        from pipeline.fusion.model_card import load_verified_model
        from pipeline.fusion.neural import OnnxFusion, default_model_path

        path = model_path or default_model_path()
        if path is None:
            raise FileNotFoundError(
                "no trained model in models/shipped/ (gnmap-default.onnx): the default method needs it;"
                " reinstall, train one (gnmap train), or choose a classic fusion explicitly (--method vote)"
            )
        _, card = load_verified_model(path)
        fusion = OnnxFusion(path)
        info = {"sha256": card.sha256, "name": Path(path).stem, "card": json.loads(card.to_json())}
        return MethodChoice(fusion, f"gnmap:{card.sha256}|{VECTORIZER_VERSION}", info)
    raise ValueError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")


@lru_cache(maxsize=8)
def cached_method(name: str, model_path: Path | None = None) -> MethodChoice:
    """:func:`make_method`, once per process: tile tasks reuse the loaded ONNX Runtime session
    (loading and hash-checking the model costs about as much as fusing a batch of tiles)."""
    return make_method(name, model_path)


#: The service's method when none is configured: the shipped model. Never a silent fallback to a
#: classic fusion: a missing or unloadable model fails the command (issue 13), because a
#: ``vote`` release published in its place has far fewer features and nobody would notice.
DEFAULT_METHOD = "gnmap"


def resolve_method(name: str | None) -> str:
    """The configured method (``DEFAULT_METHOD`` when ``None``), loaded once here so that a
    missing or corrupt model stops the command before any flow runs, with the reason."""
    method = name or DEFAULT_METHOD
    cached_method(method)
    return method
