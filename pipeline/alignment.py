"""Tour alignment: estimate each tour's pose correction against the consensus of the other tours.

Frames and units: everything here is in the region's metric CRS (``xy_m``, metres, x east-ish,
y north-ish along the grid); angles are degrees, counter-clockwise in that grid.

Error model (one tour, see docs/alignment.md): a tour's reported poses carry a GNSS bias ``b``
shared by the whole tour, a heading bias shared by the whole tour and a slow drift. An element
observed from frame ``i`` is displaced as ``p_rep = a_i + b + R(h_err) (p_true - a_i_true)``, so
the correction that undoes it rotates about the element's *observing pose* ``a`` (reported
position), not about a single tour-wide pivot::

    p_corr = a + R(dtheta) (p - a) + (dx, dy) + drift(s)

where ``s`` is the arc length of ``a`` along the tour trajectory and ``drift`` is a piecewise-linear
translation through a few knots along the trajectory. A :class:`WorldTour` keeps no
element-to-frame link, so ``a`` is the projection of the element's centroid onto the trajectory
(the centre of the sensor box for an element clipped to it).

Estimation (:func:`align_tours`): robust, supported, point-to-line ICP of every tour against the
union of the other tours (Jacobi rounds, relaxed), solved in closed form per tour with a weak
Gaussian prior on every parameter; the gauge (all tours moving together) is fixed by keeping the
mean translation correction over the tours present at each place (per connected group of
overlapping tours) at zero.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.elements import CATEGORIES, FloatArray, MapElement, element_polyline
from pipeline.environment import cpu_threads
from pipeline.geometry import (
    densify_with_tangents,
    drop_repeated,
    polyline_length,
    project_onto_polyline,
    resample_by_step,
)
from pipeline.tours import WorldTour

IntArray = npt.NDArray[np.int64]

#: Format tag of :meth:`PoseCorrection.as_dict` (stored with the tour in the database).
CORRECTION_FORMAT = "gnmap-pose-correction/1"

#: Status values of :attr:`PoseCorrection.status`.
STATUS_ALIGNED = "aligned"
STATUS_NOT_CONVERGED = "not_converged"
STATUS_TOO_FEW_MATCHES = "too_few_matches"
STATUS_SINGLE_TOUR = "single_tour"
STATUS_DIVERGED = "diverged"

# Parameter layout of one tour: [theta_rad, bx_m, by_m, k0x, k0y, k1x, k1y, ...].
_N_RIGID = 3


@dataclass(frozen=True, slots=True)
class AlignmentConfig:
    """Parameters of :func:`align_tours` (distances in metres, angles in degrees).

    Attributes:
        point_step_m: elements are densified to a point at least every this many metres.
        voxel_m: per tour and category, points are thinned to one per voxel of this edge (this
            also merges the duplicates of one element seen from many frames).
        max_match_m: a consensus point farther than this from a tour point is no match.
        robust_scale_m: scale of the Cauchy weights on point-to-line residuals.
        max_angle_deg: a match whose local directions differ by more than this is rejected.
        min_support_tours: a point is used only where at least this many *other* tours have
            consensus points within ``max_match_m`` (capped at ``n_tours - 1``), so the ghosts of
            a single other tour cannot attract it.
        neighbours: nearest neighbours examined per point (own tour's points included).
        min_points: a tour with fewer supported matches keeps a zero correction.
        max_query_points_per_tour: per round, at most this many points per tour are matched
            (evenly strided); the consensus always holds every point.
        drift_knot_spacing_m: knot spacing of the piecewise-linear drift along the trajectory;
            ``None`` estimates bias and heading only.
        prior_translation_m, prior_heading_deg, prior_drift_m: standard deviations of the
            zero-mean Gaussian priors on the bias, the heading correction and each drift knot;
            they only matter in directions the data do not observe (e.g. along a straight road).
        prior_drift_step_m: standard deviation of the difference of adjacent drift knots.
        noise_m: standard deviation of one point-to-line residual (weights data against priors).
        max_rounds: Jacobi rounds at most.
        tol_m, tol_deg: convergence when no parameter of any tour changes more than this.
        path_step_m: the trajectory stored in a correction is resampled to this spacing.
    """

    point_step_m: float = 0.5
    voxel_m: float = 0.5
    max_match_m: float = 1.5
    robust_scale_m: float = 0.25
    max_angle_deg: float = 30.0
    min_support_tours: int = 2
    neighbours: int = 16
    min_points: int = 50
    max_query_points_per_tour: int = 2000
    drift_knot_spacing_m: float | None = 250.0
    prior_translation_m: float = 2.0
    prior_heading_deg: float = 2.0
    prior_drift_m: float = 0.3
    prior_drift_step_m: float = 0.3
    noise_m: float = 0.1
    max_rounds: int = 20
    tol_m: float = 1e-3
    tol_deg: float = 1e-3
    path_step_m: float = 5.0

    def __post_init__(self) -> None:
        positive = (
            "point_step_m",
            "voxel_m",
            "max_match_m",
            "robust_scale_m",
            "prior_translation_m",
            "prior_heading_deg",
            "prior_drift_m",
            "prior_drift_step_m",
            "noise_m",
            "tol_m",
            "tol_deg",
            "path_step_m",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if self.drift_knot_spacing_m is not None and not self.drift_knot_spacing_m > 0:
            raise ValueError("drift_knot_spacing_m must be > 0 or None")
        if not 0 < self.max_angle_deg <= 90:
            raise ValueError("max_angle_deg must be in (0, 90]")
        if self.min_support_tours < 1 or self.neighbours < 2 or self.min_points < 1:
            raise ValueError("min_support_tours >= 1, neighbours >= 2 and min_points >= 1 are required")
        if self.max_query_points_per_tour < 1 or self.max_rounds < 1:
            raise ValueError("max_query_points_per_tour and max_rounds must be >= 1")


@dataclass(frozen=True, slots=True)
class PoseCorrection:
    """One tour's pose correction, in the region's metric CRS (metres, degrees CCW in the grid).

    A point ``p`` observed from the pose at ``a`` (arc length ``s`` along :attr:`path_xy_m`) is
    corrected to ``a + R(dtheta) (p - a) + (dx, dy) + drift(s)``. The corrected compass heading
    of a pose is ``heading_deg - dtheta_deg`` (compass bearings turn clockwise) and its
    corrected position is its position plus ``(dx, dy) + drift(s)``.

    Attributes:
        tour_id: the tour.
        dx_m, dy_m: translation (bias) correction, metres.
        dtheta_deg: heading correction, degrees, counter-clockwise in the CRS grid.
        pivot_xy_m: trajectory centroid (element centroid without trajectory); the rotation
            pivot when :attr:`path_xy_m` is empty.
        path_xy_m: the tour trajectory resampled every ``path_step_m`` (the rotation pivots and
            the arc-length axis of the drift); empty when the tour has no trajectory.
        drift_knots_s_m: arc lengths of the drift knots along :attr:`path_xy_m` (increasing).
        drift_knots_dxy_m: drift translation at each knot, metres (linear in between, constant
            beyond the ends).
        n_points: supported point matches used in the last evaluation.
        residual_rms_before_m, residual_rms_after_m: RMS point-to-line residual of the
            supported matches (|r| < ``max_match_m``) against the other tours, before/after
            alignment; ``None`` without matches (after: also for a zeroed correction).
        converged: the estimate converged and is trusted.
        status: one of ``aligned``, ``not_converged``, ``too_few_matches``, ``single_tour``,
            ``diverged``; only ``aligned`` and ``not_converged`` carry a non-zero correction.
    """

    tour_id: str
    dx_m: float = 0.0
    dy_m: float = 0.0
    dtheta_deg: float = 0.0
    pivot_xy_m: tuple[float, float] = (0.0, 0.0)
    path_xy_m: tuple[tuple[float, float], ...] = ()
    drift_knots_s_m: tuple[float, ...] = ()
    drift_knots_dxy_m: tuple[tuple[float, float], ...] = ()
    n_points: int = 0
    residual_rms_before_m: float | None = None
    residual_rms_after_m: float | None = None
    converged: bool = False
    status: str = STATUS_TOO_FEW_MATCHES

    def __post_init__(self) -> None:
        if len(self.drift_knots_s_m) != len(self.drift_knots_dxy_m):
            raise ValueError("drift_knots_s_m and drift_knots_dxy_m differ in length")
        if np.any(np.diff(np.asarray(self.drift_knots_s_m, dtype=np.float64)) <= 0):
            raise ValueError("drift_knots_s_m must be strictly increasing")

    @property
    def is_identity(self) -> bool:
        """True when applying the correction changes nothing."""
        return (
            self.dx_m == 0.0
            and self.dy_m == 0.0
            and self.dtheta_deg == 0.0
            and all(dx == 0.0 and dy == 0.0 for dx, dy in self.drift_knots_dxy_m)
        )

    def pivots_for(self, points_xy_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Observing-pose pivots (N, 2) and their arc lengths (N,) for points (N, 2), CRS metres.

        The pivot of a point is its orthogonal projection onto :attr:`path_xy_m`.
        """
        pts = np.asarray(points_xy_m, dtype=np.float64).reshape(-1, 2)
        path = np.asarray(self.path_xy_m, dtype=np.float64).reshape(-1, 2)
        return _project_onto_path(path, pts, np.asarray(self.pivot_xy_m, dtype=np.float64))

    def translation_at(self, s_m: FloatArray) -> FloatArray:
        """(N, 2) translation ``(dx, dy) + drift(s)`` at arc lengths ``s_m`` (N,), metres."""
        s = np.asarray(s_m, dtype=np.float64).reshape(-1)
        out = np.tile(np.array([self.dx_m, self.dy_m]), (len(s), 1))
        if self.drift_knots_s_m:
            knots_s = np.asarray(self.drift_knots_s_m, dtype=np.float64)
            knots = np.asarray(self.drift_knots_dxy_m, dtype=np.float64).reshape(-1, 2)
            out[:, 0] += np.interp(s, knots_s, knots[:, 0])
            out[:, 1] += np.interp(s, knots_s, knots[:, 1])
        return out

    def apply_with_pivots(self, points_xy_m: FloatArray, pivots_xy_m: FloatArray, s_m: FloatArray) -> FloatArray:
        """Correct points (N, 2) observed from pivots (N, 2) at arc lengths (N,); CRS metres."""
        pts = np.asarray(points_xy_m, dtype=np.float64).reshape(-1, 2)
        if len(pts) == 0:
            return pts.copy()
        c, s = math.cos(math.radians(self.dtheta_deg)), math.sin(math.radians(self.dtheta_deg))
        rot = np.array([[c, -s], [s, c]])
        return pivots_xy_m + (pts - pivots_xy_m) @ rot.T + self.translation_at(s_m)

    def apply(self, points_xy_m: FloatArray) -> FloatArray:
        """Correct points (N, 2), CRS metres, each treated as seen from its nearest trajectory pose."""
        pts = np.asarray(points_xy_m, dtype=np.float64).reshape(-1, 2)
        pivots, s = self.pivots_for(pts)
        return self.apply_with_pivots(pts, pivots, s)

    def apply_to_tour(self, tour: WorldTour) -> WorldTour:
        """The tour with corrected elements, footprints and trajectory (a new object).

        Each element rotates about the pivot of its centroid (its presumed observing pose); a
        footprint about its own frame's trajectory position when footprints and trajectory
        correspond one to one, else about the pivot of its centroid; trajectory positions
        only translate.
        """
        if tour.tour_id != self.tour_id:
            raise ValueError(f"correction of tour {self.tour_id!r} applied to tour {tour.tour_id!r}")
        traj = np.asarray(tour.trajectory_xy_m, dtype=np.float64).reshape(-1, 2)
        if self.is_identity:
            return WorldTour(
                tour.tour_id,
                tour.crs,
                list(tour.elements),
                [f.copy() for f in tour.footprints_xy_m],
                traj.copy(),
            )
        traj_pivots, traj_s = self.pivots_for(traj)
        new_traj = traj + self.translation_at(traj_s)
        elements = [e.transformed(xy) for e, xy in zip(tour.elements, self._apply_grouped(tour.elements), strict=True)]
        if len(tour.footprints_xy_m) == len(traj) and len(traj) > 0:
            counts = np.array([len(f) for f in tour.footprints_xy_m], dtype=np.int64)
            pts = np.concatenate([np.asarray(f, dtype=np.float64).reshape(-1, 2) for f in tour.footprints_xy_m])
            out = self.apply_with_pivots(pts, np.repeat(traj_pivots, counts, axis=0), np.repeat(traj_s, counts))
            footprints = np.split(out, np.cumsum(counts)[:-1])
        else:
            footprints = self._apply_grouped_arrays(tour.footprints_xy_m)
        return WorldTour(tour.tour_id, tour.crs, elements, footprints, new_traj)

    def _apply_grouped(self, elements: Sequence[MapElement]) -> list[FloatArray]:
        return self._apply_grouped_arrays([e.xy_m for e in elements])

    def _apply_grouped_arrays(self, arrays: Sequence[FloatArray]) -> list[FloatArray]:
        """Correct several point groups, each rotating about the pivot of its own centroid."""
        if not arrays:
            return []
        counts = np.array([len(a) for a in arrays], dtype=np.int64)
        pts = np.concatenate([np.asarray(a, dtype=np.float64).reshape(-1, 2) for a in arrays])
        group = np.repeat(np.arange(len(arrays)), counts)
        safe = np.maximum(counts, 1)
        centroids = np.column_stack(
            [np.bincount(group, pts[:, 0], len(arrays)) / safe, np.bincount(group, pts[:, 1], len(arrays)) / safe]
        )
        pivots, s = self.pivots_for(centroids)
        out = self.apply_with_pivots(pts, pivots[group], s[group])
        return np.split(out, np.cumsum(counts)[:-1])

    def as_dict(self) -> dict[str, Any]:
        """JSON-serialisable representation (plain floats, lists and strings)."""
        return {
            "format": CORRECTION_FORMAT,
            "tour_id": self.tour_id,
            "dx_m": self.dx_m,
            "dy_m": self.dy_m,
            "dtheta_deg": self.dtheta_deg,
            "pivot_xy_m": list(self.pivot_xy_m),
            "path_xy_m": [list(p) for p in self.path_xy_m],
            "drift_knots_s_m": list(self.drift_knots_s_m),
            "drift_knots_dxy_m": [list(k) for k in self.drift_knots_dxy_m],
            "n_points": self.n_points,
            "residual_rms_before_m": self.residual_rms_before_m,
            "residual_rms_after_m": self.residual_rms_after_m,
            "converged": self.converged,
            "status": self.status,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PoseCorrection:
        """Inverse of :meth:`as_dict`; raises ``ValueError`` on a wrong format or field."""
        if data.get("format") != CORRECTION_FORMAT:
            raise ValueError(f"not a {CORRECTION_FORMAT} record: format={data.get('format')!r}")
        try:

            def opt(key: str) -> float | None:
                return None if data.get(key) is None else float(data[key])

            return cls(
                tour_id=str(data["tour_id"]),
                dx_m=float(data["dx_m"]),
                dy_m=float(data["dy_m"]),
                dtheta_deg=float(data["dtheta_deg"]),
                pivot_xy_m=_pair(data["pivot_xy_m"]),
                path_xy_m=tuple(_pair(p) for p in data.get("path_xy_m", ())),
                drift_knots_s_m=tuple(float(s) for s in data.get("drift_knots_s_m", ())),
                drift_knots_dxy_m=tuple(_pair(k) for k in data.get("drift_knots_dxy_m", ())),
                n_points=int(data.get("n_points", 0)),
                residual_rms_before_m=opt("residual_rms_before_m"),
                residual_rms_after_m=opt("residual_rms_after_m"),
                converged=bool(data["converged"]),
                status=str(data["status"]),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"bad {CORRECTION_FORMAT} record: {exc!r}") from exc


def apply_corrections(tours: Sequence[WorldTour], corrections: Sequence[PoseCorrection]) -> list[WorldTour]:
    """Apply each tour's correction (matched by ``tour_id``); tours without one are copied as is."""
    by_id = {c.tour_id: c for c in corrections}
    return [by_id[t.tour_id].apply_to_tour(t) if t.tour_id in by_id else _copy_tour(t) for t in tours]


# --------------------------------------------------------------------------------------------
# Estimation
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class _Samples:
    """Thinned points of all tours (one per tour, category and voxel), CRS metres.

    ``xy``/``pivot`` are as reported (uncorrected); ``knot``/``frac`` locate ``s`` between global
    drift-knot rows ``knot`` and ``knot + 1`` (weights ``1 - frac`` and ``frac``).
    """

    xy: FloatArray
    tangent: FloatArray
    pivot: FloatArray
    tour: IntArray
    category: IntArray
    score: FloatArray
    knot: IntArray
    frac: FloatArray


@dataclass(slots=True)
class _TourModel:
    """Per-tour parameters and the stored geometry of a correction."""

    path: FloatArray
    pivot_xy: FloatArray
    knots_s: FloatArray
    knot_offset: int
    params: FloatArray = field(default_factory=lambda: np.zeros(_N_RIGID))

    @property
    def n_knots(self) -> int:
        return len(self.knots_s)


@dataclass(slots=True)
class _Matches:
    """Supported matches of one evaluation (one row per matched query point)."""

    query: IntArray  # sample index
    residual: FloatArray  # signed point-to-line residual, metres
    normal: FloatArray  # (M, 2) unit normal of the consensus
    support: IntArray  # distinct other tours nearby
    pair_counts: npt.NDArray[np.float64]  # (T, T) matched neighbour counts between tours


def align_tours(tours: Sequence[WorldTour], config: AlignmentConfig | None = None) -> list[PoseCorrection]:
    """Estimate every tour's pose correction against the consensus of the others.

    Args:
        tours: tours of one region (same CRS, unique ids), elements in CRS metres.
        config: parameters; defaults to :class:`AlignmentConfig`.

    Returns:
        One :class:`PoseCorrection` per tour, in input order. Corrections are relative: without
        drift the mean bias correction of every connected group of overlapping tours is zero
        (with drift, the mean translation over the tours at each place); a bias shared by all
        tours is not observable.
    """
    config = config or AlignmentConfig()
    tours = list(tours)
    if not tours:
        return []
    if len({t.crs for t in tours}) > 1:
        raise ValueError("tours must share one CRS")
    ids = [t.tour_id for t in tours]
    if len(set(ids)) != len(ids):
        raise ValueError("tour ids must be unique")

    models = _build_models(tours, config)
    if len(tours) == 1:
        return [_correction(tours[0].tour_id, models[0], config, status=STATUS_SINGLE_TOUR, zero=True)]
    samples = _build_samples(tours, models, config)
    query = _query_subset(samples, len(tours), config.max_query_points_per_tour)
    min_support = min(config.min_support_tours, len(tours) - 1)

    before = _match(samples, query, models, config, min_support, _robust_scale(config, 0))
    rms_before = _rms_by_tour(before, samples, len(tours), config)
    matches = before
    converged = False
    for round_index in range(config.max_rounds):
        scale = _robust_scale(config, round_index)
        n_by_tour = np.bincount(samples.tour[matches.query], minlength=len(tours))
        active = n_by_tour >= config.min_points
        old_theta = np.array([m.params[0] for m in models])
        old_xy, old_tangent = _current_positions(samples, models, query)
        _update(samples, matches, models, active, config, scale)
        _fix_gauge(samples, query, models, matches.pair_counts, active, config)
        change_m = _normal_change_m(samples, query, models, old_xy, old_tangent)
        change_deg = math.degrees(float(np.abs(np.array([m.params[0] for m in models]) - old_theta).max()))
        matches = _match(samples, query, models, config, min_support, _robust_scale(config, round_index + 1))
        if change_m < config.tol_m and change_deg < config.tol_deg and scale == config.robust_scale_m:
            converged = True
            break

    rms_after = _rms_by_tour(matches, samples, len(tours), config)
    n_final = np.bincount(samples.tour[matches.query], minlength=len(tours))
    out: list[PoseCorrection] = []
    for i, tour in enumerate(tours):
        if n_final[i] < config.min_points:
            status = STATUS_TOO_FEW_MATCHES
        elif rms_after[i] is not None and rms_before[i] is not None and rms_after[i] > 1.5 * rms_before[i] + 0.02:
            status = STATUS_DIVERGED
        else:
            status = STATUS_ALIGNED if converged else STATUS_NOT_CONVERGED
        out.append(
            _correction(
                tour.tour_id,
                models[i],
                config,
                status=status,
                zero=status not in (STATUS_ALIGNED, STATUS_NOT_CONVERGED),
                n_points=int(n_final[i]),
                rms=(rms_before[i], rms_after[i]),
            )
        )
    return out


def _robust_scale(config: AlignmentConfig, round_index: int) -> float:
    """Cauchy scale of a round: coarse to fine, from ``max_match_m / 2`` halving to ``robust_scale_m``."""
    return max(config.robust_scale_m, 0.5 * config.max_match_m * 0.5**round_index)


def _build_models(tours: Sequence[WorldTour], config: AlignmentConfig) -> list[_TourModel]:
    models: list[_TourModel] = []
    offset = 0
    for tour in tours:
        traj = np.asarray(tour.trajectory_xy_m, dtype=np.float64).reshape(-1, 2)
        path = np.round(_resample_path(traj, config.path_step_m), 3)
        if len(traj):
            pivot = traj.mean(axis=0)
        elif tour.elements:
            pivot = np.concatenate([e.xy_m for e in tour.elements]).mean(axis=0)
        else:
            pivot = np.zeros(2)
        length = polyline_length(path)
        if config.drift_knot_spacing_m is not None and len(path) >= 2 and length > 0.5 * config.drift_knot_spacing_m:
            n_seg = max(1, math.ceil(length / config.drift_knot_spacing_m))
            knots_s = np.linspace(0.0, length, n_seg + 1)
        else:
            knots_s = np.zeros(0)
        model = _TourModel(path, np.round(pivot, 3), knots_s, offset, np.zeros(_N_RIGID + 2 * len(knots_s)))
        models.append(model)
        offset += len(knots_s)
    return models


def _build_samples(tours: Sequence[WorldTour], models: Sequence[_TourModel], config: AlignmentConfig) -> _Samples:
    """Densify, locate pivots and thin every tour's elements (vectorised over a tour's elements).

    Tours are thinned one at a time so memory stays bounded by the largest tour (a tour keeps
    every frame's copy of an element: many times the map's length).
    """
    cat_index = {c: i for i, c in enumerate(CATEGORIES)}
    parts: list[tuple[FloatArray, ...]] = []
    for ti, (tour, model) in enumerate(zip(tours, models, strict=True)):
        if not tour.elements:
            continue
        xy, tangent, elem = densify_with_tangents([element_polyline(e) for e in tour.elements], config.point_step_m)
        if len(xy) == 0:
            continue
        n_el = len(tour.elements)
        cnt = np.maximum(np.bincount(elem, minlength=n_el), 1)
        centroids = (
            np.column_stack([np.bincount(elem, xy[:, 0], n_el), np.bincount(elem, xy[:, 1], n_el)]) / cnt[:, None]
        )
        pivots, s = _project_onto_path(model.path, centroids, model.pivot_xy)
        cats = np.array([cat_index[e.category] for e in tour.elements], dtype=np.int64)
        scores = np.array([e.score for e in tour.elements], dtype=np.float64)
        thinned = _voxel_thin(xy, tangent, cats[elem], scores[elem], pivots[elem], s[elem], config.voxel_m)
        parts.append((*thinned, np.full(len(thinned[0]), ti, dtype=np.float64)))
    if not parts:
        empty = np.zeros((0, 2))
        ints = np.zeros(0, dtype=np.int64)
        return _Samples(empty, empty, empty, ints, ints, np.zeros(0), ints, np.zeros(0))
    xy, tangent, cat, score, pivot, s, tour_idx = (np.concatenate(p) for p in zip(*parts, strict=True))
    tour_int = tour_idx.astype(np.int64)
    knot, frac = _knot_location(s, tour_int, models)
    return _Samples(xy, tangent, pivot, tour_int, cat.astype(np.int64), score, knot, frac)


def _voxel_thin(
    xy: FloatArray,
    tangent: FloatArray,
    cat: IntArray,
    score: FloatArray,
    pivot: FloatArray,
    s: FloatArray,
    voxel_m: float,
) -> tuple[FloatArray, ...]:
    """One point per (category, voxel) of one tour: means of position, pivot, arc length, score.

    Directions are averaged as doubled angles (copies of a line may run either way); voxels whose
    directions disagree (e.g. crossing corners) are dropped.
    """
    ix = np.floor((xy[:, 0] - xy[:, 0].min()) / voxel_m).astype(np.int64)
    iy = np.floor((xy[:, 1] - xy[:, 1].min()) / voxel_m).astype(np.int64)
    key = (cat * (ix.max() + 1) + ix) * (iy.max() + 1) + iy
    uniq, first, inv = np.unique(key, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    n = len(uniq)
    cnt = np.bincount(inv, minlength=n).astype(np.float64)

    def mean(values: FloatArray) -> FloatArray:
        return np.bincount(inv, values, n) / cnt

    ang2 = 2.0 * np.arctan2(tangent[:, 1], tangent[:, 0])
    c2, s2 = mean(np.cos(ang2)), mean(np.sin(ang2))
    keep = np.hypot(c2, s2) > 0.5
    half = 0.5 * np.arctan2(s2, c2)
    return (
        np.column_stack([mean(xy[:, 0]), mean(xy[:, 1])])[keep],
        np.column_stack([np.cos(half), np.sin(half)])[keep],
        cat[first][keep],
        mean(score)[keep],
        np.column_stack([mean(pivot[:, 0]), mean(pivot[:, 1])])[keep],
        mean(s)[keep],
    )


def _knot_location(s: FloatArray, tour: IntArray, models: Sequence[_TourModel]) -> tuple[IntArray, FloatArray]:
    """Global knot row and interpolation fraction of arc lengths ``s`` of the given tours.

    Tours without drift knots point at the dummy zero row (the last) with fraction 0.
    """
    dummy = sum(m.n_knots for m in models)
    knot = np.full(len(s), dummy, dtype=np.int64)
    frac = np.zeros(len(s))
    for ti, m in enumerate(models):
        if m.n_knots < 2:
            continue
        sel = tour == ti
        local = np.clip(np.searchsorted(m.knots_s, s[sel], side="right") - 1, 0, m.n_knots - 2)
        width = m.knots_s[local + 1] - m.knots_s[local]
        frac[sel] = np.clip((s[sel] - m.knots_s[local]) / width, 0.0, 1.0)
        knot[sel] = m.knot_offset + local
    return knot, frac


def _query_subset(samples: _Samples, n_tours: int, max_per_tour: int) -> IntArray:
    """Evenly strided sample indices, at most ``max_per_tour`` per tour (deterministic)."""
    order = np.argsort(samples.tour, kind="stable")
    counts = np.bincount(samples.tour, minlength=n_tours)
    starts = np.cumsum(counts) - counts
    rank = np.arange(len(order)) - np.repeat(starts, counts)
    stride = np.maximum(1, np.ceil(counts / max_per_tour).astype(np.int64))
    return np.sort(order[rank % np.repeat(stride, counts) == 0])


def _current_positions(
    samples: _Samples, models: Sequence[_TourModel], idx: IntArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Corrected positions and directions of samples ``idx`` (all by default), current parameters."""
    idx = np.arange(len(samples.xy)) if idx is None else idx
    theta = np.array([m.params[0] for m in models])[samples.tour[idx]]
    trans = _translations(samples, idx, models)
    c, s = np.cos(theta), np.sin(theta)
    rel = samples.xy[idx] - samples.pivot[idx]
    xy = samples.pivot[idx] + np.column_stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]]) + trans
    t = samples.tangent[idx]
    tangent = np.column_stack([c * t[:, 0] - s * t[:, 1], s * t[:, 0] + c * t[:, 1]])
    return xy, tangent


def _normal_change_m(
    samples: _Samples, query: IntArray, models: Sequence[_TourModel], old_xy: FloatArray, old_tangent: FloatArray
) -> float:
    """Largest per-tour RMS move of the query samples across their own lines, metres.

    Moves along a line change nothing in the map (and are often unobservable, e.g. along a
    straight road), so convergence is judged on the normal component only.
    """
    if len(query) == 0:
        return 0.0
    new_xy, _ = _current_positions(samples, models, query)
    move = new_xy - old_xy
    across = move[:, 0] * -old_tangent[:, 1] + move[:, 1] * old_tangent[:, 0]
    tour = samples.tour[query]
    n = np.maximum(np.bincount(tour, minlength=len(models)), 1)
    return float(np.sqrt(np.bincount(tour, across**2, len(models)) / n).max())


#: Query points matched per vectorised block in :func:`_match`.
_QUERY_CHUNK = 100_000


def _match(
    samples: _Samples,
    query: IntArray,
    models: Sequence[_TourModel],
    config: AlignmentConfig,
    min_support: int,
    scale_m: float,
) -> _Matches:
    """Supported point-to-line matches of the query samples against the other tours' samples."""
    n_tours = len(models)
    xy, tangent = _current_positions(samples, models)
    cos_max = math.cos(math.radians(config.max_angle_deg))
    rows_q: list[IntArray] = []
    rows_r: list[FloatArray] = []
    rows_n: list[FloatArray] = []
    rows_sup: list[IntArray] = []
    pair_counts = np.zeros((n_tours, n_tours))
    for ci in range(len(CATEGORIES)):
        cons = np.flatnonzero(samples.category == ci)
        q_all = query[samples.category[query] == ci]
        if len(cons) == 0 or len(q_all) == 0:
            continue
        k = min(config.neighbours, len(cons))
        tree = cKDTree(xy[cons])
        # Query in chunks: memory stays bounded by the chunk, whatever the number of tours
        # (each query row is independent, so the result is the same as in one piece).
        for chunk_start in range(0, len(q_all), _QUERY_CHUNK):
            q = q_all[chunk_start : chunk_start + _QUERY_CHUNK]
            dist, nb = tree.query(xy[q], k=k, distance_upper_bound=config.max_match_m, workers=cpu_threads())
            # Flat (query row, neighbour) pairs: found, of another tour, with agreeing directions.
            row, col = np.nonzero(np.isfinite(dist.reshape(len(q), k)))
            other = cons[nb.reshape(len(q), k)[row, col]]
            q_tour = samples.tour[q]
            keep = samples.tour[other] != q_tour[row]
            row, other = row[keep], other[keep]
            t_q = tangent[q[row]]
            t_n = tangent[other]
            # row-wise dot products written out: (a * b).sum(axis=1) reduces slowly over axis 1
            dot = t_n[:, 0] * t_q[:, 0] + t_n[:, 1] * t_q[:, 1]
            keep = np.abs(dot) >= cos_max
            row, other, t_q, t_n, dot = row[keep], other[keep], t_q[keep], t_n[keep], dot[keep]
            # Neighbour normals signed like the query's normal; point-to-line residual per pair.
            normal = np.column_stack([-t_n[:, 1], t_n[:, 0]]) * np.where(dot < 0, -1.0, 1.0)[:, None]
            diff = xy[q[row]] - xy[other]
            e = diff[:, 0] * normal[:, 0] + diff[:, 1] * normal[:, 1]
            # Along-line offset of the neighbour: the tangent line of a far neighbour on a curve
            # passes beside the query (sagitta d^2 / 2R), which would bias every tour outwards alike.
            along = diff[:, 0] * t_q[:, 0] + diff[:, 1] * t_q[:, 1]
            w = samples.score[other] / (1.0 + (e / scale_m) ** 2) * np.exp(-0.5 * (along / config.voxel_m) ** 2)
            # Support: distinct other tours among the neighbours of each query point.
            other_tour = samples.tour[other]
            # ``row`` is non-decreasing, so the keys are sorted but within each row's <= k entries:
            # a stable (timsort) sort is near-linear here, unlike np.unique's hash table.
            keys = np.sort(row * n_tours + other_tour, kind="stable")
            first = np.ones(len(keys), dtype=bool)
            first[1:] = keys[1:] != keys[:-1]
            support = np.bincount(keys[first] // n_tours, minlength=len(q))
            w_sum = np.bincount(row, w, len(q))
            ok = (support >= min_support) & (w_sum > 1e-9)
            if not ok.any():
                continue
            n_sum = np.column_stack(
                [np.bincount(row, w * normal[:, 0], len(q)), np.bincount(row, w * normal[:, 1], len(q))]
            )
            n_mean = n_sum[ok] / np.maximum(np.linalg.norm(n_sum[ok], axis=1, keepdims=True), 1e-12)
            rows_q.append(q[ok])
            rows_r.append(np.bincount(row, w * e, len(q))[ok] / w_sum[ok])
            rows_n.append(n_mean)
            rows_sup.append(support[ok])
            pair_counts += np.bincount(q_tour[row] * n_tours + other_tour, minlength=n_tours * n_tours).reshape(
                n_tours, n_tours
            )
    if not rows_q:
        ints = np.zeros(0, dtype=np.int64)
        return _Matches(ints, np.zeros(0), np.zeros((0, 2)), ints, pair_counts)
    return _Matches(
        np.concatenate(rows_q), np.concatenate(rows_r), np.concatenate(rows_n), np.concatenate(rows_sup), pair_counts
    )


def _update(
    samples: _Samples,
    matches: _Matches,
    models: Sequence[_TourModel],
    active: npt.NDArray[np.bool_],
    config: AlignmentConfig,
    scale_m: float,
) -> None:
    """One relaxed Gauss-Newton step per active tour (closed-form weighted least squares + prior)."""
    q = matches.query
    if len(q) == 0:
        return
    tour = samples.tour[q]
    r, n = matches.residual, matches.normal
    theta = np.array([m.params[0] for m in models])[tour]
    c, s = np.cos(theta), np.sin(theta)
    rel = samples.xy[q] - samples.pivot[q]
    rot_rel = np.column_stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]])
    j_theta = n[:, 0] * (-rot_rel[:, 1]) + n[:, 1] * rot_rel[:, 0]
    frac = samples.frac[q]
    has_knots = np.array([m.n_knots >= 2 for m in models])[tour]
    local_knot = samples.knot[q] - np.array([m.knot_offset for m in models])[tour]
    # (M, 7) Jacobian values and local parameter indices (unused slots get value 0, index 0).
    jac = np.column_stack(
        [j_theta, n[:, 0], n[:, 1], (1 - frac) * n[:, 0], (1 - frac) * n[:, 1], frac * n[:, 0], frac * n[:, 1]]
    )
    jac[~has_knots, 3:] = 0.0
    idx = np.column_stack(
        [
            np.zeros_like(local_knot),
            np.ones_like(local_knot),
            np.full_like(local_knot, 2),
            _N_RIGID + 2 * local_knot,
            _N_RIGID + 2 * local_knot + 1,
            _N_RIGID + 2 * local_knot + 2,
            _N_RIGID + 2 * local_knot + 3,
        ]
    )
    idx[~has_knots, 3:] = 0
    weight = samples.score[q] / (1.0 + (r / scale_m) ** 2) / config.noise_m**2

    sizes = np.array([len(m.params) for m in models], dtype=np.int64)
    block_start = np.concatenate([[0], np.cumsum(sizes**2)[:-1]])
    vec_start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    size_q = sizes[tour]
    flat_h = block_start[tour][:, None, None] + idx[:, :, None] * size_q[:, None, None] + idx[:, None, :]
    val_h = weight[:, None, None] * jac[:, :, None] * jac[:, None, :]
    h_all = np.bincount(flat_h.ravel(), val_h.ravel(), int((sizes**2).sum()))
    g_all = np.bincount(
        (vec_start[tour][:, None] + idx).ravel(), (weight[:, None] * jac * r[:, None]).ravel(), int(sizes.sum())
    )
    # Jacobi relaxation: a tour moving onto the mean of its m overlapping tours goes m / (m + 1)
    # of the way (exact for equal overlaps; m = 1 would otherwise oscillate forever).
    m_overlap = (_linked(matches.pair_counts, active, config).sum(axis=1)).astype(np.float64)
    omega = m_overlap / (m_overlap + 1.0)
    for ti, m in enumerate(models):
        if not active[ti]:
            continue
        p = sizes[ti]
        h = h_all[block_start[ti] : block_start[ti] + p * p].reshape(p, p)
        g = g_all[vec_start[ti] : vec_start[ti] + p]
        prior = _prior_matrix(m, config)
        step = np.linalg.solve(h + prior, -(g + prior @ m.params))
        m.params = m.params + omega[ti] * step


def _prior_matrix(model: _TourModel, config: AlignmentConfig) -> FloatArray:
    """Information matrix of the zero-mean Gaussian prior on one tour's parameters."""
    p = len(model.params)
    prior = np.zeros((p, p))
    prior[0, 0] = 1.0 / math.radians(config.prior_heading_deg) ** 2
    prior[1, 1] = prior[2, 2] = 1.0 / config.prior_translation_m**2
    k = model.n_knots
    if k:
        prior[_N_RIGID:, _N_RIGID:] += np.eye(2 * k) / config.prior_drift_m**2
        if k >= 2:
            d = np.zeros((2 * (k - 1), 2 * k))  # differences of adjacent knots, per axis
            rows = np.arange(2 * (k - 1))
            d[rows, rows] = -1.0
            d[rows, rows + 2] = 1.0
            prior[_N_RIGID:, _N_RIGID:] += d.T @ d / config.prior_drift_step_m**2
    return prior


def _linked(
    pair_counts: npt.NDArray[np.float64], active: npt.NDArray[np.bool_], config: AlignmentConfig
) -> npt.NDArray[np.bool_]:
    """(T, T) overlap graph: active tours with at least ``min_points`` matches between them."""
    linked = (pair_counts + pair_counts.T >= config.min_points) & active[:, None] & active[None, :]
    np.fill_diagonal(linked, False)
    return linked


def _fix_gauge(
    samples: _Samples,
    query: IntArray,
    models: Sequence[_TourModel],
    pair_counts: npt.NDArray[np.float64],
    active: npt.NDArray[np.bool_],
    config: AlignmentConfig,
) -> None:
    """Remove the translation common to the tours of each connected group of overlapping tours.

    Without drift: the mean bias of the group becomes zero. With drift: the mean translation
    over the tours present in each ``drift_knot_spacing_m`` cell becomes (nearly) zero, each tour
    absorbing its share by a least-squares change of bias and knots, so no spatially varying
    common field (also unobservable) can build up over the rounds. The heading correction is
    left to the data and its prior: about each tour's own poses a common heading is not a pure
    gauge (tours driving opposite ways see it differently).
    """
    n_comp, label = connected_components(coo_matrix(_linked(pair_counts, active, config)), directed=False)
    group = np.where(active, label, -1)
    counts = np.bincount(group[group >= 0], minlength=n_comp)
    q = query[(group[samples.tour[query]] >= 0) & (counts[np.maximum(group[samples.tour[query]], 0)] >= 2)]
    if len(q) == 0:
        return
    tour = samples.tour[q]
    trans = _translations(samples, q, models)
    cell_m = config.drift_knot_spacing_m
    if cell_m is None:
        cell = group[tour]  # one cell per group: plain mean-bias gauge
    else:
        ij = np.floor(samples.xy[q] / cell_m).astype(np.int64)
        _, cell = np.unique(np.column_stack([group[tour], ij]), axis=0, return_inverse=True)
        cell = cell.reshape(-1)
    n_cells = int(cell.max()) + 1
    # mean translation per (tour, cell), then the plain mean over the tours present in each cell
    tc, tc_inv = np.unique(tour * n_cells + cell, return_inverse=True)
    tc_inv = tc_inv.reshape(-1)
    tc_cnt = np.bincount(tc_inv).astype(np.float64)
    tc_mean = np.column_stack([np.bincount(tc_inv, trans[:, d], len(tc)) for d in range(2)]) / tc_cnt[:, None]
    tc_cell = tc % n_cells
    n_present = np.bincount(tc_cell, minlength=n_cells)
    field_xy = np.column_stack([np.bincount(tc_cell, tc_mean[:, d], n_cells) for d in range(2)])
    field_xy /= np.maximum(n_present, 1)[:, None]
    field_xy[n_present < 2] = 0.0
    shift = field_xy[cell]
    # per tour: its query samples as one slice of a stable sort (not a mask over all samples per tour)
    order = np.argsort(tour, kind="stable")
    tours_present, starts = np.unique(tour[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    for ti, a, b in zip(tours_present.tolist(), starts.tolist(), ends.tolist(), strict=True):
        m = models[ti]
        sel = order[a:b]
        if m.n_knots < 2:
            m.params[1:_N_RIGID] -= shift[sel].mean(axis=0)
            continue
        local = samples.knot[q[sel]] - m.knot_offset
        frac = samples.frac[q[sel]]
        design = np.zeros((len(sel), 1 + m.n_knots))
        rows = np.arange(len(design))
        design[:, 0] = 1.0
        design[rows, 1 + local] += 1.0 - frac
        design[rows, 2 + local] += frac
        delta, *_ = np.linalg.lstsq(design, shift[sel], rcond=None)
        m.params[1:_N_RIGID] -= delta[0]
        m.params[_N_RIGID:] -= delta[1:].reshape(-1)


def _translations(samples: _Samples, idx: IntArray, models: Sequence[_TourModel]) -> FloatArray:
    """(M, 2) current translation (bias + drift) of samples ``idx``, metres."""
    bias = np.array([m.params[1:_N_RIGID] for m in models]).reshape(-1, 2)[samples.tour[idx]]
    knots = np.concatenate([m.params[_N_RIGID:].reshape(-1, 2) for m in models] + [np.zeros((2, 2))])
    k, f = samples.knot[idx], samples.frac[idx][:, None]
    return bias + (1.0 - f) * knots[k] + f * knots[k + 1]


def _rms_by_tour(matches: _Matches, samples: _Samples, n_tours: int, config: AlignmentConfig) -> list[float | None]:
    inlier = np.abs(matches.residual) < config.max_match_m
    tour = samples.tour[matches.query[inlier]]
    cnt = np.bincount(tour, minlength=n_tours)
    ss = np.bincount(tour, matches.residual[inlier] ** 2, n_tours)
    return [math.sqrt(ss[i] / cnt[i]) if cnt[i] else None for i in range(n_tours)]


def _correction(
    tour_id: str,
    model: _TourModel,
    config: AlignmentConfig,
    *,
    status: str,
    zero: bool,
    n_points: int = 0,
    rms: tuple[float | None, float | None] = (None, None),
) -> PoseCorrection:
    params = np.zeros_like(model.params) if zero else model.params
    knots = params[_N_RIGID:].reshape(-1, 2)
    base = PoseCorrection(
        tour_id=tour_id,
        pivot_xy_m=(float(model.pivot_xy[0]), float(model.pivot_xy[1])),
        path_xy_m=tuple((float(x), float(y)) for x, y in model.path),
        drift_knots_s_m=tuple(float(s) for s in model.knots_s),
        drift_knots_dxy_m=tuple((float(x), float(y)) for x, y in knots),
        n_points=n_points,
        residual_rms_before_m=rms[0],
        residual_rms_after_m=None if zero else rms[1],
        converged=status == STATUS_ALIGNED,
        status=status,
    )
    return replace(base, dx_m=float(params[1]), dy_m=float(params[2]), dtheta_deg=math.degrees(float(params[0])))


def _resample_path(traj: FloatArray, step_m: float) -> FloatArray:
    """Trajectory (F, 2) -> points every ``step_m`` of arc length (ends kept, repeats dropped)."""
    if len(traj) == 0:
        return np.zeros((0, 2))
    traj = drop_repeated(traj, 1e-6)
    return traj.copy() if len(traj) == 1 else resample_by_step(traj, step_m)


def _project_onto_path(path: FloatArray, pts: FloatArray, fallback: FloatArray) -> tuple[FloatArray, FloatArray]:
    """:func:`~pipeline.geometry.project_onto_polyline`; an empty path projects everything onto
    ``fallback`` (arc length 0)."""
    if len(path) == 0:
        return np.tile(fallback, (len(pts), 1)), np.zeros(len(pts))
    return project_onto_polyline(path, pts)


def _pair(value: Any) -> tuple[float, float]:
    x, y = value
    return float(x), float(y)


def _copy_tour(tour: WorldTour) -> WorldTour:
    return WorldTour(
        tour.tour_id,
        tour.crs,
        list(tour.elements),
        [f.copy() for f in tour.footprints_xy_m],
        np.asarray(tour.trajectory_xy_m, dtype=np.float64).reshape(-1, 2).copy(),
    )
