"""``gnmap bench reproduce`` logic (bench/reproduce.py) on small exported models."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.bootstrap import F1Difference
from bench.quality import Scenario
from bench.reproduce import ReproductionReport, ReproductionRow, compare_models, write_reproduction
from pipeline.fusion.model_card import write_card
from pipeline.sim.maps.procedural import CityConfig, generate_city


def _export(path: Path, seed: int, draw_nothing: bool = False) -> Path:
    """An untrained 288 px model (its consensus prior votes like the classic fusion)."""
    torch = pytest.importorskip("torch")
    from dataclasses import replace

    from models.config import PRESETS
    from models.export import export_onnx
    from models.gnmap_net import GNMapNet

    cfg = replace(PRESETS["small"], seed=seed)
    torch.manual_seed(seed)
    model = GNMapNet(cfg)
    if draw_nothing:
        with torch.no_grad():
            model.refiner.prior_bias.fill_(-100.0)  # every element logit far below background
    onnx = export_onnx(model.eval(), cfg, path)
    write_card(onnx, cfg.to_dict(), {"synthetic": "untrained"}, seed=seed, duration_s=1.0, quality={})
    return onnx


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return Scenario("city", generate_city(CityConfig(seed=5, size_m=(150.0, 150.0))), tours_per_tile=3.0)


def test_a_model_reproduces_itself_and_a_blind_one_does_not(tmp_path: Path, scenario: Scenario) -> None:
    ref = _export(tmp_path / "ref.onnx", seed=0)
    copy = _export(tmp_path / "copy.onnx", seed=0)
    same = compare_models(ref, copy, [scenario], log=lambda _: None)
    assert same.reproduced and same.config_differences == {}
    (row,) = same.rows
    assert row.difference.diff == 0.0 and row.f1_reference == row.f1_candidate > 0.3
    assert row.verdict == "equivalent"

    blind = _export(tmp_path / "blind.onnx", seed=1, draw_nothing=True)
    report = compare_models(ref, blind, [scenario], log=lambda _: None)
    assert not report.reproduced
    (row,) = report.rows
    assert row.f1_candidate == 0.0 and row.difference.high < 0 and row.verdict == "different"
    assert report.config_differences == {"seed": (0, 1)}

    json_path, md_path = write_reproduction(report, tmp_path / "out")
    data = json.loads(json_path.read_text())
    assert data["reproduced"] is False and data["scenarios"][0]["verdict"] == "different"
    assert "does not (or not demonstrably) reproduce" in md_path.read_text()
    suffixed = write_reproduction(report, tmp_path / "out", "-validation")
    assert [p.name for p in suffixed] == ["reproduce-validation.json", "reproduce-validation.md"]


def test_verdicts_follow_the_interval_and_the_margin() -> None:
    def row(low: float, high: float) -> ReproductionRow:
        return ReproductionRow("s", 10, 0.7, 0.7, F1Difference(0.0, low, high, 0.95, 10, 4, 100), 0.02)

    assert row(-0.01, 0.015).verdict == "equivalent"
    assert row(-0.03, 0.01).verdict == "inconclusive"  # contains 0 but wider than the margin
    assert row(0.025, 0.04).verdict == "different"
    assert row(float("nan"), float("nan")).verdict == "inconclusive"
    report = ReproductionReport(Path("a"), Path("b"), {}, (1.0, 1.0), (row(-0.01, 0.01), row(-0.03, 0.01)))
    assert not report.reproduced
    assert not ReproductionReport(Path("a"), Path("b"), {}, (1.0, 1.0), ()).reproduced
