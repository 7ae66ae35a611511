"""The model commands (cli/models.py): train, approve, calibrate, overrides, model speed; in-process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cli import main

# The commands' flows report to the session's Prefect server (a command starts its own only when
# none is configured: tests/runtime/test_prefect_server.py).
pytestmark = pytest.mark.usefixtures("prefect_api")


def test_train_tiny_without_prefect_ships_a_verified_model(tmp_path: Path) -> None:
    from pipeline.fusion.model_card import read_card
    from pipeline.fusion.neural import OnnxFusion

    out = tmp_path / "models"
    rc = main(
        [
            "train",
            "--preset",
            "tiny",
            "--out",
            str(out),
            "--work-dir",
            str(tmp_path / "w"),
            "--no-prefect",
            "--procedural-only",
            "--set",
            "finetune_steps=3",
            "--set",
            "cnn_channels=[8, 16, 24]",
            "--set",
            "finetune_pool_batches=2",
        ]
    )
    assert rc == 0
    onnx = out / "gnmap-tiny.onnx"
    card = read_card(onnx)
    assert card.seed == 0 and card.config["preset"] == "tiny"
    assert card.config["finetune_steps"] == 3 and card.config["cnn_channels"] == [8, 16, 24]
    assert card.training_data["finetuning_data"].startswith("a fixed pool of 4 tiles")  # 2 batches of 2
    assert card.training_data["onnx_parity_max_abs"] < 1e-4
    assert OnnxFusion(onnx).name == "gnmap"


def test_model_speed_benchmark_on_a_tiny_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    main(
        [
            "train",
            "--preset",
            "tiny",
            "--out",
            str(tmp_path),
            "--work-dir",
            str(tmp_path / "w"),
            "--no-prefect",
            "--procedural-only",
        ]
    )
    capsys.readouterr()
    assert (
        main(
            [
                "bench",
                "model-speed",
                "--model",
                str(tmp_path / "gnmap-tiny.onnx"),
                "--out",
                str(tmp_path / "b"),
                "--batch-size",
                "2",
                "--tours",
                "2",
                "--baseline",
                str(tmp_path / "gnmap-tiny.onnx"),  # the same file: a speed-up near 1
                "--rounds",
                "2",
            ]
        )
        == 0
    )
    report = json.loads((tmp_path / "b" / "model_speed.json").read_text())
    assert report["ort_tiles_per_s"] > 0 and report["torch_tiles_per_s"] > 0
    assert report["gflops_per_tile"] > 0 and report["floor_tiles_per_s"] > 0
    assert report["baseline_tiles_per_s"] > 0
    assert report["speedup"] == pytest.approx(report["ort_tiles_per_s"] / report["baseline_tiles_per_s"])
    assert "(baseline)" in (tmp_path / "b" / "model_speed.md").read_text()


def test_parse_overrides() -> None:
    from cli.models import parse_overrides
    from models.recipe import training_config

    got = parse_overrides(["finetune_steps=300", "pretrain_input=patch_embed", "cnn_channels=[8,16]", "lr=1e-4"])
    assert got == {"finetune_steps": 300, "pretrain_input": "patch_embed", "cnn_channels": (8, 16), "lr": 1e-4}
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        parse_overrides(["finetune_steps"])
    with pytest.raises(ValueError, match="unknown GNMapConfig fields"):
        training_config("tiny", True, 0, {"finetune_stepz": 3})
    assert training_config("tiny", False, 1, {"finetune_steps": 3}).pretrain_steps == 0


def test_a_model_runs_only_once_approved_and_the_release_records_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 13: a replaced model with a recomputed card sha256 was accepted. `--model` runs an
    operator's model only after `gnmap models approve`, and the release names the model."""
    from db import queries as q
    from db.session import make_engine, session_factory
    from pipeline.fusion import neural, registry
    from pipeline.fusion.model_card import read_card
    from pipeline.ingest.gnmap_tour import write_tours_jsonl
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.procedural import CityConfig, generate_city
    from pipeline.sim.simulate import simulate_tours
    from tests.pipeline.fusion.test_trust import retrained_copy

    shipped = neural.default_model_path()
    if shipped is None:
        pytest.skip("no model shipped")
    mine = retrained_copy(shipped, tmp_path / "models" / "mine.onnx")
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    city = generate_city(CityConfig(seed=3, size_m=(120.0, 120.0)))
    write_tours_jsonl(
        simulate_tours(city, SimulatorConfig(route_length_m=(100.0, 200.0)), 2, seed=1), tmp_path / "t.jsonl"
    )
    registry.cached_method.cache_clear()
    try:
        assert main(["ingest", str(tmp_path / "t.jsonl"), "--db", url]) == 0
        capsys.readouterr()
        assert main(["rebuild", "--no-align", "--model", str(mine), "--db", url]) == 2
        assert "gnmap models approve" in capsys.readouterr().err
        assert main(["models", "approve", str(mine), "--db", url]) == 0
        assert main(["rebuild", "--no-align", "--model", str(mine), "--db", url]) == 0
    finally:
        registry.cached_method.cache_clear()
    sha = read_card(mine).sha256
    with session_factory(make_engine(url))() as s:
        [release] = [r for region in q.list_regions(s) for r in q.list_releases(s, region.id)]
        models = {m.id: m for m in q.list_model_versions(s)}
        assert release.method == "gnmap" and models[release.model_version_id].sha256 == sha  # type: ignore[index]
    capsys.readouterr()
    assert main(["models", "--db", url]) == 0
    listing = capsys.readouterr().out
    assert f"| {sha} | mine | approved" in listing and "pinned in the package" in listing
    assert main(["releases", "--db", url]) == 0
    assert f"{sha[:12]} (mine)" in capsys.readouterr().out


def test_models_calibrate_writes_a_confidence_model_that_the_method_then_uses(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from pipeline.fusion import confidence, registry
    from pipeline.vectorize.config import VECTORIZER_VERSION

    target = tmp_path / "vote.confidence.json"  # never the shipped file
    monkeypatch.setattr(confidence, "classic_confidence_path", lambda name: tmp_path / f"{name}.confidence.json")
    monkeypatch.setattr(registry, "classic_confidence_path", lambda name: tmp_path / f"{name}.confidence.json")
    assert main(["models", "calibrate", "--method", "vote", "--quick"]) == 0
    assert f"wrote {target}" in capsys.readouterr().out
    fitted = confidence.ConfidenceModel.from_json(target.read_text())
    assert fitted.calibrates == f"vote|{VECTORIZER_VERSION}" and fitted.fitted_on["command"].endswith("--method vote")
    assert registry.make_method("vote").method.confidence == fitted
    assert main(["models", "calibrate", str(tmp_path / "x.onnx"), "--method", "vote"]) == 2  # a path is for gnmap
