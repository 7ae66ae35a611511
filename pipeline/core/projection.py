"""The one module that owns projection: WGS84 lon/lat <-> the region's metric CRS <-> ego frames.

Frames:
    * ``lonlat_deg``: WGS84 (EPSG:4326) longitude, latitude in degrees (always lon first).
    * ``xy_m``: the region's metric CRS (a UTM zone unless configured), metres, x east-ish,
      y north-ish along the *grid*, which is rotated from true north by the meridian convergence
      and scaled by the point scale factor.
    * ``points_ego_m``: a vehicle frame, metres, x forward, y left, origin at the pose, on the
      ground (true metres, not grid metres).

The CRS is chosen once per region (:func:`utm_crs_for_lonlat`) and passed on; each pyproj
``Transformer`` is built once per :class:`Projector`.

``world_from_ego`` uses the projection's local Jacobian at each pose, estimated by central
differences through the same transformer, so that meridian convergence (0.44 deg in Karlsruhe)
and the UTM scale factor (up to 4e-4) are both honoured; over 60 m the linearisation error is
below a millimetre (tested against ``pyproj.Geod``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cached_property

import numpy as np
import pyproj
import shapely

from pipeline.core.elements import FloatArray, MapElement, element_geometry
from pipeline.core.geometry import Affine2D, hole_free_pieces, wrap_360
from pipeline.core.tours import GeoTour, LonLatElement, Pose, SensorRange, Tour, WorldTour, utc_ns

WGS84 = "EPSG:4326"
#: Web mercator (EPSG:3857): the CRS of map tiles (the review page's vector tiles).
WEB_MERCATOR = "EPSG:3857"
#: Default buffer around a georeferenced tour's elements that makes its footprint, metres.
GEO_FOOTPRINT_BUFFER_M = 15.0
#: Half-width of the central difference used for the Jacobian, degrees (about 1 m).
_JACOBIAN_STEP_DEG = 1e-5


def utm_crs_for_lonlat(lon_deg: float, lat_deg: float) -> str:
    """The WGS84 / UTM zone CRS (``EPSG:326zz`` north, ``EPSG:327zz`` south) for a point.

    Honours the Norway (32V) and Svalbard (31X-37X) exceptions. Raises ``ValueError`` outside
    UTM's latitude range [-80, 84], where a CRS must be configured explicitly.
    """
    if not (-80.0 <= lat_deg <= 84.0):
        raise ValueError(f"latitude {lat_deg} is outside UTM's range [-80, 84]: configure a CRS")
    lon = ((lon_deg + 180.0) % 360.0) - 180.0
    zone = int((lon + 180.0) // 6.0) + 1
    if 56.0 <= lat_deg < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    if 72.0 <= lat_deg <= 84.0 and lon >= 0.0:
        if lon < 9.0:
            zone = 31
        elif lon < 21.0:
            zone = 33
        elif lon < 33.0:
            zone = 35
        elif lon < 42.0:
            zone = 37
    zone = min(zone, 60)
    return f"EPSG:{32600 + zone if lat_deg >= 0 else 32700 + zone}"


class Projector:
    """Projection between WGS84 and one metric CRS; build one per region and pass it on."""

    def __init__(self, crs: str) -> None:
        self.crs = str(pyproj.CRS.from_user_input(crs).to_string())
        self._metric_from_lonlat = pyproj.Transformer.from_crs(WGS84, self.crs, always_xy=True)
        self._lonlat_from_metric = pyproj.Transformer.from_crs(self.crs, WGS84, always_xy=True)

    @classmethod
    def for_lonlat(cls, lon_deg: float, lat_deg: float) -> Projector:
        """A projector in the UTM zone of a point (the region's representative location)."""
        return cls(utm_crs_for_lonlat(lon_deg, lat_deg))

    @cached_property
    def geod(self) -> pyproj.Geod:
        """The ellipsoid of the CRS (for geodesic checks and distances)."""
        return pyproj.CRS.from_user_input(self.crs).get_geod() or pyproj.Geod(ellps="WGS84")

    def xy_m_from_lonlat(self, lonlat_deg: FloatArray) -> FloatArray:
        """(N, 2) lon/lat degrees -> (N, 2) metric CRS metres."""
        pts = np.asarray(lonlat_deg, dtype=np.float64).reshape(-1, 2)
        x, y = self._metric_from_lonlat.transform(pts[:, 0], pts[:, 1])
        return np.column_stack([x, y])

    def lonlat_from_xy_m(self, xy_m: FloatArray) -> FloatArray:
        """(N, 2) metric CRS metres -> (N, 2) lon/lat degrees."""
        pts = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        lon, lat = self._lonlat_from_metric.transform(pts[:, 0], pts[:, 1])
        return np.column_stack([lon, lat])

    def grid_from_enu(self, lonlat_deg: FloatArray) -> FloatArray:
        """(N, 2, 2) Jacobians d(xy_m)/d(east_m, north_m) of the projection at N points.

        Columns are the grid images of a true-east and a true-north metre; they carry both the
        meridian convergence and the point scale factor.
        """
        pts = np.asarray(lonlat_deg, dtype=np.float64).reshape(-1, 2)
        lon, lat = pts[:, 0], pts[:, 1]
        h = _JACOBIAN_STEP_DEG
        lons = np.concatenate([lon + h, lon - h, lon, lon])
        lats = np.concatenate([lat, lat, lat + h, lat - h])
        x, y = self._metric_from_lonlat.transform(lons, lats)
        n = len(pts)
        dxy_dlon = np.column_stack([x[:n] - x[n : 2 * n], y[:n] - y[n : 2 * n]]) / (2 * h)
        dxy_dlat = np.column_stack([x[2 * n : 3 * n] - x[3 * n :], y[2 * n : 3 * n] - y[3 * n :]]) / (2 * h)
        # metres per degree of the ellipsoid at each latitude (east along the parallel, north along
        # the meridian), from the radii of curvature.
        geod = self.geod
        a, f = geod.a, geod.f
        e2 = f * (2 - f)
        sin_lat = np.sin(np.radians(lat))
        w = np.sqrt(1 - e2 * sin_lat**2)
        n_radius = a / w
        m_radius = a * (1 - e2) / w**3
        east_m_per_deg = np.radians(1.0) * n_radius * np.cos(np.radians(lat))
        north_m_per_deg = np.radians(1.0) * m_radius
        jac = np.empty((n, 2, 2))
        jac[:, :, 0] = dxy_dlon / east_m_per_deg[:, None]
        jac[:, :, 1] = dxy_dlat / north_m_per_deg[:, None]
        return jac

    def convergence_deg(self, lon_deg: float, lat_deg: float) -> float:
        """Meridian convergence: grid bearing of true north, degrees clockwise from grid north."""
        jac = self.grid_from_enu(np.array([[lon_deg, lat_deg]]))[0]
        north_x, north_y = jac[0, 1], jac[1, 1]
        return math.degrees(math.atan2(north_x, north_y))

    def world_from_ego(self, poses: Sequence[Pose] | FloatArray) -> Affine2D:
        """Affine maps ego -> metric CRS for N poses: ``xy_m = linear @ points_ego_m + translation``.

        Args:
            poses: a sequence of :class:`~pipeline.core.tours.Pose` or an (N, 3) array of
                (lon_deg, lat_deg, heading_deg).

        Returns:
            N maps (``linear`` (N, 2, 2), ``translation`` (N, 2): the poses in CRS metres).
        """
        arr = _pose_array(poses)
        t = self.xy_m_from_lonlat(arr[:, :2])
        jac = self.grid_from_enu(arr[:, :2])
        h = np.radians(arr[:, 2])
        # ENU images of the ego axes: forward = (sin h, cos h), left = (-cos h, sin h).
        enu_from_ego = np.empty((len(arr), 2, 2))
        enu_from_ego[:, 0, 0] = np.sin(h)
        enu_from_ego[:, 1, 0] = np.cos(h)
        enu_from_ego[:, 0, 1] = -np.cos(h)
        enu_from_ego[:, 1, 1] = np.sin(h)
        return Affine2D(jac @ enu_from_ego, t)

    def ego_from_world(self, poses: Sequence[Pose] | FloatArray) -> Affine2D:
        """The inverse of :meth:`world_from_ego`: metric CRS -> ego for N poses."""
        return self.world_from_ego(poses).inverse()

    def pose_from_xy_yaw(self, xy_m: FloatArray, heading_grid_deg: FloatArray) -> FloatArray:
        """(N, 3) (lon, lat, true heading) from metric positions and *grid* bearings (degrees).

        Used by simulators that drive in the metric CRS and must report WGS84 poses.
        """
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        lonlat = self.lonlat_from_xy_m(xy)
        jac = self.grid_from_enu(lonlat)
        conv = np.degrees(np.arctan2(jac[:, 0, 1], jac[:, 1, 1]))
        heading_true = wrap_360(np.asarray(heading_grid_deg, dtype=np.float64) - conv)
        return np.column_stack([lonlat, heading_true])


def _pose_array(poses: Sequence[Pose] | FloatArray) -> FloatArray:
    if isinstance(poses, np.ndarray):
        return poses.reshape(-1, 3).astype(np.float64)
    return np.array([[p.lon_deg, p.lat_deg, p.heading_deg] for p in poses], dtype=np.float64).reshape(-1, 3)


# --------------------------------------------------------------------------------------------
# Tours into the region's CRS
# --------------------------------------------------------------------------------------------


def project_to_world(
    tour: Tour | GeoTour,
    projector: Projector,
    *,
    sensor: SensorRange | None = None,
    footprint_buffer_m: float = GEO_FOOTPRINT_BUFFER_M,
) -> WorldTour:
    """A tour in the projector's metric CRS, with the area it sensed (one batched transform).

    A :class:`~pipeline.core.tours.Tour` (ego-frame elements, one pose per frame): every frame's
    elements mapped by its pose's ``world_from_ego``; footprints are each frame's ``sensor`` box;
    the trajectory is the poses' positions.

    A :class:`~pipeline.core.tours.GeoTour` (lon/lat elements, no poses): footprint is the union
    of all elements (crossings as areas, polylines as lines) buffered by ``footprint_buffer_m``
    CRS metres (grid metres; they differ from ground metres by the UTM scale factor, < 0.1 %),
    returned as hole-free (K, 2) outlines without the closing repeat. A union with holes (e.g. a
    block ringed by roads) is cut into hole-free pieces along north-south lines through each
    hole, so that "inside any outline" keeps the holes unsensed. ``trajectory_xy_m`` is empty.
    """
    if isinstance(tour, Tour):
        return _project_tour(tour, projector, sensor or SensorRange())
    return _project_geo_tour(tour, projector, footprint_buffer_m)


def lonlat_elements_to_xy_m(elements: Sequence[LonLatElement], projector: Projector) -> list[MapElement]:
    """Project lon/lat elements into the projector's CRS metres (one batched transform)."""
    if not elements:
        return []
    sizes = np.array([len(e.lonlat_deg) for e in elements])
    xy_m = projector.xy_m_from_lonlat(np.concatenate([e.lonlat_deg for e in elements]))
    chunks = np.split(xy_m, np.cumsum(sizes)[:-1])
    return [MapElement(e.category, np.ascontiguousarray(xy), e.score) for e, xy in zip(elements, chunks, strict=True)]


def _project_tour(tour: Tour, projector: Projector, sensor: SensorRange) -> WorldTour:
    if not tour.frames:
        return WorldTour(tour.tour_id, projector.crs, [])
    world_from_ego = projector.world_from_ego([f.pose for f in tour.frames])
    elements: list[MapElement] = []
    footprints: list[FloatArray] = []
    box_ego_m = sensor.box_ego_m()
    for i, frame in enumerate(tour.frames):
        frame_world_from_ego = world_from_ego[i]
        elements.extend(e.transformed(frame_world_from_ego.apply(e.xy_m)) for e in frame.elements)
        footprints.append(frame_world_from_ego.apply(box_ego_m))
    started_ns = utc_ns(tour.started_at) or tour.frames[0].timestamp_ns
    return WorldTour(tour.tour_id, projector.crs, elements, footprints, world_from_ego.translation.copy(), started_ns)


def _project_geo_tour(tour: GeoTour, projector: Projector, footprint_buffer_m: float) -> WorldTour:
    elements = lonlat_elements_to_xy_m(tour.elements, projector)
    if not elements:
        return WorldTour(tour.tour_id, projector.crs, [])
    geoms = [element_geometry(e) for e in elements]
    sensed = shapely.union_all(shapely.buffer(np.array(geoms, dtype=object), footprint_buffer_m))
    footprints = [
        shapely.get_coordinates(piece.exterior)[:-1]
        for polygon in shapely.get_parts(sensed)
        if isinstance(polygon, shapely.Polygon) and not polygon.is_empty
        for piece in hole_free_pieces(polygon)
    ]
    return WorldTour(tour.tour_id, projector.crs, elements, footprints, started_ns=utc_ns(tour.started_at))
