"""Tours: what one vehicle drive reports (``gnmap-tour/1``), and the same tour in world frame.

A :class:`Tour` is validated input (see :mod:`pipeline.ingest.gnmap_tour`); its frame elements are in
that frame's ego frame (``points_ego_m``: x forward, y left, metres, origin at the pose).
A :class:`WorldTour` is the tour projected into the region's metric CRS
(:func:`pipeline.core.projection.project_to_world`), with the area the vehicle sensed (its
footprint), ready for tiling and rasterisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import numpy as np

from pipeline.core.elements import Category, FloatArray, MapElement

TOUR_FORMAT = "gnmap-tour/1"


@dataclass(frozen=True, slots=True)
class SensorRange:
    """The ego-frame box an onboard model perceives (MapTR's 60 m x 30 m by default).

    Used to build a tour's footprint: the area where absence of an element is evidence.
    """

    x_min_m: float = -30.0
    x_max_m: float = 30.0
    y_min_m: float = -15.0
    y_max_m: float = 15.0

    def box_ego_m(self) -> FloatArray:
        """(4, 2) corners of the box in the ego frame, counter-clockwise."""
        return np.array(
            [
                [self.x_min_m, self.y_min_m],
                [self.x_max_m, self.y_min_m],
                [self.x_max_m, self.y_max_m],
                [self.x_min_m, self.y_max_m],
            ]
        )


@dataclass(frozen=True, slots=True)
class Pose:
    """A vehicle pose in WGS84.

    Attributes:
        lon_deg, lat_deg: position, degrees.
        heading_deg: compass bearing of the ego x axis, clockwise from TRUE north, [0, 360).
    """

    lon_deg: float
    lat_deg: float
    heading_deg: float


@dataclass(frozen=True, slots=True)
class Frame:
    """One frame: a pose and the elements perceived around it (``xy_m`` = ``points_ego_m``)."""

    timestamp_ns: int
    pose: Pose
    elements: tuple[MapElement, ...]


@dataclass(frozen=True, slots=True)
class Tour:
    """A validated ``gnmap-tour/1`` record."""

    tour_id: str
    vehicle_id: str
    started_at: str
    frames: tuple[Frame, ...]


@dataclass(frozen=True, slots=True)
class LonLatElement:
    """A map element in WGS84.

    Attributes:
        category: what it is.
        lonlat_deg: (N, 2) float64 longitude, latitude in degrees (lon first); a ``ped_crossing``
            outline without the repeated first vertex (N >= 3), a polyline otherwise (N >= 2).
        score: confidence in [0, 1].
    """

    category: Category
    lonlat_deg: FloatArray
    score: float = 1.0


@dataclass(frozen=True, slots=True)
class GeoTour:
    """A tour delivered already georeferenced (GeoJSON features sharing a ``tour_id``).

    It has no poses: its footprint is derived from its elements (:func:`pipeline.core.projection.project_to_world`).

    Attributes:
        tour_id: the tour's id.
        vehicle_id: the ``vehicle_id`` property of its features, ``""`` when absent.
        started_at: the ``started_at`` property of its features, ``""`` when absent.
        elements: the elements in lon/lat degrees, in feature order (multi-geometries split).
    """

    tour_id: str
    vehicle_id: str
    started_at: str
    elements: tuple[LonLatElement, ...]


@dataclass(slots=True)
class WorldTour:
    """A tour in the region's metric CRS.

    Attributes:
        tour_id: the tour's id.
        crs: the metric CRS of every ``xy_m`` here.
        elements: elements in CRS metres (frames merged; duplicates across frames are kept).
        footprints_xy_m: polygons (K, 2) the vehicle sensed, CRS metres.
        trajectory_xy_m: (F, 2) pose positions in CRS metres, in frame order.
        started_ns: when the tour started, UTC ns since the epoch; 0 when unknown (a GeoJSON tour
            without ``started_at``). Time-aware fusion (:mod:`pipeline.change`) orders tours by it.
    """

    tour_id: str
    crs: str
    elements: list[MapElement]
    footprints_xy_m: list[FloatArray] = field(default_factory=list)
    trajectory_xy_m: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    started_ns: int = 0


def utc_ns(text: str) -> int:
    """ISO 8601 date-time (``Z`` or an offset; naive means UTC) -> integer ns since the epoch,
    to the microsecond (Python's ``datetime``); ``""`` -> 0, the unknown time."""
    if not text:
        return 0
    dt = datetime.fromisoformat(text.replace("Z", "+00:00"))
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    delta = dt - datetime(1970, 1, 1, tzinfo=UTC)
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


def utc_text(ns: int) -> str:
    """Integer ns since the epoch -> ``YYYY-MM-DDTHH:MM:SS.mmmZ`` (milliseconds, truncated)."""
    dt = datetime(1970, 1, 1, tzinfo=UTC) + timedelta(microseconds=ns // 1000)
    return dt.isoformat(timespec="milliseconds").replace("+00:00", "Z")
