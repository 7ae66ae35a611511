"""Tests of pipeline.align.model: a tour's fixed geometry and the flat parameter layout.

A straight 600 m trajectory in EPSG:32632 metres; exact values (tolerance 1e-9 m).
"""

from __future__ import annotations

import numpy as np

from pipeline.align.config import AlignmentConfig
from pipeline.align.model import N_RIGID, TourParams, build_tour_model
from pipeline.core.elements import Category, MapElement
from pipeline.core.tours import WorldTour

CRS = "EPSG:32632"
TRAJECTORY_XY_M = np.column_stack([np.arange(0.0, 601.0, 10.0), np.zeros(61)])


def test_model_resamples_path_and_spaces_knots() -> None:
    model = build_tour_model(WorldTour("t", CRS, [], [], TRAJECTORY_XY_M), AlignmentConfig())
    assert len(model.path) == 121  # every 5 m, both ends
    np.testing.assert_allclose(model.path[[0, -1]], [[0.0, 0.0], [600.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(model.pivot_xy, [300.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(model.knots_s, [0.0, 200.0, 400.0, 600.0], atol=1e-9)  # ceil(600 / 250) segments
    assert model.n_knots == 4


def test_model_without_drift_or_trajectory() -> None:
    assert (
        build_tour_model(
            WorldTour("t", CRS, [], [], TRAJECTORY_XY_M), AlignmentConfig(drift_knot_spacing_m=None)
        ).n_knots
        == 0
    )
    short = build_tour_model(WorldTour("t", CRS, [], [], TRAJECTORY_XY_M[:10]), AlignmentConfig())
    assert short.n_knots == 0  # 90 m is under half a knot spacing
    element = MapElement(Category.DIVIDER, np.array([[10.0, 2.0], [30.0, 4.0]]))
    bare = build_tour_model(WorldTour("t", CRS, [element]), AlignmentConfig())
    assert len(bare.path) == 0 and bare.n_knots == 0
    np.testing.assert_allclose(bare.pivot_xy, [20.0, 3.0], atol=1e-9)  # the elements' centroid
    np.testing.assert_allclose(build_tour_model(WorldTour("e", CRS, []), AlignmentConfig()).pivot_xy, [0.0, 0.0])


def test_params_layout() -> None:
    config = AlignmentConfig()
    models = [
        build_tour_model(WorldTour("a", CRS, [], [], TRAJECTORY_XY_M), config),
        build_tour_model(WorldTour("b", CRS, []), config),
    ]
    params = TourParams.zeros(models)
    assert params.sizes.tolist() == [N_RIGID + 8, N_RIGID]
    assert params.start.tolist() == [0, N_RIGID + 8]
    assert len(params.values) == 2 * N_RIGID + 8 and not params.values.any()
    vec = params.of(1)
    vec[:] = 1.0  # a copy
    assert not params.values.any()
    assert len(params.theta_rad) == 2
