"""OnnxFusion (production GNMap fusion on ONNX Runtime) and the model card it loads through."""

from __future__ import annotations

import json
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.tiles import TileGrid, TileKey
from pipeline.fusion.gmm import GMMFusion
from pipeline.fusion.model_card import (
    ModelCard,
    ModelIntegrityError,
    card_path,
    load_verified_model,
    read_card,
    sha256_hex,
    write_card,
)
from pipeline.fusion.neural import OnnxFusion
from pipeline.fusion.vote import VoteFusion
from pipeline.raster.observations import TileObservations

REPO = Path(__file__).resolve().parents[3]
# the tiny model's 64 px raster: a 6.4 m tile at 0.2 m/px plus a 16 px halo on each side
GRID = TileGrid("EPSG:32632", tile_size_m=6.4, resolution_m=0.2, halo_px=16)
PROB_ATOL = 1e-4  # probabilities sum to 1
SAME_ATOL = 1e-5  # same tile through different batch compositions


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny GNMap model exported to ONNX, with its card (torch only here, in the test)."""
    torch = pytest.importorskip("torch")
    from models.config import PRESETS
    from models.export import export_onnx
    from models.gnmap_net import GNMapNet

    cfg = PRESETS["tiny"]
    torch.manual_seed(0)
    model = GNMapNet(cfg)
    with torch.no_grad():  # make the (zero-initialised) refiner contribute
        model.refiner.out.weight.normal_(std=0.1)
    path = export_onnx(model, cfg, tmp_path_factory.mktemp("model") / "gnmap.onnx")
    write_card(path, cfg.to_dict(), {"synthetic": "random weights"}, seed=0, duration_s=0.0, quality={})
    return path


def _tile(n_tours: int, seed: int, size: int = 64) -> TileObservations:
    rng = np.random.default_rng(seed)
    rasters = (rng.random((n_tours, 4, size, size)) < 0.2).astype(np.uint8)
    return TileObservations(TileKey("EPSG:32632", seed, 0), rasters, [f"t{i}" for i in range(n_tours)], [])


def _copy_with_card(model_path: Path, dst: Path) -> Path:
    target = dst / model_path.name
    target.write_bytes(model_path.read_bytes())
    card_path(target).write_text(card_path(model_path).read_text())
    return target


# ----------------------------------------------------------------------------- OnnxFusion


def test_fuse_gives_probabilities(model_path: Path) -> None:
    fusion = OnnxFusion(model_path)
    assert fusion.name == "gnmap" and fusion.image_size_px == 64
    probs = fusion.fuse(_tile(3, seed=1), GRID)
    assert probs.shape == (4, 64, 64) and probs.dtype == np.float32
    assert np.all(probs >= 0)
    np.testing.assert_allclose(probs.sum(axis=0), 1.0, atol=PROB_ATOL)


def test_only_the_softmax_model_declares_exclusive_classes(model_path: Path) -> None:
    assert OnnxFusion(model_path).exclusive_classes
    assert not VoteFusion().exclusive_classes and not GMMFusion().exclusive_classes


def test_fuse_batch_matches_single_tiles_in_input_order(model_path: Path) -> None:
    fusion = OnnxFusion(model_path, batch_size=2, max_rasters_per_run=8)
    tiles = [_tile(n, seed=10 + i) for i, n in enumerate([5, 1, 0, 3, 2])]
    batched = fusion.fuse_batch(tiles, GRID)
    assert len(batched) == len(tiles)
    for tile, probs in zip(tiles, batched, strict=True):
        if tile.n_tours == 0:  # nothing seen: background everywhere
            np.testing.assert_array_equal(probs[0], 1.0)
            np.testing.assert_array_equal(probs[1:], 0.0)
        else:
            np.testing.assert_allclose(probs, fusion.fuse(tile, GRID), atol=SAME_ATOL)
    assert fusion.fuse_batch([], GRID) == []


def test_fuse_does_not_depend_on_tour_order(model_path: Path) -> None:
    fusion = OnnxFusion(model_path)
    tile = _tile(4, seed=3)
    flipped = TileObservations(tile.key, tile.rasters[::-1].copy(), tile.tour_ids[::-1], [])
    np.testing.assert_allclose(fusion.fuse(flipped, GRID), fusion.fuse(tile, GRID), atol=SAME_ATOL)


def test_grid_and_raster_size_mismatch_are_clear_errors(model_path: Path) -> None:
    fusion = OnnxFusion(model_path)
    with pytest.raises(ValueError, match=r"288 px.*64 px"):
        fusion.fuse(_tile(1, seed=0), TileGrid("EPSG:32632"))
    with pytest.raises(ValueError, match="rasters"):
        fusion.fuse_batch([_tile(1, seed=0, size=32)], GRID)
    with pytest.raises(ValueError):
        OnnxFusion(model_path, batch_size=0)


# ----------------------------------------------------------------------------- integrity


def test_tampered_model_is_refused_with_both_hashes(model_path: Path, tmp_path: Path) -> None:
    target = _copy_with_card(model_path, tmp_path)
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x01  # flip one bit of one byte
    target.write_bytes(bytes(data))
    expected, actual = read_card(target).sha256, sha256_hex(bytes(data))
    with pytest.raises(ModelIntegrityError) as info:
        OnnxFusion(target)
    assert expected in str(info.value) and actual in str(info.value)
    assert (info.value.expected_sha256, info.value.actual_sha256) == (expected, actual)


def test_model_without_or_with_a_broken_card_is_refused(model_path: Path, tmp_path: Path) -> None:
    target = tmp_path / "gnmap.onnx"
    target.write_bytes(model_path.read_bytes())
    with pytest.raises(ModelIntegrityError, match="no model card"):
        load_verified_model(target)
    card_path(target).write_text("{not json")
    with pytest.raises(ModelIntegrityError):
        load_verified_model(target)
    card_path(target).write_text(json.dumps({"format": "other/1"}))
    with pytest.raises(ModelIntegrityError, match="model card"):
        load_verified_model(target)


def test_card_config_must_match_onnx_metadata(model_path: Path, tmp_path: Path) -> None:
    target = _copy_with_card(model_path, tmp_path)
    card = read_card(target)
    write_card(target, {**card.config, "embed_dim": 999}, card.training_data, card.seed, card.duration_s)
    with pytest.raises(ModelIntegrityError, match="differs"):
        OnnxFusion(target)


def test_write_and_read_card_roundtrip(tmp_path: Path) -> None:
    model = tmp_path / "m.onnx"
    model.write_bytes(b"abc")
    when = datetime(2025, 1, 2, 3, 4, 5, tzinfo=UTC)
    card = write_card(model, {"a": 1}, "two maps", seed=7, duration_s=12.5, quality={"f1": 0.7}, created_at=when)
    assert card_path(model) == tmp_path / "m.card.json"
    assert card == read_card(model)
    assert card.sha256 == sha256_hex(b"abc") and card.created_at == "2025-01-02T03:04:05+00:00"
    data, loaded = load_verified_model(model)
    assert data == b"abc" and isinstance(loaded, ModelCard)
    assert not list(tmp_path.glob(".*tmp"))
    with pytest.raises(ValueError, match="sha256"):
        ModelCard.from_json(json.dumps({**json.loads(card.to_json()), "sha256": "xyz"}))


# ----------------------------------------------------------------------------- no torch in production


def test_importing_neural_fusion_does_not_import_torch() -> None:
    code = "import pipeline.fusion.neural, pipeline.fusion.model_card, sys; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=120)


#: the shipped model's probabilities sum to 1 within this (float32 softmax over 4 classes)
SHIPPED_PROB_ATOL = 1e-5


def test_shipped_model_fuses_a_real_tile_where_torch_cannot_be_imported() -> None:
    """The production path end to end on ONNX Runtime: a simulated tour observed on a tile of the
    default grid, through the shipped model, in a process where ``import torch`` fails."""
    shipped = REPO / "models" / "shipped" / "gnmap-default.onnx"
    if not shipped.is_file():
        pytest.skip("no shipped model")
    code = (
        "import sys\n"
        "sys.modules['torch'] = None  # any import of torch now raises ImportError\n"
        "import numpy as np\n"
        "from pipeline.core.elements import Category, MapElement\n"
        "from pipeline.fusion.neural import OnnxFusion\n"
        "from pipeline.raster.observations import observe_tile\n"
        "from pipeline.core.tiles import TileGrid, TileKey\n"
        "from pipeline.core.tours import WorldTour\n"
        "grid = TileGrid('EPSG:32632')\n"
        "key = TileKey(grid.crs, 10, 20)\n"
        "x0, y0, x1, y1 = grid.bounds_xy_m(key)\n"
        "line = MapElement(Category.DIVIDER, np.array([[x0 + 2.0, y0 + 20.0], [x1 - 2.0, y0 + 24.0]]))\n"
        "footprint = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])\n"
        "tours = [WorldTour(f't{i}', grid.crs, [line], [footprint]) for i in range(3)]\n"
        "(probs,) = OnnxFusion(sys.argv[1]).fuse_batch([observe_tile(tours, key, grid)], grid)\n"
        "size = grid.raster_size_px\n"
        "assert probs.shape == (4, size, size) and probs.dtype == np.float32, probs.shape\n"
        "assert np.all(probs >= 0)\n"
        "assert np.abs(probs.sum(axis=0) - 1.0).max() <= float(sys.argv[2])\n"
        "assert (probs.argmax(axis=0) == 2).any()  # the divider is found\n"
        "print('ok')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code, str(shipped), str(SHIPPED_PROB_ATOL)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
