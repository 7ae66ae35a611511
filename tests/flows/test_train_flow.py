"""The Prefect training flow on the tiny preset (ephemeral Prefect server, temporary PREFECT_HOME)."""

from __future__ import annotations

from pathlib import Path

from pipeline.fusion.model_card import load_verified_model


def test_train_flow_runs_the_recipe(tmp_path: Path) -> None:
    from flows.train import train_flow

    work = tmp_path / "work"
    result = train_flow("tiny", tmp_path / "out", work_dir=work, use_real_maps=False)
    _, card = load_verified_model(result.onnx_path)
    assert card.config["preset"] == "tiny"
    assert (work / "pretrain").is_dir() and (work / "finetune").is_dir()
    assert result.parity_max_abs < 1e-4
