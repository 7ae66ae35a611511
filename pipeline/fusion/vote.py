"""Classic raster baseline: per-pixel majority vote over tours (and the probability helpers GMM shares).

Frames: every array is in the tile's halo pixel frame (:mod:`pipeline.core.tiles`), (T, 4, H, W) tour
rasters in, (4, H, W) float32 probabilities over (background, *CATEGORIES*) out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from pipeline.core.elements import CATEGORIES
from pipeline.core.tiles import TileGrid
from pipeline.fusion.confidence import ConfidenceModel
from pipeline.raster.observations import FOOTPRINT_CHANNEL, TileObservations

Float32Array = npt.NDArray[np.float32]


def calibrate_fraction(fraction: npt.NDArray[np.floating], min_fraction: float) -> Float32Array:
    """Map a support fraction in [0, 1] to a probability so that ``min_fraction`` lands on 0.5.

    Piecewise linear: ``[min_fraction, 1] -> [0.5, 1]``; below ``min_fraction`` the evidence is
    rejected (0), so the vectorizer's 0.5 decision (and its hysteresis) cannot revive it.
    """
    f = np.asarray(fraction, dtype=np.float32)
    if min_fraction >= 1.0:
        return np.where(f >= 1.0, np.float32(1.0), np.float32(0.0)).astype(np.float32)
    p = 0.5 + 0.5 * (f - min_fraction) / (1.0 - min_fraction)
    return np.where(f >= min_fraction, p, 0.0).astype(np.float32)


def probs_from_categories(category_probs: npt.NDArray[np.floating]) -> Float32Array:
    """(3, H, W) independent per-category probabilities -> (4, H, W) over (background, *CATEGORIES*).

    Background is ``1 - max`` over categories; the four are then normalised to sum to 1 (where
    categories overlap, each one's share shrinks accordingly).
    """
    cat = np.clip(np.asarray(category_probs, dtype=np.float32), 0.0, 1.0)
    out = np.concatenate([1.0 - cat.max(axis=0, keepdims=True), cat], axis=0)
    return (out / out.sum(axis=0, keepdims=True)).astype(np.float32)


def background_probs(tile: TileObservations, grid: TileGrid) -> Float32Array:
    """(4, H, W) all-background probabilities for a tile (H, W from its rasters, else the grid)."""
    h, w = tile.rasters.shape[-2:] if tile.rasters.ndim == 4 else (grid.raster_size_px,) * 2
    out = np.zeros((len(CATEGORIES) + 1, h, w), dtype=np.float32)
    out[0] = 1.0
    return out


@dataclass(frozen=True)
class VoteFusion:
    """Per-pixel, per-category vote among the tours that observed the pixel.

    ``votes`` counts the tours drawing the category within ``dilate_px`` (Chebyshev) of the pixel,
    to tolerate misalignment; ``observers`` counts the tours whose footprint covers the pixel (or
    that drew any category within ``dilate_px`` of it, so ``votes <= observers``). A category's
    probability is :func:`calibrate_fraction` of ``votes / observers`` (0 where nobody looked),
    kept only on pixels that at least one tour drew *undilated* (so agreement does not widen
    elements; misaligned tours give the union of their lines, whose skeleton is the middle).
    Integer sums over tours: the result does not depend on tour order (bit-exact).

    Attributes:
        min_fraction: a category survives where at least this fraction of the observers drew it
            (0.5: a tie between two tours keeps it). In (0, 1].
        dilate_px: misalignment tolerance, pixels (1 px = 0.2 m at the default resolution).
    """

    min_fraction: float = 0.5
    dilate_px: int = 1
    name: str = field(default="vote", init=False)
    exclusive_classes: bool = field(default=False, init=False)
    #: calibration of the element scores (:mod:`pipeline.fusion.confidence`); None: raw scores
    confidence: ConfidenceModel | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if not 0.0 < self.min_fraction <= 1.0:
            raise ValueError("min_fraction must be in (0, 1]")
        if self.dilate_px < 0:
            raise ValueError("dilate_px must be >= 0")

    def fuse(self, tile: TileObservations, grid: TileGrid) -> Float32Array:
        """(4, H, W) float32 probabilities over (background, *CATEGORIES*), summing to 1."""
        if tile.n_tours == 0:
            return background_probs(tile, grid)
        drawn = tile.rasters[:, : len(CATEGORIES)] > 0  # (T, 3, H, W)
        if self.dilate_px > 0:
            size = (1, 1, 2 * self.dilate_px + 1, 2 * self.dilate_px + 1)
            near = ndimage.maximum_filter(drawn.view(np.uint8), size=size, mode="constant", cval=0) > 0
        else:
            near = drawn
        votes = near.sum(axis=0, dtype=np.int32)  # (3, H, W)
        looked = (tile.rasters[:, FOOTPRINT_CHANNEL] > 0) | near.any(axis=1)
        observers = looked.sum(axis=0, dtype=np.int32)  # (H, W)
        fraction = votes / np.maximum(observers, 1)[None]
        category = calibrate_fraction(fraction, self.min_fraction) * drawn.any(axis=0)
        return probs_from_categories(category)

    def fuse_batch(self, tiles: Sequence[TileObservations], grid: TileGrid) -> list[Float32Array]:
        """:meth:`fuse` per tile: votes share nothing across tiles."""
        return [self.fuse(tile, grid) for tile in tiles]
