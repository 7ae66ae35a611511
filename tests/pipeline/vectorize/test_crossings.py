"""Tests for pipeline.vectorize.crossings: filled-crossing masks -> outlines (px frame).

Rectangle recovery and clipping through ``vectorize_tile`` (CRS metres) are in test_tile.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from pipeline.vectorize.config import VectorizeConfig
from pipeline.vectorize.crossings import crossing_polygons


def test_hollow_crossing_mask_gives_its_outer_outline() -> None:
    mask = np.zeros((100, 100), dtype=bool)
    mask[20:60, 30:50] = True
    mask[25:55, 35:45] = False  # a ring (e.g. a model that only found the outline)
    polys = crossing_polygons(mask)
    assert len(polys) == 1
    # contour through the boundary pixel centres (rows 20.5 .. 59.5, cols 30.5 .. 49.5), inset 1 px
    assert shapely.Polygon(polys[0]).area == pytest.approx((39 - 2) * (19 - 2), rel=1e-6)


def test_empty_mask_gives_no_polygons() -> None:
    assert crossing_polygons(np.zeros((40, 40), dtype=bool)) == []


def test_degenerate_masks_do_not_crash() -> None:
    loose = VectorizeConfig(min_component_area_m2=0.0, min_polyline_length_m=0.0, min_crossing_area_m2=0.0)
    single = np.zeros((40, 40), dtype=bool)
    single[10, 10] = True
    assert crossing_polygons(single, loose) == []
    block = np.zeros((40, 40), dtype=bool)
    block[10:12, 10:12] = True
    crossing_polygons(block, loose)
    full = np.ones((40, 40), dtype=bool)
    assert len(crossing_polygons(full)) == 1  # touches every border
