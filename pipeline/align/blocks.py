"""The map side of an alignment round: bucket the samples into square blocks with a halo
(:func:`plan_blocks`), match one block's query samples and assemble their normal equations
(:func:`block_round`, pure), and add the blocks' sums per tour (:func:`sum_block_sums`).

See docs/alignment.md, "Partitioned formulation". ``AlignmentConfig.block_size_m = None`` is one
block holding everything: the joint estimate.

About 630 lines: planning blocks, one block's round and summing the blocks are the three parts of
one partitioned round over one sample layout (chunks by cell).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.spatial import cKDTree

from pipeline.align.config import AlignmentConfig
from pipeline.align.model import N_RIGID, TourParams
from pipeline.align.samples import TourSamples
from pipeline.core.elements import CATEGORIES, FloatArray
from pipeline.core.environment import cpu_threads

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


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
    at = start[knot_tour] + N_RIGID + 2 * local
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
    at = np.where(has, base + N_RIGID + 2 * knot, 0)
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
            N_RIGID + 2 * local_knot,
            N_RIGID + 2 * local_knot + 1,
            N_RIGID + 2 * local_knot + 2,
            N_RIGID + 2 * local_knot + 3,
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


# --------------------------------------------------------------------- blocks stored by area

#: Chunk cells per block edge: the service stores each tour's samples by cell of
#: ``block_size_m / CELLS_PER_BLOCK``, so a block's task reads its own cells plus a ring of cells
#: as wide as the halo (with 256 m blocks and the 7.5 m halo: 36 cells for 16 of its own), not
#: the whole neighbouring blocks (9 blocks: ~16 s against ~8 s per pass on a 1 km^2 city).
CELLS_PER_BLOCK = 4


@dataclass(frozen=True, slots=True)
class SampleChunk:
    """One tour's samples in one chunk cell ``key`` (by reported position), with each sample's
    ``index`` in the tour: what the service stores per (tour, cell), so that a block's task reads
    only the cells of its block and its halo (:func:`block_cells`)."""

    key: tuple[int, int]
    index: IntArray
    xy: FloatArray
    tangent: FloatArray
    pivot: FloatArray
    category: IntArray
    score: FloatArray
    knot: IntArray
    frac: FloatArray
    is_query: BoolArray

    def __len__(self) -> int:
        return len(self.xy)

    @property
    def n_query(self) -> int:
        return int(self.is_query.sum())


def split_into_cells(samples: TourSamples, block_size_m: float) -> list[SampleChunk]:
    """A tour's samples grouped by chunk cell: cell ``CELLS_PER_BLOCK * k + j`` per axis, ``k`` the
    home block of :func:`plan_blocks` (the same float operation) and ``j`` the cell within it, so a
    cell lies in exactly one block (``cell // CELLS_PER_BLOCK``)."""
    if len(samples) == 0:
        return []
    c = CELLS_PER_BLOCK
    home = np.floor(samples.xy / block_size_m).astype(np.int64)
    within = np.floor((samples.xy - home * block_size_m) / (block_size_m / c)).astype(np.int64)
    cell = c * home + np.clip(within, 0, c - 1)
    keys, inv = np.unique(cell, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    out = []
    for b in range(len(keys)):
        idx = np.flatnonzero(inv == b)
        out.append(
            SampleChunk(
                (int(keys[b, 0]), int(keys[b, 1])),
                idx.astype(np.int64),
                samples.xy[idx],
                samples.tangent[idx],
                samples.pivot[idx],
                samples.category[idx],
                samples.score[idx],
                samples.knot[idx],
                samples.frac[idx],
                samples.is_query[idx],
            )
        )
    return out


def block_of_cell(cell: tuple[int, int]) -> tuple[int, int]:
    return (cell[0] // CELLS_PER_BLOCK, cell[1] // CELLS_PER_BLOCK)


def block_cells(key: tuple[int, int], block_size_m: float, halo_m: float) -> tuple[tuple[int, int], tuple[int, int]]:
    """The inclusive (x, y) ranges of chunk cells that can hold a sample of block ``key``'s
    working set: its own cells and a ring as wide as the halo (plus 1 um against rounding)."""
    c = CELLS_PER_BLOCK
    ring = math.ceil((halo_m + 1e-6) / (block_size_m / c))
    return (c * key[0] - ring, c * key[0] + c - 1 + ring), (c * key[1] - ring, c * key[1] + c - 1 + ring)


def assemble_block(
    key: tuple[int, int],
    chunks: Sequence[tuple[int, SampleChunk]],
    block_size_m: float,
    halo_m: float,
    free: BoolArray | None = None,
) -> BlockSamples:
    """Block ``key``'s working set from ``(tour index, chunk)`` pairs of the cells of
    :func:`block_cells`: the same samples, flags and (tour-major) order as
    ``plan_blocks(...).block(b)``, so the block's sums are the same too. Samples of tours not
    ``free`` (anchors of an incremental alignment) are consensus only, never queries."""
    parts = [(t, c) for t, c in chunks if len(c)]
    if not parts:
        empty2, ints = np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
        nope = np.zeros(0, dtype=bool)
        return BlockSamples(key, empty2, empty2, empty2, ints, ints, np.zeros(0), ints, np.zeros(0), nope, nope)
    tour = np.concatenate([np.full(len(c), t, dtype=np.int64) for t, c in parts])
    index = np.concatenate([c.index for _, c in parts])
    xy = np.concatenate([c.xy for _, c in parts])
    # the halo and home tests of _plan, written the same way so that the float comparisons agree
    lo = np.floor((xy - halo_m) / block_size_m).astype(np.int64)
    hi = np.floor((xy + halo_m) / block_size_m).astype(np.int64)
    k = np.array(key, dtype=np.int64)
    inside = np.flatnonzero(((lo <= k) & (k <= hi)).all(axis=1))
    pick = inside[np.lexsort((index[inside], tour[inside]))]
    home = (np.floor(xy[pick] / block_size_m).astype(np.int64) == k).all(axis=1)

    def cat(name: str) -> npt.NDArray[Any]:
        return np.concatenate([getattr(c, name) for _, c in parts])[pick]

    return BlockSamples(
        key,
        xy[pick],
        cat("tangent"),
        cat("pivot"),
        tour[pick],
        cat("category"),
        cat("score"),
        cat("knot"),
        cat("frac"),
        cat("is_query") & (True if free is None else free[tour[pick]]),
        home,
    )
