"""The in-memory fusion path (pipeline/fusion/run.py) and the service's per-tile path
(pipeline/service.py) hand each method's class semantics to the vectorizer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pipeline.elements import Category, MapElement
from pipeline.fusion.base import FOOTPRINT_CHANNEL, TileObservations
from pipeline.fusion.run import fuse_tiles
from pipeline.raster import class_map
from pipeline.service import fuse_tiles_from_payloads
from pipeline.tiles import TileGrid, TileKey
from pipeline.tours import WorldTour

CRS = "EPSG:32632"
GRID = TileGrid(CRS)
KEY = TileKey(CRS, 10, 20)
X0, Y0, X1, Y1 = GRID.bounds_xy_m(KEY)


@dataclass
class OneClassPerPixel:
    """A stand-in for the softmax model: the class map of the first tour, one-hot."""

    exclusive_classes: bool
    name: str = "one-class"

    def fuse(self, tile: TileObservations, grid: TileGrid) -> npt.NDArray[np.float32]:
        classes = class_map(tile.rasters[0, :FOOTPRINT_CHANNEL])
        return np.eye(4, dtype=np.float32)[classes].transpose(2, 0, 1)


def tour() -> WorldTour:
    """One tour sensing the whole tile: a crossing with a divider running through it."""
    crossing = np.array([[10, 10], [16, 10], [16, 14], [10, 14]], dtype=np.float64) + [X0, Y0]
    divider = np.array([[13, 2], [13, 40]], dtype=np.float64) + [X0, Y0]
    footprint = np.array([[X0, Y0], [X1, Y0], [X1, Y1], [X0, Y1]], dtype=np.float64)
    elements = [MapElement(Category.PED_CROSSING, crossing), MapElement(Category.DIVIDER, divider)]
    return WorldTour("t0", CRS, elements, [footprint])


def crossings(elements: list[MapElement]) -> int:
    return sum(e.category is Category.PED_CROSSING for e in elements)


def test_fuse_tiles_bridges_crossings_only_for_exclusive_classes() -> None:
    methods = {"exclusive": OneClassPerPixel(True), "independent": OneClassPerPixel(False)}
    fused = fuse_tiles([tour()], GRID, methods)
    assert KEY in fused.tiles
    assert crossings(fused.maps["exclusive"].elements) == 1
    assert crossings(fused.maps["independent"].elements) == 2  # the divider's slit splits it


def test_service_path_bridges_crossings_for_exclusive_classes() -> None:
    (exclusive,) = fuse_tiles_from_payloads([(KEY, [tour()])], GRID, OneClassPerPixel(True))
    (independent,) = fuse_tiles_from_payloads([(KEY, [tour()])], GRID, OneClassPerPixel(False))
    assert crossings(exclusive) == 1 and crossings(independent) == 2
