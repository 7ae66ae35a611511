"""Tours shared by the ingest tests (and the projection test): ``gnmap-tour/1`` records, GeoJSON
tours, and small tours of both kinds built directly. Positions are lon/lat degrees around Karlsruhe."""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

from pipeline.core.elements import Category, MapElement
from pipeline.core.tours import Frame, GeoTour, LonLatElement, Pose, Tour

KARLSRUHE = (8.41970, 49.00430)


DEFAULT_TOUR_ID = "veh042-20261201T0815Z"


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:8]


def make_tour(tour_id: str = DEFAULT_TOUR_ID, n_frames: int = 4) -> dict[str, Any]:
    """A valid canonical record (every element has a score, no duplicate points). Its vehicle
    follows from its id, so that two sample tours of different ids are two tours, not one tour
    resubmitted under another id (a duplicate, which ingest counts once)."""
    frames = []
    for i in range(n_frames):
        frames.append(
            {
                "timestamp_ns": 1764576900000000000 + i * 100_000_000,
                "pose": {"lon": KARLSRUHE[0] + i * 1e-5, "lat": KARLSRUHE[1], "heading_deg": 87.5},
                "elements": [
                    {"category": "divider", "points_ego_m": [[-20.0, 1.75], [0.0, 1.8], [20.0, 1.85]], "score": 0.87},
                    {"category": "boundary", "points_ego_m": [[-25.0, -5.5], [25.0, -5.4]], "score": 1.0},
                    {
                        "category": "ped_crossing",
                        "points_ego_m": [[5.0, -4.0], [9.0, -4.0], [9.0, 4.0], [5.0, 4.0]],
                        "score": 0.5,
                    },
                ],
            }
        )
    return {
        "format": "gnmap-tour/1",
        "tour_id": tour_id,
        "vehicle_id": "veh042"
        if tour_id == DEFAULT_TOUR_ID
        else "veh-" + hashlib.sha256(tour_id.encode()).hexdigest()[:8],
        "started_at": "2026-12-01T08:15:00Z",
        "frames": frames,
    }


def assert_same_tour(a: Tour, b: Tour) -> None:
    assert (a.tour_id, a.vehicle_id, a.started_at, len(a.frames)) == (
        b.tour_id,
        b.vehicle_id,
        b.started_at,
        len(b.frames),
    )
    for fa, fb in zip(a.frames, b.frames, strict=True):
        assert fa.timestamp_ns == fb.timestamp_ns
        assert fa.pose == fb.pose
        assert len(fa.elements) == len(fb.elements)
        for ea, eb in zip(fa.elements, fb.elements, strict=True):
            assert ea.category is eb.category
            assert ea.score == eb.score
            np.testing.assert_array_equal(ea.xy_m, eb.xy_m)  # exact: floats survive JSON


def geo_feature(tour_id: str | None, category: str, geometry: dict[str, Any], **props: Any) -> dict[str, Any]:
    """A GeoJSON Feature with a ``category``, an optional ``tour_id`` and further properties."""
    properties = {"category": category, **props}
    if tour_id is not None:
        properties["tour_id"] = tour_id
    return {"type": "Feature", "geometry": geometry, "properties": properties}


def lonlat_square(lon: float, lat: float, d: float) -> list[list[float]]:
    """A closed square ring of side ``d`` degrees from its south-west corner."""
    return [[lon, lat], [lon + d, lat], [lon + d, lat + d], [lon, lat + d], [lon, lat]]


LON, LAT = KARLSRUHE


def geo_collection() -> dict[str, Any]:
    """Tour g1 (a line, a MultiLineString with altitudes, a MultiPolygon), tour g2 with a self-intersecting
    crossing, and a feature without ``tour_id``."""
    line = {"type": "LineString", "coordinates": [[LON, LAT], [LON + 4e-4, LAT]]}
    multi = {
        "type": "MultiLineString",
        "coordinates": [
            [[LON, LAT + 1e-4], [LON + 4e-4, LAT + 1e-4]],
            [[LON, LAT + 2e-4, 109.0], [LON + 4e-4, LAT + 2e-4, 110.0]],
        ],
    }
    polys = {
        "type": "MultiPolygon",
        "coordinates": [[lonlat_square(LON, LAT, 5e-5)], [lonlat_square(LON + 2e-4, LAT, 5e-5)]],
    }
    bad_poly = {
        "type": "Polygon",
        "coordinates": [[[LON, LAT], [LON + 1e-4, LAT + 1e-4], [LON + 1e-4, LAT], [LON, LAT + 1e-4]]],
    }
    return {
        "type": "FeatureCollection",
        "features": [
            geo_feature("g1", "divider", line, score=0.9, vehicle_id="veh1"),
            geo_feature("g2", "boundary", line),
            geo_feature("g1", "boundary", multi, confidence=0.4),
            geo_feature("g1", "ped_crossing", polys),
            geo_feature("g2", "ped_crossing", bad_poly),
            geo_feature(None, "divider", line),
        ],
    }


def pose_tour(*lonlat_deg: tuple[float, float]) -> Tour:
    """A pose-based tour with one frame (and one short divider) per position."""
    line = MapElement(Category.DIVIDER, np.array([[0.0, 0.0], [5.0, 0.0]]))
    frames = tuple(Frame(1_000 * i, Pose(lon, lat, 90.0), (line,)) for i, (lon, lat) in enumerate(lonlat_deg))
    return Tour("tour-1", "car-1", "2025-01-02T03:04:05Z", frames)


def geo_tour(*lonlat_deg: tuple[float, float]) -> GeoTour:
    """A georeferenced tour with one boundary through the positions (none without positions)."""
    elements = (LonLatElement(Category.BOUNDARY, np.array(lonlat_deg, dtype=np.float64)),) if lonlat_deg else ()
    return GeoTour("geo-1", "car-2", "2025-01-02T03:04:05Z", elements)
