"""Regions of the service: the CRS chosen once from the first tour, and the lon/lat box every tour
must fall in, read per format (pose-based :class:`~pipeline.core.tours.Tour` or georeferenced
:class:`~pipeline.core.tours.GeoTour`).

Frames: positions are lon/lat degrees (WGS 84).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyproj

from pipeline.core.projection import utm_crs_for_lonlat
from pipeline.core.tours import GeoTour, Tour


@dataclass(frozen=True, slots=True)
class RegionSpec:
    """A region: its CRS (chosen once) and the lon/lat box tours must fall in."""

    name: str
    crs: str
    lonlat_bounds_deg: tuple[float, float, float, float]


def region_for_first_tour(name: str, lon_deg: float, lat_deg: float, crs: str | None = None) -> RegionSpec:
    """Choose a region's CRS once, from configuration or the first tour's first position.

    The extent is the CRS's area of use (a UTM zone: 6 deg of longitude) grown by 1 deg, beyond
    which UTM distortion is no longer negligible for map production.
    """
    crs = crs or utm_crs_for_lonlat(lon_deg, lat_deg)
    area = pyproj.CRS.from_user_input(crs).area_of_use
    if area is None:  # a custom CRS: 3 deg around the first tour
        bounds = (lon_deg - 3.0, lat_deg - 3.0, lon_deg + 3.0, lat_deg + 3.0)
    else:
        bounds = (area.west - 1.0, area.south - 1.0, area.east + 1.0, area.north + 1.0)
    return RegionSpec(name, crs, bounds)


def first_position(tour: Tour | GeoTour) -> tuple[float, float] | None:
    """(lon, lat) of a tour's first pose or first vertex, ``None`` if it has none."""
    if isinstance(tour, Tour):
        return (tour.frames[0].pose.lon_deg, tour.frames[0].pose.lat_deg) if tour.frames else None
    return tuple(tour.elements[0].lonlat_deg[0]) if tour.elements else None  # type: ignore[return-value]


def outside_region(tour: Tour | GeoTour, region: RegionSpec) -> str | None:
    """A reason when any position of the tour lies outside the region's lon/lat box."""
    if isinstance(tour, Tour):
        pts = np.array([[f.pose.lon_deg, f.pose.lat_deg] for f in tour.frames]).reshape(-1, 2)
    else:
        pts = np.concatenate([e.lonlat_deg for e in tour.elements]) if tour.elements else np.zeros((0, 2))
    if len(pts) == 0:
        return "the tour has no frames or elements: it falls in no tile of the region"
    lo_lon, lo_lat, hi_lon, hi_lat = region.lonlat_bounds_deg
    out = (pts[:, 0] < lo_lon) | (pts[:, 0] > hi_lon) | (pts[:, 1] < lo_lat) | (pts[:, 1] > hi_lat)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        return (
            f"position ({pts[i, 0]:.5f}, {pts[i, 1]:.5f}) falls in no tile of region {region.name!r} "
            f"({region.crs}, lon {lo_lon:.1f}..{hi_lon:.1f}, lat {lo_lat:.1f}..{hi_lat:.1f})"
        )
    return None
