"""Tests for pipeline/sim/error_processes.py: the smooth random process."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.sim.error_processes import smooth_process


def test_smooth_process_statistics_and_smoothness() -> None:
    s = np.linspace(0.0, 1000.0, 201)
    samples = np.stack([smooth_process(s, 0.2, 200.0, 1, np.random.default_rng(i))[:, 0] for i in range(400)])
    assert samples.std() == pytest.approx(0.2, rel=0.1)
    # correlation at a lag of one correlation length ~ exp(-1/2), tolerance 0.1
    lag = 40  # 200 m at 5 m spacing
    corr = np.mean(samples[:, :-lag] * samples[:, lag:]) / samples.var()
    assert corr == pytest.approx(math.exp(-0.5), abs=0.1)
    assert np.abs(np.diff(samples, axis=1)).max() < 0.1  # no jumps over 5 m
    ring = smooth_process(np.array([0.0, 30.0]), 1.0, 8.0, 2, np.random.default_rng(0), period_m=30.0)
    assert np.allclose(ring[0], ring[1], atol=1e-9)
    assert np.allclose(smooth_process(s, 0.0, 10.0, 2, np.random.default_rng(0)), 0.0)
