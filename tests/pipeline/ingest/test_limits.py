"""Plausibility limits (issue 13, item 3): each one rejects what breaks it and names itself."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.elements import Category
from pipeline.ingest.errors import TourFormatError
from pipeline.ingest.gnmap_tour import parse_tour
from pipeline.ingest.limits import DEFAULT_LIMITS, InputLimits
from pipeline.ingest.reader import iter_tour_file
from tests.pipeline.ingest.tour_samples import LAT, LON, geo_feature, make_tour


def _geo_file(tmp_path: Path, geometry: dict, category: str) -> Path:  # type: ignore[type-arg]
    path = tmp_path / "g.json"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [geo_feature("g1", category, geometry)]}))
    return path


def test_the_385_byte_tour_with_a_3_km_crossing_is_rejected_by_name(tmp_path: Path) -> None:
    d = 0.027  # about 3 km of latitude
    ring = [[LON, LAT], [LON + 1e-4, LAT], [LON + 1e-4, LAT + d], [LON, LAT + d], [LON, LAT]]
    path = _geo_file(tmp_path, {"type": "Polygon", "coordinates": [ring]}, "ped_crossing")
    assert path.stat().st_size < 400
    [err] = list(iter_tour_file(path))
    assert isinstance(err, TourFormatError) and err.tour_id == "g1"
    assert "max_crossing_extent_m = 100 m" in err.reason and "2985" in err.reason


def test_a_60_km_two_point_divider_is_rejected_by_name(tmp_path: Path) -> None:
    path = _geo_file(tmp_path, {"type": "LineString", "coordinates": [[LON, LAT], [LON + 0.82, LAT]]}, "divider")
    [err] = list(iter_tour_file(path))
    assert isinstance(err, TourFormatError) and "max_line_extent_m = 1000 m" in err.reason


def test_a_long_line_passes_when_the_operator_raises_the_limit(tmp_path: Path) -> None:
    path = _geo_file(tmp_path, {"type": "LineString", "coordinates": [[LON, LAT], [LON + 0.02, LAT]]}, "boundary")
    assert isinstance(next(iter(iter_tour_file(path))), TourFormatError)  # 1.46 km
    raised = DEFAULT_LIMITS.with_overrides(["max_line_extent_m=2000"])
    assert not isinstance(next(iter(iter_tour_file(path, raised))), TourFormatError)


def test_too_many_elements_in_a_frame_and_points_in_an_element() -> None:
    crowded = make_tour(n_frames=1)
    crowded["frames"][0]["elements"] *= 400  # 1,200 elements
    with pytest.raises(TourFormatError, match="max_elements_per_frame = 1000") as info:
        parse_tour(crowded)
    assert info.value.frame_index == 0
    dense = make_tour(n_frames=1)
    xs = np.linspace(-50.0, 50.0, 10_001)
    dense["frames"][0]["elements"][0]["points_ego_m"] = np.column_stack([xs, np.zeros_like(xs)]).tolist()
    with pytest.raises(TourFormatError, match="max_points_per_element = 10000") as info:
        parse_tour(dense)
    assert (info.value.frame_index, info.value.element_index) == (0, 0)


def test_extent_in_lonlat_is_metres_on_the_ground() -> None:
    limits = InputLimits(max_line_extent_m=100.0)
    lat = 60.0  # a degree of longitude is half as long as at the equator
    east_90m = 90.0 / (111_320.0 * np.cos(np.radians(lat)))
    limits.check_element(Category.DIVIDER, np.array([[10.0, lat], [10.0 + east_90m, lat]]), lonlat=True)
    with pytest.raises(ValueError, match=r"extends 109\.8 m"):
        limits.check_element(Category.DIVIDER, np.array([[10.0, lat], [10.0 + 1.22 * east_90m, lat]]), lonlat=True)


@pytest.mark.parametrize(
    ("assignment", "message"),
    [("max_tiles=5", "NAME one of"), ("max_tiles_per_tour", "NAME=VALUE"), ("max_tiles_per_tour=x", "not a number")],
)
def test_bad_overrides_are_refused(assignment: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        DEFAULT_LIMITS.with_overrides([assignment])
    with pytest.raises(ValueError, match="must be positive"):
        DEFAULT_LIMITS.with_overrides(["max_tiles_per_tour=0"])


def test_a_tour_spread_over_the_earth_is_rejected_by_name() -> None:
    positions = np.array([[LON, LAT], [LON + 1e-3, LAT], [-170.0, 0.0]])  # one element 10,000 km away
    with pytest.raises(ValueError, match="max_tour_extent_m = 100000 m"):
        DEFAULT_LIMITS.check_tour_extent(positions)
    DEFAULT_LIMITS.check_tour_extent(positions[:2])
