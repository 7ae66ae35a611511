"""From world-frame tours to per-tile observation stacks (the fusion methods' input).

Each tour is rasterised on every tile its footprint touches (with halo): channels
ped_crossing, divider, boundary (lines ``line_width_px`` wide, crossings filled) and the footprint.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import shapely

from pipeline.core.elements import MapElement, element_polyline
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.tours import WorldTour
from pipeline.raster.draw import rasterize_footprint, rasterize_tile

#: Channels of a tour raster: the three categories (CATEGORIES order) then the footprint.
TOUR_CHANNELS: tuple[str, ...] = ("ped_crossing", "divider", "boundary", "footprint")
FOOTPRINT_CHANNEL = 3


@dataclass(slots=True)
class TileObservations:
    """Everything the tours saw of one tile.

    Attributes:
        key: the tile.
        rasters: (T, 4, H, W) ``uint8`` {0, 1}, one per tour, channels :data:`TOUR_CHANNELS`,
            ``H = W = grid.raster_size_px`` (tile plus halo).
        tour_ids: the T tours, in the same order (fusion must not depend on that order).
        elements: per tour, its elements (CRS metres) that touch the tile's halo raster.
        started_ns: (T,) ``int64`` each tour's start, UTC ns (0: unknown); empty when not given.
    """

    key: TileKey
    rasters: npt.NDArray[np.uint8]
    tour_ids: list[str]
    elements: list[list[MapElement]]
    started_ns: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def n_tours(self) -> int:
        return int(self.rasters.shape[0])

    def subset(self, idx: npt.NDArray[np.intp]) -> TileObservations:
        """The observations of the tours at positions ``idx`` (in that order)."""
        return TileObservations(
            self.key,
            self.rasters[idx],
            [self.tour_ids[i] for i in idx],
            [self.elements[i] for i in idx] if self.elements else [],
            self.started_ns[idx] if len(self.started_ns) else self.started_ns,
        )


@dataclass(frozen=True, slots=True)
class RasterConfig:
    """How tours are drawn for fusion.

    Attributes:
        line_width_px: width of divider and boundary lines (3 px = 0.6 m at 0.2 m/px).
        min_footprint_fraction: a tour counts as observing a tile only when its footprint covers at
            least this fraction of the tile proper.
    """

    line_width_px: int = 3
    min_footprint_fraction: float = 0.02


def tiles_of_tour(tour: WorldTour, grid: TileGrid) -> set[TileKey]:
    """Tiles whose halo raster the tour's footprint (or, lacking one, its elements) touches."""
    if tour.footprints_xy_m:
        return grid.keys_near_footprints(tour.footprints_xy_m, grid.halo_m)
    return grid.keys_near_elements(tour.elements, grid.halo_m)


def _bounds(polylines: Sequence[np.ndarray]) -> np.ndarray:
    """(N, 4) xmin, ymin, xmax, ymax of each (K, 2) array."""
    if not polylines:
        return np.zeros((0, 4))
    pts = np.concatenate(polylines)
    starts = np.cumsum([0] + [len(p) for p in polylines[:-1]])
    return np.column_stack(
        [
            np.minimum.reduceat(pts[:, 0], starts),
            np.minimum.reduceat(pts[:, 1], starts),
            np.maximum.reduceat(pts[:, 0], starts),
            np.maximum.reduceat(pts[:, 1], starts),
        ]
    )


@dataclass(slots=True)
class IndexedTour:
    """A world tour with the bounding boxes of its elements and footprints (built once per tour)."""

    tour: WorldTour
    element_bounds: np.ndarray
    footprint_bounds: np.ndarray

    @classmethod
    def of(cls, tour: WorldTour) -> IndexedTour:
        return cls(tour, _bounds([element_polyline(e) for e in tour.elements]), _bounds(tour.footprints_xy_m))

    def elements_in(self, box: tuple[float, float, float, float]) -> list[MapElement]:
        """Elements whose geometry meets the box (bounding-box prefilter, exact test after)."""
        hit = np.flatnonzero(_overlaps(self.element_bounds, box))
        if len(hit) == 0:
            return []
        cand = [self.tour.elements[i] for i in hit]
        lines = [element_polyline(e) for e in cand]
        geoms = shapely.linestrings(
            np.concatenate(lines), indices=np.repeat(np.arange(len(lines)), [len(p) for p in lines])
        )
        exact = shapely.intersects(geoms, shapely.box(*box))
        return [e for e, h in zip(cand, exact, strict=True) if h]

    def footprints_in(self, box: tuple[float, float, float, float]) -> list[np.ndarray]:
        return [self.tour.footprints_xy_m[i] for i in np.flatnonzero(_overlaps(self.footprint_bounds, box))]


def _overlaps(bounds: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
    return (bounds[:, 0] <= box[2]) & (bounds[:, 2] >= box[0]) & (bounds[:, 1] <= box[3]) & (bounds[:, 3] >= box[1])


def observe_tile(
    tours: Sequence[WorldTour | IndexedTour], key: TileKey, grid: TileGrid, config: RasterConfig | None = None
) -> TileObservations:
    """Rasterise the given tours on one tile; tours that do not really observe it are dropped."""
    config = config or RasterConfig()
    size = grid.raster_size_px
    box = grid.bounds_xy_m(key, with_halo=True)
    rasters: list[np.ndarray] = []
    ids: list[str] = []
    elems: list[list[MapElement]] = []
    started: list[int] = []
    h = grid.halo_px
    min_px = config.min_footprint_fraction * grid.tile_size_px**2
    for item in tours:
        indexed = item if isinstance(item, IndexedTour) else IndexedTour.of(item)
        tour = indexed.tour
        footprint = None
        if tour.footprints_xy_m:
            footprint = rasterize_footprint(indexed.footprints_in(box), grid, key)
            if footprint[h : size - h, h : size - h].sum() < min_px:
                continue
        near = indexed.elements_in(box)
        raster = np.zeros((4, size, size), dtype=np.uint8)
        raster[:FOOTPRINT_CHANNEL] = rasterize_tile(near, grid, key, line_width_px=config.line_width_px)
        raster[FOOTPRINT_CHANNEL] = footprint if footprint is not None else 1
        rasters.append(raster)
        ids.append(tour.tour_id)
        elems.append(near)
        started.append(tour.started_ns)
    stack = np.stack(rasters) if rasters else np.zeros((0, 4, size, size), dtype=np.uint8)
    return TileObservations(key, stack, ids, elems, np.array(started, dtype=np.int64))


def tours_by_tile(tours: Iterable[WorldTour], grid: TileGrid) -> dict[TileKey, list[IndexedTour]]:
    """Index tours by the tiles they touch."""
    index: dict[TileKey, list[IndexedTour]] = defaultdict(list)
    for tour in tours:
        indexed = IndexedTour.of(tour)
        for key in tiles_of_tour(tour, grid):
            index[key].append(indexed)
    return dict(index)
