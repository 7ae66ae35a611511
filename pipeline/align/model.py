"""A tour's correction model: its fixed geometry (:class:`TourModel`) and the flat vector of every
tour's parameters (:class:`TourParams`), in the region's metric CRS (metres, radians)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pipeline.align.config import AlignmentConfig
from pipeline.core.elements import FloatArray
from pipeline.core.geometry import drop_repeated, polyline_length, resample_by_step
from pipeline.core.tours import WorldTour

IntArray = npt.NDArray[np.int64]

# Parameter layout of one tour: [theta_rad, bx_m, by_m, k0x, k0y, k1x, k1y, ...].
N_RIGID = 3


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
        sizes = N_RIGID + 2 * n_knots
        return cls(np.zeros(int(sizes.sum())), np.cumsum(sizes) - sizes, n_knots)

    @property
    def sizes(self) -> IntArray:
        return N_RIGID + 2 * self.n_knots

    @property
    def theta_rad(self) -> FloatArray:
        return self.values[self.start]

    def of(self, tour: int) -> FloatArray:
        """Tour ``tour``'s parameter vector (a copy)."""
        return self.values[self.start[tour] : self.start[tour] + self.sizes[tour]].copy()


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


def _resample_path(traj: FloatArray, step_m: float) -> FloatArray:
    """Trajectory (F, 2) -> points every ``step_m`` of arc length (ends kept, repeats dropped)."""
    if len(traj) == 0:
        return np.zeros((0, 2))
    traj = drop_repeated(traj, 1e-6)
    return traj.copy() if len(traj) == 1 else resample_by_step(traj, step_m)
