"""Re-export from an ONNX file's own weights: both layouts are read, parity is checked, and the
shipped files' cards and confidence models follow the new file."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import onnx
import pytest
import torch

import models.export as export_module
from models.config import PRESETS
from models.export import export_onnx
from models.gnmap_net import GNMapNet, unpatchify
from models.reexport import PRETRAINING_ONLY, model_from_onnx, reexport, replace_with_reexport, state_dict_from_onnx
from pipeline.fusion.confidence import confidence_path
from pipeline.fusion.model_card import load_verified_model, read_card, write_card

CFG = PRESETS["tiny"]
PARITY_ATOL = 1e-5  # the same function in another graph: float rounding only


def _random_model() -> GNMapNet:
    """Every parameter random (no zero or one left from init): a weight read from the wrong place
    would show."""
    torch.manual_seed(0)
    model = GNMapNet(CFG).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn_like(p) * 0.05)
    return model


def _inference_state(model: GNMapNet) -> dict[str, torch.Tensor]:
    return {k: v for k, v in model.state_dict().items() if not k.startswith(PRETRAINING_ONLY)}


def _assert_same_weights(got: dict[str, torch.Tensor], model: GNMapNet) -> None:
    expected = _inference_state(model)
    assert sorted(got) == sorted(expected)
    for k, v in expected.items():
        assert torch.equal(got[k], v), k  # copied bits, not recomputed


def test_weights_read_back_from_the_current_layout(tmp_path: Path) -> None:
    model = _random_model()
    path = export_onnx(model, CFG, tmp_path / "m.onnx")
    _assert_same_weights(state_dict_from_onnx(onnx.load(str(path)), CFG), model)


def _export_old_layout(model: GNMapNet, path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Export as files were before docs/model.md's "Inference graph": the patch head through
    ``unpatchify`` and the exporter's constant folding (linear weights transposed and renamed)."""
    original = torch.onnx.export

    def folded(*args: object, **kwargs: object) -> object:
        return original(*args, **{**kwargs, "optimize": True})  # type: ignore[arg-type]

    def old_patch_head(self: GNMapNet, decoded: torch.Tensor) -> torch.Tensor:
        g = self.config.grid_size
        return unpatchify(self.seg_head(decoded), self.config.patch_size_px, g, g)

    with monkeypatch.context() as patch:
        patch.setattr(export_module.torch.onnx, "export", folded)
        patch.setattr(GNMapNet, "coarse_logits", old_patch_head)
        return export_onnx(model, CFG, path)


def test_weights_read_back_from_the_folded_layout_of_older_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = _random_model()
    proto = onnx.load(str(_export_old_layout(model, tmp_path / "old.onnx", monkeypatch)))
    assert "model.seg_head.weight" not in {i.name for i in proto.graph.initializer}  # really folded
    _assert_same_weights(state_dict_from_onnx(proto, CFG), model)


def test_reexport_keeps_the_function(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = _random_model()
    old = _export_old_layout(model, tmp_path / "old.onnx", monkeypatch)
    report = reexport(old, tmp_path / "new.onnx")
    assert report.parity_max_abs <= PARITY_ATOL
    assert old.read_bytes() != (tmp_path / "new.onnx").read_bytes()  # another graph, the same function
    _assert_same_weights(_inference_state(model_from_onnx(tmp_path / "new.onnx")), model)


def test_a_graph_of_another_architecture_is_refused(tmp_path: Path) -> None:
    path = export_onnx(_random_model(), CFG, tmp_path / "m.onnx")
    wider = dataclasses.replace(CFG, refine_channels=CFG.refine_channels * 2)
    with pytest.raises(ValueError, match="other shapes"):
        state_dict_from_onnx(onnx.load(str(path)), wider)
    proto = onnx.load(str(path))
    kept = [i for i in proto.graph.initializer if i.name != "model.refiner.conv2.weight"]
    del proto.graph.initializer[:]
    proto.graph.initializer.extend(kept)
    with pytest.raises(ValueError, match="lacks 1 weights"):
        state_dict_from_onnx(proto, CFG)


def test_a_reexport_that_changes_the_function_is_refused(tmp_path: Path) -> None:
    old = export_onnx(_random_model(), CFG, tmp_path / "old.onnx")
    with pytest.raises(ValueError, match="differs"):
        reexport(old, tmp_path / "new.onnx", tolerance=-1.0)  # no parity passes a negative bound
    assert not (tmp_path / "new.onnx").exists()


def test_replace_with_reexport_moves_card_and_confidence_to_the_new_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _export_old_layout(_random_model(), tmp_path / "gnmap-x.onnx", monkeypatch)
    old_card = write_card(path, CFG.to_dict(), "random weights", seed=0, duration_s=1.0, quality={"f1": 0.5})
    shipped_conf = Path("models/shipped/gnmap-default.confidence.json")
    conf = json.loads(shipped_conf.read_text())
    conf["calibrates"] = conf["calibrates"].split(":")[0] + f":{old_card.sha256}|vectorize/3"
    confidence_path(path).write_text(json.dumps(conf))
    report = replace_with_reexport(path)
    _, card = load_verified_model(path)  # the card vouches for the new bytes
    assert card.sha256 != old_card.sha256
    assert card.quality == old_card.quality and card.seed == old_card.seed
    assert card.export["reexported_from"] == old_card.sha256
    assert card.export["parity_max_abs"] == report.parity_max_abs <= PARITY_ATOL
    assert json.loads(confidence_path(path).read_text())["calibrates"] == f"gnmap:{card.sha256}|vectorize/3"
    assert not list(tmp_path.glob("*.reexport.onnx"))
    again = replace_with_reexport(path)  # the current exporter is deterministic: same bytes
    assert read_card(path).sha256 == card.sha256 and again.parity_max_abs == 0.0


def test_the_shipped_models_were_reexported_with_parity() -> None:
    """The shipped files' cards record the re-export and its parity with the trained export."""
    for stem in ("gnmap-default", "gnmap-default-nopretrain"):
        card = read_card(Path("models/shipped") / f"{stem}.onnx")
        assert card.export["opset"] == export_module.EXPORT_OPSET
        assert card.export["parity_max_abs"] <= PARITY_ATOL


def test_copying_a_shipped_model_reads_its_weights(tmp_path: Path) -> None:
    shutil.copy("models/shipped/gnmap-default.onnx", tmp_path / "m.onnx")
    net = model_from_onnx(tmp_path / "m.onnx")
    assert net.config.embed_dim > 0 and not net.training
