"""Which models run (issue 13, item 5): a replaced model with a recomputed card is refused; only
the package's pinned hashes and operator-approved ones run, and a file swapped after approval
is refused by every worker."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Iterator
from pathlib import Path

import onnx
import pytest

from pipeline.fusion import neural
from pipeline.fusion.model_card import read_card, sha256_hex, write_card
from pipeline.fusion.registry import (
    PINNED_CONFIDENCE_DIGEST,
    PINNED_MODEL_SHA256,
    UntrustedModelError,
    cached_method,
    parse_method_spec,
    resolve_method,
    spec_confidence,
)


def retrained_copy(source: Path, target: Path, note: str = "replaced") -> Path:
    """A loadable model that is not the shipped one (another doc string), with a matching card."""
    model = onnx.load(str(source))
    model.doc_string = note
    target.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(target))
    card = read_card(source)
    write_card(target, card.config, card.training_data, card.seed, card.duration_s, card.quality)
    return target


@pytest.fixture()
def shipped() -> Path:
    path = neural.default_model_path()
    if path is None:
        pytest.skip("no model shipped")
    return path


@pytest.fixture(autouse=True)
def _fresh_cache() -> Iterator[None]:
    cached_method.cache_clear()
    yield
    cached_method.cache_clear()


def test_every_shipped_model_is_pinned() -> None:
    found = {p.stem: sha256_hex(p.read_bytes()) for p in neural.shipped_models_dir().glob("*.onnx")}
    assert found == PINNED_MODEL_SHA256  # a retrained shipped model is pinned in the same commit


def test_a_replaced_default_model_with_a_recomputed_card_is_refused(
    shipped: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = tmp_path / "shipped"
    retrained_copy(shipped, folder / shipped.name)
    monkeypatch.setattr(neural, "shipped_models_dir", lambda: folder)
    with pytest.raises(UntrustedModelError, match="neither pinned"):
        resolve_method(None)
    with pytest.raises(UntrustedModelError, match="neither pinned"):
        cached_method("gnmap")  # a worker given the plain name checks the pins too


def test_an_approved_model_runs_and_a_swap_after_approval_is_refused(shipped: Path, tmp_path: Path) -> None:
    path = retrained_copy(shipped, tmp_path / "mine.onnx")
    sha = read_card(path).sha256
    with pytest.raises(UntrustedModelError):
        resolve_method("gnmap", path)
    spec = resolve_method("gnmap", path, approved={sha: None})
    assert parse_method_spec(spec) == ("gnmap", path.resolve(), sha)
    assert cached_method(spec).model["sha256"] == sha  # type: ignore[index]
    retrained_copy(shipped, path, note="swapped after approval")  # file and card replaced together
    cached_method.cache_clear()  # a worker that loads it now
    with pytest.raises(UntrustedModelError, match="approved when the run started"):
        cached_method(spec)


def test_the_shipped_model_needs_no_approval_and_a_classic_method_takes_no_model(shipped: Path) -> None:
    spec = resolve_method(None)  # no path: each worker uses its own installation's default model
    assert parse_method_spec(spec) == ("gnmap", None, PINNED_MODEL_SHA256[shipped.stem])
    assert cached_method(spec).model["sha256"] == PINNED_MODEL_SHA256[shipped.stem]  # type: ignore[index]
    assert resolve_method("vote") == "vote"
    with pytest.raises(ValueError, match="--model is for the gnmap method"):
        resolve_method("vote", shipped)


def test_a_model_copied_elsewhere_keeps_its_pin_only_with_its_confidence_model(shipped: Path, tmp_path: Path) -> None:
    from pipeline.fusion.confidence import ConfidenceModel, confidence_path

    copy = tmp_path / shipped.name
    shutil.copy(shipped, copy)
    shutil.copy(shipped.with_name(shipped.stem + ".card.json"), tmp_path)
    with pytest.raises(UntrustedModelError, match="without a confidence model"):
        resolve_method("gnmap", copy)  # it would publish every feature in the map
    shutil.copy(confidence_path(shipped), confidence_path(copy))
    spec = resolve_method("gnmap", copy)
    assert parse_method_spec(spec)[1] == copy.resolve()
    assert spec_confidence(spec) == PINNED_CONFIDENCE_DIGEST[shipped.stem]
    # issue 28, item 4: every bias 50 and every threshold 0 beside the pinned model
    conf = ConfidenceModel.from_json(confidence_path(shipped).read_text())
    tampered = dataclasses.replace(
        conf,
        classes={
            c: dataclasses.replace(cal, weights=(*cal.weights[:-1], 50.0), publish_threshold=0.0)
            for c, cal in conf.classes.items()
        },
    )
    confidence_path(copy).write_text(tampered.to_json())
    with pytest.raises(UntrustedModelError, match="neither pinned"):
        resolve_method("gnmap", copy)
    cached_method.cache_clear()
    with pytest.raises(UntrustedModelError, match="not the one trusted when the run started"):
        cached_method(spec)  # a worker of a run started before the file was changed
    approved = {PINNED_MODEL_SHA256[shipped.stem]: tampered.digest}  # an operator may approve it
    assert spec_confidence(resolve_method("gnmap", copy, approved)) == tampered.digest


def test_every_shipped_confidence_model_is_pinned() -> None:
    found = {}
    for p in neural.shipped_models_dir().glob("*.onnx"):
        fusion = neural.OnnxFusion(p)
        found[p.stem] = fusion.confidence.digest if fusion.confidence is not None else None
    assert found == PINNED_CONFIDENCE_DIGEST  # a refit confidence model is pinned in the same commit


def test_the_lean_shipped_model_runs_without_approval_with_its_calibration() -> None:
    """``--model models/shipped/gnmap-lean.onnx``: pinned, so no approval; calibrated for itself."""
    lean = neural.shipped_models_dir() / "gnmap-lean.onnx"
    spec = resolve_method("gnmap", lean)
    assert parse_method_spec(spec)[2] == PINNED_MODEL_SHA256["gnmap-lean"]
    fusion = neural.OnnxFusion(lean)
    assert fusion.confidence is not None  # its own confidence model, keyed to its sha256
    assert fusion.config["stem_stride"] == 4 and fusion.config["refine_depth"] == 1
