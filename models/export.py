"""Export the trained fusion network to ONNX for the production path, and check parity.

The ONNX graph takes ``tours`` (B, T, 4, H, W) float32 {0, 1} and ``tour_mask`` (B, T) float32
and returns ``probs`` (B, 4, H, W), the softmax over (background, ped_crossing, divider,
boundary). B and T are dynamic, H = W = ``config.image_size_px`` is fixed. The config JSON is
stored in the model's ``metadata_props`` under :data:`CONFIG_METADATA_KEY`.

Exporter: ``torch.onnx.export(..., dynamo=True, external_data=False)`` at opset
:data:`EXPORT_OPSET` with ``torch.export`` dynamic-shape hints (``Dim``) for B and T. The
example inputs use B = 2, T = 3: ``torch.export`` specialises dimensions whose example size is
1, so the example sizes must be >= 2.
"""

from __future__ import annotations

import copy
import logging
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import Tensor, nn

from models.config import GNMapConfig
from models.gnmap_net import GNMapNet
from pipeline.core.files import atomic_write

CONFIG_METADATA_KEY = "gnmap_config"
#: ONNX opset of the exported graph. From opset 23 ``scaled_dot_product_attention`` is one
#: ``Attention`` node (ONNX Runtime >= 1.23 has a CPU kernel) instead of about ten.
EXPORT_OPSET = 23
INPUT_NAMES: tuple[str, str] = ("tours", "tour_mask")
OUTPUT_NAME = "probs"


def class_softmax(logits: Tensor) -> Tensor:
    """Softmax over the class axis of (B, C, H, W) logits, written out: ``exp(x - max) / sum``.

    Equal to ``torch.softmax(logits, dim=1)`` to float rounding. ONNX's ``Softmax`` on axis 1 of
    an NCHW tensor makes ONNX Runtime transpose the whole tensor to the last axis and back around
    rows of C = 4 values; these element-wise ops stream it once and made the shipped model about
    a fifth faster (docs/model.md, "Inference graph").
    """
    e = torch.exp(logits - logits.amax(dim=1, keepdim=True))
    return e / e.sum(dim=1, keepdim=True)


class ProbabilityModel(nn.Module):
    """Wraps :class:`GNMapNet` so that its output is ``probs`` (softmax over classes)."""

    def __init__(self, model: GNMapNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, tours: Tensor, tour_mask: Tensor) -> Tensor:
        """(B, T, 4, H, W), (B, T) -> (B, C, H, W) probabilities."""
        return class_softmax(self.model(tours, tour_mask))


def example_inputs(config: GNMapConfig, batch: int, n_tours: int, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Random sparse {0, 1} tours (B, T, 4, H, W) and a tour mask (B, T) with some padding.

    Tile b has ``max(1, T - b)`` real tours, so batches > 1 exercise the padding path.
    """
    g = torch.Generator().manual_seed(seed)
    H = config.image_size_px
    tours = (torch.rand(batch, n_tours, config.in_channels, H, H, generator=g) < 0.15).float()
    real = torch.tensor([max(1, n_tours - b) for b in range(batch)])
    tour_mask = (torch.arange(n_tours)[None, :] < real[:, None]).float()
    return tours, tour_mask


def export_onnx(
    model: GNMapNet, config: GNMapConfig, path: str | os.PathLike[str], config_text: str | None = None
) -> Path:
    """Write ``model`` as a self-contained ONNX file (weights inside) with the config in its metadata.

    A CPU copy of the model is exported in eval mode (the caller's model is left as it is). Runs
    ``onnx.checker.check_model`` on the result and writes the file atomically. ``config_text``: the
    config JSON to store instead of ``config.to_json()`` (a re-export keeps its source's text, see
    ``models/reexport.py``); it must read back as ``config``.
    """
    if model.config.to_json() != config.to_json():
        raise ValueError("config does not match model.config")
    if config_text is not None and GNMapConfig.from_json(config_text) != config:
        raise ValueError("config_text does not read back as config")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    wrapper = ProbabilityModel(copy.deepcopy(model).cpu()).eval()
    batch = torch.export.Dim("batch", min=1, max=1024)
    n_tours = torch.export.Dim("n_tours", min=1, max=4096)
    dynamic_shapes = {"tours": {0: batch, 1: n_tours}, "tour_mask": {0: batch, 1: n_tours}}
    registry_log = logging.getLogger("torch.onnx._internal.exporter._registration")
    previous_level = registry_log.level
    registry_log.setLevel(logging.ERROR)  # "torchvision is not installed. Skipping torchvision::nms" etc.
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # Benign exporter chatter: both axes of one Dim are renamed once; a torch-internal deprecation.
            warnings.filterwarnings("ignore", message=r".*axis name: .* will not be used", category=UserWarning)
            warnings.filterwarnings("ignore", message=r".*LeafSpec.*", category=FutureWarning)
            program = torch.onnx.export(
                wrapper,
                example_inputs(config, batch=2, n_tours=3),
                dynamo=True,
                opset_version=EXPORT_OPSET,
                external_data=False,
                input_names=list(INPUT_NAMES),
                output_names=[OUTPUT_NAME],
                dynamic_shapes=dynamic_shapes,
                optimize=False,  # every parameter stays a named initializer (models/reexport.py)
                verbose=False,
            )
    finally:
        registry_log.setLevel(previous_level)
    proto = program.model_proto
    strip_stack_traces(proto)
    _set_metadata(proto, CONFIG_METADATA_KEY, config.to_json() if config_text is None else config_text)
    onnx.checker.check_model(proto, full_check=True)
    with atomic_write(out) as tmp:
        onnx.save_model(proto, tmp, save_as_external_data=False)
    return out


#: Node metadata the torch exporter fills with the Python stack of each op: source paths and line
#: numbers of the exporting checkout, so the file's bytes (and its pinned sha256) changed with any
#: edit under ``models/`` or another checkout path although the graph did not.
STACK_TRACE_KEY = "pkg.torch.onnx.stack_trace"


def strip_stack_traces(proto: onnx.ModelProto) -> None:
    """Drop :data:`STACK_TRACE_KEY` from every node, so an export depends on the graph only; the
    op's module path (``namespace``, ``pkg.torch.onnx.name_scopes``) stays for profiling."""
    graphs = [proto.graph, *(f for f in proto.functions)]
    while graphs:
        graph = graphs.pop()
        for node in graph.node:
            keep = [p for p in node.metadata_props if p.key != STACK_TRACE_KEY]
            del node.metadata_props[:]
            node.metadata_props.extend(keep)
            graphs.extend(a.g for a in node.attribute if a.type == onnx.AttributeProto.GRAPH)


def _set_metadata(proto: onnx.ModelProto, key: str, value: str) -> None:
    for prop in proto.metadata_props:
        if prop.key == key:
            prop.value = value
            return
    entry = proto.metadata_props.add()
    entry.key, entry.value = key, value


def config_text(proto: onnx.ModelProto, source: object = "model") -> str:
    """The config JSON stored in an exported model's metadata, verbatim (``source`` names the
    model in the error)."""
    for prop in proto.metadata_props:
        if prop.key == CONFIG_METADATA_KEY:
            return prop.value
    raise ValueError(f"{source}: no {CONFIG_METADATA_KEY!r} in the ONNX metadata")


def read_onnx_config(path: str | os.PathLike[str]) -> GNMapConfig:
    """The :class:`GNMapConfig` stored in an exported model's metadata."""
    proto = onnx.load_model(os.fspath(path), load_external_data=False)
    return GNMapConfig.from_json(config_text(proto, path))


def check_parity(
    model: GNMapNet,
    onnx_path: str | os.PathLike[str],
    n_tours_list: Sequence[int] = (1, 3, 7),
    batch: int = 2,
    seed: int = 0,
) -> float:
    """Max |p_onnx - p_torch| over probabilities, for every T in ``n_tours_list`` (CPU, float32).

    ONNX Runtime runs with ``CPUExecutionProvider``; inputs come from :func:`example_inputs`.
    """
    session = ort.InferenceSession(os.fspath(onnx_path), providers=["CPUExecutionProvider"])
    wrapper = ProbabilityModel(copy.deepcopy(model).cpu()).eval()
    worst = 0.0
    for i, n_tours in enumerate(n_tours_list):
        tours, tour_mask = example_inputs(model.config, batch, n_tours, seed=seed + i)
        with torch.no_grad():
            expected = wrapper(tours, tour_mask).numpy()
        (got,) = session.run([OUTPUT_NAME], {"tours": tours.numpy(), "tour_mask": tour_mask.numpy()})
        if got.shape != expected.shape:
            raise AssertionError(f"ONNX output shape {got.shape} != torch {expected.shape}")
        worst = max(worst, float(np.abs(got - expected).max()))
    return worst
