"""ONNX export: parity with PyTorch, dynamic batch / tour axes, config metadata."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import onnx
import onnxruntime as ort
import pytest
import torch

from models.config import PRESETS, GNMapConfig
from models.export import CONFIG_METADATA_KEY, check_parity, export_onnx, read_onnx_config
from models.gnmap_net import GNMapNet

CFG = PRESETS["tiny"]
PARITY_ATOL = 1e-4  # max |p_onnx - p_torch| on probabilities


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[GNMapNet, Path]:
    torch.manual_seed(0)
    model = GNMapNet(CFG)
    # perturb the zero-initialised refiner output so the refinement path is part of the parity check
    with torch.no_grad():
        model.refiner.out.weight.normal_(std=0.1)
    path = export_onnx(model, CFG, tmp_path_factory.mktemp("onnx") / "gnmap.onnx")
    return model, path


@pytest.mark.parametrize("batch", [1, 2])
def test_parity_for_several_tour_counts(exported: tuple[GNMapNet, Path], batch: int) -> None:
    model, path = exported
    assert check_parity(model, path, n_tours_list=(1, 3, 7), batch=batch) < PARITY_ATOL


def test_parity_beyond_the_example_sizes(exported: tuple[GNMapNet, Path]) -> None:
    model, path = exported
    assert check_parity(model, path, n_tours_list=(16,), batch=3) < PARITY_ATOL


def test_graph_signature_is_dynamic_in_batch_and_tours(exported: tuple[GNMapNet, Path]) -> None:
    _, path = exported
    proto = onnx.load(str(path))
    dims = {
        v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
        for v in [*proto.graph.input, *proto.graph.output]
    }
    H = CFG.image_size_px
    assert list(dims) == ["tours", "tour_mask", "probs"]
    assert isinstance(dims["tours"][0], str) and isinstance(dims["tours"][1], str)
    assert dims["tours"][2:] == [4, H, H]
    assert dims["tour_mask"] == dims["tours"][:2]
    assert dims["probs"][1:] == [CFG.num_classes, H, H]
    assert not any(init.data_location == onnx.TensorProto.EXTERNAL for init in proto.graph.initializer)


def test_parity_without_the_consensus_refiner(tmp_path: Path) -> None:
    config = dataclasses.replace(CFG, consensus_refiner=False)
    torch.manual_seed(0)
    model = GNMapNet(config)
    path = export_onnx(model, config, tmp_path / "paper-head.onnx")
    assert read_onnx_config(path) == config
    assert check_parity(model, path, n_tours_list=(1, 4), batch=2) < PARITY_ATOL


def test_parity_of_the_lean_path(tmp_path: Path) -> None:
    config = dataclasses.replace(CFG, stem_stride=4, cnn_channels=CFG.cnn_channels[1:], refine_depth=1)
    torch.manual_seed(0)
    model = GNMapNet(config)
    with torch.no_grad():
        model.refiner.out.weight.normal_(std=0.1)
    path = export_onnx(model, config, tmp_path / "lean.onnx")
    assert read_onnx_config(path) == config
    assert check_parity(model, path, n_tours_list=(1, 4), batch=2) < PARITY_ATOL


def test_export_leaves_the_callers_model_alone(exported: tuple[GNMapNet, Path]) -> None:
    model, _ = exported
    assert model.training  # exported from a copy in eval mode
    assert next(model.parameters()).device.type == "cpu"


def test_config_metadata_roundtrip(exported: tuple[GNMapNet, Path]) -> None:
    _, path = exported
    assert read_onnx_config(path) == CFG
    meta = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).get_modelmeta()
    assert GNMapConfig.from_json(meta.custom_metadata_map[CONFIG_METADATA_KEY]) == CFG


def test_export_refuses_a_config_that_is_not_the_models(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not match"):
        export_onnx(GNMapNet(CFG), dataclasses.replace(CFG, lr=0.5), tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists()


def test_read_config_of_a_foreign_onnx_file(tmp_path: Path) -> None:
    graph = onnx.helper.make_graph(
        [onnx.helper.make_node("Identity", ["x"], ["y"])],
        "g",
        [onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])],
        [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])],
    )
    onnx.save(onnx.helper.make_model(graph), tmp_path / "foreign.onnx")
    with pytest.raises(ValueError, match="gnmap_config"):
        read_onnx_config(tmp_path / "foreign.onnx")


def test_class_softmax_equals_torch_softmax_even_for_huge_logits() -> None:
    from models.export import class_softmax

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 4, 5, 6, generator=g) * 30.0
    logits[0, :, 0, 0] = torch.tensor([1e4, -1e4, 0.0, 1e4])  # exp would overflow without the max
    got = class_softmax(logits)
    assert torch.allclose(got, torch.softmax(logits, dim=1), atol=1e-6, rtol=0.0)
    assert torch.allclose(got.sum(dim=1), torch.ones(2, 5, 6), atol=1e-6)


def test_graph_has_one_attention_node_per_block_and_no_class_axis_softmax(exported: tuple[GNMapNet, Path]) -> None:
    """The faster graph (docs/model.md, "Inference graph"): opset-23 attention, written-out softmax."""
    from models.export import EXPORT_OPSET

    proto = onnx.load(str(exported[1]))
    ops = [n.op_type for n in proto.graph.node]
    assert {o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")} == {EXPORT_OPSET}
    assert ops.count("Attention") == CFG.encoder_depth + CFG.decoder_depth
    assert "Softmax" not in ops


def test_export_keeps_no_source_paths_so_its_bytes_follow_the_graph(exported: tuple[GNMapNet, Path]) -> None:
    """The exporter's per-node stack traces (paths and line numbers of this checkout) are dropped;
    the module path of each op stays."""
    from models.export import STACK_TRACE_KEY

    raw = exported[1].read_bytes()
    assert str(Path(__file__).resolve().parents[2]).encode() not in raw
    keys = {p.key for n in onnx.load(str(exported[1])).graph.node for p in n.metadata_props}
    assert STACK_TRACE_KEY not in keys
    assert "namespace" in keys
