"""The training recipe behind ``gnmap train``: data -> pretraining -> finetuning -> ONNX -> card.

Plain functions (the Prefect flow in :mod:`flows.train` only orchestrates them). Data comes from
:class:`pipeline.sim.training_data.TrainingSampler`: procedural cities plus the Karlsruhe *training*
patches when the file is available; the test patch A is never used.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from models.config import GNMapConfig, preset
from models.config import model_name as default_model_name
from models.export import check_parity, export_onnx
from models.train import finetune, latest_checkpoint, load_checkpoint, load_model, pretrain
from pipeline.core.tiles import TileGrid
from pipeline.fusion.model_card import card_path, write_card
from pipeline.sim.maps.karlsruhe import load_karlsruhe
from pipeline.sim.training_data import TrainingBatch, TrainingDataConfig, TrainingSampler

T = TypeVar("T")
#: Halo of the tile rasters the presets are trained on (tile = image - 2 * halo).
HALO_PX = 16
#: Seed offset of the fixed validation set (disjoint episodes from training).
VAL_SEED_OFFSET = 1_000_003


@dataclass(frozen=True, slots=True)
class TrainResult:
    onnx_path: Path
    card_path: Path
    parity_max_abs: float
    seconds: dict[str, float]


def grid_for(config: GNMapConfig) -> TileGrid:
    """The tile grid whose halo raster matches the model's input size (0.2 m/px)."""
    halo = HALO_PX if config.image_size_px > 4 * HALO_PX else config.image_size_px // 8
    tile_px = config.image_size_px - 2 * halo
    return TileGrid("EPSG:32632", tile_size_m=round(tile_px * 0.2, 6), resolution_m=0.2, halo_px=halo)


def _to_torch(batch: TrainingBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        torch.from_numpy(batch.tours).float(),
        torch.from_numpy(batch.tour_mask),
        torch.from_numpy(batch.target),
    )


def _prefetch(it: Iterator[T], depth: int = 3) -> Iterator[T]:
    """Produce the next items in a background thread while the model trains (numpy/opencv
    release the GIL for most of the sampling work)."""
    q: queue.Queue[Any] = queue.Queue(maxsize=depth)
    done = object()

    def work() -> None:
        try:
            for item in it:
                q.put(item)
        except BaseException as exc:  # surfaced in the consumer
            q.put(exc)
        q.put(done)

    threading.Thread(target=work, daemon=True).start()
    while True:
        item = q.get()
        if item is done:
            return
        if isinstance(item, BaseException):
            raise item
        yield item


def make_sampler(
    config: GNMapConfig, seed: int, use_real_maps: bool = True, log: Callable[[str], None] = print
) -> TrainingSampler:
    real = []
    if use_real_maps:
        try:
            real = load_karlsruhe("train")
        except FileNotFoundError as exc:
            log(f"training on procedural cities only: {exc}")
    data = TrainingDataConfig(
        max_tours=config.max_tours, noise=config.training_noise, held_out_family=config.held_out_family or None
    )
    return TrainingSampler(grid_for(config), data, real, seed=seed)


def run_pretraining(
    config: GNMapConfig, work_dir: Path, use_real_maps: bool = True, log: Callable[[str], None] = print
) -> Path | None:
    """MAE pretraining on ground-truth tiles; returns the last checkpoint (``None`` if 0 steps)."""
    if config.pretrain_steps == 0:
        return None
    done = latest_checkpoint(work_dir / "pretrain", "pretrain")
    if done is not None and int(load_checkpoint(done)["step"]) >= config.pretrain_steps:
        return done  # a finished phase is not rerun
    sampler = make_sampler(config, config.seed, use_real_maps, log)
    pretrain(
        config,
        lambda step: _prefetch(torch.from_numpy(b) for b in sampler.gt_rasters_from(step, config.batch_size)),
        work_dir / "pretrain",
        log_fn=_json_log(log),
    )
    return latest_checkpoint(work_dir / "pretrain", "pretrain")


def run_finetuning(
    config: GNMapConfig,
    work_dir: Path,
    pretrained_ckpt: Path | None,
    use_real_maps: bool = True,
    log: Callable[[str], None] = print,
) -> Path:
    """Finetuning on simulated tours (from the pretrained weights when given); returns the checkpoint."""
    sampler = make_sampler(config, config.seed, use_real_maps, log)
    val_sampler = make_sampler(config, config.seed + VAL_SEED_OFFSET, use_real_maps, log)
    val_it = val_sampler.batches_from(0, config.batch_size)
    val_batches = [_to_torch(next(val_it)) for _ in range(4)]
    # Only what pretraining trained is taken from its checkpoint (initialize_from_pretrained).
    pretrained = None
    if pretrained_ckpt is not None:
        ckpt = load_checkpoint(pretrained_ckpt)
        made_with = GNMapConfig.from_json(ckpt["config_json"])
        if made_with.pretrain_input != config.pretrain_input:
            raise ValueError(
                f"{pretrained_ckpt} was pretrained with pretrain_input={made_with.pretrain_input!r}, "
                f"this run expects {config.pretrain_input!r}"
            )
        pretrained = ckpt["model"]

    def batches_from(step: int) -> Iterator[TrainingBatch]:
        if config.finetune_pool_batches:
            return sampler.pooled_batches_from(step, config.batch_size, config.finetune_pool_batches)
        return sampler.batches_from(step, config.batch_size)

    finetune(
        config,
        lambda step: _prefetch(_to_torch(b) for b in batches_from(step)),
        work_dir / "finetune",
        pretrained_state=pretrained,
        val_batches=val_batches,
        log_fn=_json_log(log),
    )
    ckpt = latest_checkpoint(work_dir / "finetune", "finetune")
    if ckpt is None:
        raise RuntimeError(f"finetuning left no checkpoint in {work_dir / 'finetune'}")
    return ckpt


def export_with_card(
    config: GNMapConfig, ckpt: Path, out_dir: Path, name: str, training_data: dict[str, Any], duration_s: float
) -> TrainResult:
    """ONNX export, the parity check (< 1e-4, else refuse), and the model card with the sha256."""
    model = load_model(ckpt).eval()
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = export_onnx(model, config, out_dir / f"{name}.onnx")
    parity = check_parity(model, onnx_path)
    if parity >= 1e-4:
        raise RuntimeError(f"ONNX parity {parity:.2e} >= 1e-4")
    write_card(
        onnx_path,
        config.to_dict(),
        training_data={**training_data, "onnx_parity_max_abs": parity, "torch": torch.__version__},
        seed=config.seed,
        duration_s=round(duration_s, 1),
        quality={},
    )
    return TrainResult(onnx_path, card_path(onnx_path), parity, {"total": duration_s})


def training_config(
    preset_name: str, pretraining: bool, seed: int, overrides: dict[str, Any] | None = None
) -> GNMapConfig:
    overrides = overrides or {}
    unknown = sorted(set(overrides) - {f.name for f in fields(GNMapConfig)})
    if unknown:
        raise ValueError(f"unknown GNMapConfig fields {unknown}")
    config = replace(preset(preset_name), seed=seed, **overrides)
    return config if pretraining else replace(config, pretrain_steps=0)


def describe_training_data(config: GNMapConfig, name: str, use_real_maps: bool) -> dict[str, Any]:
    real = [m.name for m in make_sampler(config, config.seed, use_real_maps, lambda _: None).real_maps]
    return {
        "name": name,
        "pretraining": config.pretrain_steps > 0,
        "procedural_cities": "a fresh seeded city per episode (pipeline.sim.training_data defaults)",
        "real_maps": real,
        "held_out": ["karlsruhe-A", "procedural seed 90210"],
        "simulator": (
            "pipeline.sim.families.training_config per episode"
            + (f" (family {config.held_out_family!r} held out)" if config.held_out_family else "")
            if config.training_noise == "families"
            else "SimulatorConfig.randomized(spread=2.0) per episode"
        )
        + ", 1..max_tours tours per tile",
        "finetuning_data": (
            f"a fixed pool of {config.finetune_pool_batches * config.batch_size} tiles, cycled under square symmetries"
            if config.finetune_pool_batches
            else "fresh simulated tours every step"
        ),
        "trained_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def train_model(
    preset_name: str,
    out_dir: Path,
    *,
    work_dir: Path,
    pretraining: bool = True,
    seed: int = 0,
    model_name: str | None = None,
    overrides: dict[str, Any] | None = None,
    use_real_maps: bool = True,
    log: Callable[[str], None] = print,
) -> TrainResult:
    """Train one model end to end without Prefect; resumable: rerun with the same ``work_dir``."""
    config = training_config(preset_name, pretraining, seed, overrides)
    name = model_name or default_model_name(preset_name, pretraining)
    torch.manual_seed(seed)
    np.random.seed(seed)
    t0 = time.perf_counter()
    pre = run_pretraining(config, work_dir, use_real_maps, log)
    ckpt = run_finetuning(config, work_dir, pre, use_real_maps, log)
    meta = describe_training_data(config, name, use_real_maps)
    return export_with_card(config, ckpt, out_dir, name, meta, time.perf_counter() - t0)


def _json_log(log: Callable[[str], None]) -> Callable[[dict[str, Any]], None]:
    def record(rec: dict[str, Any]) -> None:
        log(json.dumps({k: (round(v, 5) if isinstance(v, float) else v) for k, v in rec.items()}))

    return record
