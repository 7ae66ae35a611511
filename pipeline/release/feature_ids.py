"""Stable feature ids across map releases.

A consumer keeps references to features (a divider, a crossing) from one release to the next, so a
feature that is still there keeps its id even though each release re-fuses and re-stitches it and
its geometry moves by centimetres. Frame: every geometry is in the region's metric CRS (metres).

Matching (:func:`assign_feature_ids`): a new feature and a previous one are candidates when they
have the same category and

* lines (dividers, boundaries): the symmetric mean distance (Chamfer-like: the mean over points
  sampled every ``sample_step_m`` along each line of their distance to the *other line*, averaged
  over both directions) is below ``max_chamfer_m`` and the length ratio is within
  ``length_ratio`` (a stitched line that grew a lot, or a fragment of a long one, is a new
  feature);
* crossings: the polygon IoU is above ``min_iou``.

Candidates come from a shapely STRtree; pairs are taken best first (lowest Chamfer distance, or
lowest ``1 - IoU``), one-to-one. Unmatched features get a new deterministic id: the uuid5 (32 hex
characters) of the category, the vertices rounded to ``id_round_m`` and ``release_seed``, made
unique against every id in use. A feature that keeps its id also keeps its geometry while the
new one stays within ``keep_geometry_within_m`` of it and the world did not change there
(:func:`keep_unchanged_geometry`); a split or merge of unchanged lines is undone before the
matching (:func:`suppress_reshuffles`); :func:`identify` runs the three as every publication
path does. The difference of two releases is :mod:`pipeline.release.diff`.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import shapely

from pipeline.core.elements import FloatArray, MapElement
from pipeline.release.stitch import StitchedFeature

IntArray = npt.NDArray[np.int64]

#: Longest id the ``map_features.feature_id`` column holds.
MAX_ID_LENGTH = 40


@dataclass(frozen=True)
class IdMatchConfig:
    """When a new feature inherits a previous release's id. Lengths in metres.

    Attributes:
        max_chamfer_m: lines match when their symmetric mean distance is below this (1.0 m: the
            middle of the 0.5 / 1.0 / 1.5 m Chamfer thresholds of the map metric; a re-fused line
            moves by centimetres, the nearest other line of the same category is >= ~3 m away).
        length_ratio: (min, max) allowed ratio of the new to the previous line length.
        min_iou: crossings match when their IoU is above this (0.3: a crossing re-fused with a
            0.5 m shift still overlaps by > 0.6; neighbouring crossings do not overlap).
        sample_step_m: lines are sampled every this many metres for the mean distance (exact
            point-to-line distances, so the step only sets the averaging resolution; 1 m keeps
            ~100 points on a tile-long line).
        max_samples: at most this many samples per line (long lines are sampled more coarsely).
        release_seed: mixed into new ids (e.g. the region name): the same geometry in two
            separately managed regions gets different ids.
        id_round_m: vertices are rounded to this before hashing a new id (ids are reproducible
            across platforms despite floating-point noise).
        keep_geometry_within_m: a feature that keeps its id keeps its previous geometry too while
            the new one lies within this of it (Hausdorff distance) and no detected change of the
            world meets it: re-fusion noise (a few more tours move a line by centimetres to
            decimetres) is not published as a change of geometry. 0.5 m: the map metric's
            tolerance, within which a downstream user sees the same element (0: always the new
            geometry).
        keep_ends_within_m: in that comparison, up to this much at each end of a line may differ:
            a fused line's ends come and go with where the tours' ranges and truncations end, a
            metre or two from night to night on an unchanged world, while its course is the same
            (a change of the world is the change test's to find; 0: the whole line).
    """

    max_chamfer_m: float = 1.0
    length_ratio: tuple[float, float] = (0.5, 2.0)
    min_iou: float = 0.3
    sample_step_m: float = 1.0
    max_samples: int = 100
    release_seed: str = ""
    id_round_m: float = 0.01
    keep_geometry_within_m: float = 0.5
    keep_ends_within_m: float = 2.0

    def __post_init__(self) -> None:
        lo, hi = self.length_ratio
        if not (self.max_chamfer_m > 0 and math.isfinite(self.max_chamfer_m)):
            raise ValueError("max_chamfer_m must be finite and > 0")
        if not 0.0 < lo <= 1.0 <= hi:
            raise ValueError("length_ratio must satisfy 0 < min <= 1 <= max")
        if not 0.0 <= self.min_iou < 1.0:
            raise ValueError("min_iou must be in [0, 1)")
        if not (self.sample_step_m > 0 and self.id_round_m > 0) or self.max_samples < 2:
            raise ValueError("sample_step_m and id_round_m must be > 0, max_samples >= 2")
        if not (self.keep_geometry_within_m >= 0 and math.isfinite(self.keep_geometry_within_m)):
            raise ValueError("keep_geometry_within_m must be finite and >= 0")
        if not (self.keep_ends_within_m >= 0 and math.isfinite(self.keep_ends_within_m)):
            raise ValueError("keep_ends_within_m must be finite and >= 0")


#: uuid5 namespace of GNMap feature ids.
_NAMESPACE = uuid.uuid5(uuid.NAMESPACE_URL, "https://gnmap/feature-id")


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------


def _element(f: MapElement | StitchedFeature) -> MapElement:
    return f.element if isinstance(f, StitchedFeature) else f


def _geometry(e: MapElement) -> shapely.Geometry:
    """The element as a shapely geometry (CRS metres); crossings made valid."""
    if e.category.is_polygon:
        poly = shapely.Polygon(e.xy_m) if len(e.xy_m) >= 3 else shapely.Polygon()
        return poly if poly.is_valid else shapely.make_valid(poly)
    return shapely.LineString(e.xy_m) if len(e.xy_m) >= 2 else shapely.LineString()


def _ragged_rows(offsets: IntArray, rows: IntArray) -> tuple[IntArray, IntArray]:
    """Flat indices of the ragged rows ``rows`` of an array split at ``offsets`` (len R + 1), and
    for each index the position in ``rows`` it came from."""
    counts = offsets[rows + 1] - offsets[rows]
    owner = np.repeat(np.arange(len(rows)), counts)
    within = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    return np.repeat(offsets[rows], counts) + within, owner


def _mean_distance(
    pts: npt.NDArray[np.object_], offsets: IntArray, rows: IntArray, targets: npt.NDArray[np.object_]
) -> FloatArray:
    """(K,) mean distance of the sample points of element ``rows[k]`` to geometry ``targets[k]``."""
    flat, owner = _ragged_rows(offsets, rows)
    d = shapely.distance(pts[flat], targets[owner])
    return np.bincount(owner, weights=d, minlength=len(rows)) / np.bincount(owner, minlength=len(rows))


# --------------------------------------------------------------------------------------------
# Id assignment
# --------------------------------------------------------------------------------------------


def match_features(
    new: Sequence[MapElement | StitchedFeature],
    previous: Sequence[tuple[str, MapElement]],
    config: IdMatchConfig | None = None,
) -> list[int | None]:
    """For each new feature, the index into ``previous`` it inherits its id from, or None.

    One-to-one, best pair first (module docstring); ties are broken by the previous id, then by
    position in ``new``.
    """
    config = config or IdMatchConfig()
    elements = [_element(f) for f in new]
    out: list[int | None] = [None] * len(elements)
    if not elements or not previous:
        return out
    new_geoms = np.array([_geometry(e) for e in elements], dtype=object)
    old_geoms = np.array([_geometry(e) for _, e in previous], dtype=object)
    qi, ti = shapely.STRtree(old_geoms).query(new_geoms, predicate="dwithin", distance=config.max_chamfer_m)
    new_cat = np.array([e.category for e in elements], dtype=object)
    old_cat = np.array([e.category for _, e in previous], dtype=object)
    same = new_cat[qi] == old_cat[ti]
    qi, ti = qi[same], ti[same]
    is_poly = np.array([c.is_polygon for c in new_cat[qi]], dtype=bool)
    cost = np.full(len(qi), np.inf)

    # crossings: 1 - IoU
    pq, pt = qi[is_poly], ti[is_poly]
    if len(pq):
        inter = shapely.area(shapely.intersection(new_geoms[pq], old_geoms[pt]))
        union = shapely.area(new_geoms[pq]) + shapely.area(old_geoms[pt]) - inter
        iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
        cost[is_poly] = np.where(iou > config.min_iou, 1.0 - iou, np.inf)

    # lines: symmetric mean distance, length ratio
    lq, lt = qi[~is_poly], ti[~is_poly]
    if len(lq):
        ratio = shapely.length(new_geoms[lq]) / np.maximum(shapely.length(old_geoms[lt]), 1e-12)
        ok = (ratio >= config.length_ratio[0]) & (ratio <= config.length_ratio[1])
        lq, lt = lq[ok], lt[ok]
        chamfer = np.full(len(ok), np.inf)
        if len(lq):
            new_pts, new_off = _sample_points(new_geoms, np.unique(lq), config)
            old_pts, old_off = _sample_points(old_geoms, np.unique(lt), config)
            a_to_b = _mean_distance(new_pts, new_off, lq, old_geoms[lt])
            b_to_a = _mean_distance(old_pts, old_off, lt, new_geoms[lq])
            chamfer[ok] = 0.5 * (a_to_b + b_to_a)
        cost[~is_poly] = np.where(chamfer < config.max_chamfer_m, chamfer, np.inf)

    valid = np.isfinite(cost)
    qi, ti, cost = qi[valid], ti[valid], cost[valid]
    prev_ids = np.array([fid for fid, _ in previous], dtype=object)
    order = sorted(range(len(qi)), key=lambda k: (cost[k], prev_ids[ti[k]], int(qi[k])))
    taken = np.zeros(len(previous), dtype=bool)
    for k in order:  # sequential: every match removes a previous feature for the rest
        i, j = int(qi[k]), int(ti[k])
        if out[i] is None and not taken[j]:
            out[i] = j
            taken[j] = True
    return out


def _sample_points(
    geoms: npt.NDArray[np.object_], rows: IntArray, config: IdMatchConfig
) -> tuple[npt.NDArray[np.object_], IntArray]:
    """Points evenly spaced along the lines ``geoms[rows]`` (ends included, every
    ``sample_step_m``, 2 to ``max_samples`` per line; other lines get none), with the
    (len(geoms) + 1,) offsets of each line's points."""
    counts = np.zeros(len(geoms), dtype=np.int64)
    length = shapely.length(geoms[rows])
    counts[rows] = np.clip(np.ceil(length / config.sample_step_m).astype(np.int64) + 1, 2, config.max_samples)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    flat, owner = _ragged_rows(offsets, rows)
    n = counts[rows][owner]
    frac = (flat - offsets[rows][owner]) / (n - 1)
    pts = shapely.line_interpolate_point(geoms[rows][owner], frac, normalized=True)
    return pts, offsets


def assign_feature_ids(
    new: Sequence[MapElement | StitchedFeature],
    previous: Sequence[tuple[str, MapElement]],
    config: IdMatchConfig | None = None,
) -> list[str]:
    """Ids for the features of a new release (CRS metres), one per feature, in order.

    A feature matched to a feature of the previous release (see :func:`match_features`) keeps its
    id; the others get :func:`new_feature_id`, unique against all ids in use. Raises
    ``ValueError`` when the previous ids are not unique, empty or longer than
    :data:`MAX_ID_LENGTH`.
    """
    config = config or IdMatchConfig()
    check_feature_ids([fid for fid, _ in previous])
    matches = match_features(new, previous, config)
    ids: list[str | None] = [None if m is None else previous[m][0] for m in matches]
    used = {fid for fid, _ in previous}
    for i, f in enumerate(new):
        if ids[i] is None:
            fid = new_feature_id(_element(f), config)
            k = 0
            while fid in used:  # identical geometry twice, or a previous id that was not kept
                k += 1
                fid = new_feature_id(_element(f), config, salt=str(k))
            used.add(fid)
            ids[i] = fid
    return [fid for fid in ids if fid is not None]


def new_feature_id(element: MapElement, config: IdMatchConfig | None = None, salt: str = "") -> str:
    """Deterministic 32-hex-character id: uuid5 of the category, the vertices rounded to
    ``id_round_m`` (CRS metres), ``release_seed`` and ``salt``."""
    config = config or IdMatchConfig()
    q = np.round(np.asarray(element.xy_m, dtype=np.float64) / config.id_round_m).astype(np.int64)
    text = f"{config.release_seed}|{element.category.value}|{salt}|" + ",".join(map(str, q.ravel().tolist()))
    return uuid.uuid5(_NAMESPACE, text).hex


def check_feature_ids(ids: Sequence[str]) -> None:
    """Raises ``ValueError`` unless the ids of one release are unique and 1..MAX_ID_LENGTH characters."""
    if len(set(ids)) != len(ids):
        raise ValueError("feature ids of a release must be unique")
    bad = [fid for fid in ids if not fid or len(fid) > MAX_ID_LENGTH]
    if bad:
        raise ValueError(f"feature ids must be 1..{MAX_ID_LENGTH} characters, got {bad[0]!r}")


def suppress_reshuffles(
    fresh: Sequence[StitchedFeature],
    previous: Sequence[tuple[str, MapElement]],
    changed: shapely.Geometry | None = None,
    config: IdMatchConfig | None = None,
) -> list[StitchedFeature]:
    """``fresh`` with the splits and merges of unchanged elements undone: re-fusion noise.

    A few more tours break a long line at another place, or join two pieces of it, and the
    one-to-one matching then gives the pieces new ids. Fresh and previous features of one category
    that overlap (one runs at least :data:`_OVERLAP_M` within ``keep_geometry_within_m`` of the
    other) form groups (connected components); where a group holds more than one feature on
    either side, the fresh ones together are the same as the previous ones together within
    ``keep_geometry_within_m`` and ``keep_ends_within_m`` (:func:`_same_within`) and no detected
    change of the world (``changed``) meets them, the fresh ones are replaced by the previous
    features, each with the evidence of the fresh feature most like it (:func:`_likeness`). The
    world did not change there and the map is the same within the tolerance, so the release keeps
    the pieces it had; a group whose union moved, grew or shrank by more than the tolerance is
    published as it is.
    A group of one fresh and one previous feature is left to the matching and
    :func:`keep_unchanged_geometry`. Returns the features in their order, replaced groups at the
    place of their first fresh member."""
    config = config or IdMatchConfig()
    d = config.keep_geometry_within_m
    if d <= 0 or not previous or not fresh:
        return list(fresh)
    new_geoms = np.array([_geometry(f.element) for f in fresh], dtype=object)
    old_geoms = np.array([_geometry(e) for _, e in previous], dtype=object)
    qi, ti = shapely.STRtree(old_geoms).query(new_geoms, predicate="dwithin", distance=d)
    edges = [
        (int(i), int(j))
        for i, j in zip(qi, ti, strict=True)
        if fresh[i].element.category is previous[j][1].category and _overlaps(new_geoms[i], old_geoms[j], d)
    ]
    groups = _components(len(fresh), len(previous), edges)
    replaced: dict[int, list[StitchedFeature]] = {}  # first fresh member -> the previous features
    dropped: set[int] = set()
    for news, olds in groups:
        if len(news) == 1 and len(olds) == 1:
            continue
        members = shapely.union_all([*new_geoms[news], *old_geoms[olds]])
        if changed is not None and shapely.intersects(changed, members):
            continue
        if not _same_within(new_geoms[news], old_geoms[olds], d, config.keep_ends_within_m):
            continue
        kept = []
        for j in olds:
            likeness = {i: _likeness(new_geoms[i], old_geoms[j], d) for i in news}
            i = max(news, key=lambda i: likeness[i])
            e = fresh[i].element
            # the tiles of the fresh pieces it stands for (the row's anchor tile is the first)
            tiles = fresh[i].tiles if likeness[i][0] else frozenset().union(*(fresh[k].tiles for k in news))
            kept.append(StitchedFeature(previous[j][1].with_evidence(e.score, e.n_tours, e.n_sensed), tiles, 1))
        replaced[min(news)] = kept
        dropped.update(news)
    out: list[StitchedFeature] = []
    for i, f in enumerate(fresh):
        if i in replaced:
            out += replaced[i]
        elif i not in dropped:
            out.append(f)
    return out


def _same_within(new: npt.NDArray[np.object_], old: npt.NDArray[np.object_], d: float, ends_m: float) -> bool:
    """The features ``new`` together lie within ``d`` of ``old`` together and the other way round.
    Lines: except within ``ends_m`` of the other side's line ends and for at most ``ends_m`` of
    line elsewhere (a line whose ends grew or shrank by less than that, that broke with a gap of
    less than twice that, or that wiggles out for a metre, is the same line). Crossings: except
    for at most :data:`_OVERLAP_M` squared of area. ``ends_m`` 0: the Hausdorff distance of the
    unions, exactly."""
    if ends_m <= 0:
        return bool(shapely.hausdorff_distance(shapely.union_all(new), shapely.union_all(old)) <= d)
    return _covered(new, old, d, ends_m) and _covered(old, new, d, ends_m)


def _covered(a: npt.NDArray[np.object_], b: npt.NDArray[np.object_], d: float, ends_m: float) -> bool:
    """``a`` lies within ``d`` of ``b`` but for what :func:`_same_within` allows; lines of ``a``
    shorter than ``2 * ends_m`` are left out (a fragment that short comes and goes like a line's
    end)."""
    if a[0].geom_type.endswith("Polygon"):
        outside = shapely.difference(shapely.union_all(a), shapely.buffer(shapely.union_all(b), d))
        return bool(shapely.area(outside) <= _OVERLAP_M**2)
    a = np.array([g for g in a if shapely.length(g) >= 2 * ends_m], dtype=object)
    if len(a) == 0:
        return True
    ends = shapely.union_all([shapely.boundary(g) for g in b])
    near = shapely.union_all([shapely.buffer(shapely.union_all(b), d), shapely.buffer(ends, d + ends_m)])
    return bool(shapely.length(shapely.difference(shapely.union_all(a), near)) <= ends_m)


#: Two features of one category belong to one group when one runs at least this far within the
#: keep tolerance of the other, metres (lines that only touch at a junction do not).
_OVERLAP_M = 1.0


def _likeness(new: shapely.Geometry, old: shapely.Geometry, d: float) -> tuple[bool, float]:
    """How well a fresh feature stands for a previous one (the larger, the better): the same
    geometry first (a rebuild of the same tours must publish the same rows), then how far each
    runs within ``d`` of the other (crossings: their overlap)."""
    if shapely.equals_exact(new, old, 1e-9):
        return True, math.inf
    if new.geom_type.endswith("Polygon"):
        return False, float(shapely.area(shapely.intersection(new, old)))
    both = shapely.length(shapely.intersection(new, old.buffer(d)))
    both += shapely.length(shapely.intersection(old, new.buffer(d)))
    return False, float(both)


def _overlaps(a: shapely.Geometry, b: shapely.Geometry, d: float) -> bool:
    """One runs at least :data:`_OVERLAP_M` within ``d`` of the other (crossings: they overlap by
    at least ``_OVERLAP_M`` squared)."""
    if a.geom_type.endswith("Polygon"):
        return bool(shapely.area(shapely.intersection(a, b)) >= _OVERLAP_M**2)
    return bool(shapely.length(shapely.intersection(a, b.buffer(d))) >= _OVERLAP_M)


def _components(n_new: int, n_old: int, edges: Sequence[tuple[int, int]]) -> list[tuple[list[int], list[int]]]:
    """Connected components of the bipartite overlap graph: (fresh indices, previous indices),
    only components with an edge."""
    parent = list(range(n_new + n_old))

    def root(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in edges:
        parent[root(i)] = root(n_new + j)
    groups: dict[int, tuple[list[int], list[int]]] = {}
    for i, j in edges:
        news, olds = groups.setdefault(root(i), ([], []))
        if i not in news:
            news.append(i)
        if j not in olds:
            olds.append(j)
    return [(sorted(a), sorted(b)) for a, b in groups.values()]


def identify(
    fresh: Sequence[StitchedFeature],
    previous: Sequence[tuple[str, MapElement]],
    changed: shapely.Geometry | None = None,
    config: IdMatchConfig | None = None,
) -> list[tuple[str, StitchedFeature]]:
    """Ids for freshly stitched features against the ``previous`` release's (id, element) pairs,
    as every publication path gives them: splits and merges of unchanged elements undone
    (:func:`suppress_reshuffles`), ids matched (:func:`assign_feature_ids`), and the previous
    geometry kept where it did not move (:func:`keep_unchanged_geometry`). ``changed``: where the
    world changed (there the fresh geometry is the news)."""
    fresh = suppress_reshuffles(fresh, previous, changed, config)
    ids = assign_feature_ids(fresh, previous, config)
    return list(zip(ids, keep_unchanged_geometry(ids, fresh, previous, changed, config), strict=True))


def keep_unchanged_geometry(
    ids: Sequence[str],
    fresh: Sequence[StitchedFeature],
    previous: Sequence[tuple[str, MapElement]],
    changed: shapely.Geometry | None = None,
    config: IdMatchConfig | None = None,
) -> list[StitchedFeature]:
    """``fresh`` with the previous geometry of every feature that kept its id (``ids[i]`` among
    ``previous``) and whose new geometry lies within ``keep_geometry_within_m`` of the previous one
    (:func:`_same_within`, CRS metres: the ends may differ by ``keep_ends_within_m``), unless it meets
    ``changed`` (where the world changed, the new geometry is the news). Its tour counts and
    confidence are the new ones: the evidence is refreshed, the drawing is not re-drawn."""
    config = config or IdMatchConfig()
    if config.keep_geometry_within_m <= 0 or not previous:
        return list(fresh)
    before = dict(previous)
    out = []
    for fid, f in zip(ids, fresh, strict=True):
        old = before.get(fid)
        if old is None or old.category is not f.element.category:
            out.append(f)
            continue
        new_geom, old_geom = _geometry(f.element), _geometry(old)
        near = _same_within(
            np.array([new_geom]), np.array([old_geom]), config.keep_geometry_within_m, config.keep_ends_within_m
        )
        if near and (changed is None or not shapely.intersects(changed, new_geom)):
            e = f.element
            out.append(StitchedFeature(old.with_evidence(e.score, e.n_tours, e.n_sensed), f.tiles, f.n_pieces))
        else:
            out.append(f)
    return out
