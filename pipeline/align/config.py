"""Parameters of tour alignment (:class:`AlignmentConfig`), shared by the model, samples, blocks and estimator."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class AlignmentConfig:
    """Parameters of :func:`~pipeline.align.estimator.align_tours` (distances in metres, angles in degrees).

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
            samples and a halo (:func:`~pipeline.align.blocks.plan_blocks`); ``None`` is one block
            (the joint estimate). The result is the same up to the order of float summations.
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

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def fingerprint(self) -> str:
        """sha256 of every parameter: stored alignment work is reused only under the same one."""
        return hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()
