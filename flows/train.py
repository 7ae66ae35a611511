"""The model-training flow (``gnmap train``): pretraining -> finetuning -> export, as Prefect tasks.

Task bodies only call :mod:`models.recipe`; checkpoints make every stage resumable, so a retried
or rerun flow continues where a killed one stopped. torch is imported lazily, inside the tasks.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow, task


@task(name="pretrain", retries=1, retry_delay_seconds=5)
def pretrain_task(config_json: str, work_dir: Path, use_real_maps: bool) -> Path | None:
    from models.config import GNMapConfig
    from models.recipe import run_pretraining

    return run_pretraining(GNMapConfig.from_json(config_json), work_dir, use_real_maps)


@task(name="finetune", retries=1, retry_delay_seconds=5)
def finetune_task(config_json: str, work_dir: Path, pretrained: Path | None, use_real_maps: bool) -> Path:
    from models.config import GNMapConfig
    from models.recipe import run_finetuning

    return run_finetuning(GNMapConfig.from_json(config_json), work_dir, pretrained, use_real_maps)


@task(name="export-onnx")
def export_task(config_json: str, ckpt: Path, out_dir: Path, name: str, meta: dict[str, Any], seconds: float) -> Any:
    from models.config import GNMapConfig
    from models.recipe import export_with_card

    return export_with_card(GNMapConfig.from_json(config_json), ckpt, out_dir, name, meta, seconds)


@flow(name="gnmap-train", log_prints=True)
def train_flow(
    preset_name: str,
    out_dir: Path,
    *,
    work_dir: Path,
    pretraining: bool = True,
    seed: int = 0,
    model_name: str | None = None,
    use_real_maps: bool = True,
    overrides: dict[str, Any] | None = None,
) -> Any:
    """Train, export and card one model (see :func:`models.recipe.train_model` for the recipe)."""
    from models.config import model_name as default_model_name
    from models.recipe import describe_training_data, training_config

    config = training_config(preset_name, pretraining, seed, overrides)
    name = model_name or default_model_name(preset_name, pretraining)
    t0 = time.perf_counter()
    pre = pretrain_task(config.to_json(), work_dir, use_real_maps)
    ckpt = finetune_task(config.to_json(), work_dir, pre, use_real_maps)
    meta = describe_training_data(config, name, use_real_maps)
    return export_task(config.to_json(), ckpt, out_dir, name, meta, time.perf_counter() - t0)
