"""GNMap neural fusion in production: the exported ONNX model on ONNX Runtime (CPU), no torch.

The model (see docs/model.md) takes ``tours`` (B, T, 4, H, W) float32 {0, 1} and ``tour_mask``
(B, T) and returns ``probs`` (B, 4, H, W) over (background, ped_crossing, divider, boundary),
H = W = the model's ``image_size_px``, which must equal ``grid.raster_size_px`` (tile + halo).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from pipeline.core.environment import cpu_threads
from pipeline.core.tiles import TileGrid
from pipeline.fusion.confidence import ConfidenceModel, confidence_path, load_confidence
from pipeline.fusion.model_card import ModelCard, ModelIntegrityError, load_verified_model, shipped_models_dir
from pipeline.raster.observations import TOUR_CHANNELS, TileObservations
from pipeline.vectorize.config import VECTORIZER_VERSION

#: ONNX metadata key holding the model config JSON (written by ``models.export``).
CONFIG_METADATA_KEY = "gnmap_config"
#: Quality-table rows of the shipped models and their file stems in ``models/shipped/``.
SHIPPED_MODEL_ROWS: dict[str, str] = {
    "gnmap w/o pretraining": "gnmap-default-nopretrain",
    "gnmap w/ pretraining": "gnmap-default",
    "gnmap lean": "gnmap-lean",  # the leaner full-resolution path (docs/model.md), w/ pretraining
}
#: Rows that the quality table also runs on aligned tours (``<row> + alignment``).
ALIGNED_MODEL_ROWS: tuple[str, ...] = ("gnmap w/ pretraining", "gnmap lean")
#: The model the service uses by default.
DEFAULT_MODEL_STEM = "gnmap-default"
_INPUTS = ("tours", "tour_mask")
_OUTPUT = "probs"

FloatArray32 = npt.NDArray[np.float32]


class OnnxFusion:
    """Fusion method ``gnmap``: per-pixel class probabilities from the exported GNMap network.

    Attributes:
        name: ``"gnmap"``.
        exclusive_classes: ``True``: one class per pixel (softmax), see
            :class:`pipeline.fusion.base.FusionMethod`.
        card: the verified model card.
        calibration_key: what a confidence model fitted for this model says it calibrates.
        confidence: the confidence model beside the file (:func:`~pipeline.fusion.confidence.confidence_path`)
            if one was fitted for this model and vectorizer, else ``None`` (raw scores).
        config: the model config (JSON dict from the ONNX metadata).
        image_size_px: raster edge H = W the model expects.
        batch_size: most tiles per ONNX Runtime call in :meth:`fuse_batch`.
        max_rasters_per_run: most tour rasters (tiles x padded T) per call, bounding memory.
    """

    name: str = "gnmap"
    exclusive_classes: bool = True

    def __init__(
        self,
        model_path: str | os.PathLike[str],
        batch_size: int = 8,
        max_rasters_per_run: int = 128,
        intra_op_num_threads: int | None = None,
        calibrated: bool = True,
    ) -> None:
        """Load ``model_path`` through :func:`~pipeline.fusion.model_card.load_verified_model`.

        ``calibrated``: load the confidence model beside the file (``False``: raw scores, to fit one).

        Raises:
            ModelIntegrityError: the file does not match its card, or the card's config differs
                from the config embedded in the ONNX metadata.
            ValueError: the ONNX model lacks the config metadata or the expected inputs/outputs.
        """
        if batch_size < 1 or max_rasters_per_run < 1:
            raise ValueError("batch_size and max_rasters_per_run must be >= 1")
        model_bytes, card = load_verified_model(model_path)
        options = ort.SessionOptions()
        options.intra_op_num_threads = intra_op_num_threads or cpu_threads()
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self._session = ort.InferenceSession(model_bytes, sess_options=options, providers=["CPUExecutionProvider"])
        self.card: ModelCard = card
        self.config: dict[str, Any] = _config_from_metadata(self._session, model_path)
        if card.config != self.config:
            raise ModelIntegrityError(f"{model_path}: the model card's config differs from the ONNX metadata config")
        inputs = [i.name for i in self._session.get_inputs()]
        outputs = [o.name for o in self._session.get_outputs()]
        if tuple(inputs) != _INPUTS or _OUTPUT not in outputs:
            raise ValueError(f"{model_path}: expected inputs {_INPUTS} and output {_OUTPUT!r}, got {inputs} {outputs}")
        self.image_size_px = int(self.config["image_size_px"])
        self.num_classes = int(self.config["num_classes"])
        if int(self.config["in_channels"]) != len(TOUR_CHANNELS):
            raise ValueError(f"model expects {self.config['in_channels']} channels, tiles have {len(TOUR_CHANNELS)}")
        self.batch_size = batch_size
        self.max_rasters_per_run = max_rasters_per_run
        self.calibration_key = f"gnmap:{card.sha256}|{VECTORIZER_VERSION}"
        self.confidence: ConfidenceModel | None = (
            load_confidence(confidence_path(model_path), self.calibration_key) if calibrated else None
        )

    def _check_grid(self, grid: TileGrid) -> None:
        if grid.raster_size_px != self.image_size_px:
            raise ValueError(
                f"grid raster is {grid.raster_size_px} px (tile {grid.tile_size_px} + 2 x halo {grid.halo_px}) but "
                f"the GNMap model was trained for {self.image_size_px} px rasters; use a matching grid or model"
            )

    def _check_tile(self, tile: TileObservations) -> None:
        r = tile.rasters
        expected = (len(TOUR_CHANNELS), self.image_size_px, self.image_size_px)
        if r.ndim != 4 or tuple(r.shape[1:]) != expected:
            raise ValueError(f"tile {tile.key}: rasters {r.shape}, expected (T, {', '.join(map(str, expected))})")

    def fuse(self, tile: TileObservations, grid: TileGrid) -> FloatArray32:
        """(4, H, W) float32 probabilities of one tile (sum to 1 over axis 0)."""
        return self.fuse_batch([tile], grid)[0]

    def fuse_batch(self, tiles: Sequence[TileObservations], grid: TileGrid) -> list[FloatArray32]:
        """Probabilities (4, H, W) per tile, in input order, batching tiles into ONNX Runtime calls.

        Tiles are sorted by tour count so that each call pads T (with ``tour_mask`` 0) to a similar
        maximum. A tile with no tour gets background probability 1 everywhere.
        """
        self._check_grid(grid)
        for tile in tiles:
            self._check_tile(tile)
        H = self.image_size_px
        out: list[FloatArray32 | None] = [None] * len(tiles)
        order = sorted(range(len(tiles)), key=lambda i: tiles[i].n_tours)
        chunk: list[int] = []
        for i in order:
            if tiles[i].n_tours == 0:
                empty = np.zeros((self.num_classes, H, H), dtype=np.float32)
                empty[0] = 1.0
                out[i] = empty
                continue
            # ``order`` is ascending in T, so adding i makes tiles[i].n_tours the chunk's padded T.
            if chunk and (
                len(chunk) >= self.batch_size or (len(chunk) + 1) * tiles[i].n_tours > self.max_rasters_per_run
            ):
                self._run_chunk(tiles, chunk, out)
                chunk = []
            chunk.append(i)
        if chunk:
            self._run_chunk(tiles, chunk, out)
        missing = [i for i, p in enumerate(out) if p is None]
        if missing:  # pragma: no cover - every index is filled above
            raise RuntimeError(f"internal error: no result for tiles {missing}")
        return [p for p in out if p is not None]

    def _run_chunk(self, tiles: Sequence[TileObservations], chunk: list[int], out: list[FloatArray32 | None]) -> None:
        """Run one ONNX call on ``tiles[chunk]`` (padded to their max T) and store the results."""
        t_max = max(tiles[i].n_tours for i in chunk)
        H = self.image_size_px
        tours = np.zeros((len(chunk), t_max, len(TOUR_CHANNELS), H, H), dtype=np.float32)
        tour_mask = np.zeros((len(chunk), t_max), dtype=np.float32)
        for b, i in enumerate(chunk):
            n = tiles[i].n_tours
            tours[b, :n] = tiles[i].rasters  # uint8 {0, 1} -> float32
            tour_mask[b, :n] = 1.0
        (probs,) = self._session.run([_OUTPUT], {"tours": tours, "tour_mask": tour_mask})
        for b, i in enumerate(chunk):
            out[i] = np.ascontiguousarray(probs[b], dtype=np.float32)


def shipped_models() -> dict[str, Path]:
    """Shipped ONNX models that exist, by quality-table row (see :data:`SHIPPED_MODEL_ROWS`)."""
    root = shipped_models_dir()
    found = {row: root / f"{stem}.onnx" for row, stem in SHIPPED_MODEL_ROWS.items()}
    return {row: path for row, path in found.items() if path.is_file()}


def default_model_path() -> Path | None:
    """The service's default model, or ``None`` when no trained model is shipped."""
    path = shipped_models_dir() / f"{DEFAULT_MODEL_STEM}.onnx"
    return path if path.is_file() else None


def _config_from_metadata(session: ort.InferenceSession, model_path: str | os.PathLike[str]) -> dict[str, Any]:
    meta = session.get_modelmeta().custom_metadata_map
    if CONFIG_METADATA_KEY not in meta:
        raise ValueError(f"{model_path}: ONNX metadata has no {CONFIG_METADATA_KEY!r}; not a GNMap export")
    config = json.loads(meta[CONFIG_METADATA_KEY])
    missing = {"image_size_px", "num_classes", "in_channels"} - set(config)
    if missing:
        raise ValueError(f"{model_path}: model config lacks {sorted(missing)}")
    return config
