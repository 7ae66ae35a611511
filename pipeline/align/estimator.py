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
overlapping tours) at zero. Each round is a map over spatial blocks (:func:`block_round`, each
holding only its samples and a halo) and a reduce over tours (:func:`reduce_round`); one block
is the joint estimate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.core.elements import CATEGORIES, FloatArray, MapElement, element_polyline
from pipeline.core.environment import cpu_threads
from pipeline.core.geometry import (
    densify_with_tangents,
    drop_repeated,
    polyline_length,
    project_onto_polyline,
    resample_by_step,
)
from pipeline.core.tours import WorldTour

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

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
        block_size_m: each round runs over square blocks of this edge, each holding only its
            samples and a halo (:func:`plan_blocks`); ``None`` is one block (the joint estimate).
            The result is the same up to the order of float summations.
        max_correction_m: bound on how far a correction moves a sample during the rounds; it
            sizes the blocks' halo (``max_match_m + 2 max_correction_m``). A round whose
            corrections may exceed it re-plans the blocks with twice the bound.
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
    block_size_m: float | None = None
    max_correction_m: float = 3.0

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
            "max_correction_m",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if self.drift_knot_spacing_m is not None and not self.drift_knot_spacing_m > 0:
            raise ValueError("drift_knot_spacing_m must be > 0 or None")
        if self.block_size_m is not None and not self.block_size_m > 0:
            raise ValueError("block_size_m must be > 0 or None")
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
#
# The Jacobi rounds are written as a map over spatial blocks and a reduce over tours, so that a
# block can run anywhere with only its own samples (docs/alignment.md, "Partitioned
# formulation"): build_tour_model / build_tour_samples (per tour, once) -> plan_blocks (bucket
# the samples into blocks with a halo) -> per round: block_round (per block, pure) ->
# sum_block_sums (additive) -> reduce_round (per tour: solve, relax, fix the gauge).
# ``AlignmentConfig.block_size_m = None`` is one block holding everything: the joint estimator.


@dataclass(frozen=True, slots=True)
class TourModel:
    """A tour's fixed geometry: the resampled trajectory (rotation pivots and the arc-length
    axis of the drift), the fallback pivot and the drift knots' arc lengths (CRS metres)."""

    path: FloatArray
    pivot_xy: FloatArray
    knots_s: FloatArray

    @property
    def n_knots(self) -> int:
        return len(self.knots_s)


@dataclass(frozen=True, slots=True)
class TourSamples:
    """One tour's thinned samples (one per category and voxel, CRS metres, as reported) and
    its fixed gauge design.

    ``knot``/``frac`` locate a sample's arc length between the tour's own drift knots ``knot``
    and ``knot + 1`` (weights ``1 - frac`` and ``frac``; ``knot = -1`` without drift).
    ``is_query`` marks the evenly strided subset matched each round (at most
    ``max_query_points_per_tour``).

    The gauge needs, per (tour, ``drift_knot_spacing_m`` cell), the mean translation of the
    tour's query samples. A translation is linear in the tour's [bias, knots] with the design
    row ``d = [1, (1 - frac) at knot, frac at knot + 1]`` of each sample, so the fixed sums
    ``gauge_design_sum`` (per cell in ``gauge_cells_ij``, with ``gauge_count`` samples) and
    ``gauge_normal = D^T D`` give the gauge's means and its least squares from the parameters
    alone, without a pass over the samples.
    """

    xy: FloatArray
    tangent: FloatArray
    pivot: FloatArray
    category: IntArray
    score: FloatArray
    knot: IntArray
    frac: FloatArray
    is_query: BoolArray
    gauge_cells_ij: IntArray
    gauge_count: IntArray
    gauge_design_sum: FloatArray
    gauge_normal: FloatArray
    lever_m: float  # largest |xy - pivot|: a rotation by dtheta moves no sample more than dtheta * lever_m

    def __len__(self) -> int:
        return len(self.xy)


@dataclass(frozen=True, slots=True)
class TourParams:
    """Every tour's parameters in one flat vector: all a block needs besides its samples.

    Tour ``t`` owns ``values[start[t] : start[t] + 3 + 2 n_knots[t]]`` =
    ``[theta_rad, bx_m, by_m, k0x_m, k0y_m, k1x_m, ...]``.
    """

    values: FloatArray
    start: IntArray
    n_knots: IntArray

    @classmethod
    def zeros(cls, models: Sequence[TourModel]) -> TourParams:
        n_knots = np.array([m.n_knots for m in models], dtype=np.int64)
        sizes = _N_RIGID + 2 * n_knots
        return cls(np.zeros(int(sizes.sum())), np.cumsum(sizes) - sizes, n_knots)

    @property
    def sizes(self) -> IntArray:
        return _N_RIGID + 2 * self.n_knots

    @property
    def theta_rad(self) -> FloatArray:
        return self.values[self.start]

    def of(self, tour: int) -> FloatArray:
        """Tour ``tour``'s parameter vector (a copy)."""
        return self.values[self.start[tour] : self.start[tour] + self.sizes[tour]].copy()


@dataclass(frozen=True, slots=True)
class BlockSamples:
    """A block's working set: its home samples (reported position in the block) and every
    other sample within the halo of it, in tour-major order.

    ``tour`` is the global tour index (position in the input), ``knot``/``frac`` as in
    :class:`TourSamples`. Only home query samples are matched; all samples are consensus.
    """

    key: tuple[int, int]
    xy: FloatArray
    tangent: FloatArray
    pivot: FloatArray
    tour: IntArray
    category: IntArray
    score: FloatArray
    knot: IntArray
    frac: FloatArray
    is_query: BoolArray
    is_home: BoolArray

    def __len__(self) -> int:
        return len(self.xy)

    def take(self, idx: IntArray, key: tuple[int, int], is_home: BoolArray) -> BlockSamples:
        return BlockSamples(
            key,
            self.xy[idx],
            self.tangent[idx],
            self.pivot[idx],
            self.tour[idx],
            self.category[idx],
            self.score[idx],
            self.knot[idx],
            self.frac[idx],
            self.is_query[idx],
            is_home,
        )


@dataclass(frozen=True, slots=True)
class BlockPlan:
    """Square blocks of ``block_size_m`` (``None``: one block) with their working sets.

    ``halo_m = max_match_m + 2 max_correction_m``: a neighbour within ``max_match_m`` of a
    query after correction lies within ``halo_m`` of it as reported while no sample has moved
    more than ``max_correction_m`` (checked each round, see :func:`correction_bound_m`).
    ``members[b]`` indexes the working set of block ``keys[b]`` in ``samples`` (``None``: all).
    """

    block_size_m: float | None
    max_correction_m: float
    halo_m: float
    samples: BlockSamples
    keys: tuple[tuple[int, int], ...]
    members: tuple[IntArray | None, ...]

    def __len__(self) -> int:
        return len(self.keys)

    def block(self, b: int) -> BlockSamples:
        """The input of block ``b``'s task."""
        idx = self.members[b]
        if idx is None:
            return self.samples
        key = self.keys[b]
        assert self.block_size_m is not None
        ij = np.floor(self.samples.xy[idx] / self.block_size_m).astype(np.int64)
        return self.samples.take(idx, key, (ij[:, 0] == key[0]) & (ij[:, 1] == key[1]))

    @property
    def largest_working_set(self) -> int:
        """Samples in the largest block's working set."""
        return max((len(self.samples) if m is None else len(m) for m in self.members), default=0)


@dataclass(frozen=True, slots=True)
class BlockSums:
    """What one block contributes to a round, per tour with home query samples in the block.

    All fields are additive over blocks. ``hessian``/``gradient`` are the Gauss-Newton normal
    equations of the block's supported matches, the tours' blocks concatenated in the order of
    ``tours`` (``sizes**2`` and ``sizes`` values each, parameter layout of :class:`TourParams`);
    ``pair_tours``/``pair_counts`` count matched neighbour pairs (query tour, neighbour tour);
    ``move_sum_sq_m2`` sums the squared across-line moves of the query samples since the
    previous parameters (the convergence test). :func:`sum_block_sums` of all blocks is again
    a ``BlockSums``, listing every tour (then the layout is that of :class:`TourParams`).
    """

    tours: IntArray
    n_query: IntArray
    n_matched: IntArray
    rms_count: IntArray
    rms_sum_sq_m2: FloatArray
    move_sum_sq_m2: FloatArray
    hessian: FloatArray
    gradient: FloatArray
    pair_tours: IntArray
    pair_counts: IntArray

    def rms_m(self) -> list[float | None]:
        """RMS point-to-line residual of each listed tour's inlier matches (``None`` without)."""
        return [
            math.sqrt(ss / n) if n else None
            for ss, n in zip(self.rms_sum_sq_m2.tolist(), self.rms_count.tolist(), strict=True)
        ]

    def normal_change_m(self) -> float:
        """Largest per-tour RMS move of the query samples across their lines, metres.

        Moves along a line change nothing in the map (and are often unobservable, e.g. along a
        straight road), so convergence is judged on the normal component only.
        """
        if len(self.tours) == 0:
            return 0.0
        return float(np.sqrt(self.move_sum_sq_m2 / np.maximum(self.n_query, 1)).max())


@dataclass(frozen=True, slots=True)
class GaugeTable:
    """Every tour's fixed gauge design (:class:`TourSamples`), concatenated for the reduce.

    Rows are (tour, cell) pairs; the design sums are stored as COO entries
    (row, design column, value), design column 0 being the bias and ``1 + k`` knot ``k``.
    """

    row_tour: IntArray
    row_ij: IntArray
    row_count: IntArray
    entry_row: IntArray
    entry_col: IntArray
    entry_value: FloatArray
    normals: tuple[FloatArray, ...]

    @classmethod
    def of(cls, samples: Sequence[TourSamples]) -> GaugeTable:
        n_rows = np.array([len(s.gauge_count) for s in samples], dtype=np.int64)
        first_row = np.cumsum(n_rows) - n_rows
        rows, cols = [], []
        values: list[FloatArray] = []
        for s, r0 in zip(samples, first_row.tolist(), strict=True):
            r, c = np.nonzero(s.gauge_design_sum)
            rows.append(r + r0)
            cols.append(c)
            values.append(s.gauge_design_sum[r, c])
        ints = [np.zeros(0, dtype=np.int64)]
        return cls(
            np.repeat(np.arange(len(samples)), n_rows),
            np.concatenate([s.gauge_cells_ij for s in samples] + [np.zeros((0, 2), dtype=np.int64)]),
            np.concatenate([s.gauge_count for s in samples] + ints),
            np.concatenate(rows + ints),
            np.concatenate(cols + ints),
            np.concatenate([*values, np.zeros(0)]),
            tuple(s.gauge_normal for s in samples),
        )


def align_tours(tours: Sequence[WorldTour], config: AlignmentConfig | None = None) -> list[PoseCorrection]:
    """Estimate every tour's pose correction against the consensus of the others.

    With ``config.block_size_m`` set, each round runs over square blocks of that size (each
    holding only its samples and a halo, see :func:`plan_blocks`); the result equals the joint
    estimate (``block_size_m = None``, one block) up to the order of float summations.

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

    models = [build_tour_model(t, config) for t in tours]
    params = TourParams.zeros(models)
    if len(tours) == 1:
        return [_correction(tours[0].tour_id, models[0], params.of(0), status=STATUS_SINGLE_TOUR, zero=True)]
    samples = [build_tour_samples(t, m, config) for t, m in zip(tours, models, strict=True)]
    gauge = GaugeTable.of(samples)
    lever_m = np.array([s.lever_m for s in samples])
    plan = plan_blocks(samples, config)
    del samples  # the plan holds them (once)

    totals = _run_blocks(plan, params, None, config, _robust_scale(config, 0))
    rms_before = totals.rms_m()
    converged = False
    for round_index in range(config.max_rounds):
        scale = _robust_scale(config, round_index)
        new = reduce_round(totals, params, gauge, config)
        bound_m = correction_bound_m(new, lever_m)
        if bound_m > plan.max_correction_m:
            plan = replan_blocks(plan, config, 2.0 * bound_m)
        totals = _run_blocks(plan, new, params, config, _robust_scale(config, round_index + 1))
        change_m = totals.normal_change_m()
        change_deg = math.degrees(float(np.abs(new.theta_rad - params.theta_rad).max()))
        params = new
        if change_m < config.tol_m and change_deg < config.tol_deg and scale == config.robust_scale_m:
            converged = True
            break

    rms_after = totals.rms_m()
    n_final = totals.n_matched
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
                params.of(i),
                status=status,
                zero=status not in (STATUS_ALIGNED, STATUS_NOT_CONVERGED),
                n_points=int(n_final[i]),
                rms=(rms_before[i], rms_after[i]),
            )
        )
    return out


def _run_blocks(
    plan: BlockPlan, params: TourParams, previous: TourParams | None, config: AlignmentConfig, scale_m: float
) -> BlockSums:
    """One pass over all blocks, in this process (a Dask orchestration maps ``block_round``)."""
    return sum_block_sums(
        [block_round(plan.block(b), params, config, scale_m, previous) for b in range(len(plan))], params
    )


def _robust_scale(config: AlignmentConfig, round_index: int) -> float:
    """Cauchy scale of a round: coarse to fine, from ``max_match_m / 2`` halving to ``robust_scale_m``."""
    return max(config.robust_scale_m, 0.5 * config.max_match_m * 0.5**round_index)


def build_tour_model(tour: WorldTour, config: AlignmentConfig) -> TourModel:
    """The tour's trajectory resampled every ``path_step_m``, its pivot and its drift knots."""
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
    return TourModel(path, np.round(pivot, 3), knots_s)


def build_tour_samples(tour: WorldTour, model: TourModel, config: AlignmentConfig) -> TourSamples:
    """Densify, locate pivots and thin one tour's elements (vectorised over its elements).

    One tour at a time, so memory stays bounded by the largest tour (a tour keeps every
    frame's copy of an element: many times the map's length).
    """
    cat_index = {c: i for i, c in enumerate(CATEGORIES)}
    xy, tangent, elem = densify_with_tangents([element_polyline(e) for e in tour.elements], config.point_step_m)
    if len(xy) == 0:
        empty = np.zeros((0, 2))
        ints = np.zeros(0, dtype=np.int64)
        return _tour_samples((empty, empty, ints, np.zeros(0), empty, np.zeros(0)), model, config)
    n_el = len(tour.elements)
    cnt = np.maximum(np.bincount(elem, minlength=n_el), 1)
    centroids = np.column_stack([np.bincount(elem, xy[:, 0], n_el), np.bincount(elem, xy[:, 1], n_el)]) / cnt[:, None]
    pivots, s = _project_onto_path(model.path, centroids, model.pivot_xy)
    cats = np.array([cat_index[e.category] for e in tour.elements], dtype=np.int64)
    scores = np.array([e.score for e in tour.elements], dtype=np.float64)
    thinned = _voxel_thin(xy, tangent, cats[elem], scores[elem], pivots[elem], s[elem], config.voxel_m)
    return _tour_samples(thinned, model, config)


def _tour_samples(thinned: tuple[FloatArray, ...], model: TourModel, config: AlignmentConfig) -> TourSamples:
    """Knot locations, the query subset and the gauge design of one tour's thinned samples
    (``thinned``: position, direction, category, score, pivot, arc length, as :func:`_voxel_thin`)."""
    xy, tangent, cat, score, pivot, s = thinned
    n = len(xy)
    knot = np.full(n, -1, dtype=np.int64)
    frac = np.zeros(n)
    if model.n_knots >= 2:
        local = np.clip(np.searchsorted(model.knots_s, s, side="right") - 1, 0, model.n_knots - 2)
        width = model.knots_s[local + 1] - model.knots_s[local]
        frac = np.clip((s - model.knots_s[local]) / width, 0.0, 1.0)
        knot = local
    stride = max(1, math.ceil(n / config.max_query_points_per_tour))
    is_query = np.arange(n) % stride == 0
    # gauge design of the query samples: one row d per sample, summed per cell
    q_knot, q_frac = knot[is_query], frac[is_query]
    design = np.zeros((len(q_knot), 1 + model.n_knots))
    design[:, 0] = 1.0
    if model.n_knots >= 2:
        rows = np.arange(len(design))
        design[rows, 1 + q_knot] += 1.0 - q_frac
        design[rows, 2 + q_knot] += q_frac
    cell_m = config.drift_knot_spacing_m
    ij = np.zeros((len(q_knot), 2), dtype=np.int64)
    if cell_m is not None:
        ij = np.floor(xy[is_query] / cell_m).astype(np.int64)
    cells, inv = np.unique(ij, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    design_sum = np.zeros((len(cells), design.shape[1]))
    np.add.at(design_sum, inv, design)
    lever = np.hypot(*(xy - pivot).T)
    return TourSamples(
        xy,
        tangent,
        pivot,
        cat.astype(np.int64),
        score,
        knot,
        frac,
        is_query,
        cells.reshape(-1, 2).astype(np.int64),
        np.bincount(inv, minlength=len(cells)).astype(np.int64),
        design_sum,
        design.T @ design,
        float(lever.max()) if n else 0.0,
    )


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


def plan_blocks(
    samples: Sequence[TourSamples], config: AlignmentConfig, max_correction_m: float | None = None
) -> BlockPlan:
    """Bucket every tour's samples into square blocks of ``config.block_size_m`` by reported position.

    Each sample has one home block; a block's working set adds every sample within
    ``halo_m = max_match_m + 2 max_correction_m`` of it (``max_correction_m`` defaults to
    ``config.max_correction_m``). Only blocks with home query samples are planned (the others
    have nothing to match). Working sets are in tour-major order, the same bucketing applied to
    each tour's samples on its own and concatenated in tour order.
    """
    n = np.array([len(s) for s in samples], dtype=np.int64)
    parts = [s for s in samples if len(s)]

    def cat(name: str, empty: npt.NDArray[Any]) -> npt.NDArray[Any]:
        return np.concatenate([getattr(s, name) for s in parts] + [empty])

    empty2 = np.zeros((0, 2))
    ints = np.zeros(0, dtype=np.int64)
    is_query = cat("is_query", np.zeros(0, dtype=bool))
    all_samples = BlockSamples(
        (0, 0),
        cat("xy", empty2),
        cat("tangent", empty2),
        cat("pivot", empty2),
        np.repeat(np.arange(len(samples)), n),
        cat("category", ints),
        cat("score", np.zeros(0)),
        cat("knot", ints),
        cat("frac", np.zeros(0)),
        is_query,
        np.ones(len(is_query), dtype=bool),
    )
    move_m = config.max_correction_m if max_correction_m is None else max_correction_m
    return _plan(all_samples, config.block_size_m, move_m, config.max_match_m + 2.0 * move_m)


def replan_blocks(plan: BlockPlan, config: AlignmentConfig, max_correction_m: float) -> BlockPlan:
    """The same blocks with the halo for a larger bound on the corrections."""
    return _plan(plan.samples, plan.block_size_m, max_correction_m, config.max_match_m + 2.0 * max_correction_m)


def _plan(samples: BlockSamples, block_size_m: float | None, max_correction_m: float, halo_m: float) -> BlockPlan:
    if block_size_m is None:
        keys: tuple[tuple[int, int], ...] = ((0, 0),) if samples.is_query.any() else ()
        return BlockPlan(None, max_correction_m, halo_m, samples, keys, (None,) * len(keys))
    xy = samples.xy
    home = np.floor(xy / block_size_m).astype(np.int64)
    lo = np.floor((xy - halo_m) / block_size_m).astype(np.int64)
    span = np.floor((xy + halo_m) / block_size_m).astype(np.int64) - lo + 1
    reps = span[:, 0] * span[:, 1]
    # (sample, block) pairs: every block whose halo-grown square contains the sample
    idx = np.repeat(np.arange(len(xy)), reps)
    k = np.arange(len(idx)) - np.repeat(np.cumsum(reps) - reps, reps)
    bx = lo[idx, 0] + k // span[idx, 1]
    by = lo[idx, 1] + k % span[idx, 1]
    wanted = np.unique(home[samples.is_query], axis=0).reshape(-1, 2)
    key_pairs = np.column_stack([bx, by])
    all_keys, inv = np.unique(np.concatenate([wanted, key_pairs]), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    is_wanted = np.zeros(len(all_keys), dtype=bool)
    is_wanted[inv[: len(wanted)]] = True
    block_of_pair = inv[len(wanted) :]
    keep = is_wanted[block_of_pair]
    block_of_pair, idx = block_of_pair[keep], idx[keep]
    order = np.lexsort((idx, block_of_pair))
    block_of_pair, idx = block_of_pair[order], idx[order]
    blocks, starts = np.unique(block_of_pair, return_index=True)
    members = tuple(np.split(idx, starts[1:])) if len(blocks) else ()
    keys = tuple((int(all_keys[b, 0]), int(all_keys[b, 1])) for b in blocks)
    return BlockPlan(block_size_m, max_correction_m, halo_m, samples, keys, members)


def correction_bound_m(params: TourParams, lever_m: FloatArray) -> float:
    """Upper bound of how far the parameters move any sample from its reported position, metres.

    ``|R(theta) v - v| <= |theta| |v|`` with ``|v| <= lever_m`` of the tour, and a translation
    ``bias + (1 - f) k_a + f k_b`` is at most ``|bias| + max |k|``.
    """
    values, start = params.values, params.start
    if len(start) == 0:
        return 0.0
    bound = np.abs(values[start]) * lever_m + np.hypot(values[start + 1], values[start + 2])
    knot_tour = np.repeat(np.arange(len(start)), params.n_knots)
    local = np.arange(len(knot_tour)) - np.repeat(np.cumsum(params.n_knots) - params.n_knots, params.n_knots)
    at = start[knot_tour] + _N_RIGID + 2 * local
    knot_max = np.zeros(len(start))
    np.maximum.at(knot_max, knot_tour, np.hypot(values[at], values[at + 1]))
    return float((bound + knot_max).max())


def _translations(samples: BlockSamples, idx: IntArray, params: TourParams) -> FloatArray:
    """(M, 2) current translation (bias + drift) of samples ``idx``, metres."""
    base = params.start[samples.tour[idx]]
    v = np.concatenate([params.values, np.zeros(4)])  # room for the masked rows of tours without knots
    bias = np.column_stack([v[base + 1], v[base + 2]])
    knot = samples.knot[idx]
    has = knot >= 0
    at = np.where(has, base + _N_RIGID + 2 * knot, 0)
    f = samples.frac[idx][:, None]
    k0 = np.where(has[:, None], np.column_stack([v[at], v[at + 1]]), 0.0)
    k1 = np.where(has[:, None], np.column_stack([v[at + 2], v[at + 3]]), 0.0)
    return bias + (1.0 - f) * k0 + f * k1


def _current_positions(
    samples: BlockSamples, params: TourParams, idx: IntArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Corrected positions and directions of samples ``idx`` (all by default), given parameters."""
    idx = np.arange(len(samples.xy)) if idx is None else idx
    theta = params.theta_rad[samples.tour[idx]]
    trans = _translations(samples, idx, params)
    c, s = np.cos(theta), np.sin(theta)
    rel = samples.xy[idx] - samples.pivot[idx]
    xy = samples.pivot[idx] + np.column_stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]]) + trans
    t = samples.tangent[idx]
    tangent = np.column_stack([c * t[:, 0] - s * t[:, 1], s * t[:, 0] + c * t[:, 1]])
    return xy, tangent


@dataclass(slots=True)
class _Matches:
    """Supported matches of one block (one row per matched home query sample)."""

    query: IntArray  # sample index in the block
    residual: FloatArray  # signed point-to-line residual, metres
    normal: FloatArray  # (M, 2) unit normal of the consensus
    pair_keys: IntArray  # query tour * n_tours + neighbour tour
    pair_counts: IntArray


def block_round(
    block: BlockSamples,
    params: TourParams,
    config: AlignmentConfig,
    scale_m: float,
    previous: TourParams | None = None,
) -> BlockSums:
    """One block's share of a round (pure: samples and parameters in, additive sums out).

    Matches the block's home query samples against its whole working set under ``params``
    with Cauchy scale ``scale_m``, assembles their normal equations, and measures their
    across-line moves since ``previous`` (zero without).
    """
    n_tours = len(params.start)
    min_support = min(config.min_support_tours, n_tours - 1)
    query = np.flatnonzero(block.is_home & block.is_query)
    tours, pos = np.unique(block.tour[query], return_inverse=True)
    pos = pos.reshape(-1)
    n = len(tours)
    matches = _match(block, query, params, config, min_support, scale_m)
    m_pos = np.searchsorted(tours, block.tour[matches.query])
    inlier = np.abs(matches.residual) < config.max_match_m
    hessian, gradient = _normal_equations(block, matches, m_pos, tours, params, config, scale_m)
    move = np.zeros(n)
    if previous is not None and len(query):
        old_xy, old_tangent = _current_positions(block, previous, query)
        new_xy, _ = _current_positions(block, params, query)
        d = new_xy - old_xy
        across = d[:, 0] * -old_tangent[:, 1] + d[:, 1] * old_tangent[:, 0]
        move = np.bincount(pos, across**2, n)
    return BlockSums(
        tours,
        np.bincount(pos, minlength=n),
        np.bincount(m_pos, minlength=n),
        np.bincount(m_pos[inlier], minlength=n),
        np.bincount(m_pos[inlier], matches.residual[inlier] ** 2, n),
        move,
        hessian,
        gradient,
        np.column_stack([matches.pair_keys // n_tours, matches.pair_keys % n_tours]),
        matches.pair_counts,
    )


#: Query points matched per vectorised block in :func:`_match`.
_QUERY_CHUNK = 100_000


def _match(
    block: BlockSamples,
    query: IntArray,
    params: TourParams,
    config: AlignmentConfig,
    min_support: int,
    scale_m: float,
) -> _Matches:
    """Supported point-to-line matches of the query samples against the other tours' samples."""
    n_tours = len(params.start)
    xy, tangent = _current_positions(block, params)
    cos_max = math.cos(math.radians(config.max_angle_deg))
    rows_q: list[IntArray] = []
    rows_r: list[FloatArray] = []
    rows_n: list[FloatArray] = []
    pair_keys: list[IntArray] = []
    pair_counts: list[IntArray] = []
    for ci in range(len(CATEGORIES)):
        cons = np.flatnonzero(block.category == ci)
        q_all = query[block.category[query] == ci]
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
            q_tour = block.tour[q]
            keep = block.tour[other] != q_tour[row]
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
            w = block.score[other] / (1.0 + (e / scale_m) ** 2) * np.exp(-0.5 * (along / config.voxel_m) ** 2)
            # Support: distinct other tours among the neighbours of each query point.
            other_tour = block.tour[other]
            # ``row`` is non-decreasing, so the keys are sorted but within each row's <= k entries:
            # a stable (timsort) sort is near-linear here, unlike np.unique's hash table.
            keys = np.sort(row * n_tours + other_tour, kind="stable")
            first = np.ones(len(keys), dtype=bool)
            first[1:] = keys[1:] != keys[:-1]
            support = np.bincount(keys[first] // n_tours, minlength=len(q))
            # neighbour pairs between tours, sparse (there may be ~10^4 tours)
            pk, pc = np.unique(q_tour[row] * n_tours + other_tour, return_counts=True)
            pair_keys.append(pk)
            pair_counts.append(pc)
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
    ints = np.zeros(0, dtype=np.int64)
    keys_all, inv = np.unique(np.concatenate([*pair_keys, ints]), return_inverse=True)
    counts_all = np.bincount(inv.reshape(-1), np.concatenate([*pair_counts, ints]), len(keys_all)).astype(np.int64)
    if not rows_q:
        return _Matches(ints, np.zeros(0), np.zeros((0, 2)), keys_all, counts_all)
    return _Matches(np.concatenate(rows_q), np.concatenate(rows_r), np.concatenate(rows_n), keys_all, counts_all)


def _normal_equations(
    block: BlockSamples,
    matches: _Matches,
    m_pos: IntArray,
    tours: IntArray,
    params: TourParams,
    config: AlignmentConfig,
    scale_m: float,
) -> tuple[FloatArray, FloatArray]:
    """Gauss-Newton normal equations (H, g) of the matches, per tour of ``tours`` (concatenated).

    ``m_pos`` is each match's position in ``tours``. The weights are score times Cauchy(r).
    """
    sizes = params.sizes[tours]
    total_h, total_g = int((sizes**2).sum()), int(sizes.sum())
    q = matches.query
    if len(q) == 0:
        return np.zeros(total_h), np.zeros(total_g)
    tour = block.tour[q]
    r, n = matches.residual, matches.normal
    theta = params.theta_rad[tour]
    c, s = np.cos(theta), np.sin(theta)
    rel = block.xy[q] - block.pivot[q]
    rot_rel = np.column_stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]])
    j_theta = n[:, 0] * (-rot_rel[:, 1]) + n[:, 1] * rot_rel[:, 0]
    frac = block.frac[q]
    has_knots = params.n_knots[tour] >= 2
    local_knot = block.knot[q]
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
    weight = block.score[q] / (1.0 + (r / scale_m) ** 2) / config.noise_m**2
    h_start = np.cumsum(sizes**2) - sizes**2
    g_start = np.cumsum(sizes) - sizes
    size_q = sizes[m_pos]
    flat_h = h_start[m_pos][:, None, None] + idx[:, :, None] * size_q[:, None, None] + idx[:, None, :]
    val_h = weight[:, None, None] * jac[:, :, None] * jac[:, None, :]
    hessian = np.bincount(flat_h.ravel(), val_h.ravel(), total_h)
    gradient = np.bincount(
        (g_start[m_pos][:, None] + idx).ravel(), (weight[:, None] * jac * r[:, None]).ravel(), total_g
    )
    return hessian, gradient


def sum_block_sums(sums: Sequence[BlockSums], params: TourParams) -> BlockSums:
    """Add block sums per tour: the totals of a round, listing every tour (associative, so a
    tree reduction works too)."""
    n_tours = len(params.start)
    sizes = params.sizes
    h_start = np.cumsum(sizes**2) - sizes**2
    n_query = np.zeros(n_tours, dtype=np.int64)
    n_matched = np.zeros(n_tours, dtype=np.int64)
    rms_count = np.zeros(n_tours, dtype=np.int64)
    rms_ss = np.zeros(n_tours)
    move_ss = np.zeros(n_tours)
    hessian = np.zeros(int((sizes**2).sum()))
    gradient = np.zeros(int(sizes.sum()))
    for s in sums:
        # a block lists each tour once, so fancy-indexed += adds every entry
        n_query[s.tours] += s.n_query
        n_matched[s.tours] += s.n_matched
        rms_count[s.tours] += s.rms_count
        rms_ss[s.tours] += s.rms_sum_sq_m2
        move_ss[s.tours] += s.move_sum_sq_m2
        hessian[_ranges(h_start[s.tours], sizes[s.tours] ** 2)] += s.hessian
        gradient[_ranges(params.start[s.tours], sizes[s.tours])] += s.gradient
    pair_tours = np.concatenate([s.pair_tours for s in sums] + [np.zeros((0, 2), dtype=np.int64)])
    pair_counts = np.concatenate([s.pair_counts for s in sums] + [np.zeros(0, dtype=np.int64)])
    pairs = coo_matrix((pair_counts, (pair_tours[:, 0], pair_tours[:, 1])), shape=(n_tours, n_tours)).tocsr().tocoo()
    return BlockSums(
        np.arange(n_tours),
        n_query,
        n_matched,
        rms_count,
        rms_ss,
        move_ss,
        hessian,
        gradient,
        np.column_stack([pairs.row, pairs.col]).astype(np.int64),
        pairs.data.astype(np.int64),
    )


def _ranges(starts: IntArray, lengths: IntArray) -> IntArray:
    """Concatenated ``arange(start, start + length)`` for each pair."""
    offsets = np.cumsum(lengths) - lengths
    return np.repeat(starts - offsets, lengths) + np.arange(int(lengths.sum()))


def reduce_round(totals: BlockSums, params: TourParams, gauge: GaugeTable, config: AlignmentConfig) -> TourParams:
    """The next parameters: one relaxed Gauss-Newton step per active tour, then the gauge fix.

    ``totals`` is :func:`sum_block_sums` of all blocks. A tour is active with at least
    ``min_points`` supported matches. The step solves its normal equations plus the prior in
    closed form.
    """
    n_tours = len(params.start)
    if not np.array_equal(totals.tours, np.arange(n_tours)):
        raise ValueError("reduce_round needs the totals of all blocks (sum_block_sums)")
    active = totals.n_matched >= config.min_points
    pairs = coo_matrix((totals.pair_counts, (totals.pair_tours[:, 0], totals.pair_tours[:, 1])), (n_tours, n_tours))
    linked = _linked(pairs.tocsr(), active, config)
    # Jacobi relaxation: a tour moving onto the mean of its m overlapping tours goes m / (m + 1)
    # of the way (exact for equal overlaps; m = 1 would otherwise oscillate forever).
    m_overlap = np.diff(linked.indptr).astype(np.float64)
    omega = m_overlap / (m_overlap + 1.0)
    sizes = params.sizes
    h_start = np.cumsum(sizes**2) - sizes**2
    values = params.values.copy()
    priors: dict[int, FloatArray] = {}
    for ti in np.flatnonzero(active).tolist():
        p, a = int(sizes[ti]), int(params.start[ti])
        h = totals.hessian[h_start[ti] : h_start[ti] + p * p].reshape(p, p)
        g = totals.gradient[a : a + p]
        k = int(params.n_knots[ti])
        if k not in priors:
            priors[k] = _prior_matrix(k, config)
        prior = priors[k]
        step = np.linalg.solve(h + prior, -(g + prior @ values[a : a + p]))
        values[a : a + p] = values[a : a + p] + omega[ti] * step
    return _fix_gauge(replace(params, values=values), gauge, linked, active, config)


def _prior_matrix(n_knots: int, config: AlignmentConfig) -> FloatArray:
    """Information matrix of the zero-mean Gaussian prior on one tour's parameters."""
    k = n_knots
    p = _N_RIGID + 2 * k
    prior = np.zeros((p, p))
    prior[0, 0] = 1.0 / math.radians(config.prior_heading_deg) ** 2
    prior[1, 1] = prior[2, 2] = 1.0 / config.prior_translation_m**2
    if k:
        prior[_N_RIGID:, _N_RIGID:] += np.eye(2 * k) / config.prior_drift_m**2
        if k >= 2:
            d = np.zeros((2 * (k - 1), 2 * k))  # differences of adjacent knots, per axis
            rows = np.arange(2 * (k - 1))
            d[rows, rows] = -1.0
            d[rows, rows + 2] = 1.0
            prior[_N_RIGID:, _N_RIGID:] += d.T @ d / config.prior_drift_step_m**2
    return prior


def _linked(pairs: csr_matrix, active: BoolArray, config: AlignmentConfig) -> csr_matrix:
    """Sparse (T, T) overlap graph: active tours with at least ``min_points`` matches between them."""
    both = (pairs + pairs.T).tocoo()
    keep = (both.data >= config.min_points) & active[both.row] & active[both.col] & (both.row != both.col)
    n = pairs.shape[0]
    return coo_matrix((np.ones(int(keep.sum()), dtype=bool), (both.row[keep], both.col[keep])), shape=(n, n)).tocsr()


def _fix_gauge(
    params: TourParams, gauge: GaugeTable, linked: csr_matrix, active: BoolArray, config: AlignmentConfig
) -> TourParams:
    """Remove the translation common to the tours of each connected group of overlapping tours.

    Without drift: the mean bias of the group becomes zero. With drift: the mean translation
    over the tours present in each ``drift_knot_spacing_m`` cell becomes (nearly) zero, each tour
    absorbing its share by a least-squares change of bias and knots, so no spatially varying
    common field (also unobservable) can build up over the rounds. The heading correction is
    left to the data and its prior: about each tour's own poses a common heading is not a pure
    gauge (tours driving opposite ways see it differently).

    The means come from the fixed design sums of :class:`GaugeTable` and the parameters; each
    tour's least squares ``min |D delta - shift|`` is solved as ``D^T D delta = D^T shift``
    (min-norm, the same solution set as the least squares on ``D``).
    """
    n_comp, label = connected_components(linked, directed=False)
    group = np.where(active, label, -1)
    counts = np.bincount(group[group >= 0], minlength=n_comp)
    included = (group >= 0) & (counts[np.maximum(group, 0)] >= 2)
    rows = np.flatnonzero(included[gauge.row_tour])
    if len(rows) == 0:
        return params
    row_tour = gauge.row_tour[rows]
    _, cell = np.unique(np.column_stack([group[row_tour], gauge.row_ij[rows]]), axis=0, return_inverse=True)
    cell = cell.reshape(-1)
    n_cells = int(cell.max()) + 1
    local_row = np.full(len(gauge.row_tour), -1, dtype=np.int64)
    local_row[rows] = np.arange(len(rows))
    ent = np.flatnonzero(local_row[gauge.entry_row] >= 0)
    e_row, e_col, e_val = local_row[gauge.entry_row[ent]], gauge.entry_col[ent], gauge.entry_value[ent]
    e_tour = row_tour[e_row]
    values = params.values
    # design column c of a tour is its bias (c = 0) or knot c - 1: x at start + 1 + 2c, y next
    at = params.start[e_tour] + 1 + 2 * e_col
    # mean translation per (tour, cell), then the plain mean over the tours present in each cell
    tc_mean = np.column_stack([np.bincount(e_row, e_val * values[at + d], len(rows)) for d in range(2)])
    tc_mean /= gauge.row_count[rows][:, None]
    n_present = np.bincount(cell, minlength=n_cells)
    field_xy = np.column_stack([np.bincount(cell, tc_mean[:, d], n_cells) for d in range(2)])
    field_xy /= np.maximum(n_present, 1)[:, None]
    field_xy[n_present < 2] = 0.0
    # right-hand sides D^T shift per tour, design columns concatenated over tours
    d_size = 1 + params.n_knots
    d_start = np.cumsum(d_size) - d_size
    shift = field_xy[cell[e_row]]
    rhs = np.column_stack(
        [np.bincount(d_start[e_tour] + e_col, e_val * shift[:, d], int(d_size.sum())) for d in range(2)]
    )
    values = values.copy()
    for ti in np.unique(row_tour).tolist():
        a, b = int(d_start[ti]), int(d_start[ti] + d_size[ti])
        delta, *_ = np.linalg.lstsq(gauge.normals[ti], rhs[a:b], rcond=None)
        start = int(params.start[ti])
        values[start + 1 : start + _N_RIGID] -= delta[0]
        values[start + _N_RIGID : start + params.sizes[ti]] -= delta[1:].reshape(-1)
    return replace(params, values=values)


def _correction(
    tour_id: str,
    model: TourModel,
    params: FloatArray,
    *,
    status: str,
    zero: bool,
    n_points: int = 0,
    rms: tuple[float | None, float | None] = (None, None),
) -> PoseCorrection:
    params = np.zeros_like(params) if zero else params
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
    """:func:`~pipeline.core.geometry.project_onto_polyline`; an empty path projects everything onto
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
