"""Per-pixel class probabilities -> clean bool category masks (hysteresis, crossing slits, specks and pinholes).

Masks live in the tile's *halo* pixel frame ``px`` of :mod:`pipeline.core.tiles` (row down).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from pipeline.core.elements import CATEGORIES
from pipeline.vectorize.config import VectorizeConfig

BoolArray = npt.NDArray[np.bool_]

#: 8-connectivity structuring element.
_EIGHT = np.ones((3, 3), dtype=bool)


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
