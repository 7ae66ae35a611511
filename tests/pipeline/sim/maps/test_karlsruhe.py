"""Tests for pipeline/sim/maps/karlsruhe.py: the patch split (on the hand-written map of
``conftest.py``), the train/test split, and the Karlsruhe example map itself (``shared_data``,
skipped when the file cannot be located)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from pipeline.core.elements import Category
from pipeline.core.projection import Projector
from pipeline.sim.maps.karlsruhe import (
    KARLSRUHE_PATCH_CENTRES_LONLAT,
    KARLSRUHE_TEST_PATCHES,
    KARLSRUHE_TRAIN_PATCHES,
    load_karlsruhe,
    load_karlsruhe_patches,
    split_patches,
)
from pipeline.sim.maps.lanelet2 import read_lanelet2_osm, road_map_from_osm_xml
from pipeline.sim.maps.real_maps import KARLSRUHE, locate_real_map
from pipeline.sim.maps.road_map import RoadMap
from tests.pipeline.sim.maps.conftest import CRS, X0, Y0, line_length_m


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


def test_split_patches_of_an_empty_map() -> None:
    empty = road_map_from_osm_xml("<osm version='0.6'/>", Projector(CRS))
    assert split_patches(empty) == {}


def test_load_karlsruhe_rejects_unknown_split() -> None:
    with pytest.raises(ValueError, match="unknown split"):
        load_karlsruhe("validation")
    assert set(KARLSRUHE_TEST_PATCHES).isdisjoint(KARLSRUHE_TRAIN_PATCHES)
    assert set(KARLSRUHE_TEST_PATCHES) | set(KARLSRUHE_TRAIN_PATCHES) == set(KARLSRUHE_PATCH_CENTRES_LONLAT)


def test_unknown_split_is_refused_before_any_file_is_read(isolated: Path) -> None:
    with pytest.raises(ValueError, match="unknown split"):
        load_karlsruhe("validation", data_dir=isolated / "nowhere")


# ----------------------------------------------------------------------------------------------
# The Karlsruhe example map (shared data)
# ----------------------------------------------------------------------------------------------


def _karlsruhe_path() -> Path | None:
    try:
        return locate_real_map(KARLSRUHE)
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
    return load_karlsruhe_patches()


def _total_length(road_map: RoadMap, category: Category) -> float:
    return sum(line_length_m(e.xy_m) for e in road_map.elements.of(category))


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
    assert all(len(lane.centerline_xy_m) >= 2 and line_length_m(lane.centerline_xy_m) > 0.5 for lane in lanes)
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
    test = load_karlsruhe("test")
    train = load_karlsruhe("train")
    assert [m.name for m in test] == ["karlsruhe-A"]
    assert [m.name for m in train] == ["karlsruhe-B", "karlsruhe-C", "karlsruhe-D"]
