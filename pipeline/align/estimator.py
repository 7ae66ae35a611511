"""Tour alignment: estimate each tour's pose correction against the consensus of the other tours.

Estimation (:func:`align_tours`): robust, supported, point-to-line ICP of every tour against the
union of the other tours (Jacobi rounds, relaxed), solved in closed form per tour with a weak
Gaussian prior on every parameter; the gauge (all tours moving together) is fixed by keeping the
mean translation correction over the tours present at each place (per connected group of
overlapping tours) at zero. Each round is a map over spatial blocks
(:func:`~pipeline.align.blocks.block_round`, each holding only its samples and a halo) and a
reduce over tours (:func:`reduce_round`); one block is the joint estimate. The correction model
and its application are in :mod:`pipeline.align.correction` (frames and units there).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.align.blocks import (
    BlockPlan,
    BlockSums,
    block_round,
    correction_bound_m,
    plan_blocks,
    replan_blocks,
    sum_block_sums,
)
from pipeline.align.config import AlignmentConfig
from pipeline.align.correction import (
    STATUS_ALIGNED,
    STATUS_DIVERGED,
    STATUS_NOT_CONVERGED,
    STATUS_SINGLE_TOUR,
    STATUS_TOO_FEW_MATCHES,
    PoseCorrection,
)
from pipeline.align.model import N_RIGID, TourModel, TourParams, build_tour_model
from pipeline.align.samples import TourGauge, TourSamples, build_tour_samples
from pipeline.core.elements import FloatArray
from pipeline.core.tours import WorldTour

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

# The Jacobi rounds are written as a map over spatial blocks and a reduce over tours, so that a
# block can run anywhere with only its own samples (docs/alignment.md, "Partitioned
# formulation"): build_tour_model / build_tour_samples (per tour, once) -> plan_blocks (bucket
# the samples into blocks with a halo) -> per round: block_round (per block, pure) ->
# sum_block_sums (additive) -> reduce_round (per tour: solve, relax, fix the gauge).
# ``AlignmentConfig.block_size_m = None`` is one block holding everything: the joint estimator.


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
    def of(cls, samples: Sequence[TourSamples | TourGauge]) -> GaugeTable:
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


@dataclass(frozen=True, slots=True)
class PreparedTour:
    """What the rounds need of one tour, computed once (per tour, so it can run anywhere)."""

    tour_id: str
    model: TourModel
    samples: TourSamples


def prepare_tour(tour: WorldTour, config: AlignmentConfig) -> PreparedTour:
    """A tour's correction model and thinned samples (its reported geometry only)."""
    model = build_tour_model(tour, config)
    return PreparedTour(tour.tour_id, model, build_tour_samples(tour, model, config))


@dataclass(frozen=True, slots=True)
class RoundRequest:
    """What every block of a round needs besides its samples: the parameters to match under,
    the previous ones (for the convergence test; ``None`` in the first pass), the Cauchy scale
    and the bound on the corrections that sizes the halo (``max_match_m + 2 max_correction_m``)."""

    params: TourParams
    previous: TourParams | None
    scale_m: float
    max_correction_m: float

    def halo_m(self, config: AlignmentConfig) -> float:
        return config.max_match_m + 2.0 * self.max_correction_m


@dataclass(frozen=True, slots=True)
class AlignmentState:
    """The estimator between two passes over the blocks; O(tours), never samples.

    ``reductions`` counts the Gauss-Newton steps taken; ``rms_before_m`` (NaN: no inlier) is
    set by the first pass. When ``done``, ``request.params`` are the estimate and the totals of
    the last pass (run on them) give the statuses (:func:`finish_alignment`).
    """

    request: RoundRequest
    reductions: int
    rms_before_m: FloatArray | None
    converged: bool = False
    done: bool = False
    #: the tours being estimated (``None``: all); the others are anchors (:func:`reduce_round`)
    free: BoolArray | None = None


def start_alignment(
    models: Sequence[TourModel],
    config: AlignmentConfig,
    initial: TourParams | None = None,
    free: BoolArray | None = None,
) -> AlignmentState:
    """The first pass: every tour at zero correction, or at ``initial`` (a warm start, and the
    anchors' corrections when ``free`` marks only some tours to estimate)."""
    params = initial if initial is not None else TourParams.zeros(models)
    request = RoundRequest(params, None, _robust_scale(config, 0), config.max_correction_m)
    return AlignmentState(request, 0, None, free=free)


def advance_alignment(
    state: AlignmentState, totals: BlockSums, gauge: GaugeTable, lever_m: FloatArray, config: AlignmentConfig
) -> AlignmentState:
    """Take the totals of the pass just run on ``state.request``: stop, or the next request.

    The pass after reduction ``r`` (0-based) tests convergence: no query sample moved across
    its line more than ``tol_m``, no heading more than ``tol_deg``, at the final Cauchy scale.
    A step whose corrections may exceed the halo's bound doubles it (the blocks re-plan).
    """
    request = state.request
    rms_before = state.rms_before_m
    if rms_before is None:
        rms_before = np.array([np.nan if r is None else r for r in totals.rms_m()])
    else:
        assert request.previous is not None
        change_m = totals.normal_change_m()
        change_deg = math.degrees(float(np.abs(request.params.theta_rad - request.previous.theta_rad).max()))
        scale = _robust_scale(config, state.reductions - 1)
        if change_m < config.tol_m and change_deg < config.tol_deg and scale == config.robust_scale_m:
            return replace(state, converged=True, done=True)
    if state.reductions >= config.max_rounds:
        return replace(state, rms_before_m=rms_before, done=True)
    new = reduce_round(totals, request.params, gauge, config, state.free)
    bound_m = correction_bound_m(new, lever_m)
    max_correction_m = request.max_correction_m
    if bound_m > max_correction_m:
        max_correction_m = 2.0 * bound_m
    next_request = RoundRequest(new, request.params, _robust_scale(config, state.reductions + 1), max_correction_m)
    return AlignmentState(next_request, state.reductions + 1, rms_before, free=state.free)


def finish_alignment(
    tour_ids: Sequence[str],
    models: Sequence[TourModel],
    state: AlignmentState,
    totals: BlockSums,
    config: AlignmentConfig,
) -> list[PoseCorrection]:
    """One correction per tour from a ``done`` state and the totals of its last pass."""
    if not state.done or state.rms_before_m is None:
        raise ValueError("the alignment is not done")
    params = state.request.params
    rms_before = [None if math.isnan(r) else float(r) for r in state.rms_before_m.tolist()]
    rms_after = totals.rms_m()
    n_final = totals.n_matched
    out: list[PoseCorrection] = []
    for i, tour_id in enumerate(tour_ids):
        if n_final[i] < config.min_points:
            status = STATUS_TOO_FEW_MATCHES
        elif rms_after[i] is not None and rms_before[i] is not None and rms_after[i] > 1.5 * rms_before[i] + 0.02:
            status = STATUS_DIVERGED
        else:
            status = STATUS_ALIGNED if state.converged else STATUS_NOT_CONVERGED
        out.append(
            _correction(
                tour_id,
                models[i],
                params.of(i),
                status=status,
                zero=status not in (STATUS_ALIGNED, STATUS_NOT_CONVERGED),
                n_points=int(n_final[i]),
                rms=(rms_before[i], rms_after[i]),
            )
        )
    return out


def params_from_corrections(models: Sequence[TourModel], corrections: Sequence[PoseCorrection | None]) -> TourParams:
    """Parameters holding stored corrections (a warm start); zero for a tour without one or
    whose stored drift knots no longer match its model."""
    params = TourParams.zeros(models)
    values = params.values.copy()
    for i, (model, c) in enumerate(zip(models, corrections, strict=True)):
        if c is None or len(c.drift_knots_dxy_m) != model.n_knots:
            continue
        a = int(params.start[i])
        vector = np.r_[math.radians(c.dtheta_deg), c.dx_m, c.dy_m, np.ravel(c.drift_knots_dxy_m)]
        values[a : a + len(vector)] = vector
    return replace(params, values=values)


def single_tour_correction(tour_id: str, model: TourModel) -> PoseCorrection:
    """A lone tour has nothing to align against: zero correction."""
    return _correction(tour_id, model, TourParams.zeros([model]).of(0), status=STATUS_SINGLE_TOUR, zero=True)


def align_tours(
    tours: Sequence[WorldTour],
    config: AlignmentConfig | None = None,
    fixed: Mapping[str, PoseCorrection] | None = None,
) -> list[PoseCorrection]:
    """Estimate every tour's pose correction against the consensus of the others, in this process.

    With ``config.block_size_m`` set, each round runs over square blocks of that size (each
    holding only its samples and a halo, see :func:`plan_blocks`); the result equals the joint
    estimate (``block_size_m = None``, one block) up to the order of float summations. The
    service runs the same state machine (:func:`start_alignment`, :func:`advance_alignment`,
    :func:`finish_alignment`) with the blocks as distributed tasks.

    Args:
        tours: tours of one region (same CRS, unique ids), elements in CRS metres.
        config: parameters; defaults to :class:`AlignmentConfig`.
        fixed: tours (by id) held at these corrections, as anchors for the others (incremental
            alignment of new tours against aligned ones); they are returned as given.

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

    fixed = fixed or {}
    prepared = [prepare_tour(t, config) for t in tours]
    models = [p.model for p in prepared]
    if len(tours) == 1 and not fixed:
        return [single_tour_correction(ids[0], models[0])]
    samples = [p.samples for p in prepared]
    gauge = GaugeTable.of(samples)
    lever_m = np.array([s.lever_m for s in samples])
    free = np.array([i not in fixed for i in ids])
    for model, tour_id in zip(models, ids, strict=True):
        if tour_id in fixed and len(fixed[tour_id].drift_knots_dxy_m) != model.n_knots:
            raise ValueError(f"the correction of fixed tour {tour_id!r} has other drift knots than its model")
    initial = params_from_corrections(models, [fixed.get(i) for i in ids]) if fixed else None
    # anchors are consensus only: none of their samples is matched
    samples = [
        s if f else replace(s, is_query=np.zeros(len(s), dtype=bool)) for s, f in zip(samples, free, strict=True)
    ]
    plan = plan_blocks(samples, config)
    del samples, prepared  # the plan holds them (once)

    state = start_alignment(models, config, initial, free if fixed else None)
    while True:
        if state.request.max_correction_m != plan.max_correction_m:
            plan = replan_blocks(plan, config, state.request.max_correction_m)
        totals = _run_blocks(plan, state.request, config)
        state = advance_alignment(state, totals, gauge, lever_m, config)
        if state.done:
            out = finish_alignment(ids, models, state, totals, config)
            return [fixed.get(c.tour_id, c) for c in out]


def _run_blocks(plan: BlockPlan, request: RoundRequest, config: AlignmentConfig) -> BlockSums:
    """One pass over all blocks, in this process (the service maps ``block_round`` on Dask)."""
    r = request
    sums = [block_round(plan.block(b), r.params, config, r.scale_m, r.previous) for b in range(len(plan))]
    return sum_block_sums(sums, request.params)


def _robust_scale(config: AlignmentConfig, round_index: int) -> float:
    """Cauchy scale of a round: coarse to fine, from ``max_match_m / 2`` halving to ``robust_scale_m``."""
    return max(config.robust_scale_m, 0.5 * config.max_match_m * 0.5**round_index)


def reduce_round(
    totals: BlockSums,
    params: TourParams,
    gauge: GaugeTable,
    config: AlignmentConfig,
    free: BoolArray | None = None,
) -> TourParams:
    """The next parameters: one relaxed Gauss-Newton step per active tour, then the gauge fix.

    ``totals`` is :func:`sum_block_sums` of all blocks. A tour is active with at least
    ``min_points`` supported matches. The step solves its normal equations plus the prior in
    closed form. ``free`` (default: every tour) marks the tours to estimate; the others are
    anchors held at their parameters (incremental alignment): they count as overlapping tours
    and a group holding one needs no gauge fix.
    """
    n_tours = len(params.start)
    if not np.array_equal(totals.tours, np.arange(n_tours)):
        raise ValueError("reduce_round needs the totals of all blocks (sum_block_sums)")
    anchor = np.zeros(n_tours, dtype=bool) if free is None else ~free
    active = (totals.n_matched >= config.min_points) & ~anchor
    pairs = coo_matrix((totals.pair_counts, (totals.pair_tours[:, 0], totals.pair_tours[:, 1])), (n_tours, n_tours))
    linked = _linked(pairs.tocsr(), active | anchor, config)
    # Jacobi relaxation: a tour moving onto the mean of its m overlapping tours goes m / (m + 1)
    # of the way (exact for equal overlaps; m = 1 would otherwise oscillate forever). A tour
    # overlapping only anchors, which do not move, takes the full step.
    m_overlap = np.diff(linked.indptr).astype(np.float64)
    m_moving = np.asarray(linked[:, np.flatnonzero(~anchor)].sum(axis=1)).reshape(-1) if anchor.any() else m_overlap
    omega = np.where((m_moving == 0) & (m_overlap > 0), 1.0, m_overlap / (m_overlap + 1.0))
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
    return _fix_gauge(replace(params, values=values), gauge, linked, active | anchor, anchor, config)


def _prior_matrix(n_knots: int, config: AlignmentConfig) -> FloatArray:
    """Information matrix of the zero-mean Gaussian prior on one tour's parameters."""
    k = n_knots
    p = N_RIGID + 2 * k
    prior = np.zeros((p, p))
    prior[0, 0] = 1.0 / math.radians(config.prior_heading_deg) ** 2
    prior[1, 1] = prior[2, 2] = 1.0 / config.prior_translation_m**2
    if k:
        prior[N_RIGID:, N_RIGID:] += np.eye(2 * k) / config.prior_drift_m**2
        if k >= 2:
            d = np.zeros((2 * (k - 1), 2 * k))  # differences of adjacent knots, per axis
            rows = np.arange(2 * (k - 1))
            d[rows, rows] = -1.0
            d[rows, rows + 2] = 1.0
            prior[N_RIGID:, N_RIGID:] += d.T @ d / config.prior_drift_step_m**2
    return prior


def _linked(pairs: csr_matrix, active: BoolArray, config: AlignmentConfig) -> csr_matrix:
    """Sparse (T, T) overlap graph: active tours with at least ``min_points`` matches between them."""
    both = (pairs + pairs.T).tocoo()
    keep = (both.data >= config.min_points) & active[both.row] & active[both.col] & (both.row != both.col)
    n = pairs.shape[0]
    return coo_matrix((np.ones(int(keep.sum()), dtype=bool), (both.row[keep], both.col[keep])), shape=(n, n)).tocsr()


def _fix_gauge(
    params: TourParams,
    gauge: GaugeTable,
    linked: csr_matrix,
    active: BoolArray,
    anchor: BoolArray,
    config: AlignmentConfig,
) -> TourParams:
    """Remove the translation common to the tours of each connected group of overlapping tours.

    A group holding an anchor (a tour held fixed) is left alone: the anchors fix its frame.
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
    anchored = np.bincount(group[(group >= 0) & anchor], minlength=n_comp) > 0  # held by fixed tours
    included = (group >= 0) & (counts[np.maximum(group, 0)] >= 2) & ~anchored[np.maximum(group, 0)]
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
        values[start + 1 : start + N_RIGID] -= delta[0]
        values[start + N_RIGID : start + params.sizes[ti]] -= delta[1:].reshape(-1)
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
    knots = params[N_RIGID:].reshape(-1, 2)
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
