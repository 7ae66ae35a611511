"""The per-tile change test: do the recent tours of a tile disagree with the older ones, per class,
consistently and not by noise? (``docs/freshness.md``)

Per class and pixel, with the tours ordered by start time and split at ``k`` (older ``[:k]``,
newer ``[k:]``), each side's evidence that an element is there is
``e = drawn * hit_nats - missed * miss_nats`` (:class:`~pipeline.change.config.FreshnessConfig`;
a tour missed a pixel when it passed it well inside its range and drew nothing of the class near it).
The log likelihood ratio of "the pixel switched state at ``k``" against "it kept its state" is
``min(e_before, -e_after)`` for a removal and ``min(e_after, -e_before)`` for an addition: both
sides must hold their view strongly. Per class the split whose changed pixels carry the most
evidence wins; its changed pixels, in connected areas of at least ``min_area_m2``, are the
changes, and a removed and an added area of the class close together are one ``moved`` change.

Frames: rasters are the tile's halo raster (:class:`pipeline.core.tiles.TileGrid`); outlines are
CRS metres. A change is reported by the tile whose proper area holds its centre (neighbours see
it in their halo too), but its stale evidence is dropped over the whole halo raster.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import shapely

from pipeline.change.config import FreshnessConfig
from pipeline.core.elements import CATEGORIES, Category, FloatArray
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.raster.observations import FOOTPRINT_CHANNEL, TileObservations

#: Pixels an element must cover before the tile's own hit rate replaces the prior.
_MIN_RATE_PX = 200
#: Weight of the prior hit rate, in tours, against a pixel's own record.
_PRIOR_TOURS = 4.0


class ChangeKind(StrEnum):
    ADDED = "added"
    REMOVED = "removed"
    MOVED = "moved"


@dataclass(frozen=True, slots=True)
class TileChange:
    """One change of the world that a tile's tours show.

    Attributes:
        category: the class that changed.
        kind: added, removed or moved (a removed and an added area of the class side by side).
        tile: the tile that reports it.
        outline_xy_m: (N, 2) ring around the changed place, CRS metres, N >= 3 (not closed).
        since_ns: start of the first tour after the change (UTC ns): the world changed between
            ``before_ns`` and ``since_ns``.
        before_ns: start of the last tour before it.
        n_before, n_after: tours before / after the split that passed the place (drew or missed it).
        evidence_nats: the strongest per-pixel log likelihood ratio of the change.
        area_m2: the changed pixels' area.
    """

    category: Category
    kind: ChangeKind
    tile: TileKey
    outline_xy_m: FloatArray
    since_ns: int
    before_ns: int
    n_before: int
    n_after: int
    evidence_nats: float
    area_m2: float

    def to_json(self) -> dict[str, Any]:
        return {
            "category": self.category.value,
            "kind": self.kind.value,
            "tile": [self.tile.ix, self.tile.iy],
            "outline_xy_m": np.round(self.outline_xy_m, 3).tolist(),
            "since_ns": int(self.since_ns),
            "before_ns": int(self.before_ns),
            "n_before": int(self.n_before),
            "n_after": int(self.n_after),
            "evidence_nats": round(float(self.evidence_nats), 3),
            "area_m2": round(float(self.area_m2), 3),
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any], crs: str) -> TileChange:
        return cls(
            Category(obj["category"]),
            ChangeKind(obj["kind"]),
            TileKey(crs, int(obj["tile"][0]), int(obj["tile"][1])),
            np.asarray(obj["outline_xy_m"], dtype=np.float64),
            int(obj["since_ns"]),
            int(obj["before_ns"]),
            int(obj["n_before"]),
            int(obj["n_after"]),
            float(obj["evidence_nats"]),
            float(obj["area_m2"]),
        )


@dataclass(slots=True)
class ChangeTest:
    """A tile's change test.

    Attributes:
        changes: the changes the tile reports (centre in its proper area).
        stale_px: (T, H, W) bool, per tour of the observations (their order), where its evidence
            is stale: around every change the test found in the halo raster, for the tours before
            that change's split. None when nothing is stale.
    """

    changes: list[TileChange]
    stale_px: npt.NDArray[np.bool_] | None


@dataclass(slots=True)
class _Area:
    kind: ChangeKind
    mask: npt.NDArray[np.bool_]
    centre_px: tuple[float, float]
    evidence: float
    n_before: int
    n_after: int


def detect_tile_changes(obs: TileObservations, grid: TileGrid, config: FreshnessConfig) -> ChangeTest:
    """Run the change test on one tile's observations (see the module docstring)."""
    timed = np.flatnonzero(obs.started_ns > 0) if len(obs.started_ns) == obs.n_tours else np.zeros(0, np.int64)
    n = len(timed)
    if not config.detect or n < config.min_tours_before + config.min_tours_after:
        return ChangeTest([], None)
    order = timed[np.argsort(obs.started_ns[timed], kind="stable")]
    footprint = obs.rasters[order, FOOTPRINT_CHANNEL]
    classes = obs.rasters[order, :FOOTPRINT_CHANNEL]
    drawn = _dilated(classes, config.dilation_px) & (footprint > 0)[:, None]
    # a miss: the tour passed well inside its range and drew nothing of the class near the pixel
    near = _dilated(classes, round(config.aside_within_m / grid.resolution_m))
    missed = _eroded(footprint, round(config.sensed_margin_m / grid.resolution_m))[:, None] & ~near
    min_px = max(1, round(config.min_area_m2 / grid.resolution_m**2))
    splits = np.arange(config.min_tours_before, n - config.min_tours_after + 1)
    changes: list[TileChange] = []
    stale = np.zeros((obs.n_tours, *footprint.shape[1:]), dtype=bool)
    margin = np.ones((2 * round(config.stale_margin_m / grid.resolution_m) + 1,) * 2, np.uint8)
    within_px = config.moved_within_m / grid.resolution_m
    for c, category in enumerate(CATEGORIES):
        best = _best_split(drawn[:, c], missed[:, c], splits, config, min_px)
        if best is None:
            continue
        k, e_before, e_after = best
        removed, added = np.minimum(e_before, -e_after), np.minimum(e_after, -e_before)
        passed = drawn[:, c] | missed[:, c]
        n_before, n_after = passed[:k].sum(axis=0), passed[k:].sum(axis=0)
        areas = _areas(removed, ChangeKind.REMOVED, n_before, n_after, config, min_px)
        areas += _areas(added, ChangeKind.ADDED, n_before, n_after, config, min_px)
        for area in _pair_moves(areas, within_px):
            stale[order[:k]] |= cv2.dilate(area.mask.astype(np.uint8), margin).astype(bool)[None]
            if _in_tile_proper(area.centre_px, grid):
                changes.append(
                    TileChange(
                        category,
                        area.kind,
                        obs.key,
                        _outline_xy_m(area.mask, grid, obs.key),
                        int(obs.started_ns[order[k]]),
                        int(obs.started_ns[order[k - 1]]),
                        area.n_before,
                        area.n_after,
                        area.evidence,
                        float(area.mask.sum()) * grid.resolution_m**2,
                    )
                )
    return ChangeTest(changes, stale if stale.any() else None)


def _best_split(
    drawn: npt.NDArray[np.bool_],
    missed: npt.NDArray[np.bool_],
    splits: npt.NDArray[np.int64],
    config: FreshnessConfig,
    min_px: int,
) -> tuple[int, npt.NDArray[np.float32], npt.NDArray[np.float32]] | None:
    """The split whose changed pixels carry the most evidence (a change after tour 6 also shows,
    weaker, at every split between 4 and 6), with each side's evidence per pixel (H, W); None
    when no split changes ``min_px`` pixels. ``drawn``: (T, H, W) the tours that drew each pixel;
    ``missed``: those that passed it and drew nothing of the class near it; tours in time order.

    Only pixels some tour drew can change (elsewhere both sides say "absent"), so the search runs
    on those, every split at once: (splits, pixels) arrays instead of a loop over full rasters.
    """
    flat = drawn.reshape(len(drawn), -1)
    candidates = np.flatnonzero(flat.any(axis=0))
    if len(candidates) < min_px:
        return None
    zero = np.zeros((1, len(candidates)), np.float32)
    cum_drawn = np.concatenate([zero, np.cumsum(flat[:, candidates], axis=0, dtype=np.float32)])
    cum_missed = np.concatenate([zero, np.cumsum(missed.reshape(len(missed), -1)[:, candidates], 0, np.float32)])
    a_before, m_before = cum_drawn[splits], cum_missed[splits]  # (K, P)
    a_after, m_after = cum_drawn[-1] - a_before, cum_missed[-1] - m_before
    hit, miss = _nats(a_before, m_before, config)  # (K, 1)
    e_before = a_before * hit - m_before * miss
    e_after = a_after * hit - m_after * miss
    changed = np.maximum(np.minimum(e_before, -e_after), np.minimum(e_after, -e_before))
    over = changed >= config.min_evidence
    counts = over.sum(axis=1)
    if counts.max() < min_px:
        return None
    totals = np.where(over, changed, 0.0).sum(axis=1)
    totals[counts < min_px] = -np.inf
    i = int(np.argmax(totals))
    # pixels no tour drew: evidence of absence on both sides, as many nats as tours missed them
    misses_before = missed[: splits[i]].sum(axis=0).astype(np.float32)
    full_before = -misses_before * float(miss[i, 0])
    full_after = -(missed.sum(axis=0) - misses_before) * float(miss[i, 0])
    full_before.flat[candidates] = e_before[i]
    full_after.flat[candidates] = e_after[i]
    return int(splits[i]), full_before, full_after


def _nats(
    a_before: npt.NDArray[np.float32], m_before: npt.NDArray[np.float32], config: FreshnessConfig
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """(hit, miss) nats per split, (K, 1) each. ``hit_prob`` is the prior; where the tours before
    the split hold an element to be there, their share of passing tours that drew it (per pixel,
    shrunk towards the prior by :data:`_PRIOR_TOURS` tours, then averaged) replaces it, clamped
    to [4 x ``ghost_prob``, 0.95]. Before the split only: under "no change" that share is the
    class's hit rate here, and a removal does not lower it. A class the tours draw less often
    (a curb at the sensing range's edge) makes each miss weaker evidence."""
    p0, g = config.hit_prob, config.ghost_prob
    present = a_before * config.hit_nats - m_before * config.miss_nats >= config.min_evidence
    shrunk = (a_before + _PRIOR_TOURS * p0) / (a_before + m_before + _PRIOR_TOURS)
    n_present = present.sum(axis=1)
    mean = np.where(present, shrunk, 0.0).sum(axis=1) / np.maximum(n_present, 1)
    p = np.clip(np.where(n_present >= _MIN_RATE_PX, mean, p0), 4 * g, 0.95).astype(np.float32)[:, None]
    return np.log(p / g), np.log((1 - g) / (1 - p))


def _dilated(rasters: npt.NDArray[np.uint8], radius_px: int) -> npt.NDArray[np.bool_]:
    """(T, C, H, W) {0, 1} -> bool, each image dilated by a square of half-size ``radius_px``.
    OpenCV per image: 5x faster than ``scipy.ndimage.maximum_filter`` over the stack (measured,
    30 tours: 10 ms against 50 ms), and the change test runs on every fused tile."""
    if radius_px == 0:
        return rasters > 0
    kernel = np.ones((2 * radius_px + 1,) * 2, np.uint8)
    t, c, h, w = rasters.shape
    images = rasters.reshape(t * c, h, w)
    return np.stack([cv2.dilate(img, kernel) for img in images]).reshape(t, c, h, w) > 0


def _eroded(masks: npt.NDArray[np.uint8], radius_px: int) -> npt.NDArray[np.bool_]:
    """(T, H, W) {0, 1} -> bool, each mask eroded by a square of half-size ``radius_px`` (outside
    the raster counts as sensed, ``BORDER_REPLICATE``: a footprint does not end at the tile's edge)."""
    kernel = np.ones((2 * radius_px + 1,) * 2, np.uint8)
    return np.stack([cv2.erode(m, kernel, borderType=cv2.BORDER_REPLICATE) for m in masks]) > 0


def _areas(
    llr: npt.NDArray[np.float32],
    kind: ChangeKind,
    n_before: npt.NDArray[np.int64],
    n_after: npt.NDArray[np.int64],
    config: FreshnessConfig,
    min_px: int,
) -> list[_Area]:
    """Connected areas (8-neighbourhood) of pixels at or above the evidence, at least ``min_px``;
    ``n_before``, ``n_after``: (H, W) tours before / after the split that passed each pixel."""
    changed = (llr >= config.min_evidence).astype(np.uint8)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(changed, connectivity=8)
    out: list[_Area] = []
    for label in range(1, n):
        if stats[label, cv2.CC_STAT_AREA] < min_px:
            continue
        mask = labels == label
        out.append(
            _Area(
                kind,
                mask,
                (float(centroids[label, 0]), float(centroids[label, 1])),
                float(llr[mask].max()),
                int(np.median(n_before[mask])),
                int(np.median(n_after[mask])),
            )
        )
    return out


def _pair_moves(areas: list[_Area], within_px: float) -> list[_Area]:
    """Removed and added areas of one class within ``within_px`` of each other, nearest first,
    as one ``moved`` area each; the rest as they are."""
    removed = [a for a in areas if a.kind is ChangeKind.REMOVED]
    added = [a for a in areas if a.kind is ChangeKind.ADDED]
    if not removed or not added:
        return areas
    pts = [np.argwhere(a.mask) for a in removed], [np.argwhere(a.mask) for a in added]
    geoms_r = [shapely.multipoints(p) for p in pts[0]]
    geoms_a = [shapely.multipoints(p) for p in pts[1]]
    dist = np.array([[shapely.distance(r, a) for a in geoms_a] for r in geoms_r])
    used_r: set[int] = set()
    used_a: set[int] = set()
    out: list[_Area] = []
    for flat in np.argsort(dist, axis=None):
        i, j = np.unravel_index(flat, dist.shape)
        if dist[i, j] > within_px:
            break
        if i in used_r or j in used_a:
            continue
        used_r.add(int(i))
        used_a.add(int(j))
        r, a = removed[i], added[j]
        mask = r.mask | a.mask
        rows, cols = np.nonzero(mask)
        out.append(
            _Area(
                ChangeKind.MOVED,
                mask,
                (float(cols.mean()), float(rows.mean())),
                max(r.evidence, a.evidence),
                max(r.n_before, a.n_before),
                max(r.n_after, a.n_after),
            )
        )
    out += [a for i, a in enumerate(removed) if i not in used_r]
    out += [a for j, a in enumerate(added) if j not in used_a]
    return out


def _in_tile_proper(centre_px: tuple[float, float], grid: TileGrid) -> bool:
    lo, hi = grid.halo_px, grid.halo_px + grid.tile_size_px
    return lo <= centre_px[0] < hi and lo <= centre_px[1] < hi


def _outline_xy_m(mask: npt.NDArray[np.bool_], grid: TileGrid, key: TileKey) -> FloatArray:
    """A ring around the area (its pixels' convex hull, pixel edges included), CRS metres."""
    rows, cols = np.nonzero(mask)
    corners = np.concatenate(
        [np.column_stack([cols + dx, rows + dy]) for dx in (0.0, 1.0) for dy in (0.0, 1.0)]
    ).astype(np.float32)
    hull = cv2.convexHull(corners).reshape(-1, 2).astype(np.float64)
    return grid.xy_m_from_px(key, hull)
