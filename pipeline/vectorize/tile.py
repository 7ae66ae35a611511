"""Per-pixel class probabilities (or one tour's raster) of a tile -> vector map elements.

Every fusion method's output and every single tour's raster goes through this module, so the
metric compares like with like.

Frames and units:
    * rasters and masks live in the tile's *halo* pixel frame ``px`` of :mod:`pipeline.core.tiles`:
      (col, row), column right (+x), row down (-y), pixel ``[r, c]`` has its centre at
      ``(c + 0.5, r + 0.5)``;
    * :func:`trace_skeleton` and :func:`crossing_polygons` return vertices in that ``px`` frame;
    * :func:`vectorize_tile` and :func:`vectorize_raster` return :class:`MapElement` in the
      region's CRS metres (``xy_m``).

Lines (dividers, boundaries) are thresholded, skeletonised, traced as a junction graph, pruned of
spurs, re-joined through junctions and simplified (Douglas-Peucker). Crossings are outer contours
of the filled regions, inset by the rasteriser's outline half-width and snapped to a rotated
rectangle when they are rectangular enough.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt
import shapely
import shapely.affinity
from scipy import ndimage, sparse
from scipy.sparse import csgraph
from skimage.morphology import skeletonize

from pipeline.core.elements import CATEGORIES, Category, FloatArray, MapElement
from pipeline.core.geometry import ccw_exterior, densify, end_direction, oriented_ring, polyline_length
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.raster.draw import draw_polylines

BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

#: Version of what this module makes of given probabilities. Part of the service's tile-fusion
#: cache key (:func:`pipeline.fusion.registry.make_method`), so tiles cached by an older vectorizer are
#: fused again after an upgrade instead of being mixed with new ones. Bump it with every change
#: that alters the output. 2: crossing slits bridged for exclusive classes.
VECTORIZER_VERSION = "vectorize/2"

#: 8-connectivity structuring element.
_EIGHT = np.ones((3, 3), dtype=bool)
#: Channels of the category masks: the crossing, and the line categories.
_CROSSING_CHANNEL = CATEGORIES.index(Category.PED_CROSSING)
_LINE_CHANNELS = [i for i, c in enumerate(CATEGORIES) if not c.is_polygon]


@dataclass(frozen=True)
class VectorizeConfig:
    """How probabilities become vector elements. Lengths in metres unless the name says ``_px``.

    Attributes:
        high_threshold: per category (:data:`CATEGORIES` order), a pixel whose probability is
            ``>=`` this seeds a region (hysteresis "strong" level). 0.5 makes the decision match
            an argmax for two-way (background vs. category) probabilities.
        low_threshold: per category, pixels ``>=`` this are kept when 8-connected to a seed
            (hysteresis "weak" level). 0.3 keeps lines continuous where two categories overlap
            and a fusion normalised them (e.g. 1.0 and 0.5 -> 0.67 and 0.33).
        min_component_area_m2: 8-connected regions smaller than this are noise (0.4 m^2 = 10 px
            at 0.2 m/px; a 3 px wide line of 0.7 m).
        max_hole_area_m2: holes smaller than this are filled before skeletonising so that they do
            not turn into tiny loops (0.2 m^2 = 5 px).
        spur_length_m: branches with a free end shorter than this are pruned at junctions
            (1.0 m = 5 px, twice the half-width of a vote-fused 5 px line).
        simplify_tolerance_m: Douglas-Peucker tolerance for polylines (0.1 m = half a pixel:
            removes the skeleton's staircase without moving the line by more than that).
        min_polyline_length_m: polylines (and clipped pieces) shorter than this are dropped.
        refine_radius_px: half-size of the window whose (probability-weighted) centroid moves each
            skeleton pixel across the line, for sub-pixel centre lines; 0 disables it. Pixels near
            junctions are not moved. 3 (a 7 x 7 window) spans a vote-fused line (3 px tour lines
            dilated by 1 px: 5 px) with a pixel to spare.
        end_fit_px: at a free end, the last this many skeleton pixels are projected onto the line
            through the next ``2 * end_fit_px`` (the skeleton hooks into the end cap); 0 disables.
        junction_merge_m: two junctions joined by a branch shorter than this are one junction
            (two lines crossing at an angle skeletonise as two junctions and a short bridge).
        through_angle_deg: at a junction of three or more branches, the two branches whose
            directions differ by at least this much are joined into one polyline (a T-junction
            becomes a through-line plus a stem); 180 disables it.
        min_crossing_area_m2: crossing polygons smaller than this (after inset and clipping) are
            dropped.
        crossing_epsilon_m: simplification tolerance for crossing outlines that are not
            rectangular (shapely simplify, 0.2 m = 1 px).
        crossing_rect_fill: a crossing whose area is at least this fraction of its minimum rotated
            rectangle is replaced by that rectangle (scaled to the outline's area).
        crossing_inset_px: the outer contour runs through the centres of the region's boundary
            pixels; :func:`pipeline.raster.draw.rasterize_tile` also draws the outline of a filled
            crossing ``line_width_px`` wide (3 by default), which puts those centres
            ``(3 - 1) / 2 = 1`` px outside the outline: the contour is inset by that much.

        crossing_slit_px: with mutually exclusive classes (``vectorize_tile(...,
            exclusive_classes=True)``), the widest slit that a line cuts through a crossing mask
            and that is bridged (:func:`bridge_crossing_slits`); 3 = the training targets'
            ``line_width_px``; 0 disables it.
    """

    high_threshold: tuple[float, float, float] = (0.5, 0.5, 0.5)
    low_threshold: tuple[float, float, float] = (0.3, 0.3, 0.3)
    min_component_area_m2: float = 0.4
    max_hole_area_m2: float = 0.2
    spur_length_m: float = 1.0
    simplify_tolerance_m: float = 0.1
    min_polyline_length_m: float = 1.0
    refine_radius_px: int = 3
    end_fit_px: int = 3
    junction_merge_m: float = 1.0
    through_angle_deg: float = 150.0
    min_crossing_area_m2: float = 2.0
    crossing_epsilon_m: float = 0.2
    crossing_rect_fill: float = 0.85
    crossing_inset_px: float = 1.0
    crossing_slit_px: int = 3

    def __post_init__(self) -> None:
        n = len(CATEGORIES)
        if len(self.high_threshold) != n or len(self.low_threshold) != n:
            raise ValueError(f"thresholds need one value per category ({n})")
        for lo, hi in zip(self.low_threshold, self.high_threshold, strict=True):
            if not 0.0 < lo <= hi <= 1.0:
                raise ValueError("thresholds must satisfy 0 < low <= high <= 1")
        lengths = (
            self.min_component_area_m2,
            self.max_hole_area_m2,
            self.spur_length_m,
            self.simplify_tolerance_m,
            self.min_polyline_length_m,
            self.junction_merge_m,
            self.min_crossing_area_m2,
            self.crossing_epsilon_m,
            self.crossing_inset_px,
        )
        if min(lengths) < 0 or min(self.refine_radius_px, self.end_fit_px, self.crossing_slit_px) < 0:
            raise ValueError("sizes and tolerances must be >= 0")
        if not 0.0 < self.crossing_rect_fill <= 1.0 or not 0.0 <= self.through_angle_deg <= 180.0:
            raise ValueError("crossing_rect_fill must be in (0, 1], through_angle_deg in [0, 180]")


# --------------------------------------------------------------------------------------------
# Masks
# --------------------------------------------------------------------------------------------


def masks_from_probs(probs: npt.NDArray[np.floating], config: VectorizeConfig | None = None) -> BoolArray:
    """(4, H, W) probabilities over (background, *CATEGORIES*) -> (3, H, W) bool category masks.

    Per category, hysteresis: pixels ``>= low_threshold`` that are 8-connected to a pixel
    ``>= high_threshold``. Categories are decided independently (masks may overlap, like the
    channels of a tour raster).
    """
    config = config or VectorizeConfig()
    if probs.ndim != 3 or probs.shape[0] != len(CATEGORIES) + 1:
        raise ValueError(f"probs must be (4, H, W), got {probs.shape}")
    out = np.zeros((len(CATEGORIES), *probs.shape[1:]), dtype=bool)
    for ch in range(len(CATEGORIES)):
        p = probs[ch + 1]
        out[ch] = _hysteresis(p >= config.low_threshold[ch], p >= config.high_threshold[ch])
    return out


def _hysteresis(weak: BoolArray, strong: BoolArray) -> BoolArray:
    """Weak pixels 8-connected to any strong pixel (strong is a subset of weak)."""
    labels, n = ndimage.label(weak, structure=_EIGHT)
    if n == 0:
        return np.zeros_like(weak)
    keep = np.zeros(n + 1, dtype=bool)
    keep[np.unique(labels[strong & weak])] = True
    keep[0] = False
    return keep[labels]


def bridge_crossing_slits(crossing: BoolArray, lines: BoolArray, slit_px: int) -> BoolArray:
    """(H, W) crossing mask with the line pixels that cut through it given back to it.

    One class per pixel (the neural model's softmax, trained on class maps where lines win over
    crossing fill) leaves a slit ``line_width`` px wide wherever a divider or boundary crosses a
    crossing, which splits its polygon in two or notches its outline. A morphological closing
    with a ``(slit_px + 2)``-px square bridges slits up to ``slit_px + 1`` px wide; only pixels
    of ``lines`` (H, W) are added, so a crossing never grows into the background. Pixel frame.
    """
    crossing = np.asarray(crossing, dtype=bool)
    if slit_px <= 0 or not crossing.any():
        return crossing.copy()
    # pad so that the closing treats the raster edge as open (no bridging against the border)
    pad = slit_px + 2
    padded = np.pad(crossing, pad)
    closed = ndimage.binary_closing(padded, structure=np.ones((slit_px + 2, slit_px + 2), dtype=bool))
    return crossing | (closed[pad:-pad, pad:-pad] & np.asarray(lines, dtype=bool))


def clean_mask(mask: BoolArray, min_area_px: float, max_hole_px: float) -> BoolArray:
    """Drop 8-connected components smaller than ``min_area_px`` and fill 4-connected holes
    (background regions not touching the border) smaller than ``max_hole_px``; pixel frame."""
    mask = np.asarray(mask, dtype=bool)
    labels, n = ndimage.label(mask, structure=_EIGHT)
    if n == 0:
        return mask.copy()
    area = np.bincount(labels.ravel(), minlength=n + 1)
    keep = area >= min_area_px
    keep[0] = False
    out = keep[labels]
    if max_hole_px > 0:
        holes, nh = ndimage.label(~out)
        if nh:
            hole_area = np.bincount(holes.ravel(), minlength=nh + 1)
            border = np.unique(np.concatenate([holes[0], holes[-1], holes[:, 0], holes[:, -1]]))
            fill = hole_area < max_hole_px
            fill[border] = False
            fill[0] = False
            out |= fill[holes]
    return out


# --------------------------------------------------------------------------------------------
# Skeleton tracing
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Crossings
# --------------------------------------------------------------------------------------------


def crossing_polygons(
    mask: BoolArray, config: VectorizeConfig | None = None, resolution_m: float = 0.2
) -> list[FloatArray]:
    """Outlines of a (H, W) bool filled-crossing mask as (K, 2) px polygons (no repeated vertex).

    Outer contours only (holes are ignored), inset by ``crossing_inset_px``, snapped to the minimum
    rotated rectangle when rectangular enough, else simplified; valid, K >= 3, counter-clockwise
    in the CRS (clockwise on screen, since rows point down).
    """
    config = config or VectorizeConfig()
    px2 = resolution_m * resolution_m
    mask = clean_mask(mask, config.min_component_area_m2 / px2, 0.0)
    if not mask.any():
        return []
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    min_area_px = config.min_crossing_area_m2 / px2
    out: list[FloatArray] = []
    for contour in contours:
        pts = contour.reshape(-1, 2).astype(np.float64) + 0.5
        # the inset only shrinks it: a contour already below the minimum area cannot pass
        if len(pts) < 3 or cv2.contourArea(contour) < min_area_px:
            continue
        poly = shapely.Polygon(pts)
        poly = _largest_polygon(poly if poly.is_valid else shapely.make_valid(poly))
        if poly is None:
            continue
        if config.crossing_inset_px > 0:
            poly = _largest_polygon(poly.buffer(-config.crossing_inset_px, join_style="mitre"))
            if poly is None:
                continue
        rect = shapely.oriented_envelope(poly)
        if rect.area > 0 and poly.area >= config.crossing_rect_fill * rect.area:
            # The envelope hugs the outermost pixel corners of slanted edges: shrink it about its
            # centre to the outline's area (same orientation and aspect ratio).
            f = math.sqrt(poly.area / rect.area)
            poly = shapely.affinity.scale(rect, f, f, origin=rect.centroid)
        else:
            poly = _largest_polygon(poly.simplify(config.crossing_epsilon_m / resolution_m))
        if poly is None or poly.area < min_area_px:
            continue
        # counter-clockwise in the CRS is clockwise in px, where rows point down
        out.append(oriented_ring(np.asarray(poly.exterior.coords, dtype=np.float64)[:-1], ccw=False))
    return out


def _largest_polygon(geom: shapely.Geometry) -> shapely.Polygon | None:
    """The largest non-empty polygon part of a geometry, or None."""
    polys = [g for g in shapely.get_parts(geom) if isinstance(g, shapely.Polygon) and not g.is_empty]
    if not polys:
        return None
    best = max(polys, key=lambda g: g.area)
    return best if best.area > 0 else None


# --------------------------------------------------------------------------------------------
# Tiles
# --------------------------------------------------------------------------------------------


def vectorize_tile(
    probs: npt.NDArray[np.floating],
    grid: TileGrid,
    key: TileKey,
    config: VectorizeConfig | None = None,
    clip_to_tile: bool = True,
    exclusive_classes: bool = False,
) -> list[MapElement]:
    """(4, H, W) halo-raster probabilities over (background, *CATEGORIES*) -> elements, CRS metres.

    ``exclusive_classes``: the probabilities put one class per pixel (a softmax; see
    :attr:`pipeline.fusion.base.FusionMethod.exclusive_classes`), so lines have cut slits into crossings
    that :func:`bridge_crossing_slits` closes before the crossings are traced.

    ``score`` is the mean category probability along a polyline (over the interior of a crossing).
    With ``clip_to_tile`` every element is clipped to the tile proper (no halo), so neighbouring
    tiles' outputs can be concatenated.
    """
    config = config or VectorizeConfig()
    masks = masks_from_probs(probs, config)
    if exclusive_classes:
        lines = masks[_LINE_CHANNELS].any(axis=0)
        masks[_CROSSING_CHANNEL] = bridge_crossing_slits(masks[_CROSSING_CHANNEL], lines, config.crossing_slit_px)
    return _vectorize_masks(masks, np.asarray(probs[1:], dtype=np.float32), grid, key, config, clip_to_tile)


def vectorize_raster(
    raster: npt.NDArray[np.generic],
    grid: TileGrid,
    key: TileKey,
    config: VectorizeConfig | None = None,
    clip_to_tile: bool = True,
) -> list[MapElement]:
    """One tour's (3, H, W) (or (4, H, W) with footprint, ignored) {0, 1} raster -> elements, CRS m.

    The 'single' baseline; the same tracing as :func:`vectorize_tile` with the raster as masks
    (scores are about 1).
    """
    config = config or VectorizeConfig()
    n = len(CATEGORIES)
    if raster.ndim != 3 or raster.shape[0] not in (n, n + 1):
        raise ValueError(f"raster must be (3, H, W) or (4, H, W), got {raster.shape}")
    masks = np.asarray(raster[:n]) > 0
    return _vectorize_masks(masks, masks.astype(np.float32), grid, key, config, clip_to_tile)


def _vectorize_masks(
    masks: BoolArray,
    weights: npt.NDArray[np.float32],
    grid: TileGrid,
    key: TileKey,
    config: VectorizeConfig,
    clip_to_tile: bool,
) -> list[MapElement]:
    """Shared back end: (3, H, W) masks and per-category weights (probabilities) -> elements."""
    res = grid.resolution_m
    box = grid.bounds_xy_m(key)
    elements: list[MapElement] = []
    for ch, cat in enumerate(CATEGORIES):
        if not masks[ch].any():
            continue
        if cat.is_polygon:
            for poly_px in crossing_polygons(masks[ch], config, res):
                elements.extend(_crossing_elements(poly_px, weights[ch], grid, key, box, config, clip_to_tile))
        else:
            for line_px in trace_skeleton(masks[ch], config, res, weights[ch]):
                elements.extend(_line_elements(cat, line_px, weights[ch], grid, key, box, config, clip_to_tile))
    return elements


def _line_elements(
    cat: Category,
    line_px: FloatArray,
    weight: npt.NDArray[np.float32],
    grid: TileGrid,
    key: TileKey,
    box: tuple[float, float, float, float],
    config: VectorizeConfig,
    clip_to_tile: bool,
) -> list[MapElement]:
    xy_m = grid.xy_m_from_px(key, line_px)
    pieces: Sequence[FloatArray] = [xy_m]
    if clip_to_tile:
        clipped = shapely.line_merge(shapely.clip_by_rect(shapely.linestrings(xy_m), *box))
        pieces = [
            np.asarray(shapely.get_coordinates(g), dtype=np.float64)
            for g in shapely.get_parts(clipped)
            if isinstance(g, shapely.LineString) and not g.is_empty
        ]
    out = []
    for piece in pieces:
        if len(piece) < 2 or polyline_length(piece) < config.min_polyline_length_m:
            continue
        samples = grid.px_from_xy_m(key, densify(piece, grid.resolution_m))
        out.append(MapElement(cat, piece, _sample_mean(weight, samples)))
    return out


def _crossing_elements(
    poly_px: FloatArray,
    weight: npt.NDArray[np.float32],
    grid: TileGrid,
    key: TileKey,
    box: tuple[float, float, float, float],
    config: VectorizeConfig,
    clip_to_tile: bool,
) -> list[MapElement]:
    poly = shapely.Polygon(grid.xy_m_from_px(key, poly_px))
    parts = [poly]
    if clip_to_tile:
        inter = shapely.intersection(shapely.make_valid(poly), shapely.box(*box))
        parts = [g for g in shapely.get_parts(inter) if isinstance(g, shapely.Polygon) and not g.is_empty]
    out = []
    for part in parts:
        if part.area < config.min_crossing_area_m2:
            continue
        xy_m = ccw_exterior(part)
        if len(xy_m) < 3:
            continue
        canvas = np.zeros(weight.shape, dtype=np.uint8)
        draw_polylines(canvas, [grid.px_from_xy_m(key, np.concatenate([xy_m, xy_m[:1]]))], 1, filled=True)
        inside = canvas > 0
        score = float(weight[inside].mean()) if inside.any() else 0.0
        out.append(MapElement(Category.PED_CROSSING, xy_m, score))
    return out


def _sample_mean(weight: npt.NDArray[np.float32], px: FloatArray) -> float:
    """Mean of a (H, W) raster at the pixels containing the (N, 2) px points (outside -> 0)."""
    if len(px) == 0:
        return 0.0
    h, w = weight.shape
    col = np.floor(px[:, 0]).astype(np.int64)
    row = np.floor(px[:, 1]).astype(np.int64)
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    vals = np.zeros(len(px), dtype=np.float64)
    vals[ok] = weight[row[ok], col[ok]]
    return float(vals.mean())
