"""The Argoverse 2 map-archive reader (pipeline/sim/maps/av2.py): its class rule on a small
synthetic archive, and the real Pittsburgh archive of ../shared/data (skipped when absent).
Tolerances: 1e-6 m on coordinates."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category
from pipeline.core.projection import Projector
from pipeline.sim.maps.av2 import CITY_ORIGINS, city_of, read_av2_map_archive
from pipeline.sim.maps.loading import load_ground_truth, load_road_map
from tests.conftest import SHARED_DATA

PITTSBURGH = (
    SHARED_DATA
    / "av2_pittsburgh_47896"
    / ("log_map_archive_7fab2350-7eaf-3b7e-a39d-6937a4c1bede____PIT_city_47896.json")
)
TOL_M = 1e-6


def _pts(*xy: tuple[float, float]) -> list[dict[str, float]]:
    return [{"x": x, "y": y, "z": 0.0} for x, y in xy]


def _segment(sid: int, left: list, right: list, left_mark: str, right_mark: str, successors=()) -> dict:  # type: ignore[no-untyped-def]
    return {
        "id": sid,
        "is_intersection": False,
        "lane_type": "VEHICLE",
        "left_lane_boundary": left,
        "right_lane_boundary": right,
        "left_lane_mark_type": left_mark,
        "right_lane_mark_type": right_mark,
        "successors": list(successors),
        "predecessors": [],
        "left_neighbor_id": None,
        "right_neighbor_id": None,
    }


def _archive(tmp_path: Path) -> Path:
    """Two lanes side by side sharing a dashed line (stored once each way), a solid edge line,
    a successor lane that continues the solid line, a crossing whose edges run against each
    other, and two adjacent drivable areas."""
    shared = _pts((0, 3.5), (50, 3.5))
    archive = {
        "lane_segments": {
            "1": _segment(1, shared, _pts((0, 0), (50, 0)), "DASHED_WHITE", "SOLID_WHITE", successors=[3]),
            "2": _segment(2, _pts((50, 7), (0, 7)), shared[::-1], "NONE", "DASHED_WHITE"),
            "3": _segment(3, _pts((50, 3.5), (90, 3.5)), _pts((50, 0), (90, 0)), "NONE", "SOLID_WHITE"),
        },
        "pedestrian_crossings": {
            "9": {"id": 9, "edge1": _pts((20, -1), (20, 8)), "edge2": _pts((23, 8), (23, -1))},
        },
        "drivable_areas": {
            "5": {"id": 5, "area_boundary": _pts((0, 0), (50, 0), (50, 7), (0, 7))},
            "6": {"id": 6, "area_boundary": _pts((50, 0), (90, 0), (90, 7), (50, 7))},
        },
    }
    path = tmp_path / "log_map_archive_test____PIT_city_1.json"
    path.write_text(json.dumps(archive))
    return path


def test_the_class_rule_on_a_small_archive(tmp_path: Path) -> None:
    road_map = read_av2_map_archive(_archive(tmp_path))
    lat, lon, _zone = CITY_ORIGINS["PIT"]
    assert road_map.crs == "EPSG:32617" and road_map.origin_lonlat_deg == (lon, lat)
    origin = Projector("EPSG:32617").xy_m_from_lonlat(np.array([[lon, lat]]))[0]
    by_cat = {c: [e.xy_m - origin for e in road_map.elements.elements if e.category is c] for c in Category}
    # dividers: the shared dashed line once; the two solid pieces chained into one 90 m line; NONE is not paint
    lengths = sorted(round(shapely.LineString(xy).length, 6) for xy in by_cat[Category.DIVIDER])
    assert lengths == [50.0, 90.0]
    # boundaries: the two areas unioned; the outline is cut where it runs on the map's extent (all of it here)
    assert by_cat[Category.BOUNDARY] == []
    # the crossing: edges against each other still give a simple 3 m x 9 m quadrilateral
    [crossing] = by_cat[Category.PED_CROSSING]
    assert shapely.Polygon(crossing).is_valid and shapely.Polygon(crossing).area == pytest.approx(27.0, abs=TOL_M)
    # lanes: centre lines and the successor link
    lanes = {la.lane_id: la for la in road_map.lanes}
    np.testing.assert_allclose(lanes[1].centerline_xy_m - origin, [[0, 1.75], [50, 1.75]], atol=TOL_M)
    assert lanes[1].successors == (3,) and lanes[2].successors == ()


def test_an_island_inside_the_drivable_area_is_a_boundary_and_the_crop_is_not(tmp_path: Path) -> None:
    """Two C-shaped areas around a 20 m x 10 m island: their union has the island as a hole, whose
    outline is a road edge; the outer outline runs on the map's extent (the archive's crop)."""
    path = _archive(tmp_path)
    archive = json.loads(path.read_text())
    left = _pts((0, 0), (50, 0), (50, 10), (40, 10), (40, 20), (50, 20), (50, 30), (0, 30))
    right = _pts((50, 0), (100, 0), (100, 30), (50, 30), (50, 20), (60, 20), (60, 10), (50, 10))
    archive["drivable_areas"] = {"5": {"id": 5, "area_boundary": left}, "6": {"id": 6, "area_boundary": right}}
    path.write_text(json.dumps(archive))
    boundaries = [e for e in read_av2_map_archive(path).elements.elements if e.category is Category.BOUNDARY]
    assert [round(shapely.LineString(e.xy_m).length, 6) for e in boundaries] == [60.0]


def test_the_city_comes_from_the_file_name_or_is_named(tmp_path: Path) -> None:
    assert city_of("log_map_archive_x____WDC_city_77.json") == "WDC"
    with pytest.raises(ValueError, match="no AV2 city code"):
        city_of(tmp_path / "map.json")
    path = _archive(tmp_path)
    renamed = path.rename(tmp_path / "map.json")
    assert load_road_map(f"av2:MIA:{renamed}").crs == "EPSG:32617"  # Miami is zone 17 too
    assert load_road_map(f"av2:ATX:{renamed}").crs == "EPSG:32614"
    with pytest.raises(ValueError, match="not an Argoverse 2 map archive"):
        (tmp_path / "other.json").write_text("{}")
        read_av2_map_archive(tmp_path / "other.json", "PIT")


@pytest.mark.shared_data
@pytest.mark.skipif(not PITTSBURGH.exists(), reason="../shared/data is not available")
def test_the_pittsburgh_archive() -> None:
    """The real map: counts with the default rule (docs/ground-truth.md, "Argoverse 2")."""
    road_map = load_road_map(str(PITTSBURGH))  # sniffed as an AV2 archive
    counts = {c: sum(e.category is c for e in road_map.elements.elements) for c in Category}
    assert counts == {Category.PED_CROSSING: 11, Category.DIVIDER: 21, Category.BOUNDARY: 14}
    assert road_map.crs == "EPSG:32617" and len(road_map.lanes) == 163
    xy = np.concatenate([e.xy_m for e in road_map.elements.elements])
    lon, lat = Projector("EPSG:32617").lonlat_from_xy_m(xy.mean(axis=0, keepdims=True))[0]
    assert -80.1 < lon < -79.9 and 40.4 < lat < 40.5  # Pittsburgh
    gt, projector = load_ground_truth(PITTSBURGH)
    assert projector.crs == "EPSG:32617" and len(gt.elements) == sum(counts.values())
