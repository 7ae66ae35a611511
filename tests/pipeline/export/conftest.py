"""A sample release shared by the export tests: two features per category near Karlsruhe (EPSG:32632)."""

from __future__ import annotations

import numpy as np

from pipeline.core.elements import Category, MapElement
from pipeline.core.projection import Projector
from pipeline.export.features import ExportFeature

LON, LAT = 8.4197, 49.0043
PROJECTOR = Projector.for_lonlat(LON, LAT)
CRS = PROJECTOR.crs  # EPSG:32632
SRS_ID = 32632
X0, Y0 = PROJECTOR.xy_m_from_lonlat(np.array([[LON, LAT]]))[0]
ORIGIN = np.array([X0, Y0])

CCW_BOX = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 4.0], [0.0, 4.0]])
CW_BOX = CCW_BOX[::-1] + np.array([20.0, 5.0])


def release(release_id: int = 7) -> list[ExportFeature]:
    """Two features per category in EPSG:32632 metres near Karlsruhe (one crossing clockwise)."""
    elements = [
        MapElement(Category.PED_CROSSING, CCW_BOX + ORIGIN),
        MapElement(Category.DIVIDER, np.array([[0.0, 0.0], [25.123456789, 0.5], [50.0, 3.25]]) + ORIGIN),
        MapElement(Category.PED_CROSSING, CW_BOX + ORIGIN),
        MapElement(Category.BOUNDARY, np.array([[-3.0, -7.0], [60.0, -7.5]]) + ORIGIN),
        MapElement(Category.DIVIDER, np.array([[0.0, 10.0], [40.0, 11.0]]) + ORIGIN),
        MapElement(Category.BOUNDARY, np.array([[-3.0, 20.0], [30.0, 21.0], [61.0, 22.5]]) + ORIGIN),
    ]
    return [
        ExportFeature(f"f-{i}", e, release_id, n_tours=i + 1, confidence=round(0.5 + 0.08 * i, 2))
        for i, e in enumerate(elements)
    ]
