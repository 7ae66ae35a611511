"""Calibration of element scores (pipeline/eval/calibration.py). Tolerance 1e-12."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.core.elements import Category, MapElement
from pipeline.eval.calibration import ece_noise_floor, expected_calibration_error, reliability_bins
from pipeline.eval.chamfer import ChamferAP

TOL = 1e-12


def test_calibrated_scores_have_no_error_and_overconfident_ones_do() -> None:
    scores = np.array([0.25] * 4 + [0.75] * 4)
    real = np.array([True, False, False, False, True, True, True, False])
    assert expected_calibration_error(scores, real) == pytest.approx(0.0, abs=TOL)
    assert expected_calibration_error(np.full(5, 0.9), np.zeros(5, dtype=bool)) == pytest.approx(0.9, abs=TOL)
    assert math.isnan(expected_calibration_error(np.zeros(0), np.zeros(0, dtype=bool)))


def test_bins_are_equal_width_and_the_last_includes_one() -> None:
    bins = reliability_bins(np.array([0.0, 0.05, 0.1, 1.0]), np.array([False, True, True, True]), n_bins=10)
    assert [b.n for b in bins] == [2, 1, 0, 0, 0, 0, 0, 0, 0, 1]
    assert bins[0].mean_score == pytest.approx(0.025, abs=TOL) and bins[0].fraction_real == 0.5
    assert math.isnan(bins[2].mean_score)


def _line(y_m: float, score: float) -> MapElement:
    return MapElement(Category.DIVIDER, np.array([[0.0, y_m], [30.0, y_m]]), score)


def test_the_chamfer_matches_feed_the_calibration() -> None:
    ap = ChamferAP()
    # a real line at score 0.8 and a ghost 20 m away at score 0.6
    ap.add([_line(0.0, 0.8), _line(20.0, 0.6)], [_line(0.0, 1.0)])
    scores, real = ap.matches(1.0)
    assert sorted(zip(scores.tolist(), real.tolist(), strict=True)) == [(0.6, False), (0.8, True)]
    # bins of 0.8 (real) and 0.6 (not): |1 - 0.8| and |0 - 0.6|, weighted equally
    assert ap.report().ece == pytest.approx(0.5 * 0.2 + 0.5 * 0.6, abs=TOL)


def test_the_noise_floor_is_what_perfect_calibration_shows_by_chance() -> None:
    scores = np.random.default_rng(1).uniform(0.0, 1.0, 130)
    floor = ece_noise_floor(scores)
    # a few hundred elements: bins of about 13, each scattering by sqrt(p (1 - p) / 13)
    assert 0.04 < floor < 0.12
    assert ece_noise_floor(np.random.default_rng(1).uniform(0.0, 1.0, 20_000)) < 0.01
    assert ece_noise_floor(scores) == floor  # seeded
    assert np.isnan(ece_noise_floor(np.zeros(0)))
