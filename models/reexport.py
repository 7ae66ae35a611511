"""Re-export a model with the current exporter, from the weights inside its own ONNX file.

The shipped models come without a PyTorch checkpoint, but their ONNX initializers hold every
weight that inference uses. :func:`model_from_onnx` rebuilds the :class:`GNMapNet` from them,
:func:`reexport` writes it again with :func:`models.export.export_onnx` (a faster graph of the same
function, docs/model.md "Inference graph") and measures its parity with the old file on the same
inputs: a re-export changes how the model is computed, never what it computes.

Two layouts are read. Files exported with ``optimize=False`` (the current exporter) keep every
parameter as an initializer named ``model.<state-dict key>``. Older files were exported with the
exporter's constant folding, which stores each ``nn.Linear`` weight transposed under a generated
name: it is the constant right operand of the ``MatMul`` whose result gets ``model.<linear>.bias``
added.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import numpy_helper

from models.config import GNMapConfig
from models.export import EXPORT_OPSET, INPUT_NAMES, OUTPUT_NAME, config_text, example_inputs, export_onnx
from models.gnmap_net import GNMapNet, check_weights
from pipeline.core.files import atomic_write

_PREFIX = "model."  # ProbabilityModel's attribute: the exporter names parameters model.<key>
#: State-dict entries that only pretraining uses; inference graphs do not contain them.
PRETRAINING_ONLY: tuple[str, ...] = ("mask_token", "pretrain_head.", "gt_embed.")


@dataclass(frozen=True, slots=True)
class ReexportReport:
    """What :func:`reexport` did, for the new file's card."""

    source: str
    target: str
    opset: int
    parity_max_abs: float  #: max |p_new - p_old| over probabilities on :func:`example_inputs`

    def as_dict(self) -> dict[str, object]:
        return {
            "opset": self.opset,
            "parity_max_abs": self.parity_max_abs,
        }


def state_dict_from_onnx(proto: onnx.ModelProto, config: GNMapConfig) -> dict[str, torch.Tensor]:
    """The inference weights of a :class:`GNMapNet` stored in an exported graph, by state-dict key.

    Raises ``ValueError`` when a weight that inference needs is missing or has another shape than
    ``config`` gives it (another architecture), so a partial read cannot leave random weights.
    """
    arrays = {init.name: numpy_helper.to_array(init) for init in proto.graph.initializer}
    found = {name[len(_PREFIX) :]: a for name, a in arrays.items() if name.startswith(_PREFIX)}
    producer = {out: node for node in proto.graph.node for out in node.output}
    for node in proto.graph.node:  # folded linears: MatMul(x, W^T) + model.<linear>.bias
        if node.op_type != "Add":
            continue
        bias = next((x for x in node.input if x.startswith(_PREFIX) and x.endswith(".bias")), None)
        other = next((x for x in node.input if x != bias), None)
        matmul = producer.get(other) if other is not None else None
        if bias is None or matmul is None or matmul.op_type != "MatMul" or matmul.input[1] not in arrays:
            continue
        key = bias[len(_PREFIX) : -len(".bias")] + ".weight"
        found.setdefault(key, arrays[matmul.input[1]].T)
    expected = GNMapNet(config).state_dict()
    needed = [k for k in expected if not k.startswith(PRETRAINING_ONLY)]
    check_weights(found, expected, needed, "the graph")
    return {k: torch.from_numpy(np.array(found[k], dtype=np.float32)) for k in needed}


def model_from_onnx(path: str | os.PathLike[str]) -> GNMapNet:
    """The network in an exported file (eval mode); pretraining-only parts keep their init."""
    return _model_from_proto(onnx.load_model(os.fspath(path)), path)


def _model_from_proto(proto: onnx.ModelProto, source: object) -> GNMapNet:
    config = GNMapConfig.from_json(config_text(proto, source))
    net = GNMapNet(config).eval()
    state = state_dict_from_onnx(proto, config)
    result = net.load_state_dict(state, strict=False)
    if result.unexpected_keys or any(not k.startswith(PRETRAINING_ONLY) for k in result.missing_keys):
        raise ValueError(f"state dict does not fit: {result}")  # pragma: no cover - checked above
    return net


def onnx_parity(
    old_path: str | os.PathLike[str],
    new_path: str | os.PathLike[str],
    config: GNMapConfig,
    n_tours_list: tuple[int, ...] = (1, 3, 7),
    batch: int = 2,
) -> float:
    """Max |p_new - p_old| over the probabilities of two ONNX files on the same example inputs."""
    sessions = [ort.InferenceSession(os.fspath(p), providers=["CPUExecutionProvider"]) for p in (old_path, new_path)]
    worst = 0.0
    for i, n_tours in enumerate(n_tours_list):
        tours, tour_mask = example_inputs(config, batch, n_tours, seed=i)
        feeds = {INPUT_NAMES[0]: tours.numpy(), INPUT_NAMES[1]: tour_mask.numpy()}
        old, new = (s.run([OUTPUT_NAME], feeds)[0] for s in sessions)
        worst = max(worst, float(np.abs(new - old).max()))
    return worst


def reexport(source: str | os.PathLike[str], target: str | os.PathLike[str], tolerance: float = 1e-5) -> ReexportReport:
    """Export the network in ``source`` again to ``target`` and check parity with ``source``.

    Raises ``ValueError`` (and removes ``target``) when a probability moves by more than
    ``tolerance``: then the new graph is not the same function.
    """
    src, dst = Path(source), Path(target)
    proto = onnx.load_model(os.fspath(src))
    net = _model_from_proto(proto, src)
    # The source's config text verbatim: the card compares it as text.
    export_onnx(net, net.config, dst, config_text=config_text(proto, src))
    parity = onnx_parity(src, dst, net.config)
    if not parity <= tolerance:
        dst.unlink(missing_ok=True)
        raise ValueError(f"re-exported graph differs from {src.name} by {parity:.2e} > {tolerance:.0e}")
    return ReexportReport(src.name, dst.name, EXPORT_OPSET, parity)


def replace_with_reexport(model_path: str | os.PathLike[str], tolerance: float = 1e-5) -> ReexportReport:
    """Re-export a carded model in place: the new file, its card and its confidence model.

    The card keeps its training record (config, data, seed, quality) and gains ``export``; its
    sha256 becomes the new file's. The confidence model beside the file, fitted on the old file's
    outputs, is re-keyed to the new sha256: with probabilities equal within ``tolerance`` its
    features and so its fit are the same. The model's sha256 pin (``PINNED_MODEL_SHA256``) is
    code and is updated by hand in the same commit (a test fails until it is).
    """
    from pipeline.fusion.confidence import ConfidenceModel, confidence_path
    from pipeline.fusion.model_card import card_path, load_verified_model, sha256_hex

    path = Path(model_path)
    old_bytes, card = load_verified_model(path)
    tmp = path.with_name(path.stem + ".reexport.onnx")
    try:
        report = reexport(path, tmp, tolerance)
        new_bytes = tmp.read_bytes()
    finally:
        tmp.unlink(missing_ok=True)
    old_sha, new_sha = sha256_hex(old_bytes), sha256_hex(new_bytes)
    now = datetime.now(UTC).isoformat(timespec="seconds")
    export = {**report.as_dict(), "reexported_from": old_sha, "exported_at": now}
    conf_path = confidence_path(path)
    conf = ConfidenceModel.from_json(conf_path.read_text()) if conf_path.is_file() else None
    with atomic_write(path) as tmp_model:
        tmp_model.write_bytes(new_bytes)
    with atomic_write(card_path(path)) as tmp_card:
        tmp_card.write_text(dataclasses.replace(card, sha256=new_sha, export=export).to_json() + "\n", encoding="utf-8")
    if conf is not None and old_sha in conf.calibrates:
        rekeyed = dataclasses.replace(conf, calibrates=conf.calibrates.replace(old_sha, new_sha))
        with atomic_write(conf_path) as tmp_conf:
            tmp_conf.write_text(rekeyed.to_json() + "\n", encoding="utf-8")
    return report
