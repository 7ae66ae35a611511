"""How many tours support each fused element: ``n_tours`` (drew it) and ``n_sensed`` (passed it).

A fused element is looked up in every tour raster of its tile (:class:`TileObservations`): a
tour *drew* it when at least ``min_fraction`` of the points along it lie within ``radius_m`` of
a pixel of the same category in that tour's raster, and *sensed* it when at least
``min_fraction`` of them lie in the tour's footprint. These counts are the evidence beside the
mean class probability that :mod:`pipeline.fusion.confidence` turns into a calibrated
confidence: a divider piece that one tour of five drew is a ghost far more often than one that
four drew, whatever the probability the model gave it.

Frames: elements in the region's CRS metres; rasters in the tile's halo pixel frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from pipeline.core.elements import CATEGORIES, MapElement
from pipeline.core.geometry import densify
from pipeline.core.tiles import TileGrid
from pipeline.raster.observations import FOOTPRINT_CHANNEL, TileObservations


@dataclass(frozen=True, slots=True)
class EvidenceConfig:
    """Attributes:
    radius_m: how far from a tour's drawn pixel a point of the fused element still counts
        as drawn by it (1.0 m: the pose error of a tour is mostly below it, and a tour line is
        drawn 0.6 m wide).
    min_fraction: the share of an element's points a tour must draw (or cover) to count.
    """

    radius_m: float = 1.0
    min_fraction: float = 0.5


def count_support(
    elements: Sequence[MapElement],
    tile: TileObservations,
    grid: TileGrid,
    config: EvidenceConfig | None = None,
) -> list[MapElement]:
    """The elements (CRS metres, of ``tile``) with ``n_tours`` and ``n_sensed`` filled in (score
    kept). Points outside the halo raster count as neither drawn nor sensed."""
    if not elements:
        return []
    config = config or EvidenceConfig()
    radius_px = max(0, round(config.radius_m / grid.resolution_m))
    drawn_by_channel: dict[int, npt.NDArray[np.bool_]] = {}
    footprint = tile.rasters[:, FOOTPRINT_CHANNEL] > 0  # (T, H, W)
    out = []
    for e in elements:
        ch = CATEGORIES.index(e.category)
        if ch not in drawn_by_channel:
            drawn_by_channel[ch] = _dilated(tile.rasters[:, ch] > 0, radius_px)
        points = e.xy_m if not e.category.is_polygon else np.concatenate([e.xy_m, e.xy_m[:1]])
        px = grid.px_from_xy_m(tile.key, densify(points, grid.resolution_m))
        drew = _fraction_inside(drawn_by_channel[ch], px) >= config.min_fraction
        sensed = _fraction_inside(footprint, px) >= config.min_fraction
        out.append(e.with_evidence(e.score, int(drew.sum()), int((sensed | drew).sum())))
    return out


def _dilated(masks: npt.NDArray[np.bool_], radius_px: int) -> npt.NDArray[np.bool_]:
    """(T, H, W) masks dilated by a square of half-size ``radius_px`` per tour (separable, so
    cheaper than a disc; the corner reach of sqrt(2) x radius is within a tour's pose error)."""
    if radius_px == 0:
        return masks
    size = (1, 2 * radius_px + 1, 2 * radius_px + 1)
    return ndimage.maximum_filter(masks, size=size, mode="constant", cval=False)


def _fraction_inside(masks: npt.NDArray[np.bool_], px: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(T,) share of the (N, 2) (col, row) points whose pixel is set in each (H, W) mask."""
    t, h, w = masks.shape
    if len(px) == 0:
        return np.zeros(t)
    col = np.floor(px[:, 0]).astype(np.int64)
    row = np.floor(px[:, 1]).astype(np.int64)
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    hits = np.zeros((t, len(px)), dtype=bool)
    hits[:, ok] = masks[:, row[ok], col[ok]]
    return hits.mean(axis=1)
