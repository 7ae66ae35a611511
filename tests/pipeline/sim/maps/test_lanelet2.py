"""Tests for pipeline/sim/maps/lanelet2.py and pipeline/sim/maps/real_maps.py.

A hand-written OSM document covers each class rule without shared data; the Karlsruhe checks
(``shared_data``) are skipped when the file cannot be located. Geometry tolerances: 1e-6 m for
the round trip lon/lat -> UTM of the hand-written map, 1e-9 for pure array arithmetic.
"""

from __future__ import annotations

import hashlib
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from pipeline.core.elements import Category, FloatArray
from pipeline.core.projection import Projector
from pipeline.sim.maps import real_maps
from pipeline.sim.maps.lanelet2 import (
    KARLSRUHE_PATCH_CENTRES_LONLAT,
    Lanelet2ClassRule,
    align_bounds,
    centerline_from_bounds,
    chain_node_sequences,
    dedupe_polygons,
    pair_marking_lines,
    read_lanelet2_osm,
    road_map_from_osm_xml,
    split_patches,
)
from pipeline.sim.maps.road_map import RoadMap

CRS = "EPSG:32632"
X0, Y0 = 457000.0, 5428000.0  # a UTM 32N origin in Karlsruhe, metres
GEO_TOL_M = 1e-6


# ----------------------------------------------------------------------------------------------
# A hand-written Lanelet2 map (local metres -> WGS84 XML)
# ----------------------------------------------------------------------------------------------


class _OsmBuilder:
    """Writes Lanelet2 OSM XML from local-metre coordinates (x east, y north from X0, Y0)."""

    def __init__(self) -> None:
        self.projector = Projector(CRS)
        self.nodes: dict[tuple[float, float], int] = {}
        self.parts: list[str] = []
        self.next_id = 1

    def _id(self) -> int:
        self.next_id += 1
        return self.next_id

    def node(self, x: float, y: float) -> int:
        if (x, y) not in self.nodes:
            self.nodes[(x, y)] = self._id()
        return self.nodes[(x, y)]

    def way(self, pts: list[tuple[float, float]], tags: dict[str, str], extra: str = "") -> int:
        way_id = self._id()
        nds = "".join(f"<nd ref='{self.node(x, y)}'/>" for x, y in pts)
        tag_xml = "".join(f"<tag k='{k}' v='{v}'/>" for k, v in tags.items())
        self.parts.append(f"<way id='{way_id}'{extra}>{nds}{tag_xml}</way>")
        return way_id

    def lanelet(self, left: int, right: int, **tags: str) -> int:
        rel_id = self._id()
        tags = {"type": "lanelet", **tags}
        tag_xml = "".join(f"<tag k='{k}' v='{v}'/>" for k, v in tags.items())
        self.parts.append(
            f"<relation id='{rel_id}'><member type='way' ref='{left}' role='left'/>"
            f"<member type='way' ref='{right}' role='right'/>{tag_xml}</relation>"
        )
        return rel_id

    def xml(self) -> str:
        xy = np.array([[X0 + x, Y0 + y] for x, y in self.nodes])
        lonlat = self.projector.lonlat_from_xy_m(xy)
        node_xml = "".join(
            f"<node id='{i}' lat='{lat:.12f}' lon='{lon:.12f}'/>"
            for i, (lon, lat) in zip(self.nodes.values(), lonlat, strict=True)
        )
        return f"<?xml version='1.0'?><osm version='0.6'>{node_xml}{''.join(self.parts)}</osm>"


def _toy_map() -> tuple[str, dict[str, int]]:
    """Two lanes east along y in [0, 7], x in [0, 50], continued to x = 120; see test names."""
    b = _OsmBuilder()
    ids: dict[str, int] = {}
    curb_south = b.way([(0, 0), (25, 0), (50, 0)], {"type": "curbstone", "subtype": "high"})
    divider = b.way([(0, 3.5), (50, 3.5)], {"type": "line_thin", "subtype": "dashed"})
    curb_north = b.way([(0, 7), (50, 7)], {"type": "curbstone"})
    ids["L1"] = b.lanelet(divider, curb_south, subtype="road", one_way="yes")
    ids["L2"] = b.lanelet(curb_north, divider, subtype="road", one_way="no")
    # second segment; its right bound is stored against the driving direction
    divider2 = b.way([(50, 3.5), (100, 3.5)], {"type": "line_thick", "subtype": "solid"})
    border = b.way([(100, 0), (50, 0)], {"type": "road_border"})
    ids["L3"] = b.lanelet(divider2, border, subtype="road")  # no one_way tag: default yes
    # third segment bounded by virtual lines only (no paint)
    v_left = b.way([(100, 3.5), (120, 3.5)], {"type": "virtual"})
    v_right = b.way([(100, 0), (120, 0)], {"type": "virtual"})
    ids["L4"] = b.lanelet(v_left, v_right, subtype="road", one_way="true")
    # crosswalk lanelet across the road at x in [60, 64]
    cw_left = b.way([(60, 0), (60, 7)], {"type": "pedestrian_marking"})
    cw_right = b.way([(64, 7), (64, 0)], {"type": "pedestrian_marking"})
    ids["CW"] = b.lanelet(cw_left, cw_right, subtype="crosswalk", one_way="no")
    # zebra: a road lanelet with zebra bounds, one stored reversed (would be a bow tie)
    z_left = b.way([(40, 7), (40, 0)], {"type": "zebra_marking"})
    z_right = b.way([(43, 7), (43, 0)], {"type": "zebra_marking"})
    ids["ZEBRA"] = b.lanelet(z_right, z_left, subtype="road", one_way="no")
    # footpath: an unmarked crosswalk lanelet between a curb and a wall (not a painted crossing)
    fp_curb = b.way([(0, 10), (30, 10)], {"type": "curbstone"})
    fp_wall = b.way([(0, 12), (30, 12)], {"type": "wall"})
    ids["FOOTPATH"] = b.lanelet(fp_curb, fp_wall, subtype="crosswalk")
    # free-standing crossing edge lines: one pair, a duplicate of the crosswalk, a lonely line
    b.way([(20, 0), (20, 7)], {"type": "pedestrian_marking"})
    b.way([(24, 0.2), (24, 6.8)], {"type": "pedestrian_marking"})
    b.way([(60.3, 0.2), (60.3, 6.8)], {"type": "pedestrian_marking"})
    b.way([(63.7, 0.2), (63.7, 6.8)], {"type": "pedestrian_marking"})
    b.way([(90, 0), (90, 2)], {"type": "pedestrian_marking"})
    # free painted lines: one near the lanelets (deliberately unreferenced), one far away
    b.way([(10, 15), (40, 15)], {"type": "line_thin"})
    b.way([(300, 3.5), (330, 3.5)], {"type": "line_thin", "subtype": "solid"})
    # a deleted way must be ignored
    b.way([(0, -5), (50, -5)], {"type": "curbstone"}, extra=" action='delete'")
    return b.xml(), ids


@pytest.fixture(scope="module")
def toy() -> tuple[RoadMap, dict[str, int]]:
    xml, ids = _toy_map()
    return road_map_from_osm_xml(xml, Projector(CRS), name="toy"), ids


def _local(xy_m: FloatArray) -> FloatArray:
    return np.asarray(xy_m) - [X0, Y0]


def _length(xy_m: FloatArray) -> float:
    return float(np.linalg.norm(np.diff(xy_m, axis=0), axis=1).sum())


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
    lengths = sorted(_length(e.xy_m) for e in boundaries)
    # south curb + reversed road border chained (100 m); north curb (50 m). The footpath's curb
    # and wall bound no drivable lanelet; the deleted way is ignored.
    assert lengths == pytest.approx([50.0, 100.0], abs=1e-5)
    south = next(_local(e.xy_m) for e in boundaries if _length(e.xy_m) > 60)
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
    xml, _ = _toy_map()
    strict = Lanelet2ClassRule(divider_min_drivable_bounds=2, uncovered_margin_m=None, merge_chains=False)
    road_map = road_map_from_osm_xml(xml, Projector(CRS), strict)
    dividers = road_map.elements.of(Category.DIVIDER)
    # only the first divider bounds two drivable lanelets (L1 and L2); no chaining, no fallback
    assert len(dividers) == 1
    assert _length(dividers[0].xy_m) == pytest.approx(50.0, abs=1e-5)
    assert len(road_map.elements.of(Category.BOUNDARY)) == 3
    all_crosswalks = road_map_from_osm_xml(xml, Projector(CRS), Lanelet2ClassRule(crosswalk_requires_marking=False))
    assert len(all_crosswalks.elements.of(Category.PED_CROSSING)) == 4  # the footpath now counts


def test_toy_default_projector_is_utm32(tmp_path: Path) -> None:
    xml, _ = _toy_map()
    path = tmp_path / "toy.osm"
    path.write_text(xml)
    road_map = read_lanelet2_osm(path)
    assert road_map.crs == CRS
    assert road_map.name == "toy"


def test_toy_split_patches(toy: tuple[RoadMap, dict[str, int]]) -> None:
    road_map, _ = toy
    projector = Projector(CRS)
    centres = {
        name: tuple(projector.lonlat_from_xy_m(np.array([[X0 + x, Y0]]))[0]) for name, x in (("W", 50.0), ("E", 315.0))
    }
    patches = split_patches(road_map, centres, name_prefix="toy")
    assert set(patches) == {"W", "E"}
    assert patches["E"].name == "toy-E"
    assert len(patches["E"].elements.elements) == 1 and not patches["E"].lanes
    assert len(patches["W"].lanes) == len(road_map.lanes)
    assert len(patches["W"].elements.elements) == len(road_map.elements.elements) - 1
    assert patches["W"].crs == CRS


def test_empty_and_invalid_documents() -> None:
    empty = road_map_from_osm_xml("<osm version='0.6'/>", Projector(CRS))
    assert empty.elements.elements == [] and empty.lanes == []
    assert split_patches(empty) == {}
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


# ----------------------------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------------------------


def _source_for(content: bytes, relpath: str = "toy/map.osm") -> real_maps.RealMapSource:
    return real_maps.RealMapSource("toy", relpath, hashlib.sha256(content).hexdigest(), "https://example.invalid/x", "")


def test_locate_real_map_order_and_checksum(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    content = b"<osm/>"
    source = _source_for(content)
    env_dir, explicit = tmp_path / "env", tmp_path / "explicit"
    for d in (env_dir, explicit):
        (d / "toy").mkdir(parents=True)
        (d / "toy" / "map.osm").write_bytes(content)
    monkeypatch.setenv(real_maps.SHARED_DATA_ENV, str(env_dir))
    monkeypatch.setenv(real_maps.CACHE_DIR_ENV, str(tmp_path / "cache"))
    assert real_maps.locate_real_map(source, explicit) == explicit / "toy" / "map.osm"
    assert real_maps.locate_real_map(source) == env_dir / "toy" / "map.osm"
    (env_dir / "toy" / "map.osm").write_bytes(b"<osm>tampered</osm>")
    with pytest.raises(ValueError, match="sha256"):
        real_maps.locate_real_map(source)
    assert real_maps.candidate_dirs()[-1] == tmp_path / "cache"


def test_locate_real_map_not_found(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(real_maps.SHARED_DATA_ENV, str(tmp_path))
    monkeypatch.setenv(real_maps.CACHE_DIR_ENV, str(tmp_path / "cache"))
    source = _source_for(b"x", relpath="does/not/exist-7c1e.osm")
    with pytest.raises(FileNotFoundError, match="download_real_map") as info:
        real_maps.locate_real_map(source)
    assert str(tmp_path / "does/not/exist-7c1e.osm") in str(info.value)


def test_load_karlsruhe_rejects_unknown_split() -> None:
    with pytest.raises(ValueError, match="unknown split"):
        real_maps.load_karlsruhe("validation")
    assert set(real_maps.KARLSRUHE_TEST_PATCHES).isdisjoint(real_maps.KARLSRUHE_TRAIN_PATCHES)
    assert set(real_maps.KARLSRUHE_TEST_PATCHES) | set(real_maps.KARLSRUHE_TRAIN_PATCHES) == set(
        KARLSRUHE_PATCH_CENTRES_LONLAT
    )


# ----------------------------------------------------------------------------------------------
# The Karlsruhe example map (shared data)
# ----------------------------------------------------------------------------------------------


def _karlsruhe_path() -> Path | None:
    try:
        return real_maps.locate_real_map(real_maps.KARLSRUHE)
    except FileNotFoundError:
        return None


KARLSRUHE_PATH = _karlsruhe_path()
needs_karlsruhe = pytest.mark.skipif(
    KARLSRUHE_PATH is None, reason="lanelet2_karlsruhe not found (see docs/ground-truth.md)"
)


@pytest.fixture(scope="module")
def karlsruhe() -> RoadMap:
    assert KARLSRUHE_PATH is not None
    return read_lanelet2_osm(KARLSRUHE_PATH)


@pytest.fixture(scope="module")
def karlsruhe_patches() -> dict[str, RoadMap]:
    return real_maps.load_karlsruhe_patches()


def _total_length(road_map: RoadMap, category: Category) -> float:
    return sum(_length(e.xy_m) for e in road_map.elements.of(category))


@pytest.mark.shared_data
@needs_karlsruhe
def test_karlsruhe_counts(karlsruhe: RoadMap) -> None:
    assert karlsruhe.crs == CRS
    crossings = karlsruhe.elements.of(Category.PED_CROSSING)
    # README: 8 crosswalk lanelets, 4 zebras, ~30 marking pairs -> "about 35 to 40" instances
    assert 25 <= len(crossings) <= 45
    # README: painted lines 4.1 km in all, 1.84 km between two lanes; we keep edge lines too
    assert 3000.0 <= _total_length(karlsruhe, Category.DIVIDER) <= 4500.0
    # lanelet-bound curbs/borders ~3.7 km plus barriers and lanelet-free areas (patch C, east B)
    assert 6000.0 <= _total_length(karlsruhe, Category.BOUNDARY) <= 11000.0
    for e in crossings:
        p = Polygon(e.xy_m)
        assert p.is_valid and p.exterior.is_ccw and p.area > 2.0
    for e in karlsruhe.elements.elements:
        assert e.xy_m.ndim == 2 and e.xy_m.shape[1] == 2 and np.isfinite(e.xy_m).all()


@pytest.mark.shared_data
@needs_karlsruhe
def test_karlsruhe_lanes(karlsruhe: RoadMap) -> None:
    lanes = karlsruhe.lanes
    ids = {lane.lane_id for lane in lanes}
    assert len(ids) == len(lanes) >= 300  # 345 road/highway lanelets, some two-way
    assert all(s in ids for lane in lanes for s in lane.successors)
    assert sum(bool(lane.successors) for lane in lanes) / len(lanes) >= 0.8
    assert all(len(lane.centerline_xy_m) >= 2 and _length(lane.centerline_xy_m) > 0.5 for lane in lanes)
    # a lane continues where its predecessor ends (successor tolerance 0.5 m at both bounds)
    by_id = {lane.lane_id: lane for lane in lanes}
    gaps = [
        np.linalg.norm(lane.centerline_xy_m[-1] - by_id[s].centerline_xy_m[0])
        for lane in lanes
        for s in lane.successors
    ]
    assert max(gaps) <= 0.5 + 1e-9


@pytest.mark.shared_data
@needs_karlsruhe
def test_karlsruhe_patches(karlsruhe_patches: dict[str, RoadMap]) -> None:
    assert set(karlsruhe_patches) == {"A", "B", "C", "D"}
    geod = Projector(CRS).geod
    for letter, patch in karlsruhe_patches.items():
        assert patch.name == f"karlsruhe-{letter}"
        assert patch.crs == CRS
        lon, lat = KARLSRUHE_PATCH_CENTRES_LONLAT[letter]
        _, _, dist_m = geod.inv(lon, lat, *patch.origin_lonlat_deg)
        assert dist_m < 150.0, (letter, dist_m)
        lane_ids = {lane.lane_id for lane in patch.lanes}
        assert all(s in lane_ids for lane in patch.lanes for s in lane.successors)
    a = karlsruhe_patches["A"]
    assert all(a.elements.of(c) for c in Category)  # the test patch has all three classes
    assert a.lanes
    assert not karlsruhe_patches["D"].elements.of(Category.PED_CROSSING)
    # patches are disjoint: farther apart than the link distance (60 m, less the coarse buffer's
    # inscribed-polygon factor cos(22.5 deg))
    shapes = {k: shapely.MultiLineString([e.xy_m for e in p.elements.elements]) for k, p in karlsruhe_patches.items()}
    for k1 in shapes:
        for k2 in shapes:
            if k1 < k2:
                assert shapes[k1].distance(shapes[k2]) > 60.0 * math.cos(math.pi / 8)


@pytest.mark.shared_data
@needs_karlsruhe
def test_load_karlsruhe_split() -> None:
    test = real_maps.load_karlsruhe("test")
    train = real_maps.load_karlsruhe("train")
    assert [m.name for m in test] == ["karlsruhe-A"]
    assert [m.name for m in train] == ["karlsruhe-B", "karlsruhe-C", "karlsruhe-D"]
