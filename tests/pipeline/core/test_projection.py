"""Tests for pipeline.core.projection against pyproj.Geod geodesics (the ground truth for ego metres)."""

from __future__ import annotations

import numpy as np
import pyproj
import pytest
import shapely

from pipeline.core.projection import Projector, project_to_world, utm_crs_for_lonlat
from pipeline.core.tours import GeoTour, Pose
from pipeline.ingest.geojson_tours import parse_geo_tours
from tests.pipeline.ingest.tour_samples import LAT, LON, geo_collection

GEOD = pyproj.Geod(ellps="WGS84")

#: (label, lon, lat, CRS or None for the point's own UTM zone)
PLACES: list[tuple[str, float, float, str | None]] = [
    ("karlsruhe", 8.4197, 49.0043, None),
    ("pittsburgh", -79.99, 40.44, None),
    ("sydney", 151.2093, -33.8688, None),
    ("tromso", 18.9553, 69.6492, None),
    ("bergen_32V", 5.3221, 60.3913, None),  # Norway exception: zone 32, far west of its meridian
    ("zone_edge_inside", 11.999, 48.0, None),  # 3 deg east of zone 32's central meridian
    ("zone_edge_outside", 12.4, 48.0, "EPSG:32632"),  # a region CRS used just past its zone
    ("quito_equator", -78.4678, -0.1807, None),
    ("svalbard", 15.6, 78.22, None),
]
PLACE_IDS = [p[0] for p in PLACES]


def _projector(lon: float, lat: float, crs: str | None) -> Projector:
    return Projector(crs) if crs else Projector.for_lonlat(lon, lat)


def _ego_ring() -> np.ndarray:
    """(K, 2) ego points up to 60 m away in all directions (x forward, y left)."""
    angles = np.radians(np.arange(0.0, 360.0, 15.0))
    radii = np.array([0.5, 5.0, 20.0, 42.0, 60.0])
    a, r = np.meshgrid(angles, radii)
    return np.column_stack([(r * np.cos(a)).ravel(), (r * np.sin(a)).ravel()])


@pytest.mark.parametrize(("label", "lon", "lat", "crs"), PLACES, ids=PLACE_IDS)
@pytest.mark.parametrize("heading_deg", [0.0, 87.5, 180.0, 271.3, 359.99])
def test_world_from_ego_matches_geodesics(
    label: str, lon: float, lat: float, crs: str | None, heading_deg: float
) -> None:
    """An ego point is the geodesic from the pose with bearing heading - atan2(y, x); tolerance 2 cm."""
    projector = _projector(lon, lat, crs)
    ego = _ego_ring()
    got = projector.world_from_ego([Pose(lon, lat, heading_deg)])[0].apply(ego)
    dist_m = np.hypot(ego[:, 0], ego[:, 1])
    bearing_deg = heading_deg - np.degrees(np.arctan2(ego[:, 1], ego[:, 0]))
    lon2, lat2, _ = GEOD.fwd(np.full(len(ego), lon), np.full(len(ego), lat), bearing_deg, dist_m)
    expected = projector.xy_m_from_lonlat(np.column_stack([lon2, lat2]))
    err_m = np.hypot(*(got - expected).T)
    assert err_m.max() < 0.02, f"{label}: {err_m.max():.2e} m"
    # Also the true ground distance (no grid scale): ego metres are ground metres.
    back = projector.lonlat_from_xy_m(got)
    _, _, ground_m = GEOD.inv(np.full(len(ego), lon), np.full(len(ego), lat), back[:, 0], back[:, 1])
    np.testing.assert_allclose(ground_m, dist_m, atol=0.02)


def test_world_from_ego_batched_array_equals_list() -> None:
    """Batched (N, 3) array input equals the list-of-Pose input; tolerance 1e-9 m."""
    poses = [Pose(8.4197, 49.0043, 10.0), Pose(8.4200, 49.0050, 200.0), Pose(8.43, 49.01, 359.0)]
    arr = np.array([[p.lon_deg, p.lat_deg, p.heading_deg] for p in poses])
    projector = Projector("EPSG:32632")
    from_list = projector.world_from_ego(poses)
    from_array = projector.world_from_ego(arr)
    assert from_list.linear.shape == (3, 2, 2) and from_list.translation.shape == (3, 2)
    np.testing.assert_allclose(from_list.linear, from_array.linear, atol=1e-12)
    np.testing.assert_allclose(from_list.translation, from_array.translation, atol=1e-9)


@pytest.mark.parametrize(("label", "lon", "lat", "crs"), PLACES, ids=PLACE_IDS)
def test_lonlat_xy_round_trip(label: str, lon: float, lat: float, crs: str | None) -> None:
    """lon/lat -> xy -> lon/lat -> xy reproduces the points to 1e-6 m (ground and grid)."""
    projector = _projector(lon, lat, crs)
    rng = np.random.default_rng(7)
    lonlat = np.column_stack([lon + rng.uniform(-0.01, 0.01, 50), lat + rng.uniform(-0.01, 0.01, 50)])
    xy = projector.xy_m_from_lonlat(lonlat)
    back = projector.lonlat_from_xy_m(xy)
    _, _, ground_m = GEOD.inv(lonlat[:, 0], lonlat[:, 1], back[:, 0], back[:, 1])
    assert np.max(ground_m) < 1e-6
    assert np.max(np.abs(projector.xy_m_from_lonlat(back) - xy)) < 1e-6


def test_round_trip_shapes_and_empty() -> None:
    projector = Projector("EPSG:32632")
    assert projector.xy_m_from_lonlat(np.zeros((0, 2))).shape == (0, 2)
    assert projector.lonlat_from_xy_m(np.zeros((0, 2))).shape == (0, 2)
    assert projector.xy_m_from_lonlat(np.array([8.4, 49.0])).shape == (1, 2)


@pytest.mark.parametrize(("label", "lon", "lat", "crs"), PLACES, ids=PLACE_IDS)
def test_ego_from_world_inverts_world_from_ego(label: str, lon: float, lat: float, crs: str | None) -> None:
    """Both directions compose to the identity; tolerance 1e-8 m (float64 ulp at 1e7 m northing is 2e-9 m)."""
    projector = _projector(lon, lat, crs)
    poses = np.array([[lon, lat, 12.0], [lon + 1e-4, lat - 1e-4, 300.0]])
    world_from_ego = projector.world_from_ego(poses)
    ego_from_world = projector.ego_from_world(poses)
    ego = _ego_ring()
    for i in range(len(poses)):
        world = world_from_ego[i].apply(ego)
        np.testing.assert_allclose(ego_from_world[i].apply(world), ego, rtol=0, atol=1e-8)
        np.testing.assert_allclose(ego_from_world.linear[i] @ world_from_ego.linear[i], np.eye(2), atol=1e-12)


@pytest.mark.parametrize(("label", "lon", "lat", "crs"), PLACES, ids=PLACE_IDS)
def test_convergence_matches_projected_north_geodesic(label: str, lon: float, lat: float, crs: str | None) -> None:
    """The grid bearing of a 50 m north-going geodesic equals the convergence; tolerance 1e-4 deg."""
    projector = _projector(lon, lat, crs)
    lon2, lat2, _ = GEOD.fwd(lon, lat, 0.0, 50.0)
    xy = projector.xy_m_from_lonlat(np.array([[lon, lat], [lon2, lat2]]))
    dx, dy = xy[1] - xy[0]
    expected_deg = np.degrees(np.arctan2(dx, dy))
    assert projector.convergence_deg(lon, lat) == pytest.approx(expected_deg, abs=1e-4)


def test_convergence_sign_and_magnitude_karlsruhe() -> None:
    """8.42E 49N is 0.58 deg west of zone 32's meridian: ~0.44 deg, true north points grid-east."""
    conv = Projector("EPSG:32632").convergence_deg(8.4197, 49.0043)
    approx = (9.0 - 8.4197) * np.sin(np.radians(49.0043))  # spherical first-order formula
    assert conv == pytest.approx(0.438, abs=0.002)
    assert conv == pytest.approx(approx, abs=0.002)
    assert Projector("EPSG:32632").convergence_deg(9.0, 49.0) == pytest.approx(0.0, abs=1e-6)  # on the meridian
    assert Projector("EPSG:32632").convergence_deg(9.6, 49.0) < 0.0  # east of it: the other way
    assert Projector("EPSG:32756").convergence_deg(151.2, -33.87) < 0.0  # south, west of 153E: negative too


def test_grid_from_enu_scale_factor() -> None:
    """On zone 32's central meridian the point scale factor is k0 = 0.9996 (tolerance 1e-6)."""
    jac = Projector("EPSG:32632").grid_from_enu(np.array([[9.0, 0.0], [9.0, 49.0]]))
    for j in jac:
        np.testing.assert_allclose(j, 0.9996 * np.eye(2), atol=1e-6)


def test_pose_from_xy_yaw_round_trip() -> None:
    """A grid heading becomes the true heading whose ego x axis points along that grid bearing."""
    projector = Projector("EPSG:32632")
    xy = projector.xy_m_from_lonlat(np.array([[8.4197, 49.0043], [8.5, 49.1]]))
    grid_heading = np.array([30.0, 0.1])
    poses = projector.pose_from_xy_yaw(xy, grid_heading)
    assert poses.shape == (2, 3)
    assert np.all((poses[:, 2] >= 0.0) & (poses[:, 2] < 360.0))
    world_from_ego = projector.world_from_ego(poses)
    np.testing.assert_allclose(world_from_ego.translation, xy, atol=1e-6)
    forward = world_from_ego.linear[:, :, 0]  # grid image of the ego x axis
    np.testing.assert_allclose(np.degrees(np.arctan2(forward[:, 0], forward[:, 1])), grid_heading, atol=1e-6)


@pytest.mark.parametrize(
    ("lon", "lat", "crs"),
    [
        (8.4197, 49.0043, "EPSG:32632"),
        (-79.99, 40.44, "EPSG:32617"),
        (151.2093, -33.8688, "EPSG:32756"),
        (18.9553, 69.6492, "EPSG:32634"),
        (0.0, 0.0, "EPSG:32631"),  # equator counts as north
        (-0.0001, -0.0001, "EPSG:32730"),
        (5.9999, 45.0, "EPSG:32631"),  # zone edge
        (6.0, 45.0, "EPSG:32632"),
        (-180.0, 10.0, "EPSG:32601"),
        (180.0, 10.0, "EPSG:32601"),  # wraps to -180
        (179.9999, -10.0, "EPSG:32760"),
        (190.0, 10.0, "EPSG:32602"),  # normalised longitude: 170W
        # Norway 32V: 56-64N, 3-12E is zone 32
        (5.3221, 60.3913, "EPSG:32632"),
        (3.0, 56.0, "EPSG:32632"),
        (2.99, 60.0, "EPSG:32631"),
        (5.0, 64.0, "EPSG:32631"),  # band W is normal again
        (5.0, 55.99, "EPSG:32631"),
        # Svalbard 72-84N: zones 31, 33, 35, 37 only
        (8.9, 78.0, "EPSG:32631"),
        (9.0, 78.0, "EPSG:32633"),
        (15.6, 78.22, "EPSG:32633"),
        (20.9, 78.0, "EPSG:32633"),
        (21.0, 78.0, "EPSG:32635"),
        (33.0, 80.0, "EPSG:32637"),
        (41.9, 80.0, "EPSG:32637"),
        (42.0, 80.0, "EPSG:32638"),
        (10.0, 71.99, "EPSG:32632"),  # below band X: normal
        (-20.0, 80.0, "EPSG:32627"),  # western hemisphere in band X: normal
        (10.0, 84.0, "EPSG:32633"),  # northern limit included
        (10.0, -80.0, "EPSG:32732"),  # southern limit included
    ],
)
def test_utm_crs_for_lonlat(lon: float, lat: float, crs: str) -> None:
    assert utm_crs_for_lonlat(lon, lat) == crs


@pytest.mark.parametrize(("lon", "lat"), [(0.0, 84.01), (10.0, 90.0), (0.0, -80.01), (170.0, -89.0)])
def test_utm_crs_polar_error(lon: float, lat: float) -> None:
    with pytest.raises(ValueError, match="outside UTM's range"):
        utm_crs_for_lonlat(lon, lat)


def test_projector_normalises_crs_and_for_lonlat() -> None:
    assert Projector("epsg:32632").crs == "EPSG:32632"
    assert Projector.for_lonlat(8.4197, 49.0043).crs == "EPSG:32632"
    with pytest.raises(pyproj.exceptions.CRSError):
        Projector("EPSG:999999")


def test_project_geo_tour_footprint() -> None:
    (g1,) = [r for r in parse_geo_tours(geo_collection()) if isinstance(r, GeoTour)]
    projector = Projector.for_lonlat(LON, LAT)
    world = project_to_world(g1, projector)
    assert world.crs == projector.crs == "EPSG:32632"
    assert world.trajectory_xy_m.shape == (0, 2)
    for e, w in zip(g1.elements, world.elements, strict=True):
        np.testing.assert_allclose(w.xy_m, projector.xy_m_from_lonlat(e.lonlat_deg), atol=1e-9)
    footprint = shapely.union_all([shapely.Polygon(p) for p in world.footprints_xy_m])
    for w in world.elements:
        geom = shapely.Polygon(w.xy_m) if w.category.is_polygon else shapely.LineString(w.xy_m)
        assert footprint.contains(geom.buffer(14.9))  # 15 m buffer, tolerance 0.1 m for arc segments
        assert not footprint.contains(geom.buffer(16.0))


def test_project_empty_geo_tour() -> None:
    world = project_to_world(GeoTour("e", "", "", ()), Projector("EPSG:32632"))
    assert world.elements == [] and world.footprints_xy_m == []
