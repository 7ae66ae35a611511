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


#: The vectorizer with crossings extended to the lines they end on (the default, spelt out).
ON = VectorizeConfig(crossing_to_edge_lines=True)


def _curb_case() -> tuple[np.ndarray, np.ndarray]:
    """A crossing from curb to curb as one class per pixel decodes it: rows 23..76 are crossing,
    the 3 px curbs (rows 20..22 and 77..79, centres 21.5 and 78.5) are line pixels."""
    lines = np.zeros((100, 100), dtype=bool)
    lines[20:23, :] = lines[77:80, :] = True
    mask = np.zeros_like(lines)
    mask[23:77, 40:60] = True
    return mask, lines


def test_a_crossing_ending_on_curbs_reaches_under_them() -> None:
    mask, lines = _curb_case()
    (plain,) = crossing_polygons(mask)
    (extended,) = crossing_polygons(mask, ON, edge_lines=lines)
    ys = np.asarray(plain)[:, 1]
    assert ys.min() == pytest.approx(24.5) and ys.max() == pytest.approx(75.5)  # inset: 3 px short of each curb
    ys, xs = np.asarray(extended)[:, 1], np.asarray(extended)[:, 0]
    # the ends move under the curbs, a quarter of their width short of their centres (within a
    # quarter pixel: the probes step half a pixel)
    assert ys.min() == pytest.approx(21.5 + 0.75, abs=0.25) and ys.max() == pytest.approx(78.5 - 0.75, abs=0.25)
    np.testing.assert_allclose([xs.min(), xs.max()], [41.5, 58.5])  # the sides, beside no line, stay


@pytest.mark.parametrize(
    "case",
    [
        "line across a side",
        "line past a corner",
        "line along a side",
        "road before the line",
        "no exclusive",
        "option off",
    ],
)
def test_edges_beside_no_line_stay(case: str) -> None:
    mask = np.zeros((100, 100), dtype=bool)
    mask[30:70, 40:60] = True
    lines = np.zeros_like(mask)
    if case == "line across a side":  # a divider crossing the crossing's left side at 45 degrees
        for i in range(-20, 20):
            lines[50 + i, 40 + i : 43 + i] = True
        lines &= ~mask
    elif case == "line past a corner":  # a curb along the top that only touches the corner's last 4 px
        lines[27:30, 20:44] = True
    elif case == "line along a side":  # a stop line, or a cross street's curb, beside the long left side
        lines[30:70, 37:40] = True
    elif case in ("road before the line", "option off"):
        # 4 px of road between the crossing and the curb, or a curb it touches with the option off
        lines[23:26, :] = True
        if case == "option off":
            lines[27:30, :] = True
    (plain,) = crossing_polygons(mask)
    config = VectorizeConfig(crossing_to_edge_lines=False) if case == "option off" else ON
    (out,) = crossing_polygons(mask, config, edge_lines=None if case == "no exclusive" else lines)
    np.testing.assert_allclose(out, plain)
