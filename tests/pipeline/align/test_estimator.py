"""Tests of pipeline.align.estimator on synthetic tours built here (no simulator dependency).

Ground truth: a 4-lane road (straight, 90 deg curve, straight; ~390 m) in EPSG:32632 around
(460000, 5427000) with boundaries, dividers and two crossings. Each tour drives a lane, takes a
frame every 8 m, sees ~65% of the elements clipped to a 60 m x 30 m sensor box, and reports its
poses with a GNSS bias and a heading bias: an element seen from frame i is displaced as
``a_i + b + R(h) (p - a_i)`` (so the true correction is ``dtheta = -h``, ``(dx, dy) = -b``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pytest
import shapely
from scipy.spatial import cKDTree
from shapely.geometry import LineString, Polygon

from pipeline.align.config import AlignmentConfig
from pipeline.align.correction import (
    STATUS_ALIGNED,
    STATUS_SINGLE_TOUR,
    STATUS_TOO_FEW_MATCHES,
    PoseCorrection,
    apply_corrections,
)
from pipeline.align.estimator import align_tours
from pipeline.core.elements import Category, FloatArray, MapElement
from pipeline.core.geometry import densify
from pipeline.core.tours import SensorRange, WorldTour

CRS = "EPSG:32632"
ORIGIN = np.array([460000.0, 5427000.0])


def _centreline() -> FloatArray:
    """Road centre (M, 2), 1 m spacing, CRS metres: 150 m east, R=40 m left turn, 150 m north."""
    a = np.column_stack([np.arange(0.0, 150.0, 1.0), np.zeros(150)])
    ang = np.linspace(-math.pi / 2, 0.0, 64)[:-1]
    b = np.column_stack([150.0 + 40.0 * np.cos(ang), 40.0 + 40.0 * np.sin(ang)])
    c = np.column_stack([np.full(151, 190.0), np.arange(40.0, 191.0, 1.0)])
    return ORIGIN + np.concatenate([a, b, c])


def _offset(line: FloatArray, offset_m: float) -> FloatArray:
    """Parallel polyline, ``offset_m`` to the left."""
    t = np.gradient(line, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return line + offset_m * np.column_stack([-t[:, 1], t[:, 0]])


def _ground_truth(shift: FloatArray | None = None) -> list[MapElement]:
    centre = _centreline() + (0.0 if shift is None else shift)
    elements = [MapElement(Category.BOUNDARY, _offset(centre, o)) for o in (-7.0, 7.0)]
    elements += [MapElement(Category.DIVIDER, _offset(centre, o)) for o in (-3.5, 0.0, 3.5)]
    for i in (60, 320):  # crossings 4 m along x 14 m across, on the straight parts
        p, q = centre[i], centre[i + 4]
        u = (q - p) / np.linalg.norm(q - p)
        n = np.array([-u[1], u[0]])
        elements.append(MapElement(Category.PED_CROSSING, np.array([p - 7 * n, q - 7 * n, q + 7 * n, p + 7 * n])))
    return elements


@dataclass
class TrueError:
    """Applied pose error of one tour: bias (metres) and CCW heading error (degrees)."""

    bias_m: FloatArray
    heading_deg: float
    drift_per_km: FloatArray = field(default_factory=lambda: np.zeros(2))


def _rot(deg: float) -> FloatArray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s], [s, c]])


def _make_tour(
    tour_id: str,
    gt: list[MapElement],
    rng: np.random.Generator,
    *,
    reverse: bool,
    bias_m: FloatArray,
    heading_deg: float,
    detect: float = 0.65,
    ghost_fraction: float = 0.1,
    jitter_m: float = 0.05,
    frame_step_m: float = 8.0,
    shift: FloatArray | None = None,
    drift: tuple[float, float] = (0.0, 0.0),
) -> WorldTour:
    """One tour observing ``gt`` from the right-hand lane of its direction, with pose errors."""
    centre = _centreline() + (0.0 if shift is None else shift)
    lane = _offset(centre, 1.75 if reverse else -1.75)
    lane = lane[::-1] if reverse else lane
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=1))]
    s0, s1 = rng.uniform(0, 40), s[-1] - rng.uniform(0, 40)
    fs = np.arange(s0, s1, frame_step_m)
    pos = np.column_stack([np.interp(fs, s, lane[:, 0]), np.interp(fs, s, lane[:, 1])])
    tangent = np.gradient(pos, axis=0)
    yaw = np.arctan2(tangent[:, 1], tangent[:, 0])
    seen = [e for e in gt if rng.random() < detect]
    box = SensorRange().box_ego_m()
    rot_err = _rot(heading_deg)
    elements: list[MapElement] = []
    footprints: list[FloatArray] = []
    trajectory = []
    for i in range(len(fs)):
        c, sn = math.cos(yaw[i]), math.sin(yaw[i])
        world_from_ego = np.array([[c, -sn], [sn, c]])
        box_w = box @ world_from_ego.T + pos[i]
        drift_i = np.array(drift) * (fs[i] - s0) / 1000.0
        err_t = bias_m + drift_i

        def report(p: FloatArray, i: int = i, err_t: FloatArray = err_t) -> FloatArray:
            return pos[i] + err_t + (p - pos[i]) @ rot_err.T

        box_poly = Polygon(box_w)
        frame_elements: list[MapElement] = []
        for e in seen:
            geom = Polygon(e.xy_m) if e.category.is_polygon else LineString(e.xy_m)
            if e.category.is_polygon:
                if box_poly.contains(geom):
                    frame_elements.append(e)
                continue
            clipped = shapely.intersection(geom, box_poly)
            for part in getattr(clipped, "geoms", [clipped]):
                xy = np.asarray(part.coords) if not part.is_empty else np.zeros((0, 2))
                if len(xy) >= 2 and part.length > 1.0:
                    frame_elements.append(MapElement(e.category, xy))
        n_ghost = rng.binomial(len(frame_elements) + 1, ghost_fraction / (1 - ghost_fraction))
        for _ in range(n_ghost):
            start = rng.uniform([-25, -14], [15, 14])
            ang = rng.uniform(0, 2 * math.pi)
            ghost = start + np.outer([0.0, rng.uniform(6, 12)], [math.cos(ang), math.sin(ang)])
            cat = Category.DIVIDER if rng.random() < 0.5 else Category.BOUNDARY
            frame_elements.append(MapElement(cat, ghost @ world_from_ego.T + pos[i], score=0.6))
        for e in frame_elements:
            xy = e.xy_m + rng.normal(0.0, jitter_m, e.xy_m.shape)
            elements.append(MapElement(e.category, report(xy), e.score))
        footprints.append(report(box_w))
        trajectory.append(pos[i] + err_t)
    return WorldTour(tour_id, CRS, elements, footprints, np.array(trajectory))


def _make_fleet(
    n: int, seed: int, ghost_fraction: float | list[float] = 0.1, drift_per_km: float = 0.0
) -> tuple[list[WorldTour], list[TrueError]]:
    """``n`` tours (alternating directions) with random bias, heading error and linear drift."""
    rng = np.random.default_rng(seed)
    gt = _ground_truth()
    tours, truth = [], []
    for k in range(n):
        mag = rng.uniform(0.3, 0.6)
        ang = rng.uniform(0, 2 * math.pi)
        bias = mag * np.array([math.cos(ang), math.sin(ang)])
        heading = rng.uniform(0.3, 0.6) * rng.choice([-1.0, 1.0])
        d_ang = rng.uniform(0, 2 * math.pi)
        drift = (drift_per_km * math.cos(d_ang), drift_per_km * math.sin(d_ang))
        gf = ghost_fraction[k] if isinstance(ghost_fraction, list) else ghost_fraction
        tours.append(
            _make_tour(
                f"t{k}", gt, rng, reverse=bool(k % 2), bias_m=bias, heading_deg=heading, ghost_fraction=gf, drift=drift
            )
        )
        truth.append(TrueError(bias, heading, np.array(drift)))
    return tours, truth


def _errors_mod_gauge(corrections: list[PoseCorrection], truth: list[TrueError]) -> tuple[FloatArray, FloatArray]:
    """Per-tour translation (m) and heading (deg) errors after removing the mean across tours."""
    dt = np.array([[c.dx_m + t.bias_m[0], c.dy_m + t.bias_m[1]] for c, t in zip(corrections, truth, strict=True)])
    dh = np.array([c.dtheta_deg + t.heading_deg for c, t in zip(corrections, truth, strict=True)])
    return np.linalg.norm(dt - dt.mean(axis=0), axis=1), np.abs(dh - dh.mean())


NO_DRIFT = AlignmentConfig(drift_knot_spacing_m=None)


@pytest.fixture(scope="module")
def fleet() -> tuple[list[WorldTour], list[TrueError]]:
    return _make_fleet(7, seed=3)


@pytest.fixture(scope="module")
def aligned(fleet: tuple[list[WorldTour], list[TrueError]]) -> list[PoseCorrection]:
    return align_tours(fleet[0], NO_DRIFT)


def test_recovers_bias_and_heading_modulo_gauge(
    fleet: tuple[list[WorldTour], list[TrueError]], aligned: list[PoseCorrection]
) -> None:
    tours, truth = fleet
    err_m, err_deg = _errors_mod_gauge(aligned, truth)
    before_m, before_deg = _errors_mod_gauge([PoseCorrection(t.tour_id) for t in tours], truth)
    # tolerance: 0.1 m and 0.1 deg per tour (errors before were 0.3-1.2 m, 0.3-1.2 deg)
    assert err_m.max() < 0.1, (err_m, before_m)
    assert err_deg.max() < 0.1, (err_deg, before_deg)
    assert all(c.converged and c.status == STATUS_ALIGNED for c in aligned)
    assert all(c.residual_rms_after_m < c.residual_rms_before_m for c in aligned)
    # the gauge: the mean bias correction over the tours is zero (tolerance 1e-9 m)
    assert np.abs(np.mean([[c.dx_m, c.dy_m] for c in aligned], axis=0)).max() < 1e-9


def _map_errors(tours: list[WorldTour], cell_m: float = 25.0) -> FloatArray:
    """Per-tour RMS offset (m) of its true (score 1) element points from the ground-truth lines.

    The offset to the nearest ground-truth point is the across-line displacement (moves along a
    line are invisible in a map). Modulo the gauge: per ``cell_m`` cell, the mean offset over the
    tours present there is removed first.
    """
    gt_pts = np.concatenate(
        [densify(e.xy_m if not e.category.is_polygon else np.r_[e.xy_m, e.xy_m[:1]], 0.05) for e in _ground_truth()]
    )
    tree = cKDTree(gt_pts)
    rows = []
    for ti, t in enumerate(tours):
        pts = np.concatenate([e.xy_m for e in t.elements if e.score == 1.0])
        _, i = tree.query(pts)
        cell = np.floor((pts - ORIGIN) / cell_m).astype(np.int64)
        rows.append(np.column_stack([np.full(len(pts), ti), cell, pts - gt_pts[i]]))
    arr = np.concatenate(rows)
    _, tc = np.unique(arr[:, :3].astype(np.int64), axis=0, return_inverse=True)
    tc = tc.reshape(-1)
    n_tc = np.bincount(tc)
    tc_off = np.column_stack([np.bincount(tc, arr[:, 3 + d]) / n_tc for d in range(2)])
    tc_key = np.unique(arr[:, :3].astype(np.int64), axis=0)
    _, cell = np.unique(tc_key[:, 1:], axis=0, return_inverse=True)
    cell = cell.reshape(-1)
    n_c = np.bincount(cell)
    mean_c = np.column_stack([np.bincount(cell, tc_off[:, d]) / n_c for d in range(2)])
    rel = np.where((n_c[cell] >= 2)[:, None], tc_off - mean_c[cell], 0.0)
    tour = tc_key[:, 0]
    return np.sqrt(np.bincount(tour, (rel**2).sum(axis=1) * n_tc) / np.bincount(tour, n_tc))


def test_corrected_elements_match_truth(
    fleet: tuple[list[WorldTour], list[TrueError]], aligned: list[PoseCorrection]
) -> None:
    """Relative across-line error of each tour's elements vs truth (tolerance 0.1 m per tour)."""
    tours, _ = fleet
    before = _map_errors(tours)
    after = _map_errors(apply_corrections(tours, aligned))
    assert after.max() < 0.1 < before.mean(), (before, after)


def _pose_translation_errors(
    tours: list[WorldTour], corrections: list[PoseCorrection], truth: list[TrueError]
) -> FloatArray:
    """RMS over each tour's poses of (estimated - true) translation, after removing the mean over all."""
    errs = []
    for tour, c, t in zip(tours, corrections, truth, strict=True):
        _, s = c.pivots_for(tour.trajectory_xy_m)
        true_shift = -(t.bias_m + np.outer(s - s.min(), t.drift_per_km) / 1000.0)
        errs.append(c.translation_at(s) - true_shift)
    mean = np.concatenate(errs).mean(axis=0)
    return np.array([np.sqrt(((e - mean) ** 2).sum(axis=1).mean()) for e in errs])


def test_drift_model_follows_drift() -> None:
    tours, _ = _make_fleet(6, seed=12, drift_per_km=1.5)  # up to 0.5 m over a tour
    corr = align_tours(tours, AlignmentConfig(drift_knot_spacing_m=150.0))
    rigid = align_tours(tours, NO_DRIFT)
    assert all(c.converged for c in corr)
    assert all(len(c.drift_knots_s_m) >= 3 for c in corr)
    err_drift = _map_errors(apply_corrections(tours, corr))
    err_rigid = _map_errors(apply_corrections(tours, rigid))
    # tolerance: 0.1 m RMS across-line error per tour, and clearly better than rigid only
    assert err_drift.max() < 0.1, (err_drift, err_rigid)
    assert err_drift.mean() < 0.8 * err_rigid.mean()
    rms = np.array([[c.residual_rms_after_m, r.residual_rms_after_m] for c, r in zip(corr, rigid, strict=True)])
    assert (rms[:, 0] <= rms[:, 1] + 1e-3).all()


def test_one_tour_with_many_ghosts_still_aligns() -> None:
    tours, truth = _make_fleet(6, seed=5, ghost_fraction=[0.3, 0.1, 0.1, 0.1, 0.1, 0.1])
    corr = align_tours(tours, NO_DRIFT)
    err_m, err_deg = _errors_mod_gauge(corr, truth)
    assert corr[0].converged
    assert err_m[0] < 0.1 and err_deg[0] < 0.1  # tolerance 0.1 m, 0.1 deg


def test_tour_with_nothing_in_common_gets_zero_correction(fleet: tuple[list[WorldTour], list[TrueError]]) -> None:
    tours, _ = fleet
    far = np.array([5000.0, 0.0])
    lonely = _make_tour(
        "lonely",
        _ground_truth(far),
        np.random.default_rng(1),
        reverse=False,
        bias_m=np.array([0.4, 0.2]),
        heading_deg=0.5,
        shift=far,
    )
    corr = align_tours([*tours[:3], lonely], NO_DRIFT)
    assert corr[-1].is_identity
    assert not corr[-1].converged
    assert corr[-1].status == STATUS_TOO_FEW_MATCHES
    assert all(c.converged for c in corr[:3])


def test_empty_and_single_and_elementless() -> None:
    assert align_tours([]) == []
    tours, _ = _make_fleet(1, seed=2)
    (single,) = align_tours(tours)
    assert single.is_identity and not single.converged and single.status == STATUS_SINGLE_TOUR
    empty_a = WorldTour("a", CRS, [])
    empty_b = WorldTour("b", CRS, [], [], np.zeros((0, 2)))
    corr = align_tours([empty_a, empty_b])
    assert [c.status for c in corr] == [STATUS_TOO_FEW_MATCHES] * 2
    assert all(c.is_identity for c in corr)


def test_invalid_input() -> None:
    a = WorldTour("a", CRS, [])
    with pytest.raises(ValueError, match="unique"):
        align_tours([a, WorldTour("a", CRS, [])])
    with pytest.raises(ValueError, match="CRS"):
        align_tours([a, WorldTour("b", "EPSG:32633", [])])
    with pytest.raises(ValueError, match="max_match_m"):
        AlignmentConfig(max_match_m=0.0)


def test_deterministic(fleet: tuple[list[WorldTour], list[TrueError]], aligned: list[PoseCorrection]) -> None:
    again = align_tours(fleet[0], NO_DRIFT)
    assert [c.as_dict() for c in again] == [c.as_dict() for c in aligned]


def test_runtime_moderate_case() -> None:
    tours, _ = _make_fleet(8, seed=7)
    t0 = time.perf_counter()
    align_tours(tours)
    assert time.perf_counter() - t0 < 5.0


def test_two_tours_meet_halfway() -> None:
    """With two tours each needs only one other in support; they split the offset (0.1 m, 0.1 deg)."""
    tours, truth = _make_fleet(2, seed=4)
    corr = align_tours(tours, NO_DRIFT)
    assert all(c.converged for c in corr)
    err_m, err_deg = _errors_mod_gauge(corr, truth)
    assert err_m.max() < 0.1 and err_deg.max() < 0.1
    assert abs(corr[0].dx_m + corr[1].dx_m) < 1e-9  # mean bias zero (1e-9 m)


def test_incremental_alignment_of_new_tours_against_fixed_ones(aligned: list[PoseCorrection]) -> None:
    """Three new tours aligned against the seven aligned ones held fixed (``fixed=``): the new
    ones land in the fixed tours' frame within 0.1 m and 0.1 deg, the fixed are returned as is."""
    tours, truth = _make_fleet(10, seed=3)  # the same seven first tours, then three new ones
    fixed = {c.tour_id: c for c in aligned}
    out = align_tours(tours, NO_DRIFT, fixed=fixed)
    assert out[:7] == aligned
    frame_t = np.mean(
        [[c.dx_m + t.bias_m[0], c.dy_m + t.bias_m[1]] for c, t in zip(aligned, truth, strict=False)], axis=0
    )
    frame_h = np.mean([c.dtheta_deg + t.heading_deg for c, t in zip(aligned, truth, strict=False)])
    for c, t in zip(out[7:], truth[7:], strict=True):
        assert c.status == STATUS_ALIGNED and c.residual_rms_after_m < c.residual_rms_before_m
        err_m = np.hypot(c.dx_m + t.bias_m[0] - frame_t[0], c.dy_m + t.bias_m[1] - frame_t[1])
        before_m = np.hypot(t.bias_m[0] - frame_t[0], t.bias_m[1] - frame_t[1])
        assert err_m < 0.1 < before_m, (err_m, before_m)
        assert abs(c.dtheta_deg + t.heading_deg - frame_h) < 0.1
    with pytest.raises(ValueError, match="other drift knots"):
        align_tours(tours, AlignmentConfig(drift_knot_spacing_m=50.0), fixed=fixed)
