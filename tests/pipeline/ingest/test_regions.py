"""Regions (pipeline/ingest/regions.py): the CRS chosen from the first tour and the lon/lat box tours must
fall in. Tolerance 1e-9 deg on positions."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.ingest.regions import RegionSpec, first_position, outside_region, region_for_first_tour
from tests.pipeline.ingest.tour_samples import geo_tour, pose_tour

KARLSRUHE = (8.40, 49.01)  # lon, lat degrees: UTM zone 32N


def test_region_takes_the_utm_zone_of_the_first_tour_grown_by_one_degree() -> None:
    region = region_for_first_tour("ka", *KARLSRUHE)
    assert region == RegionSpec("ka", "EPSG:32632", region.lonlat_bounds_deg)
    lo_lon, lo_lat, hi_lon, hi_lat = region.lonlat_bounds_deg
    np.testing.assert_allclose([lo_lon, hi_lon], [6.0 - 1.0, 12.0 + 1.0], atol=1e-9)  # zone 32: 6..12 deg E
    assert lo_lat < KARLSRUHE[1] < hi_lat


def test_configured_crs_wins_and_a_crs_without_area_of_use_gets_three_degrees() -> None:
    assert region_for_first_tour("ka", *KARLSRUHE, crs="EPSG:25832").crs == "EPSG:25832"
    custom = "+proj=tmerc +lat_0=49 +lon_0=8.4 +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    region = region_for_first_tour("local", *KARLSRUHE, crs=custom)
    np.testing.assert_allclose(region.lonlat_bounds_deg, (5.40, 46.01, 11.40, 52.01), atol=1e-9)


def test_first_position_of_both_tour_kinds_and_of_empty_tours() -> None:
    assert first_position(pose_tour((8.4, 49.0), (8.5, 49.1))) == (8.4, 49.0)
    assert first_position(geo_tour((8.41, 49.02), (8.42, 49.03))) == pytest.approx((8.41, 49.02), abs=1e-9)
    assert first_position(pose_tour()) is None
    assert first_position(geo_tour()) is None


def test_outside_region_names_the_first_position_outside_the_box() -> None:
    region = region_for_first_tour("ka", *KARLSRUHE)
    assert outside_region(pose_tour((8.4, 49.0), (12.9, 49.0)), region) is None  # inside the 1 deg margin
    reason = outside_region(pose_tour((8.4, 49.0), (14.5, 49.0)), region)
    assert reason is not None and "(14.50000, 49.00000)" in reason and "'ka'" in reason and "EPSG:32632" in reason
    assert outside_region(geo_tour((8.4, 49.0), (8.4, 49.1)), region) is None
    assert outside_region(geo_tour((8.4, 49.0), (15.0, 49.0)), region) is not None
    for empty in (pose_tour(), geo_tour()):
        assert "no frames or elements" in (outside_region(empty, region) or "")
