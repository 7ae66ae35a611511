"""Shared map test data: a hand-written Lanelet2 OSM document (local metres -> WGS84 XML) and an
isolated data-directory environment for the real-map registry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.core.elements import FloatArray
from pipeline.core.projection import Projector
from pipeline.sim.maps.lanelet2 import road_map_from_osm_xml
from pipeline.sim.maps.real_maps import CACHE_DIR_ENV, SHARED_DATA_ENV
from pipeline.sim.maps.road_map import RoadMap

CRS = "EPSG:32632"
X0, Y0 = 457000.0, 5428000.0  # a UTM 32N origin in Karlsruhe, metres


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


def toy_map() -> tuple[str, dict[str, int]]:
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
    xml, ids = toy_map()
    return road_map_from_osm_xml(xml, Projector(CRS), name="toy"), ids


def line_length_m(xy_m: FloatArray) -> float:
    return float(np.linalg.norm(np.diff(xy_m, axis=0), axis=1).sum())


@pytest.fixture
def isolated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """No shared-data variable, an empty cache and a working directory whose ../shared is empty."""
    monkeypatch.delenv(SHARED_DATA_ENV, raising=False)
    monkeypatch.setenv(CACHE_DIR_ENV, str(tmp_path / "cache"))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    return tmp_path
