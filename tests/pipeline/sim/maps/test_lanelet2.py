"""Tests for pipeline/sim/maps/lanelet2.py, the generic Lanelet2 reader.

A hand-written OSM document (``conftest.py``) covers each class rule without shared data; the
Karlsruhe map itself is checked in ``test_karlsruhe.py``. Geometry tolerances: 1e-6 m for
the round trip lon/lat -> UTM of the hand-written map, 1e-9 for pure array arithmetic.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from pipeline.core.elements import Category, FloatArray
from pipeline.core.projection import Projector
from pipeline.sim.maps.lanelet2 import (
    Lanelet2ClassRule,
    align_bounds,
    centerline_from_bounds,
    chain_node_sequences,
    dedupe_polygons,
    pair_marking_lines,
    read_lanelet2_osm,
    road_map_from_osm_xml,
)
from pipeline.sim.maps.road_map import RoadMap
from tests.pipeline.sim.maps.conftest import CRS, X0, Y0, line_length_m, toy_map

GEO_TOL_M = 1e-6


def _local(xy_m: FloatArray) -> FloatArray:
    return np.asarray(xy_m) - [X0, Y0]


def test_toy_crs_and_origin(toy: tuple[RoadMap, dict[str, int]]) -> None:
    road_map, _ = toy
    assert road_map.crs == CRS
    assert road_map.name == "toy"
    lon, lat = road_map.origin_lonlat_deg
    assert 8.3 < lon < 8.5 and 48.9 < lat < 49.1


def test_toy_dividers_exclude_virtual_and_nearby_free_lines(toy: tuple[RoadMap, dict[str, int]]) -> None:
    road_map, _ = toy
    dividers = sorted((_local(e.xy_m) for e in road_map.elements.of(Category.DIVIDER)), key=lambda a: a[0, 0])
    # the two lane dividers are chained at their shared node (50, 3.5); the far free line is kept
    # by the lanelet-free-area fallback; virtual lines and the free line near lanes are not.
    assert len(dividers) == 2
    np.testing.assert_allclose(dividers[0], [[0, 3.5], [50, 3.5], [100, 3.5]], atol=GEO_TOL_M)
    np.testing.assert_allclose(dividers[1], [[300, 3.5], [330, 3.5]], atol=GEO_TOL_M)


def test_toy_boundaries_chain_and_skip_footpath(toy: tuple[RoadMap, dict[str, int]]) -> None:
    road_map, _ = toy
    boundaries = road_map.elements.of(Category.BOUNDARY)
    lengths = sorted(line_length_m(e.xy_m) for e in boundaries)
    # south curb + reversed road border chained (100 m); north curb (50 m). The footpath's curb
    # and wall bound no drivable lanelet; the deleted way is ignored.
    assert lengths == pytest.approx([50.0, 100.0], abs=1e-5)
    south = next(_local(e.xy_m) for e in boundaries if line_length_m(e.xy_m) > 60)
    assert np.all(np.abs(south[:, 1]) < GEO_TOL_M)


def test_toy_crossings(toy: tuple[RoadMap, dict[str, int]]) -> None:
    road_map, _ = toy
    crossings = road_map.elements.of(Category.PED_CROSSING)
    polys = [Polygon(_local(e.xy_m)) for e in crossings]
    # crosswalk lanelet (28 m2), zebra (21 m2, bow tie repaired by aligning its bounds), marking
    # pair (convex hull, 4 m x [6.6..7] m); the duplicate pair and the footpath are not kept.
    areas = sorted(p.area for p in polys)
    assert len(polys) == 3
    assert areas == pytest.approx([21.0, 4 * 6.8, 28.0], abs=1e-4)
    for e, p in zip(crossings, polys, strict=True):
        assert p.is_valid and p.exterior.is_ccw
        assert len(e.xy_m) >= 3
        assert np.linalg.norm(e.xy_m[0] - e.xy_m[-1]) > 1e-3  # no repeated closing vertex
    centroids = sorted(round(p.centroid.x) for p in polys)
    assert centroids == [22, 42, 62]


def test_toy_lanes_directions_and_successors(toy: tuple[RoadMap, dict[str, int]]) -> None:
    road_map, ids = toy
    lanes = {lane.lane_id: lane for lane in road_map.lanes}
    # L1, L2 (+ its reverse: one_way=no), L3, L4; zebra/crosswalk/footpath are not lanes
    expected = {2 * ids["L1"], 2 * ids["L2"], 2 * ids["L2"] + 1, 2 * ids["L3"], 2 * ids["L4"]}
    assert set(lanes) == expected
    l1 = _local(lanes[2 * ids["L1"]].centerline_xy_m)
    np.testing.assert_allclose(l1[[0, -1]], [[0, 1.75], [50, 1.75]], atol=GEO_TOL_M)
    l3 = _local(lanes[2 * ids["L3"]].centerline_xy_m)  # its bound was stored reversed
    np.testing.assert_allclose(l3[[0, -1]], [[50, 1.75], [100, 1.75]], atol=GEO_TOL_M)
    l2_rev = _local(lanes[2 * ids["L2"] + 1].centerline_xy_m)
    np.testing.assert_allclose(l2_rev[[0, -1]], [[50, 5.25], [0, 5.25]], atol=GEO_TOL_M)
    assert lanes[2 * ids["L1"]].successors == (2 * ids["L3"],)
    assert lanes[2 * ids["L3"]].successors == (2 * ids["L4"],)
    assert lanes[2 * ids["L2"]].successors == ()
    assert lanes[2 * ids["L2"] + 1].successors == ()  # no U-turn into its own forward lane
    assert lanes[2 * ids["L4"]].successors == ()


def test_toy_rule_is_configurable() -> None:
    xml, _ = toy_map()
    strict = Lanelet2ClassRule(divider_min_drivable_bounds=2, uncovered_margin_m=None, merge_chains=False)
    road_map = road_map_from_osm_xml(xml, Projector(CRS), strict)
    dividers = road_map.elements.of(Category.DIVIDER)
    # only the first divider bounds two drivable lanelets (L1 and L2); no chaining, no fallback
    assert len(dividers) == 1
    assert line_length_m(dividers[0].xy_m) == pytest.approx(50.0, abs=1e-5)
    assert len(road_map.elements.of(Category.BOUNDARY)) == 3
    all_crosswalks = road_map_from_osm_xml(xml, Projector(CRS), Lanelet2ClassRule(crosswalk_requires_marking=False))
    assert len(all_crosswalks.elements.of(Category.PED_CROSSING)) == 4  # the footpath now counts


def test_toy_default_projector_is_utm32(tmp_path: Path) -> None:
    xml, _ = toy_map()
    path = tmp_path / "toy.osm"
    path.write_text(xml)
    road_map = read_lanelet2_osm(path)
    assert road_map.crs == CRS
    assert road_map.name == "toy"


def test_empty_and_invalid_documents() -> None:
    empty = road_map_from_osm_xml("<osm version='0.6'/>", Projector(CRS))
    assert empty.elements.elements == [] and empty.lanes == []
    with pytest.raises(ValueError, match="explicit projector"):
        road_map_from_osm_xml("<osm version='0.6'/>")
    with pytest.raises(ValueError, match="not an OSM document"):
        road_map_from_osm_xml("<gpx/>", Projector(CRS))
    with pytest.raises(ValueError, match="lat/lon"):
        road_map_from_osm_xml("<osm><node id='1' lat='49.0'/></osm>", Projector(CRS))
    with pytest.raises(ET.ParseError):
        road_map_from_osm_xml("<osm><node", Projector(CRS))


def test_dangling_references_are_skipped() -> None:
    xml = (
        "<osm><node id='1' lat='49.0' lon='8.4'/><node id='2' lat='49.0001' lon='8.4'/>"
        "<way id='10'><nd ref='1'/><nd ref='99'/><tag k='type' v='curbstone'/></way>"
        "<way id='11'><nd ref='1'/><nd ref='2'/><tag k='type' v='line_thin'/></way>"
        "<relation id='20'><member type='way' ref='11' role='left'/><member type='way' ref='10' role='right'/>"
        "<tag k='type' v='lanelet'/></relation>"
        "<relation id='21'><member type='way' ref='11' role='left'/><tag k='type' v='lanelet'/></relation></osm>"
    )
    road_map = road_map_from_osm_xml(xml, Projector(CRS))
    # the curb and both lanelets are dropped; the line, now in a map without lanelets, is kept
    assert road_map.lanes == []
    assert [e.category for e in road_map.elements.elements] == [Category.DIVIDER]


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------


def test_chain_node_sequences() -> None:
    # reversed pieces join; a T junction (node 3 shared by three ends) is not joined across
    assert chain_node_sequences([[1, 2], [3, 2]]) == [[1, 2, 3]]
    assert chain_node_sequences([[2, 1], [2, 3], [4, 3]]) == [[4, 3, 2, 1]]  # runs like the first
    assert chain_node_sequences([[1, 3], [3, 4], [3, 5]]) == [[1, 3], [3, 4], [3, 5]]
    loop = chain_node_sequences([[1, 2], [2, 3], [3, 1]])
    assert len(loop) == 1 and loop[0][0] == loop[0][-1] and sorted(set(loop[0])) == [1, 2, 3]
    assert chain_node_sequences([]) == []


def test_align_bounds_and_centerline() -> None:
    left = np.array([[10.0, 2.0], [0.0, 2.0]])  # stored against the driving direction (+x)
    right = np.array([[0.0, 0.0], [4.0, 0.0], [10.0, 0.0]])
    a_left, a_right = align_bounds(left, right)
    np.testing.assert_array_equal(a_left, left[::-1])
    np.testing.assert_array_equal(a_right, right)
    centre = centerline_from_bounds(a_left, a_right)
    np.testing.assert_allclose(centre, [[0, 1], [4, 1], [10, 1]], atol=1e-9)
    # both reversed: the lane runs -x
    b_left, b_right = align_bounds(right[::-1].copy(), left.copy())
    assert b_left[0, 0] > b_left[-1, 0] and b_right[0, 0] > b_right[-1, 0]
    # a zero-length bound (a lane that narrows to a point) still gives a valid centre line
    degenerate = centerline_from_bounds(np.array([[0.0, 2.0], [10.0, 2.0]]), np.array([[5.0, 0.0], [5.0, 0.0]]))
    np.testing.assert_allclose(degenerate[[0, -1]], [[2.5, 1.0], [7.5, 1.0]], atol=1e-9)


def test_pair_marking_lines() -> None:
    lines = [
        np.array([[0.0, 0.0], [0.0, 7.0]]),
        np.array([[4.0, 0.5], [4.1, 6.5]]),  # partner of 0
        np.array([[0.0, 9.0], [0.0, 15.0]]),  # collinear with 0: not a partner
        np.array([[20.0, 0.0], [20.0, 3.0]]),
        np.array([[20.0, 4.0], [20.0, 7.0]]),  # two collinear pieces facing ...
        np.array([[24.0, 0.0], [24.0, 7.0]]),  # ... one long line: one crossing of three
        np.array([[40.0, 0.0], [47.0, 0.0]]),  # perpendicular to everything: alone
    ]
    assert pair_marking_lines(lines) == [[0, 1], [3, 4, 5]]
    assert pair_marking_lines(lines[:1]) == []
    assert pair_marking_lines([np.array([[0.0, 0.0], [0.0, 0.0]]), lines[0]]) == []
    wide = Lanelet2ClassRule(pair_max_separation_m=3.0)
    assert pair_marking_lines(lines, wide) == []


def test_dedupe_polygons() -> None:
    big = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 7.0], [0.0, 7.0]])
    inside = big * 0.5 + 0.5
    shifted = big + np.array([3.5, 0.0])  # IoU 0.5 / 7.5 < 0.3: a different crossing
    kept = dedupe_polygons([big, inside, shifted, big + np.array([0.5, 0.0])])
    assert len(kept) == 2
    np.testing.assert_array_equal(kept[1], shifted)
    assert dedupe_polygons([]) == []
