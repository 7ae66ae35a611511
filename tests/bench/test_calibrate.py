"""Fitting a confidence model on validation scenarios (bench/calibrate.py)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibrate import (
    FEATURE_SETS,
    THIN_TOURS_PER_TILE,
    THRESHOLDS,
    _labelled_validation,
    calibration_scenarios,
    fit_confidence,
)
from bench.quality import Scenario
from pipeline.change.config import FreshnessConfig
from pipeline.core.elements import CATEGORIES, MapElement
from pipeline.fusion.confidence import FEATURES, ConfidenceModel, is_published
from pipeline.fusion.vote import VoteFusion
from pipeline.release.builder import build_full_release
from pipeline.sim.maps.procedural import CityConfig, generate_city


def test_fit_on_a_small_city_calibrates_on_its_own_elements_and_picks_listed_thresholds() -> None:
    city = Scenario("city", generate_city(CityConfig(seed=5, size_m=(150.0, 150.0))), tours_per_tile=3.0, seed=11)
    scenarios = calibration_scenarios([city])
    assert [s.name for s in scenarios] == ["city", "city-thin"]
    assert scenarios[1].tours_per_tile == THIN_TOURS_PER_TILE and scenarios[1].seed == 12
    log: list[str] = []
    model = fit_confidence(VoteFusion(), "vote|test", scenarios, command="test", log=log.append)
    assert model.calibrates == "vote|test" and set(model.classes) == set(CATEGORIES)
    assert all(model.threshold(c) in THRESHOLDS for c in CATEGORIES)
    fitted = model.fitted_on
    assert fitted["scenarios"] == ["city", "city+aligned", "city-thin", "city-thin+aligned"]
    assert fitted["command"] == "test"
    # on the elements it was fitted on, the logistic fit is better calibrated than vote's raw fraction
    assert fitted["ece_fitted"] < fitted["ece_raw"]
    # the feature set is the one that transfers best to a scenario left out of the fit
    assert set(fitted["ece_held_out"]) == set(FEATURE_SETS)
    assert fitted["ece_held_out"][fitted["feature_set"]] == min(fitted["ece_held_out"].values())
    unused = [i for i, f in enumerate(FEATURES) if f not in FEATURE_SETS[fitted["feature_set"]]]
    assert all(model.classes[c].weights[i] == 0.0 for c in CATEGORIES for i in unused)
    assert any("pixel F1 by publish threshold" in line for line in log)
    assert ConfidenceModel.from_json(model.to_json()).digest == model.digest


def test_fit_refuses_a_method_that_is_already_calibrated() -> None:
    calibrated = VoteFusion(confidence=ConfidenceModel("vote|test", {}))
    city = Scenario("city", generate_city(CityConfig(seed=5, size_m=(150.0, 150.0))))
    with pytest.raises(ValueError, match="raw scores"):
        fit_confidence(calibrated, "vote|test", [city])


def test_thresholds_are_chosen_on_the_map_the_builder_publishes_with_the_fit() -> None:
    """The calibrated features the threshold search scores, split by the fitted thresholds, are
    the map layer a release with the fitted method publishes (tolerance: the fusion cache rounds
    scores to 1e-4, after calibration in the service and before it in the fit; coordinates are
    the same)."""
    city = Scenario("city", generate_city(CityConfig(seed=5, size_m=(150.0, 150.0))), tours_per_tile=3.0, seed=11)
    fused, *_ = _labelled_validation(VoteFusion(), [city], False, lambda _: None)
    model = fit_confidence(VoteFusion(), "vote|test", [city], with_alignment=False, log=lambda _: None)
    scored = [e for e in fused[0].calibrated(model, VoteFusion()) if is_published(e, model.thresholds())]
    method = VoteFusion(confidence=model)
    published = build_full_release(fused[0].tiles, fused[0].grid, method, freshness=FreshnessConfig()).map().elements
    assert len(scored) == len(published) > 0
    for a, b in zip(sorted(scored, key=_key), sorted(published, key=_key), strict=True):
        assert a.category == b.category and a.score == pytest.approx(b.score, abs=2e-4)
        assert np.allclose(a.xy_m, b.xy_m, atol=1e-9)


def _key(e: MapElement) -> tuple[str, float, float]:
    return (e.category.value, float(e.xy_m[0][0]), float(e.xy_m[0][1]))
