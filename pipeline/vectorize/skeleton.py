"""A (H, W) bool line mask -> centre-line polylines in px: skeleton graph, tracing, pruning and joining.

Vertices are in the tile's *halo* pixel frame ``px`` of :mod:`pipeline.core.tiles`: (col, row),
column right, row down, pixel ``[r, c]`` has its centre at ``(c + 0.5, r + 0.5)``.

Lines (dividers, boundaries) are cleaned, skeletonised, traced as a junction graph, pruned of
spurs, re-joined through junctions and simplified (Douglas-Peucker).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt
import shapely
from scipy import sparse
from scipy.sparse import csgraph
from skimage.morphology import skeletonize

from pipeline.core.elements import FloatArray
from pipeline.core.geometry import end_direction, polyline_length
from pipeline.vectorize.config import VectorizeConfig
from pipeline.vectorize.masks import BoolArray, clean_mask

IntArray = npt.NDArray[np.int64]


@dataclass(slots=True)
class _Branch:
    """A skeleton branch in px between two graph nodes (junction clusters or free ends)."""

    pts: FloatArray  # (K, 2) px (col, row), first at node `start`, last at node `end`
    start: int
    end: int
    closed: bool = False

    @property
    def length(self) -> float:
        return polyline_length(self.pts)


@dataclass(slots=True)
class _BranchGraph:
    """Branches keyed by id and, per node, the incident branch ends ``(branch id, at_end)``."""

    branches: dict[int, _Branch] = field(default_factory=dict)
    incidence: dict[int, list[tuple[int, bool]]] = field(default_factory=dict)
    next_id: int = 0

    def add(self, b: _Branch) -> int:
        bid = self.next_id
        self.next_id += 1
        self.branches[bid] = b
        if not b.closed:
            self.incidence.setdefault(b.start, []).append((bid, False))
            self.incidence.setdefault(b.end, []).append((bid, True))
        return bid

    def remove(self, bid: int) -> _Branch:
        b = self.branches.pop(bid)
        if not b.closed:
            for node in (b.start, b.end):
                self.incidence[node] = [inc for inc in self.incidence[node] if inc[0] != bid]
        return b

    def merge_nodes(self, keep: int, gone: int) -> None:
        """Re-attach every branch end at node ``gone`` to node ``keep``."""
        for bid, at_end in self.incidence.pop(gone, []):
            b = self.branches[bid]
            if at_end:
                b.end = keep
            else:
                b.start = keep
            self.incidence.setdefault(keep, []).append((bid, at_end))

    def degree(self, node: int) -> int:
        return len(self.incidence.get(node, ()))

    def join(self, node: int, a: tuple[int, bool], b: tuple[int, bool]) -> None:
        """Join two branch ends that meet at ``node`` into one branch (a loop if the same branch)."""
        if a[0] == b[0]:
            br = self.remove(a[0])
            self.add(_Branch(br.pts, node, node, closed=True))
            return
        ba, bb = self.remove(a[0]), self.remove(b[0])
        pa = ba.pts if a[1] else ba.pts[::-1]  # ends at node
        pb = bb.pts[::-1] if b[1] else bb.pts  # starts at node
        other_a = ba.start if a[1] else ba.end
        other_b = bb.start if b[1] else bb.end
        # Both carry the node's point (a junction centroid, off the centre line by up to a pixel):
        # the joined line goes straight from one branch's last pixel to the other's first.
        self.add(_Branch(np.concatenate([pa[:-1], pb[1:]]), other_a, other_b))

    def direction(self, node: int, inc: tuple[int, bool], reach_px: float) -> FloatArray:
        """Unit vector from ``node`` along the branch end ``inc``, over about ``reach_px``."""
        return end_direction(self.branches[inc[0]].pts, reach_px, at_end=inc[1], short_line="end")


def _skeleton_graph(skel: BoolArray) -> tuple[IntArray, IntArray, sparse.csr_matrix]:
    """Skeleton pixels (rows, cols) and their symmetric 8-neighbour adjacency.

    A diagonal edge is dropped when the two pixels share a 4-neighbour on the skeleton: the path
    through it remains, and the pixel triangles that would fake junctions disappear.
    """
    rows, cols = np.nonzero(skel)
    n = rows.size
    pad = np.pad(skel, 1)
    index = np.full(pad.shape, -1, dtype=np.int64)
    r, c = rows + 1, cols + 1
    index[r, c] = np.arange(n)
    src: list[IntArray] = []
    dst: list[IntArray] = []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        nb = index[r + dr, c + dc]
        ok = nb >= 0
        if dr and dc:
            ok &= ~(pad[r, c + dc] | pad[r + dr, c])
        src.append(np.flatnonzero(ok))
        dst.append(nb[ok])
    s, d = np.concatenate(src), np.concatenate(dst)
    adj = sparse.coo_matrix((np.ones(2 * s.size, dtype=np.int8), (np.r_[s, d], np.r_[d, s])), shape=(n, n))
    return rows, cols, adj.tocsr()


def _refine_offsets(
    mask: BoolArray, weights: npt.NDArray[np.floating] | None, rows: IntArray, cols: IntArray, radius: int
) -> FloatArray:
    """(N, 2) px offset from each skeleton pixel centre to the weighted centroid of its window."""
    w = mask.astype(np.float64) if weights is None else np.where(mask, weights, 0.0).astype(np.float64)
    k = 2 * radius + 1
    rr, cc = np.indices(mask.shape, dtype=np.float64)
    box = {"ddepth": -1, "ksize": (k, k), "normalize": False, "borderType": cv2.BORDER_CONSTANT}
    s = cv2.boxFilter(w, **box)[rows, cols]
    sc = cv2.boxFilter(w * cc, **box)[rows, cols]
    sr = cv2.boxFilter(w * rr, **box)[rows, cols]
    safe = np.where(s > 0, s, 1.0)
    off = np.column_stack([sc / safe - cols, sr / safe - rows])
    off[s <= 0] = 0.0
    return off


def _normal_shift(pts: FloatArray, offsets: FloatArray, closed: bool, step: int = 2) -> FloatArray:
    """Offsets projected on the local normal of the ordered pixel chain ``pts`` (px), |.| <= 1."""
    k = len(pts)
    if k < 3:
        return np.zeros_like(offsets)
    i = np.arange(k)
    if closed:
        t = pts[(i + step) % k] - pts[(i - step) % k]
    else:
        t = pts[np.minimum(i + step, k - 1)] - pts[np.maximum(i - step, 0)]
    norm = np.hypot(*t.T)[:, None]
    t = np.divide(t, norm, out=np.zeros_like(t), where=norm > 0)
    normal = offsets - (offsets * t).sum(axis=1, keepdims=True) * t
    mag = np.hypot(*normal.T)[:, None]
    return normal * np.minimum(1.0, 1.0 / np.maximum(mag, 1e-12))


def _straighten_start(pts: FloatArray, n: int) -> FloatArray:
    """Project the first ``n`` px of a chain onto the line fitted to the next ``2 n`` (skeletons
    hook towards a corner of the line's end cap)."""
    if len(pts) < 3 * n:
        return pts
    ref = pts[n : 3 * n]
    centre = ref.mean(axis=0)
    direction = np.linalg.svd(ref - centre, full_matrices=False)[2][0]
    out = pts.copy()
    out[:n] = centre + ((pts[:n] - centre) @ direction)[:, None] * direction
    return out


def _trace_branches(
    skel: BoolArray,
    mask: BoolArray,
    weights: npt.NDArray[np.floating] | None,
    refine_radius: int,
    end_fit: int,
) -> _BranchGraph:
    """Build the branch graph of a skeleton: junction clusters and free ends as nodes."""
    graph = _BranchGraph()
    rows, cols, adj = _skeleton_graph(skel)
    n = rows.size
    if n == 0:
        return graph
    base = np.column_stack([cols + 0.5, rows + 0.5])
    degree = np.diff(adj.indptr)
    is_junction = degree >= 3
    junction_idx = np.flatnonzero(is_junction)
    branch_idx = np.flatnonzero(~is_junction)

    # Junction clusters: connected junction pixels form one node at their centroid.
    n_clusters, cluster_of_j = csgraph.connected_components(adj[junction_idx][:, junction_idx], directed=False)
    cluster = np.full(n, -1, dtype=np.int64)
    cluster[junction_idx] = cluster_of_j
    cluster_xy = np.zeros((n_clusters, 2))
    if n_clusters:
        counts = np.bincount(cluster_of_j, minlength=n_clusters)[:, None]
        np.add.at(cluster_xy, cluster_of_j, base[junction_idx])
        cluster_xy /= counts

    # Sub-pixel refinement of branch pixels, away from junctions.
    offsets = np.zeros_like(base)
    if refine_radius > 0:
        offsets = _refine_offsets(mask, weights, rows, cols, refine_radius)
        if junction_idx.size:
            near = np.zeros(skel.shape, dtype=bool)
            near[rows[junction_idx], cols[junction_idx]] = True
            near = cv2.dilate(near.astype(np.uint8), np.ones((2 * refine_radius + 3,) * 2, np.uint8)) > 0
            offsets[near[rows, cols]] = 0.0

    if branch_idx.size == 0:
        return graph
    sub = adj[branch_idx][:, branch_idx]
    n_comp, comp = csgraph.connected_components(sub, directed=False)
    sub_degree = np.diff(sub.indptr)
    # One start per component: an end pixel (degree <= 1) if any, else any pixel (a cycle).
    order = np.lexsort((np.arange(branch_idx.size), sub_degree > 1, comp))
    first_of_comp = order[np.r_[True, np.diff(comp[order]) != 0]]
    is_cycle = sub_degree[first_of_comp] == 2
    # One depth-first walk from a virtual root linked to every start orders all chains at once.
    m = branch_idx.size
    root_links = sparse.coo_matrix(
        (
            np.ones(2 * n_comp, dtype=np.int8),
            (np.r_[np.full(n_comp, m), first_of_comp], np.r_[first_of_comp, np.full(n_comp, m)]),
        ),
        shape=(m + 1, m + 1),
    )
    walk = sparse.bmat([[sub, None], [None, sparse.csr_matrix((1, 1), dtype=np.int8)]]).tocsr() + root_links.tocsr()
    dfs = csgraph.depth_first_order(walk, m, directed=False, return_predecessors=False)[1:]
    chains = np.split(dfs, np.flatnonzero(np.diff(comp[dfs])) + 1)

    # Which junction cluster each chain end touches (only chain ends can touch junctions).
    coo = adj[branch_idx].tocoo()
    touch = cluster[coo.col] >= 0
    touches: dict[int, list[int]] = {}
    for local, cl in zip(coo.row[touch].tolist(), cluster[coo.col[touch]].tolist(), strict=True):
        touches.setdefault(local, []).append(cl)

    next_node = n_clusters
    for chain in chains:
        c_id = int(comp[chain[0]])
        pix = branch_idx[chain]
        pts = base[pix]
        cyc = bool(is_cycle[c_id])
        if refine_radius > 0:
            pts = pts + _normal_shift(pts, offsets[pix], cyc)
        if cyc:
            graph.add(_Branch(np.concatenate([pts, pts[:1]]), next_node, next_node, closed=True))
            next_node += 1
            continue
        head = list(touches.get(int(chain[0]), []))
        tail = list(touches.get(int(chain[-1]), [])) if len(chain) > 1 else head[1:]
        if end_fit > 0:
            if not head:
                pts = _straighten_start(pts, end_fit)
            if not tail:
                pts = _straighten_start(pts[::-1], end_fit)[::-1]
        parts = [pts]
        if head:
            start = head[0]
            parts.insert(0, cluster_xy[start][None])
        else:
            start, next_node = next_node, next_node + 1
        if tail:
            end = tail[0]
            parts.append(cluster_xy[end][None])
        else:
            end, next_node = next_node, next_node + 1
        graph.add(_Branch(np.concatenate(parts), start, end))
    return graph


def _prune_and_join(graph: _BranchGraph, spur_px: float, merge_px: float, through_cos: float) -> None:
    """Prune short free-ended spurs at junctions, merge nearby junctions, then join branches
    through junctions, in place (lengths in px)."""
    # Short self-loops at a junction are skeleton bubbles.
    for bid, b in list(graph.branches.items()):
        if not b.closed and b.start == b.end and b.length < spur_px:
            graph.remove(bid)
    # Spurs: shortest first, and only while the junction keeps at least two other branches.
    spurs = sorted(
        ((b.length, bid) for bid, b in graph.branches.items() if not b.closed and b.start != b.end),
        key=lambda t: t[0],
    )
    for length, bid in spurs:
        if length >= spur_px:
            break
        b = graph.branches.get(bid)
        if b is None:
            continue
        ds, de = graph.degree(b.start), graph.degree(b.end)
        if (ds == 1 and de >= 3) or (de == 1 and ds >= 3):
            graph.remove(bid)
    # Junction pairs joined by a short bridge (two lines crossing at an angle skeletonise as
    # two nearby junctions) become one node.
    bridges = sorted(
        ((b.length, bid) for bid, b in graph.branches.items() if not b.closed and b.start != b.end),
        key=lambda t: t[0],
    )
    for length, bid in bridges:
        if length >= merge_px:
            break
        b = graph.branches.get(bid)
        if b is not None and b.start != b.end and graph.degree(b.start) >= 3 and graph.degree(b.end) >= 3:
            graph.remove(bid)
            graph.merge_nodes(b.start, b.end)
    # Joins: a plain degree-2 node always; at a junction, the most opposite pairs (greedy) while
    # they are at least `through_angle_deg` apart.
    for node in list(graph.incidence):
        through = False
        while True:
            inc = graph.incidence.get(node, [])
            if len(inc) < 2:
                break
            if len(inc) == 2 and not through:
                graph.join(node, inc[0], inc[1])
                break
            # directions over two spur lengths: the skeleton bends towards a junction's centroid
            dirs = np.array([graph.direction(node, i, 2 * spur_px) for i in inc])
            cos = dirs @ dirs.T
            np.fill_diagonal(cos, np.inf)
            a, b = np.unravel_index(int(np.argmin(cos)), cos.shape)
            if cos[a, b] > through_cos:
                break
            graph.join(node, inc[a], inc[b])
            through = True


def trace_skeleton(
    mask: BoolArray,
    config: VectorizeConfig | None = None,
    resolution_m: float = 0.2,
    weights: npt.NDArray[np.floating] | None = None,
) -> list[FloatArray]:
    """Centre lines of a (H, W) bool line mask as (K, 2) float (col, row) px polylines.

    Closed loops repeat their first vertex at the end. ``weights`` (H, W), e.g. the category's
    probability, steer the sub-pixel centring; metre sizes of ``config`` are converted with
    ``resolution_m`` (metres per pixel).
    """
    config = config or VectorizeConfig()
    px2 = resolution_m * resolution_m
    mask = clean_mask(mask, config.min_component_area_m2 / px2, config.max_hole_area_m2 / px2)
    if not mask.any():
        return []
    # Lee's method: Zhang-Suen (the default) erodes whole arms of 2-3 px thick diagonal lines.
    skel = skeletonize(mask, method="lee") > 0
    graph = _trace_branches(skel, mask, weights, config.refine_radius_px, config.end_fit_px)
    spur_px = config.spur_length_m / resolution_m
    merge_px = config.junction_merge_m / resolution_m
    _prune_and_join(graph, spur_px, merge_px, math.cos(math.radians(config.through_angle_deg)))
    min_px = config.min_polyline_length_m / resolution_m
    kept = [b.pts for b in graph.branches.values() if len(b.pts) >= 2 and b.length >= min_px]
    if not kept:
        return []
    lines = shapely.simplify(
        np.array([shapely.linestrings(p) for p in kept]), config.simplify_tolerance_m / resolution_m
    )
    out = [np.asarray(shapely.get_coordinates(g), dtype=np.float64) for g in lines]
    return [p for p in out if len(p) >= 2 and polyline_length(p) >= min_px]
