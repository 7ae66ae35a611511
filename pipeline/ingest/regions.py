"""Regions of the service (cities): each has its own metric CRS and tile grid, chosen once, and a
lon/lat box; this module decides which region a tour belongs to.

Frames: positions are lon/lat degrees (WGS 84); a tour's positions are its poses (a
:class:`~pipeline.core.tours.Tour`) or its element vertices (a :class:`~pipeline.core.tours.GeoTour`).

Assignment rule (:func:`assign_region`), applied to every tour at ingest:

1. Each position belongs to at most one region: the first region whose box contains it, with
   configured cities before auto-created zone regions (a city inside a zone is the more specific
   answer), then in creation order.
2. The tour goes, whole, to the region holding most of its positions; a tie goes to the region
   created first. A tour is never split: its pose correction is one rigid transform, and a
   tour's few kilometres past a box edge project well enough in the neighbouring CRS. Its
   observations beyond the box are kept in that region's grid.
3. A tour none of whose positions lies in a region gets a new region for its UTM zone
   (:func:`auto_region`) when the database allows auto-created regions (the default), and is
   rejected with :func:`no_region_reason` otherwise.

Assignment happens once, at ingest: configuring a city later does not move tours already stored.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyproj

from pipeline.core.elements import FloatArray
from pipeline.core.projection import utm_crs_for_lonlat
from pipeline.core.tours import GeoTour, Tour

#: Margin added around a CRS's area of use for an auto-created region's box, degrees: beyond
#: it, UTM distortion is no longer negligible for map production.
AREA_OF_USE_MARGIN_DEG = 1.0
#: Longest region name and CRS text, characters (the database columns are this wide).
MAX_REGION_NAME_LENGTH = 100
#: A region name: letters, digits, ``_``, ``-`` and ``.``, starting with a letter or a digit. It
#: goes into file names (``export`` writes ``OUT.<region>.geojson``), event resources
#: (``gnmap.region.<name>``) and tables, so nothing that is a path, a separator or markup.
REGION_NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
MAX_CRS_LENGTH = 40


@dataclass(frozen=True, slots=True)
class RegionSpec:
    """A region: its CRS (chosen once), its lon/lat box (lon_min, lat_min, lon_max, lat_max), and
    whether it was created automatically for a UTM zone (else an operator configured it)."""

    name: str
    crs: str
    lonlat_bounds_deg: tuple[float, float, float, float]
    auto_created: bool = False

    def contains(self, lonlat_deg: FloatArray) -> np.ndarray:
        """(N,) bool: which of the (N, 2) positions lie in the box (edges included)."""
        lo_lon, lo_lat, hi_lon, hi_lat = self.lonlat_bounds_deg
        pts = np.asarray(lonlat_deg, dtype=np.float64).reshape(-1, 2)
        return (pts[:, 0] >= lo_lon) & (pts[:, 0] <= hi_lon) & (pts[:, 1] >= lo_lat) & (pts[:, 1] <= hi_lat)


def utm_zone_name(lon_deg: float, lat_deg: float) -> str:
    """``utm32n``, ``utm18s``: the name of an auto-created region, after the position's UTM zone."""
    code = int(utm_crs_for_lonlat(lon_deg, lat_deg).removeprefix("EPSG:"))
    return f"utm{code % 100}{'n' if code < 32700 else 's'}"


def region_for_first_tour(name: str, lon_deg: float, lat_deg: float, crs: str | None = None) -> RegionSpec:
    """An auto-created region: its CRS from configuration or the first tour's first position.

    The extent is the CRS's area of use (a UTM zone: 6 deg of longitude) grown by
    :data:`AREA_OF_USE_MARGIN_DEG`.
    """
    crs = crs or utm_crs_for_lonlat(lon_deg, lat_deg)
    area = pyproj.CRS.from_user_input(crs).area_of_use
    if area is None:  # a custom CRS: 3 deg around the first tour
        bounds = (lon_deg - 3.0, lat_deg - 3.0, lon_deg + 3.0, lat_deg + 3.0)
    else:
        m = AREA_OF_USE_MARGIN_DEG
        bounds = (area.west - m, area.south - m, area.east + m, area.north + m)
    return RegionSpec(name, crs, bounds, auto_created=True)


def auto_region(lon_deg: float, lat_deg: float, taken: Sequence[str], crs: str | None = None) -> RegionSpec:
    """The region created for a tour that lies in none: named after its UTM zone (``utm32n``), a
    ``-2``, ``-3``... suffix when an operator already took that name."""
    base = utm_zone_name(lon_deg, lat_deg)
    name, n = base, 1
    while name in taken:
        n += 1
        name = f"{base}-{n}"
    return region_for_first_tour(name, lon_deg, lat_deg, crs)


def check_region_name(name: str) -> None:
    """Raises ``ValueError`` unless ``name`` is 1 to :data:`MAX_REGION_NAME_LENGTH` characters of
    :data:`REGION_NAME_PATTERN`."""
    if len(name) > MAX_REGION_NAME_LENGTH or not REGION_NAME_PATTERN.fullmatch(name):
        shown = name if len(name) <= 40 and name.isprintable() else f"{name[:40]!r}... ({len(name)} characters)"
        raise ValueError(
            f"region name {shown}: 1-{MAX_REGION_NAME_LENGTH} letters, digits, '_', '-' or '.',"
            " starting with a letter or a digit"
        )


def configured_region(
    name: str, lonlat_bounds_deg: tuple[float, float, float, float], crs: str | None = None
) -> RegionSpec:
    """A city an operator configures: its box, and its CRS (default: the UTM zone of the box centre).

    Raises ``ValueError`` for an unknown CRS, an empty or inverted box, or one outside lon
    [-180, 180], lat [-90, 90].
    """
    lo_lon, lo_lat, hi_lon, hi_lat = (float(v) for v in lonlat_bounds_deg)
    if not name.strip():
        raise ValueError("a region needs a name")
    check_region_name(name)
    if not (-180.0 <= lo_lon < hi_lon <= 180.0 and -90.0 <= lo_lat < hi_lat <= 90.0):
        raise ValueError(
            f"bbox {lonlat_bounds_deg} must be LON_MIN LAT_MIN LON_MAX LAT_MAX with min < max,"
            " lon in [-180, 180] and lat in [-90, 90]"
        )
    crs = check_crs(crs or utm_crs_for_lonlat((lo_lon + hi_lon) / 2.0, (lo_lat + hi_lat) / 2.0))
    return RegionSpec(name, crs, (lo_lon, lo_lat, hi_lon, hi_lat), auto_created=False)


def check_crs(crs: str) -> str:
    """``crs`` if it is a code pyproj knows that fits the database column; ``ValueError`` otherwise."""
    if len(crs) > MAX_CRS_LENGTH:
        raise ValueError(f"a CRS is given by a code such as 'EPSG:32632' (at most {MAX_CRS_LENGTH} characters)")
    try:
        pyproj.CRS.from_user_input(crs)  # before anything is stored
    except pyproj.exceptions.CRSError as exc:
        raise ValueError(f"unknown CRS {crs!r}: {exc}") from exc
    return crs


def tour_positions_deg(tour: Tour | GeoTour) -> FloatArray:
    """(N, 2) lon/lat degrees: a pose tour's poses, a georeferenced tour's element vertices."""
    if isinstance(tour, Tour):
        return np.array([[f.pose.lon_deg, f.pose.lat_deg] for f in tour.frames], dtype=np.float64).reshape(-1, 2)
    if not tour.elements:
        return np.zeros((0, 2))
    return np.concatenate([np.asarray(e.lonlat_deg, dtype=np.float64) for e in tour.elements])


def first_position(tour: Tour | GeoTour) -> tuple[float, float] | None:
    """(lon, lat) of a tour's first pose or first vertex, ``None`` if it has none."""
    pts = tour_positions_deg(tour)
    return (float(pts[0, 0]), float(pts[0, 1])) if len(pts) else None


def assign_region(lonlat_deg: FloatArray, regions: Sequence[RegionSpec]) -> RegionSpec | None:
    """The region a tour with these (N, 2) positions belongs to (the module's rule, steps 1-2);
    ``None`` when no position lies in any region. ``regions`` are in creation order."""
    pts = np.asarray(lonlat_deg, dtype=np.float64).reshape(-1, 2)
    if not regions or len(pts) == 0:
        return None
    # priority: configured cities first, then creation order (a stable sort keeps it)
    ranked = sorted(range(len(regions)), key=lambda i: regions[i].auto_created)
    owner = np.full(len(pts), -1)
    for i in ranked:
        owner[(owner < 0) & regions[i].contains(pts)] = i
    counts = np.bincount(owner[owner >= 0], minlength=len(regions))
    if counts.sum() == 0:
        return None
    return regions[int(np.argmax(counts))]  # argmax: the first maximum, i.e. the region created first


def no_region_reason(lonlat_deg: FloatArray, regions: Sequence[RegionSpec]) -> str:
    """Why a tour in no region is rejected when auto-created regions are disabled."""
    pts = np.asarray(lonlat_deg, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return "the tour has no frames or elements: it falls in no region"
    names = ", ".join(repr(r.name) for r in regions) or "none configured"
    return (
        f"no position of the tour lies in a region (first at ({pts[0, 0]:.5f}, {pts[0, 1]:.5f}); regions:"
        f" {names}) and auto-created regions are disabled: configure its city with `gnmap regions add`"
    )
