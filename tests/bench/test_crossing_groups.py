"""Overlapping ground-truth crossings (bench/crossing_groups.py)."""

from __future__ import annotations

import numpy as np
import shapely

from bench.crossing_groups import (
    crossing_groups_markdown,
    measure,
    overlap_groups,
    union_overlapping_crossings,
)
from pipeline.core.elements import Category, MapElement, VectorMap

CRS = "EPSG:32632"
X0, Y0 = 400_000.0, 5_400_000.0


def _crossing(x0: float, y0: float, x1: float, y1: float) -> MapElement:
    xy = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64) + [X0, Y0]
    return MapElement(Category.PED_CROSSING, xy)


#: Two legs of one intersection overlapping in a 3 x 3 m corner (AV2's convention), a crossing that
#: only touches another along an edge, and one alone.
LEG_EAST = _crossing(10.0, 10.0, 28.0, 13.0)
LEG_NORTH = _crossing(10.0, 10.0, 13.0, 28.0)
TOUCHING = (_crossing(40.0, 10.0, 43.0, 28.0), _crossing(43.0, 10.0, 46.0, 28.0))
ALONE = _crossing(60.0, 40.0, 63.0, 55.0)
DIVIDER = MapElement(Category.DIVIDER, np.array([[0.0, 35.0], [70.0, 35.0]]) + [X0, Y0])
#: MapTR's mAP counts a class without ground truth as AP 0: every class is present.
BOUNDARY = MapElement(Category.BOUNDARY, np.array([[0.0, 5.0], [70.0, 5.0]]) + [X0, Y0])


def test_groups_are_overlaps_not_contacts() -> None:
    polygons = [shapely.Polygon(e.xy_m) for e in (LEG_EAST, ALONE, *TOUCHING, LEG_NORTH)]
    assert overlap_groups(polygons) == [[0, 4], [1], [2], [3]]
    assert overlap_groups([]) == []


def test_the_union_keeps_other_classes_and_merges_only_the_group() -> None:
    gt = VectorMap(CRS, [LEG_EAST, LEG_NORTH, *TOUCHING, ALONE, DIVIDER])
    merged = union_overlapping_crossings(gt)
    crossings = [shapely.Polygon(e.xy_m) for e in merged.elements if e.category is Category.PED_CROSSING]
    assert len(crossings) == 4 and sum(e.category is Category.DIVIDER for e in merged.elements) == 1
    ell = max(crossings, key=lambda p: p.area)
    assert abs(ell.area - (2 * 18 * 3 - 9)) < 1e-9  # two legs less their shared corner, m^2


def test_the_ceiling_is_one_without_overlaps_and_below_it_with_them() -> None:
    clean = measure("clean", VectorMap(CRS, [*TOUCHING, ALONE, DIVIDER, BOUNDARY]))
    assert (clean.n_crossings, clean.n_overlapping, clean.n_groups) == (3, 0, 0)
    assert clean.ceiling_crossing_ap == 1.0 and clean.ceiling_chamfer_map == 1.0
    legs = measure("legs", VectorMap(CRS, [LEG_EAST, LEG_NORTH, ALONE, DIVIDER, BOUNDARY]))
    assert (legs.n_crossings, legs.n_overlapping, legs.n_groups) == (3, 2, 1)
    assert legs.ceiling_crossing_ap < 0.9 and legs.ceiling_chamfer_map < 1.0
    assert "| legs | 3 | 2 | 1 |" in crossing_groups_markdown([clean, legs])


def test_the_leg_split_changes_nothing_on_a_map_without_overlapping_crossings() -> None:
    from bench.crossing_groups import leg_split_markdown, leg_split_rows
    from bench.quality import MethodRow, Scenario
    from pipeline.fusion.vote import VoteFusion
    from pipeline.sim.maps.procedural import CityConfig, generate_city

    city = Scenario("city", generate_city(CityConfig(seed=5, size_m=(150.0, 150.0))), tours_per_tile=3.0)
    off, on = leg_split_rows(city, [MethodRow("vote", VoteFusion())])
    assert (off.split, on.split) == (False, True) and off.n_crossings > 0
    assert (off.crossing_chamfer_ap, off.crossing_f1, off.f1) == (on.crossing_chamfer_ap, on.crossing_f1, on.f1)
    assert leg_split_markdown([off, on]).count("| city | vote |") == 2
