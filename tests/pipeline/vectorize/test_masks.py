"""Tests for pipeline.vectorize.masks: probabilities -> bool masks, crossing slits, mask cleaning (px frame)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.elements import CATEGORIES
from pipeline.vectorize.masks import bridge_crossing_slits, clean_mask, masks_from_probs


def test_masks_from_probs_hysteresis() -> None:
    probs = np.zeros((4, 20, 20), dtype=np.float32)
    probs[2, 5, 2:10] = 0.4  # weak ...
    probs[2, 5, 10] = 0.6  # ... connected to a strong pixel: kept
    probs[2, 15, 2:10] = 0.4  # weak alone: dropped
    probs[3, 10, 10] = 0.5  # exactly the high threshold: kept
    probs[0] = 1.0 - probs[1:].sum(axis=0)
    masks = masks_from_probs(probs)
    assert masks.shape == (len(CATEGORIES), 20, 20) and masks.dtype == bool
    assert masks[1, 5, 2:11].all() and not masks[1, 15].any()
    assert masks[2, 10, 10] and masks[2].sum() == 1
    assert not masks[0].any()
    with pytest.raises(ValueError):
        masks_from_probs(probs[1:])


def test_clean_mask_removes_specks_and_fills_pinholes() -> None:
    mask = np.zeros((30, 30), dtype=bool)
    mask[5:15, 5:15] = True
    mask[9, 9] = False  # 1 px hole
    mask[25, 25] = True  # 1 px speck
    out = clean_mask(mask, min_area_px=4, max_hole_px=5)
    assert out[9, 9] and not out[25, 25] and out.sum() == 100


def test_bridging_adds_only_line_pixels_inside_narrow_slits() -> None:
    crossing = np.zeros((40, 60), dtype=bool)
    crossing[10:30, 10:50] = True
    line = np.zeros_like(crossing)
    line[:, 28:31] = True  # a 3 px line through the crossing
    line[8:10, :] = True  # and one along its top edge, outside it
    crossing &= ~line
    bridged = bridge_crossing_slits(crossing, line, 3)
    assert bridged[10:30, 10:50].all()  # the slit is closed
    assert not bridged[8:10].any() and not bridged[:, :10].any()  # nothing added outside the crossing
    assert (bridged & ~crossing).sum() == 20 * 3
    wide = np.zeros_like(crossing)
    wide[10:30, 10:20] = wide[10:30, 40:50] = True  # 20 px apart: two crossings, not a slit
    gap = np.zeros_like(crossing)
    gap[:, 20:40] = True
    np.testing.assert_array_equal(bridge_crossing_slits(wide, gap, 3), wide)
    empty = np.zeros_like(crossing)
    np.testing.assert_array_equal(bridge_crossing_slits(empty, line, 3), empty)
    np.testing.assert_array_equal(bridge_crossing_slits(crossing, line, 0), crossing)
