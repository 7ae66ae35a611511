"""A tour's alignment samples: its elements densified, located on its trajectory and drift knots,
and thinned to one per category and voxel, with the fixed design sums of the gauge."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pipeline.align.config import AlignmentConfig
from pipeline.align.correction import project_onto_path
from pipeline.align.model import TourModel
from pipeline.core.elements import CATEGORIES, FloatArray, element_polyline
from pipeline.core.geometry import densify_with_tangents
from pipeline.core.tours import WorldTour

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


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
class TourGauge:
    """The fixed part of a tour that the reduce needs (gauge design sums, lever), without samples."""

    gauge_cells_ij: IntArray
    gauge_count: IntArray
    gauge_design_sum: FloatArray
    gauge_normal: FloatArray
    lever_m: float

    @classmethod
    def of(cls, samples: TourSamples) -> TourGauge:
        return cls(
            samples.gauge_cells_ij, samples.gauge_count, samples.gauge_design_sum, samples.gauge_normal, samples.lever_m
        )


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
    pivots, s = project_onto_path(model.path, centroids, model.pivot_xy)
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
