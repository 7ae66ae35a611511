"""Map elements: the three categories GNMap produces and the small dataclasses that carry them.

Frames: a :class:`MapElement` stores its vertices in *one* metric frame, named by the container
that holds it (``points_ego_m`` inside a tour frame, ``xy_m`` in the region's metric CRS for a
:class:`VectorMap`). Validation happens at the boundaries (file readers); inside the pipeline
the types are trusted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import numpy.typing as npt
import shapely

FloatArray = npt.NDArray[np.float64]


class Category(StrEnum):
    """Element categories; the value is the public string used in every file format."""

    PED_CROSSING = "ped_crossing"
    DIVIDER = "divider"
    BOUNDARY = "boundary"

    @property
    def class_index(self) -> int:
        """Index in the model's class axis (0 is background)."""
        return CLASS_INDEX[self]

    @property
    def is_polygon(self) -> bool:
        """Crossings are closed outlines; dividers and boundaries are polylines."""
        return self is Category.PED_CROSSING


#: The fixed order of categories in every raster channel axis and every table.
CATEGORIES: tuple[Category, ...] = (Category.PED_CROSSING, Category.DIVIDER, Category.BOUNDARY)
#: Model class indices: 0 = background, then :data:`CATEGORIES` in order.
CLASS_INDEX: dict[Category, int] = {c: i + 1 for i, c in enumerate(CATEGORIES)}
NUM_CLASSES = len(CATEGORIES) + 1


@dataclass(frozen=True, slots=True)
class MapElement:
    """One vectorized element.

    Attributes:
        category: what it is.
        xy_m: (N, 2) float64 vertices in metres in the frame of the containing object. A
            ``ped_crossing`` is a closed outline stored *without* the repeated first vertex
            (N >= 3); dividers and boundaries are open polylines (N >= 2).
        score: detection confidence in [0, 1] (1.0 for ground truth). A fused element's score
            is the calibrated confidence when its method has a confidence model
            (:mod:`pipeline.fusion.confidence`), else the mean class probability along it.
        n_tours: for a fused element, the tours whose own raster drew it (0 when not counted:
            ground truth, a tour's own elements).
        n_sensed: for a fused element, the tours whose footprint covered it, drawn or not.
    """

    category: Category
    xy_m: FloatArray
    score: float = 1.0
    n_tours: int = 0
    n_sensed: int = 0

    def transformed(self, xy_m: FloatArray) -> MapElement:
        """The same element with new vertices (e.g. after a frame change, or a clipped part)."""
        return MapElement(self.category, xy_m, self.score, self.n_tours, self.n_sensed)

    def with_evidence(self, score: float, n_tours: int, n_sensed: int) -> MapElement:
        """The same geometry with a new score and support counts."""
        return MapElement(self.category, self.xy_m, score, n_tours, n_sensed)


@dataclass(slots=True)
class VectorMap:
    """A set of elements in one region's metric CRS (e.g. ``EPSG:32632``), metres.

    Attributes:
        crs: the region's metric CRS as an authority string; all ``xy_m`` are in it.
        elements: the elements.
        name: a human-readable label for reports.
    """

    crs: str
    elements: list[MapElement] = field(default_factory=list)
    name: str = ""

    def of(self, category: Category) -> list[MapElement]:
        """Elements of one category."""
        return [e for e in self.elements if e.category is category]

    def bounds_xy_m(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) over all vertices; raises ``ValueError`` when empty."""
        if not self.elements:
            raise ValueError("empty map has no bounds")
        pts = np.concatenate([e.xy_m for e in self.elements])
        return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())


def closed_ring(xy_m: FloatArray) -> FloatArray:
    """(N, 2) outline -> (N+1, 2) ring that repeats the first vertex."""
    return np.concatenate([xy_m, xy_m[:1]], axis=0)


def element_geometry(e: MapElement) -> shapely.Geometry:
    """The element as shapely geometry in its own frame: Polygon for crossings, else LineString."""
    return shapely.Polygon(e.xy_m) if e.category.is_polygon else shapely.LineString(e.xy_m)


def element_polyline(e: MapElement) -> FloatArray:
    """Vertices to draw: the closed ring for crossings, the polyline otherwise."""
    return closed_ring(e.xy_m) if e.category.is_polygon else e.xy_m
