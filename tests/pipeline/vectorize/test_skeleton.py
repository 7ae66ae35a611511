"""Tests for pipeline.vectorize.skeleton: line masks -> centre-line polylines (px frame).

End-to-end tracing (centring, junctions, rings) through ``vectorize_tile`` is in test_tile.py.
"""

from __future__ import annotations

import numpy as np

from pipeline.vectorize.config import VectorizeConfig
from pipeline.vectorize.skeleton import trace_skeleton


def test_spur_is_pruned_but_long_branch_kept() -> None:
    mask = np.zeros((120, 120), dtype=bool)
    mask[58:63, 10:110] = True  # 5 px wide line
    mask[56:58, 60:63] = True  # a stub: its skeleton branch is 4 px = 0.8 m long
    out = trace_skeleton(mask)
    assert len(out) == 1
    assert np.ptp(out[0][:, 1]) <= 1.0  # stays on the line's rows (px)
    mask[20:58, 60:63] = True  # now a 7.6 m branch: kept
    assert len(trace_skeleton(mask)) == 2


def test_empty_mask_gives_no_polylines() -> None:
    assert trace_skeleton(np.zeros((40, 40), dtype=bool)) == []


def test_degenerate_masks_do_not_crash() -> None:
    loose = VectorizeConfig(min_component_area_m2=0.0, min_polyline_length_m=0.0, min_crossing_area_m2=0.0)
    single = np.zeros((40, 40), dtype=bool)
    single[10, 10] = True
    assert trace_skeleton(single, loose) == []  # one pixel has no length
    thin = np.zeros((40, 40), dtype=bool)
    thin[10, 5:35] = True  # 1 px wide line
    out = trace_skeleton(thin, loose)
    assert len(out) == 1
    np.testing.assert_allclose(out[0], [[5.5, 10.5], [34.5, 10.5]], atol=1e-9)
    diagonal = np.eye(40, dtype=bool)
    assert len(trace_skeleton(diagonal, loose)) == 1
    block = np.zeros((40, 40), dtype=bool)
    block[10:12, 10:12] = True
    trace_skeleton(block, loose)
    full = np.ones((40, 40), dtype=bool)
    trace_skeleton(full)
    border = np.zeros((40, 40), dtype=bool)
    border[0, :] = True  # along the raster edge
    assert len(trace_skeleton(border, loose)) == 1
