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
(:func:`keep_unchanged_geometry`). The difference of two releases is :mod:`pipeline.release.diff`.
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
    """

    max_chamfer_m: float = 1.0
    length_ratio: tuple[float, float] = (0.5, 2.0)
    min_iou: float = 0.3
    sample_step_m: float = 1.0
    max_samples: int = 100
    release_seed: str = ""
    id_round_m: float = 0.01
    keep_geometry_within_m: float = 0.5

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


def keep_unchanged_geometry(
    ids: Sequence[str],
    fresh: Sequence[StitchedFeature],
    previous: Sequence[tuple[str, MapElement]],
    changed: shapely.Geometry | None = None,
    config: IdMatchConfig | None = None,
) -> list[StitchedFeature]:
    """``fresh`` with the previous geometry of every feature that kept its id (``ids[i]`` among
    ``previous``) and whose new geometry lies within ``keep_geometry_within_m`` of the previous one
    (Hausdorff, CRS metres), unless it meets ``changed`` (where the world changed, the new geometry
    is the news). Its tour counts and confidence are the new ones: the evidence is refreshed, the
    drawing is not re-drawn."""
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
        near = shapely.hausdorff_distance(new_geom, old_geom) <= config.keep_geometry_within_m
        if near and (changed is None or not shapely.intersects(changed, new_geom)):
            e = f.element
            out.append(StitchedFeature(old.with_evidence(e.score, e.n_tours, e.n_sensed), f.tiles, f.n_pieces))
        else:
            out.append(f)
    return out
