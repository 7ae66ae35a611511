"""Tests of pipeline.align.samples: densify, locate on the path and knots, thin per voxel.

Short dividers 3 m beside a straight 600 m trajectory (EPSG:32632 metres); knots every 200 m.
Tolerances: 1e-9 m for positions and fractions.
"""

from __future__ import annotations

import numpy as np

from pipeline.align.config import AlignmentConfig
from pipeline.align.model import build_tour_model
from pipeline.align.samples import TourSamples, build_tour_samples
from pipeline.core.elements import Category, MapElement
from pipeline.core.tours import WorldTour

CRS = "EPSG:32632"
TRAJECTORY_XY_M = np.column_stack([np.arange(0.0, 601.0, 10.0), np.zeros(61)])
CONFIG = AlignmentConfig(drift_knot_spacing_m=200.0, max_query_points_per_tour=50)


def _dividers(copies: int = 1) -> list[MapElement]:
    """10 m dividers every 20 m, 3 m left of the trajectory, each seen ``copies`` times."""
    return [
        MapElement(Category.DIVIDER, np.array([[x, 3.0], [x + 10.0, 3.0]]))
        for x in np.arange(5.0, 590.0, 20.0)
        for _ in range(copies)
    ]


def _samples(elements: list[MapElement]) -> TourSamples:
    tour = WorldTour("t", CRS, elements, [], TRAJECTORY_XY_M)
    return build_tour_samples(tour, build_tour_model(tour, CONFIG), CONFIG)


def test_copies_of_an_element_thin_to_one_set() -> None:
    once, thrice = _samples(_dividers(1)), _samples(_dividers(3))
    assert len(once) == len(thrice) > 0
    np.testing.assert_allclose(thrice.xy, once.xy, atol=1e-9)
    np.testing.assert_allclose(np.abs(once.tangent), np.tile([1.0, 0.0], (len(once), 1)), atol=1e-9)


def test_knots_pivots_query_subset_and_gauge_design() -> None:
    s = _samples(_dividers())
    # each sample pivots on its element's centroid projected onto the path, 3 m below it
    np.testing.assert_allclose(s.pivot[:, 1], 0.0, atol=1e-9)
    assert np.all(np.abs(s.xy[:, 0] - s.pivot[:, 0]) <= 5.0 + 1e-9)
    assert 3.0 <= s.lever_m <= np.hypot(5.0, 3.0) + 1e-9
    # arc length of the pivot = its x; knots at 0, 200, 400, 600 m
    np.testing.assert_allclose(s.knot, np.minimum(s.pivot[:, 0] // 200.0, 2), atol=0)
    np.testing.assert_allclose(s.frac, (s.pivot[:, 0] - 200.0 * s.knot) / 200.0, atol=1e-9)
    assert 0 < s.is_query.sum() <= CONFIG.max_query_points_per_tour
    # one gauge design row [1, 1 - frac, frac] per query sample, summed per 200 m cell
    assert s.gauge_count.sum() == s.is_query.sum()
    np.testing.assert_allclose(s.gauge_design_sum[:, 0], s.gauge_count, atol=1e-9)
    np.testing.assert_allclose(s.gauge_design_sum.sum(axis=1), 2.0 * s.gauge_count, atol=1e-9)
    np.testing.assert_allclose(s.gauge_normal[0], s.gauge_design_sum.sum(axis=0), atol=1e-9)


def test_empty_tour_has_no_samples() -> None:
    s = _samples([])
    assert len(s) == 0 and s.lever_m == 0.0 and len(s.gauge_count) == 0
