"""The gnmap command line, run in-process (flows/cli.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flows.cli import main
from tests.conftest import SHARED_DATA

KARLSRUHE_OSM = SHARED_DATA / "lanelet2_karlsruhe" / "mapping_example.osm"


def test_simulate_writes_valid_tours_and_ground_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.ingest.reader import iter_tour_file

    out, gt = tmp_path / "tours.jsonl", tmp_path / "gt.geojson"
    assert main(["simulate", "--city-size-m", "150", "--tours", "3", "--out", str(out), "--gt-out", str(gt)]) == 0
    tours = list(iter_tour_file(out))
    assert len(tours) == 3 and all(not isinstance(t, Exception) for t in tours)
    assert json.loads(gt.read_text())["type"] == "FeatureCollection"
    assert "wrote 3 tours" in capsys.readouterr().out


def test_evaluate_a_map_against_itself_is_perfect(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gt = tmp_path / "gt.geojson"
    main(["simulate", "--city-size-m", "150", "--tours", "1", "--out", str(tmp_path / "t.jsonl"), "--gt-out", str(gt)])
    capsys.readouterr()
    assert main(["evaluate", "--pred", str(gt), "--gt", str(gt), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["F1"] == pytest.approx(1.0, abs=1e-9)
    assert set(report["AP"]) == {"ped_crossing", "divider", "boundary"}
    assert report["chamfer"]["mAP"] == pytest.approx(1.0, abs=1e-9)


def test_evaluate_reports_a_clear_error_for_a_bad_prediction(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gt = tmp_path / "gt.geojson"
    main(["simulate", "--city-size-m", "150", "--tours", "1", "--out", str(tmp_path / "t.jsonl"), "--gt-out", str(gt)])
    bad = tmp_path / "bad.geojson"
    bad.write_text(
        '{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"category": "lane"},'
        ' "geometry": {"type": "LineString", "coordinates": [[8.4, 49.0], [8.4001, 49.0]]}}]}'
    )
    capsys.readouterr()
    assert main(["evaluate", "--pred", str(bad), "--gt", str(gt)]) == 2
    assert "lane" in capsys.readouterr().err


@pytest.mark.shared_data
@pytest.mark.skipif(not KARLSRUHE_OSM.exists(), reason="../shared/data is not available")
def test_evaluate_against_the_lanelet2_map_with_a_region(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.core.projection import Projector
    from pipeline.ingest.geojson_maps import vector_map_to_geojson
    from pipeline.sim.maps.lanelet2 import read_lanelet2_osm

    road_map = read_lanelet2_osm(KARLSRUHE_OSM)
    pred = tmp_path / "pred.geojson"
    pred.write_text(json.dumps(vector_map_to_geojson(road_map.elements, Projector(road_map.crs))))
    region = tmp_path / "region.geojson"
    lon0, lat0 = 8.4160, 49.0030  # a box around part of patch A
    ring = [[lon0, lat0], [lon0 + 0.006, lat0], [lon0 + 0.006, lat0 + 0.003], [lon0, lat0 + 0.003], [lon0, lat0]]
    region.write_text(json.dumps({"type": "Polygon", "coordinates": [ring]}))
    assert main(["evaluate", "--pred", str(pred), "--gt", str(KARLSRUHE_OSM), "--region", str(region), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["F1"] == pytest.approx(1.0, abs=1e-9)
    assert 0 < report["n_tiles"] < 100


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
            ]
        )
        == 0
    )
    report = json.loads((tmp_path / "b" / "model_speed.json").read_text())
    assert report["ort_tiles_per_s"] > 0 and report["torch_tiles_per_s"] > 0
    assert report["gflops_per_tile"] > 0 and report["floor_tiles_per_s"] > 0


def test_parse_overrides() -> None:
    from flows.cli import parse_overrides
    from models.recipe import training_config

    got = parse_overrides(["finetune_steps=300", "pretrain_input=patch_embed", "cnn_channels=[8,16]", "lr=1e-4"])
    assert got == {"finetune_steps": 300, "pretrain_input": "patch_embed", "cnn_channels": (8, 16), "lr": 1e-4}
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        parse_overrides(["finetune_steps"])
    with pytest.raises(ValueError, match="unknown GNMapConfig fields"):
        training_config("tiny", True, 0, {"finetune_stepz": 3})
    assert training_config("tiny", False, 1, {"finetune_steps": 3}).pretrain_steps == 0
