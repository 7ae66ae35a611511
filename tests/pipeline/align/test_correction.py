"""Tests of pipeline.align.correction: applying a pose correction to points and tours, its JSON.

Tolerances are stated per test (1e-9 m for exact inverses, 1e-12 m for interpolation).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.align.correction import STATUS_ALIGNED, PoseCorrection, project_onto_path
from pipeline.core.elements import Category, FloatArray, MapElement
from pipeline.core.tours import WorldTour

CRS = "EPSG:32632"
ORIGIN = np.array([460000.0, 5427000.0])


def _rot(deg: float) -> FloatArray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s], [s, c]])


def _corrections() -> list[PoseCorrection]:
    """A full correction (path, drift knots, residuals, aligned) and a bare one (``None`` residuals)."""
    path = tuple((460000.0 + 5.0 * i, 5427000.0) for i in range(21))
    full = PoseCorrection(
        "t0",
        dx_m=-0.31,
        dy_m=0.2,
        dtheta_deg=-0.47,
        pivot_xy_m=(460050.0, 5427000.0),
        path_xy_m=path,
        drift_knots_s_m=(0.0, 50.0, 100.0),
        drift_knots_dxy_m=((0.01, -0.02), (0.0, 0.03), (-0.05, 0.0)),
        n_points=812,
        residual_rms_before_m=0.21,
        residual_rms_after_m=0.05,
        converged=True,
        status=STATUS_ALIGNED,
    )
    return [full, PoseCorrection("t1")]


def test_json_round_trip() -> None:
    for c in _corrections():
        text = json.dumps(c.as_dict())
        back = PoseCorrection.from_dict(json.loads(text))
        assert back == c
    with pytest.raises(ValueError, match="format"):
        PoseCorrection.from_dict({"tour_id": "x"})
    with pytest.raises(ValueError, match="bad"):
        PoseCorrection.from_dict({"format": "gnmap-pose-correction/1", "tour_id": "x"})


def test_apply_inverts_the_pose_error_model() -> None:
    """A frame-wise error a + b + R(h)(p - a) is undone exactly by the matching correction (1e-9 m)."""
    traj = ORIGIN + np.column_stack([np.arange(0.0, 101.0, 5.0), np.zeros(21)])
    corr = PoseCorrection(
        "t",
        dx_m=-0.3,
        dy_m=0.2,
        dtheta_deg=-0.5,
        pivot_xy_m=tuple(traj.mean(axis=0)),
        path_xy_m=tuple(map(tuple, traj)),
    )
    pivot = traj[7]
    true_pts = pivot + np.array([[0.0, 5.0], [0.0, -4.0], [0.0, 12.0]])  # beside the pose
    reported = pivot + np.array([0.3, -0.2]) + (true_pts - pivot) @ _rot(0.5).T
    # apply() pivots each point on its projection onto the path (= pivot + bias along x here)
    fixed = corr.apply_with_pivots(reported, np.tile(pivot + [0.3, -0.2], (3, 1)), np.full(3, 35.0))
    np.testing.assert_allclose(fixed, true_pts, atol=1e-9)
    tour = WorldTour("t", CRS, [MapElement(Category.DIVIDER, reported)], [reported[:3]], traj)
    moved = corr.apply_to_tour(tour)
    np.testing.assert_allclose(moved.trajectory_xy_m, traj + [-0.3, 0.2], atol=1e-9)
    assert len(moved.footprints_xy_m) == 1 and moved.elements[0].category is Category.DIVIDER
    np.testing.assert_allclose(corr.apply(np.zeros((0, 2))), np.zeros((0, 2)))
    with pytest.raises(ValueError, match="applied to tour"):
        corr.apply_to_tour(WorldTour("other", CRS, []))


def test_drift_translation_interpolates() -> None:
    corr = PoseCorrection(
        "t",
        dx_m=1.0,
        drift_knots_s_m=(0.0, 100.0),
        drift_knots_dxy_m=((0.0, 0.0), (0.2, -0.4)),
    )
    np.testing.assert_allclose(
        corr.translation_at(np.array([-10.0, 50.0, 200.0])), [[1.0, 0.0], [1.1, -0.2], [1.2, -0.4]], atol=1e-12
    )
    with pytest.raises(ValueError, match="increasing"):
        PoseCorrection("t", drift_knots_s_m=(1.0, 1.0), drift_knots_dxy_m=((0, 0), (0, 0)))
    assert PoseCorrection("t").apply(np.ones((2, 2))).tolist() == [[1.0, 1.0], [1.0, 1.0]]


def testproject_onto_path() -> None:
    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    pts = np.array([[4.0, 3.0], [12.0, 6.0], [-5.0, 1.0]])
    proj, s = project_onto_path(path, pts, np.zeros(2))
    np.testing.assert_allclose(proj, [[4.0, 0.0], [10.0, 6.0], [0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(s, [4.0, 16.0, 0.0], atol=1e-12)
    proj, s = project_onto_path(np.zeros((0, 2)), pts, np.array([1.0, 2.0]))
    np.testing.assert_allclose(proj, np.tile([1.0, 2.0], (3, 1)))
