"""A tour's pose correction: the type, its application to points and tours, and its JSON record.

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
(the centre of the sensor box for an element clipped to it). The estimator that produces the
corrections is :func:`pipeline.align.estimator.align_tours`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.core.elements import FloatArray, MapElement
from pipeline.core.geometry import project_onto_polyline
from pipeline.core.tours import WorldTour

#: Format tag of :meth:`PoseCorrection.as_dict` (stored with the tour in the database).
CORRECTION_FORMAT = "gnmap-pose-correction/1"

#: Status values of :attr:`PoseCorrection.status`.
STATUS_ALIGNED = "aligned"
STATUS_NOT_CONVERGED = "not_converged"
STATUS_TOO_FEW_MATCHES = "too_few_matches"
STATUS_SINGLE_TOUR = "single_tour"
STATUS_DIVERGED = "diverged"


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
        return project_onto_path(path, pts, np.asarray(self.pivot_xy_m, dtype=np.float64))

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
                tour.started_ns,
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
        return WorldTour(tour.tour_id, tour.crs, elements, footprints, new_traj, tour.started_ns)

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


def project_onto_path(path: FloatArray, pts: FloatArray, fallback: FloatArray) -> tuple[FloatArray, FloatArray]:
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
        tour.started_ns,
    )
