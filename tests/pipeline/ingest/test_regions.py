"""Regions (pipeline/ingest/regions.py): auto-created zone regions, configured cities, and the rule
that assigns a tour to one region by its positions. Tolerance 1e-9 deg on positions."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.ingest.regions import (
    RegionSpec,
    assign_region,
    auto_region,
    configured_region,
    first_position,
    no_region_reason,
    region_for_first_tour,
    tour_positions_deg,
    utm_zone_name,
)
from tests.pipeline.ingest.tour_samples import geo_tour, pose_tour

KARLSRUHE = (8.40, 49.01)  # lon, lat degrees: UTM zone 32N
#: two configured cities side by side in zone 32N, meeting at lon 8.5 (edges included in both)
WEST = RegionSpec("west", "EPSG:32632", (8.3, 48.9, 8.5, 49.1))
EAST = RegionSpec("east", "EPSG:32632", (8.5, 48.9, 8.7, 49.1))


def test_region_takes_the_utm_zone_of_the_first_tour_grown_by_one_degree() -> None:
    region = region_for_first_tour("ka", *KARLSRUHE)
    assert region == RegionSpec("ka", "EPSG:32632", region.lonlat_bounds_deg, auto_created=True)
    lo_lon, lo_lat, hi_lon, hi_lat = region.lonlat_bounds_deg
    np.testing.assert_allclose([lo_lon, hi_lon], [6.0 - 1.0, 12.0 + 1.0], atol=1e-9)  # zone 32: 6..12 deg E
    assert lo_lat < KARLSRUHE[1] < hi_lat


def test_configured_crs_wins_and_a_crs_without_area_of_use_gets_three_degrees() -> None:
    assert region_for_first_tour("ka", *KARLSRUHE, crs="EPSG:25832").crs == "EPSG:25832"
    custom = "+proj=tmerc +lat_0=49 +lon_0=8.4 +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    region = region_for_first_tour("local", *KARLSRUHE, crs=custom)
    np.testing.assert_allclose(region.lonlat_bounds_deg, (5.40, 46.01, 11.40, 52.01), atol=1e-9)


def test_auto_regions_are_named_after_their_utm_zone() -> None:
    assert utm_zone_name(*KARLSRUHE) == "utm32n"
    assert utm_zone_name(13.40, 52.52) == "utm33n"  # Berlin
    assert utm_zone_name(-73.98, -40.0) == "utm18s"
    assert utm_zone_name(5.3, 60.4) == "utm32n"  # Bergen: Norway's 32V exception
    made = auto_region(13.40, 52.52, ["default", "west"])
    assert (made.name, made.crs, made.auto_created) == ("utm33n", "EPSG:32633", True)
    assert auto_region(13.40, 52.52, ["utm33n", "utm33n-2"]).name == "utm33n-3"  # name taken by an operator


def test_configured_city_gets_its_box_and_the_zone_of_its_centre() -> None:
    city = configured_region("karlsruhe", (8.3, 48.9, 8.5, 49.1))
    assert city == RegionSpec("karlsruhe", "EPSG:32632", (8.3, 48.9, 8.5, 49.1), auto_created=False)
    assert configured_region("ka", (8.3, 48.9, 8.5, 49.1), crs="EPSG:25832").crs == "EPSG:25832"
    # a box straddling zones 32/33 (12 deg E) takes the zone of its centre
    assert configured_region("straddle", (11.0, 48.0, 13.4, 49.0)).crs == "EPSG:32633"
    for bad in ((8.5, 48.9, 8.3, 49.1), (8.3, 49.1, 8.5, 49.1), (-190.0, 0.0, 1.0, 1.0), (0.0, 80.0, 1.0, 95.0)):
        with pytest.raises(ValueError, match="bbox"):
            configured_region("bad", bad)
    with pytest.raises(ValueError, match="name"):
        configured_region(" ", (8.3, 48.9, 8.5, 49.1))
    with pytest.raises(ValueError, match="unknown CRS"):
        configured_region("ka", (8.3, 48.9, 8.5, 49.1), crs="EPSG:999999")


def test_positions_of_both_tour_kinds_and_of_empty_tours() -> None:
    assert first_position(pose_tour((8.4, 49.0), (8.5, 49.1))) == (8.4, 49.0)
    assert first_position(geo_tour((8.41, 49.02), (8.42, 49.03))) == pytest.approx((8.41, 49.02), abs=1e-9)
    vertices = tour_positions_deg(geo_tour((8.41, 49.02), (8.42, 49.03)))
    np.testing.assert_allclose(vertices, [[8.41, 49.02], [8.42, 49.03]], atol=1e-9)
    assert first_position(pose_tour()) is None and first_position(geo_tour()) is None
    assert tour_positions_deg(pose_tour()).shape == (0, 2) and tour_positions_deg(geo_tour()).shape == (0, 2)


def test_a_tour_goes_to_the_region_holding_most_of_its_positions() -> None:
    three_west_two_east = [(8.40, 49.0), (8.45, 49.0), (8.49, 49.0), (8.55, 49.0), (8.60, 49.0)]
    assert assign_region(tour_positions_deg(pose_tour(*three_west_two_east)), [WEST, EAST]) == WEST
    assert assign_region(tour_positions_deg(pose_tour(*three_west_two_east)), [EAST, WEST]) == WEST  # not order
    one_west_two_east = [(8.40, 49.0), (8.55, 49.0), (8.60, 49.0)]
    assert assign_region(tour_positions_deg(geo_tour(*one_west_two_east)), [WEST, EAST]) == EAST
    # positions outside every region do not count: the tour still goes, whole, to a region
    mostly_nowhere = [(8.40, 49.0), (9.5, 49.0), (9.6, 49.0), (9.7, 49.0)]
    assert assign_region(np.array(mostly_nowhere), [WEST, EAST]) == WEST


def test_ties_go_to_the_region_created_first() -> None:
    two_and_two = np.array([(8.40, 49.0), (8.45, 49.0), (8.55, 49.0), (8.60, 49.0)])
    assert assign_region(two_and_two, [WEST, EAST]) == WEST
    assert assign_region(two_and_two, [EAST, WEST]) == EAST
    # a position on the shared edge counts once, for the region created first: 1 : 1, then 1 : 2
    assert assign_region(np.array([(8.5, 49.0), (8.6, 49.0)]), [WEST, EAST]) == WEST
    assert assign_region(np.array([(8.5, 49.0), (8.6, 49.0), (8.65, 49.0)]), [WEST, EAST]) == EAST


def test_configured_cities_win_over_the_zone_region_that_contains_them() -> None:
    zone = region_for_first_tour("default", *KARLSRUHE)  # auto-created first: lon 5..13
    in_both = np.array([(8.40, 49.0), (8.45, 49.0)])
    assert assign_region(in_both, [zone, WEST]) == WEST  # though the zone region is older
    # but a tour mostly outside the city, yet inside the zone, goes to the zone region
    mostly_zone = np.array([(8.40, 49.0), (9.5, 49.0), (9.6, 49.0)])
    assert assign_region(mostly_zone, [zone, WEST]) == zone


def test_a_tour_in_no_region_has_none_and_a_clear_reason() -> None:
    far = np.array([(-122.4, 37.8), (-122.41, 37.8)])
    assert assign_region(far, [WEST, EAST]) is None and assign_region(far, []) is None
    assert assign_region(np.zeros((0, 2)), [WEST]) is None
    reason = no_region_reason(far, [WEST, EAST])
    assert "(-122.40000, 37.80000)" in reason and "'west', 'east'" in reason and "gnmap regions add" in reason
    assert "none configured" in no_region_reason(far, [])
    assert "no frames or elements" in no_region_reason(np.zeros((0, 2)), [WEST])


@pytest.mark.parametrize("name", ["../../etc/x", "a|b", "a/b", ".hidden", "-flag", "two words", "x" * 101, "é"])
def test_region_names_are_a_safe_set(name: str) -> None:
    # a name goes into export file names, event resources and tables (#28 item 14)
    with pytest.raises(ValueError, match="region name"):
        configured_region(name, (8.3, 48.9, 8.5, 49.1))


def test_usual_region_names_pass() -> None:
    for name in ("karlsruhe", "utm32n", "San_Francisco-2026.v1", "7"):
        assert configured_region(name, (8.3, 48.9, 8.5, 49.1)).name == name
