"""Projection of a validated tour into the region CRS, for the service's ingest."""

from __future__ import annotations

from pipeline.projection import Projector
from pipeline.tour_format import GeoTour, project_geo_tour
from pipeline.tours import Tour, WorldTour, project_tour


def world_tour(tour: Tour | GeoTour, projector: Projector) -> WorldTour:
    """Project a validated tour (pose-based or georeferenced) into the region CRS."""
    return project_tour(tour, projector) if isinstance(tour, Tour) else project_geo_tour(tour, projector)
