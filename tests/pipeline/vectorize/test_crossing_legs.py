"""Tests for pipeline.vectorize.crossing_legs: a crossing region -> the overlapping strips it is made of."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import shapely.affinity

from pipeline.vectorize.config import VectorizeConfig
from pipeline.vectorize.crossing_legs import split_legs
from pipeline.vectorize.crossings import crossing_polygons

#: Leg bounds are recovered to within one raster cell (metres, cell 0.1 m).
CELL_M = 0.1
PROBE_M = 5.0
EAST, NORTH = shapely.box(0, 0, 18, 3), shapely.box(0, 0, 3, 18)


def split(region: shapely.Polygon) -> list[shapely.Polygon]:
    return split_legs(region, PROBE_M, CELL_M, rect_fill=0.85, min_area=2.0, epsilon=0.05)


def matches(legs: list[shapely.Polygon], strips: list[shapely.Polygon]) -> bool:
    """Each strip has one leg with IoU > 0.95."""
    return len(legs) == len(strips) and all(
        max(shapely.intersection(leg, s).area / shapely.union(leg, s).area for leg in legs) > 0.95 for s in strips
    )


@pytest.mark.parametrize(
    "strips",
    [
        [EAST, NORTH],  # L: two legs sharing a corner square
        [EAST, shapely.box(7, 0, 10, 18)],  # T
        [EAST, NORTH, shapely.box(15, 0, 18, 18)],  # U
        [shapely.box(0, 7, 18, 10), shapely.box(7, 0, 10, 18)],  # +: two strips crossing
        [EAST, shapely.box(0, 0, 3, 7)],  # a short leg, still longer than the probe
    ],
)
def test_overlapping_strips_are_recovered(strips: list[shapely.Polygon]) -> None:
    legs = split(shapely.union_all(strips))
    assert matches(legs, strips)
    for leg, strip in zip(sorted(legs, key=lambda g: g.bounds), sorted(strips, key=lambda g: g.bounds), strict=True):
        assert np.allclose(leg.bounds, strip.bounds, atol=CELL_M)


def test_a_rotated_l_is_split_along_its_own_axes() -> None:
    strips = [shapely.affinity.rotate(s, 33.0, origin=(0, 0)) for s in (EAST, NORTH)]
    assert matches(split(shapely.union_all(strips)), strips)


@pytest.mark.parametrize(
    "region",
    [
        EAST,  # one strip
        shapely.Polygon([(0, 0), (18, 0), (21, 3), (3, 3)]),  # a skewed crossing: a parallelogram
        shapely.union_all([shapely.box(0, 0, 8, 8), shapely.box(6, 6, 12, 12)]),  # legs wider than the probe
        shapely.union_all([EAST, shapely.box(0, 0, 3, 4)]),  # a stub shorter than the probe: 7 % of it
        shapely.Polygon([(0, 0), (18, 0), (18, 3), (9, 9), (0, 3)]),  # a blob, not strips
    ],
)
def test_a_region_not_made_of_legs_is_kept(region: shapely.Polygon) -> None:
    assert split(region) == [region]


def test_an_edge_along_the_cut_is_no_leg_direction() -> None:
    """A diagonal crossing that a tile's edge (y = 6.1 m) cuts, as fused on the procedural test
    city: its cut edge is 5.2 m long and would count as a second leg at 0 degrees."""
    region = shapely.Polygon([(5.0, 2.1), (8.0, 6.1), (2.8, 6.1), (0.0, 2.1), (2.7, 0.0), (4.4, 0.9)])
    assert len(split(region)) == 2
    cut = shapely.LineString([(-20.0, 6.1), (20.0, 6.1)])
    assert split_legs(region, PROBE_M, CELL_M, 0.85, 2.0, 0.05, cut=cut) == [region]


def test_probe_zero_keeps_the_region() -> None:
    region = shapely.union_all([EAST, NORTH])
    assert split_legs(region, 0.0, CELL_M, 0.85, 2.0, 0.05) == [region]


def test_the_tile_vectorizer_splits_a_mask_unless_the_option_is_zero() -> None:
    """An L of two 3 x 18 m legs on the 0.2 m tile raster (px frame, as the vectorizer sees it);
    the split is on by default (a 5 m probe)."""
    mask = np.zeros((140, 140), dtype=bool)
    mask[20:35, 20:110] = True
    mask[20:110, 20:35] = True
    (merged,) = crossing_polygons(mask, VectorizeConfig(crossing_leg_probe_m=0.0))
    assert VectorizeConfig().crossing_leg_probe_m == PROBE_M
    legs = [shapely.Polygon(p) for p in crossing_polygons(mask)]
    assert len(legs) == 2
    # as an unsplit crossing: the contour through the boundary pixel centres (14 x 89 px), inset
    # by 1 px (the rasteriser's outline width): 12 x 87 px, to within a 1 px raster cell of area
    assert sorted(g.area for g in legs) == pytest.approx([12 * 87, 12 * 87], abs=12 + 87)
    # oriented as every crossing outline of the vectorizer
    assert {shapely.is_ccw(g.exterior) for g in legs} == {shapely.is_ccw(shapely.LinearRing(merged))}
