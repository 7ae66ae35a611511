"""A ground-truth road map: the three element categories plus the lanes a vehicle can drive.

Everything is in one region's metric CRS (``crs``), metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.core.elements import FloatArray, VectorMap


@dataclass(frozen=True, slots=True)
class Lane:
    """A drivable lane.

    Attributes:
        lane_id: unique within the map.
        centerline_xy_m: (N, 2) centre line in driving direction, CRS metres, N >= 2.
        successors: ids of lanes a vehicle may continue into at the end of this one.
    """

    lane_id: int
    centerline_xy_m: FloatArray
    successors: tuple[int, ...] = ()


@dataclass(slots=True)
class RoadMap:
    """Ground truth for simulation and evaluation.

    Attributes:
        name: label for reports (e.g. ``"karlsruhe-A"``, ``"procedural-seed7"``).
        elements: the ground-truth elements (``elements.crs`` is the region's CRS).
        lanes: the drivable lane graph (may be empty for a map one cannot drive).
        origin_lonlat_deg: a representative (lon, lat) of the region.
    """

    name: str
    elements: VectorMap
    lanes: list[Lane] = field(default_factory=list)
    origin_lonlat_deg: tuple[float, float] = (0.0, 0.0)

    @property
    def crs(self) -> str:
        return self.elements.crs
