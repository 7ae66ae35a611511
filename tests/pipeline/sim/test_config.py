"""Tests for pipeline/sim/config.py: validation, the noise scales and the presets."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pipeline.core.tours import SensorRange
from pipeline.sim.config import SimulatorConfig


@pytest.mark.parametrize(
    "bad",
    [
        {"frame_spacing_m": 0.0},
        {"detection_prob": 1.5},
        {"pose_bias_xy_sigma_m": -0.1},
        {"route_length_m": (10.0, 5.0)},
        {"resample_points": (2, 20)},
        {"sensor": SensorRange(-80.0, 80.0, -60.0, 60.0)},
        {"sensor": SensorRange(10.0, -10.0, -15.0, 15.0)},
        {"truncation_max_fraction": 1.0},
        {"ghost_kind_weights": (0.0, 0.0, 0.0)},
        {"start_time_utc": "yesterday"},
        {"speed_mps": math.nan},
        {"ghost_rate_per_100m": -1},
        {"n_vehicles": 0},
    ],
)
def test_config_rejects_invalid_values(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SimulatorConfig(**bad)  # type: ignore[arg-type]


def test_resolved_folds_scales_into_knobs() -> None:
    base = SimulatorConfig()
    doubled = dataclasses.replace(base, pose_error_scale=2.0).resolved()
    assert doubled.pose_bias_xy_sigma_m == pytest.approx(2 * base.pose_bias_xy_sigma_m, abs=1e-12)
    assert doubled.vertex_noise_sigma_m == pytest.approx(base.vertex_noise_sigma_m, abs=1e-12)
    assert doubled.pose_error_scale == 1.0
    noisy = dataclasses.replace(base, noise_scale=2.0).resolved()
    assert 1 - noisy.detection_prob == pytest.approx(2 * (1 - base.detection_prob), abs=1e-12)
    assert noisy.ghost_rate_per_100m == pytest.approx(2 * base.ghost_rate_per_100m, abs=1e-12)
    assert dataclasses.replace(base, noise_scale=10.0).resolved().detection_prob == 0.0  # clamped
    off = dataclasses.replace(base, noise_scale=0.0).resolved()
    assert off.detection_prob == 1.0
    assert off.ghost_rate_per_100m == off.pose_bias_xy_sigma_m == off.flicker_miss_prob == 0.0


def test_noiseless_allows_switching_one_error_on() -> None:
    cfg = SimulatorConfig.noiseless(confusion_prob=1.0).resolved()
    assert cfg.confusion_prob == 1.0
    assert cfg.detection_prob == 1.0 and cfg.pose_bias_heading_sigma_deg == 0.0


def test_randomized_is_seeded_and_bounded() -> None:
    a = SimulatorConfig.randomized(np.random.default_rng(3))
    b = SimulatorConfig.randomized(np.random.default_rng(3))
    assert a == b
    base = SimulatorConfig()
    draws = [SimulatorConfig.randomized(np.random.default_rng(i), spread=2.0) for i in range(20)]
    ratios = np.array([d.pose_bias_xy_sigma_m / base.pose_bias_xy_sigma_m for d in draws])
    assert ratios.min() >= 0.5 - 1e-12 and ratios.max() <= 2.0 + 1e-12
    assert len(set(ratios.round(6))) == 20  # varied
    assert all(0.0 <= d.detection_prob <= 1.0 for d in draws)
    with pytest.raises(ValueError):
        SimulatorConfig.randomized(np.random.default_rng(0), spread=0.5)
