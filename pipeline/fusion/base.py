"""The fusion interface shared by the classic baselines and the neural model.

A fusion method sees one tile at a time: the rasters of every tour that observed it, with halo
(:class:`pipeline.raster.observations.TileObservations`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import numpy.typing as npt

from pipeline.core.tiles import TileGrid
from pipeline.fusion.confidence import ConfidenceModel
from pipeline.raster.observations import TileObservations


class FusionMethod(Protocol):
    """Fuse tiles: per-pixel class probabilities over (background, ped, divider, boundary).

    Attributes:
        name: the method's name (``vote``, ``gmm``, ``gnmap``).
        exclusive_classes: whether the classes are mutually exclusive per pixel. The neural
            model's softmax is trained on class maps in which a divider or boundary drawn across a
            crossing wins the pixel (:data:`pipeline.raster.draw.CLASS_PRIORITY`), so its crossing
            probabilities have a line-wide slit there that the vectorizer bridges
            (:func:`pipeline.vectorize.masks.bridge_crossing_slits`). Vote and GMM decide each category
            on its own and need no bridging.
        confidence: the calibration of the method's element scores, fitted on validation tiles
            (:mod:`pipeline.fusion.confidence`); ``None`` leaves the raw scores.
    """

    name: str
    exclusive_classes: bool
    confidence: ConfidenceModel | None

    def fuse(self, tile: TileObservations, grid: TileGrid) -> npt.NDArray[np.float32]:
        """(4, H, W) float32 probabilities summing to 1 over axis 0, same H, W as the rasters."""
        ...

    def fuse_batch(self, tiles: Sequence[TileObservations], grid: TileGrid) -> list[npt.NDArray[np.float32]]:
        """:meth:`fuse` of each tile, in input order (a method may share work across the batch)."""
        ...
