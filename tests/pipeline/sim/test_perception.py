"""Tests for pipeline/sim/perception.py: the per-frame output (clipping, slivers, range-dependent miss)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category
from pipeline.core.geometry import Affine2D
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.perception import PerceivedElement, render_frames


def _identity_frame() -> Affine2D:
    """One frame whose ego frame is the world frame."""
    return Affine2D(np.eye(2)[None], np.zeros((1, 2)))


def test_render_splits_a_line_that_leaves_and_reenters_the_box() -> None:
    u_shape = np.array([[-20.0, 0.0], [-20.0, 40.0], [20.0, 40.0], [20.0, 0.0]])  # out at y=15, back in
    perceived = [PerceivedElement(u_shape, Category.BOUNDARY, 4)]
    cfg = SimulatorConfig.noiseless().resolved()
    elements, sources = render_frames(perceived, _identity_frame(), cfg, np.random.default_rng(0))
    assert len(elements[0]) == 2 and sources[0] == [4, 4]
    for e in elements[0]:
        assert np.allclose(np.abs(e.xy_m[:, 0]), 20.0, atol=1e-9)
        assert e.xy_m[:, 1].max() == pytest.approx(15.0, abs=1e-9)


def test_render_clips_crossings_and_drops_slivers_and_empty_input() -> None:
    big = np.array([[25.0, -5.0], [35.0, -5.0], [35.0, 5.0], [25.0, 5.0]])  # half inside (x <= 30)
    sliver = np.array([[29.9, -5.0], [31.0, -5.0], [31.0, 5.0], [29.9, 5.0]])  # 0.1 m x 10 m inside
    outside = np.array([[40.0, 0.0], [50.0, 0.0]])
    perceived = [
        PerceivedElement(big, Category.PED_CROSSING, 0),
        PerceivedElement(sliver, Category.PED_CROSSING, 1),
        PerceivedElement(outside, Category.DIVIDER, 2),
    ]
    cfg = SimulatorConfig.noiseless().resolved()
    elements, sources = render_frames(perceived, _identity_frame(), cfg, np.random.default_rng(0))
    assert sources == [[0]]
    assert shapely.Polygon(elements[0][0].xy_m).area == pytest.approx(50.0, abs=1e-9)
    empty, empty_sources = render_frames([], _identity_frame(), cfg, np.random.default_rng(0))
    assert empty == [[]] and empty_sources == [[]]


def test_range_dependent_miss_drops_far_parts_more() -> None:
    near = np.array([[-1.0, 0.5], [1.0, 0.5]])
    far = np.array([[27.0, 14.0], [29.0, 14.0]])
    perceived = [PerceivedElement(near, Category.DIVIDER, 0), PerceivedElement(far, Category.DIVIDER, 1)]
    cfg = SimulatorConfig.noiseless(range_miss_prob=1.0).resolved()
    shown = np.zeros(2)
    for i in range(200):
        _, sources = render_frames(perceived, _identity_frame(), cfg, np.random.default_rng(i))
        shown += np.isin([0, 1], sources[0])
    # miss probability = distance / 33.5 m: near ~0.03, far ~0.93; tolerance ~4 binomial std
    assert shown[0] / 200 > 0.9 and shown[1] / 200 < 0.2
