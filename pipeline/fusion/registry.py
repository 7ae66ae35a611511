"""Fusion methods by name, for the service: ``gnmap`` (the shipped ONNX model), ``gmm``, ``vote``.

Which models run. A model's card vouches for its file (the card's sha256), but both lie in one
folder: whoever can replace the model can rewrite its card. So a model runs only if its sha256
is pinned here, in the package's code (:data:`PINNED_MODEL_SHA256`, the shipped models), or was
approved by an operator into the database (``gnmap models approve PATH``). A command checks
this once (:func:`resolve_method`) and hands the tasks a *method spec*, ``gnmap?sha256=HEX``
(the shipped default, found by each worker in its own installation) or ``gnmap?model=PATH&
sha256=HEX``: every worker refuses a file whose sha256 is not that one, and the release refuses
to start for a hash that is neither pinned nor approved (a spec forged through the Prefect API).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlencode

from pipeline.change.config import FreshnessConfig
from pipeline.core.elements import Category
from pipeline.fusion.base import FusionMethod
from pipeline.fusion.confidence import ConfidenceModel, classic_confidence_path, load_confidence
from pipeline.fusion.vote import VoteFusion
from pipeline.vectorize.config import VECTORIZER_VERSION

if TYPE_CHECKING:
    from pipeline.fusion.gmm import GMMFusion

METHODS = ("gnmap", "gmm", "vote")


@dataclass(frozen=True, slots=True)
class MethodChoice:
    method: FusionMethod
    key: str  #: cache key: name, model sha256 (neural), vectorizer version
    model: dict[str, Any] | None  #: {"sha256", "name", "card"} for the neural method

    def publish_thresholds(self) -> dict[Category, float]:
        """The method's publish threshold per category (none without a confidence model)."""
        return self.method.confidence.thresholds() if self.method.confidence is not None else {}


def make_method(name: str, model_path: Path | None = None) -> MethodChoice:
    """The named method; ``gnmap`` loads (and hash-checks) the given or shipped default model."""
    if name in ("vote", "gmm"):
        method = classic_method(name)
        return MethodChoice(method, _cache_key(classic_calibration_key(name), method.confidence), None)
    if name == "gnmap":
        from pipeline.fusion.neural import OnnxFusion, default_model_path

        path = model_path or default_model_path()
        if path is None:
            raise FileNotFoundError(
                "no trained model in models/shipped/ (gnmap-default.onnx): the default method needs it;"
                " reinstall, train one (gnmap train), or choose a classic fusion explicitly (--method vote)"
            )
        fusion = OnnxFusion(path)  # one read: the bytes hashed are the bytes the runtime runs
        card = fusion.card
        info = {"sha256": card.sha256, "name": Path(path).stem, "card": json.loads(card.to_json())}
        if fusion.confidence is not None:
            info["confidence"] = fusion.confidence.digest
        return MethodChoice(fusion, _cache_key(fusion.calibration_key, fusion.confidence), info)
    raise ValueError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")


def _cache_key(calibration_key: str, confidence: ConfidenceModel | None) -> str:
    """A tile fusion's cache key: the method's calibration key and, with a confidence model, its
    digest (new weights or thresholds change every tile's output)."""
    return calibration_key if confidence is None else f"{calibration_key}|confidence:{confidence.digest}"


def fusion_key(method_key: str, freshness: FreshnessConfig) -> str:
    """A tile fusion's cache key in a region, the one home of it: the method's key
    (:attr:`MethodChoice.key`: its calibration key with the vectorizer version, its confidence
    model's digest) and the region's age rule. A cached fusion is reused only under the same key."""
    return f"{method_key}|age:{freshness.digest()}"


def classic_calibration_key(name: str) -> str:
    """What a confidence model fitted for ``vote`` or ``gmm`` says it calibrates."""
    return f"{name}|{VECTORIZER_VERSION}"


def classic_method(name: str, calibrated: bool = True) -> VoteFusion | GMMFusion:
    """``vote`` or ``gmm`` with its shipped confidence model, if one was fitted for this
    vectorizer (``calibrated=False``: raw scores, to fit one)."""
    confidence = load_confidence(classic_confidence_path(name), classic_calibration_key(name)) if calibrated else None
    if name == "vote":
        return VoteFusion(confidence=confidence)
    if name == "gmm":
        from pipeline.fusion.gmm import GMMFusion  # scikit-learn: loaded only for the GMM baseline

        return GMMFusion(confidence=confidence)
    raise ValueError(f"{name!r} is not a classic method (vote, gmm)")


#: sha256 of each model shipped in ``models/shipped/`` (a test fails when a shipped file and
#: its pin differ: a retrained model is pinned here in the same commit).
PINNED_MODEL_SHA256 = {
    "gnmap-default": "145bf39a9a65522dd9e29f921007d02ae136520bc253272572509775dbc640df",
    "gnmap-default-nopretrain": "a65b59a5de166570e1734c214d6d4e2cad38024792d233e3eca9401a298a4187",
    "gnmap-lean": "3864616932886bde38ffd493db16f8a206c9c1e1e26b6eef1795a0e26e8ce6f5",
}


#: The digest of each shipped model's confidence model (``models/shipped/NAME.confidence.json``,
#: :attr:`~pipeline.fusion.confidence.ConfidenceModel.digest`: its weights and publish
#: thresholds). It decides what is published as much as the model does, so a pinned model runs
#: only with its pinned confidence model (a copy of the shipped file beside another one is not
#: the shipped method). Refit in the same commit as the file.
PINNED_CONFIDENCE_DIGEST = {
    "gnmap-default": "a901db05f9760753",
    "gnmap-default-nopretrain": "09978dfde1289d37",
    "gnmap-lean": "c2facec890db2bb4",
}


def pinned_models() -> dict[str, str | None]:
    """sha256 -> confidence digest of every pinned model."""
    return {sha: PINNED_CONFIDENCE_DIGEST.get(name) for name, sha in PINNED_MODEL_SHA256.items()}


class UntrustedModelError(ValueError):
    """A model whose sha256 is neither pinned in the package nor approved in the database, or a
    file that changed after the command approved it."""


def method_spec(
    name: str, model_path: Path | None = None, sha256: str | None = None, confidence: str | None = None
) -> str:
    """The text that names a method and, for ``gnmap``, its model's sha256 and its confidence
    model's digest (as trusted when the run started) and, unless it is the shipped default (which
    each worker finds in its own installation), the model file."""
    pairs = (
        ("model", str(model_path) if model_path else ""),
        ("sha256", sha256 or ""),
        ("confidence", confidence or ""),
    )
    fields = {k: v for k, v in pairs if v}
    return f"{name}?{urlencode(fields)}" if fields else name


def parse_method_spec(spec: str) -> tuple[str, Path | None, str | None]:
    """(name, model path, sha256) of a :func:`method_spec`."""
    name, _, query = spec.partition("?")
    if not query:
        return name, None, None
    fields = parse_qs(query)
    path = fields.get("model", [""])[0]
    return name, Path(path) if path else None, fields.get("sha256", [""])[0] or None


def spec_confidence(spec: str) -> str | None:
    """The confidence digest a :func:`method_spec` names (None: none)."""
    _, _, query = spec.partition("?")
    return parse_qs(query).get("confidence", [""])[0] or None if query else None


def method_name(spec: str) -> str:
    """The method's name in a spec (what a release records; its model is recorded beside it)."""
    return parse_method_spec(spec)[0]


@lru_cache(maxsize=8)
def cached_method(spec: str) -> MethodChoice:
    """The method of a :func:`method_spec`, once per process: tile tasks reuse the loaded ONNX
    Runtime session (loading and hash-checking the model costs about as much as fusing a batch
    of tiles). ``gnmap`` without a model is the shipped default, which must be pinned; with a
    sha256, the model (the given file, or the default) must still have that sha256. Which
    hashes an operator approved is checked where the release starts
    (:func:`service.releases.start_release`), not here.

    Raises:
        UntrustedModelError: as above.
    """
    name, path, sha256 = parse_method_spec(spec)
    choice = make_method(name, path)
    if choice.model is not None:
        actual, digest = choice.model["sha256"], choice.model.get("confidence")
        if sha256 is None and not model_is_trusted(actual, digest, {}):
            raise UntrustedModelError(_untrusted(path or "the shipped model", actual, digest))
        if sha256 is not None and actual != sha256:
            raise UntrustedModelError(f"{path}: sha256 {actual} is not {sha256}, approved when the run started")
        if sha256 is not None and digest != spec_confidence(spec):
            raise UntrustedModelError(
                f"{path}: its confidence model ({digest or 'none'}) is not the one trusted when the run started"
                f" ({spec_confidence(spec) or 'none'})"
            )
    return choice


def _untrusted(path: object, sha256: str, confidence: str | None) -> str:
    beside = f"with confidence model {confidence}" if confidence else "without a confidence model"
    return (
        f"{path}: model sha256 {sha256} {beside} is neither pinned in this package nor approved in the"
        " database; approve it with `gnmap models approve PATH` if you trust it (the approval covers the"
        " model and the confidence model beside it)"
    )


#: The service's method when none is configured: the shipped model. Never a silent fallback to a
#: classic fusion: a missing or unloadable model fails the command (issue 13), because a
#: ``vote`` release published in its place has far fewer features and nobody would notice.
DEFAULT_METHOD = "gnmap"


def resolve_method(
    name: str | None, model_path: Path | None = None, approved: Mapping[str, str | None] | None = None
) -> str:
    """The configured method as a :func:`method_spec` (``DEFAULT_METHOD`` when ``None``), loaded
    once here so that a missing, corrupt or untrusted model stops the command before any flow
    runs, with the reason. ``model_path``: a model other than the shipped default (``--model``);
    ``approved``: the models an operator approved, sha256 -> confidence digest (the database's).

    Raises:
        FileNotFoundError: no model file.
        ValueError: a model for a classic method; :class:`UntrustedModelError`;
            :class:`~pipeline.fusion.model_card.ModelIntegrityError` (file and card disagree).
    """
    method = name or DEFAULT_METHOD
    if method != "gnmap":
        if model_path is not None:
            raise ValueError(f"--model is for the gnmap method, not {method!r}")
        cached_method(method)
        return method
    from pipeline.fusion.neural import default_model_path

    path = model_path or default_model_path()
    if path is None:
        make_method(method)  # raises FileNotFoundError with the reason
        raise AssertionError("unreachable")
    if not Path(path).exists():
        raise FileNotFoundError(f"no model file {path}")
    loaded = make_method(method, Path(path)).model  # hash-checked against its card
    assert loaded is not None
    sha, digest = loaded["sha256"], loaded.get("confidence")
    if not model_is_trusted(sha, digest, approved or {}):
        raise UntrustedModelError(_untrusted(path, sha, digest))
    spec = method_spec(method, Path(path).resolve() if model_path is not None else None, sha, digest)
    cached_method(spec)
    return spec


def model_is_trusted(sha256: str, confidence: str | None, approved: Mapping[str, str | None]) -> bool:
    """The model with this confidence model (its digest; None: none) is pinned in the package or
    approved by an operator (``approved``: sha256 -> the confidence digest approved with it)."""
    pinned = pinned_models()
    in_package = sha256 in pinned and pinned[sha256] == confidence
    return in_package or (sha256 in approved and approved[sha256] == confidence)
