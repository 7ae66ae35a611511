"""Fuse world-frame tours into a vector map, tile by tile, with any fusion method.

This is the in-memory path shared by the benchmarks and the demo; the service's flows run the
same per-tile functions against the database.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely

from pipeline.elements import MapElement, VectorMap
from pipeline.fusion.base import FusionMethod, TileObservations, has_exclusive_classes
from pipeline.observations import RasterConfig, observe_tile, tours_by_tile
from pipeline.tiles import TileGrid, TileKey
from pipeline.tours import WorldTour
from pipeline.vectorize import VectorizeConfig, vectorize_raster, vectorize_tile


@dataclass(slots=True)
class FusedMaps:
    """Outputs of several methods over the same tiles.

    Attributes:
        maps: method label -> fused map (elements clipped to their tiles), CRS metres.
        single: tour id -> that tour's own vectorised map (the 'single' baseline), if requested.
        tiles: the tiles processed.
    """

    maps: dict[str, VectorMap]
    single: dict[str, VectorMap] = field(default_factory=dict)
    tiles: list[TileKey] = field(default_factory=list)


def fuse_tiles(
    tours: Sequence[WorldTour],
    grid: TileGrid,
    methods: Mapping[str, FusionMethod],
    *,
    with_single: bool = False,
    raster_config: RasterConfig | None = None,
    vectorize_config: VectorizeConfig | None = None,
    batch_size: int = 16,
    progress: Callable[[int, int], None] | None = None,
) -> FusedMaps:
    """Observe every tile the tours touch, fuse it with each method and vectorise the result.

    ``methods`` maps a unique label (a table row) to its method: two rows may run the same kind
    of method (e.g. two ONNX models, both named ``gnmap``). Methods exposing
    ``fuse_batch(list[TileObservations])`` (the ONNX model) get batches of ``batch_size`` tiles.
    """
    index = tours_by_tile(tours, grid)
    keys = sorted(index)
    out: dict[str, list[MapElement]] = {label: [] for label in methods}
    single: dict[str, list[MapElement]] = {t.tour_id: [] for t in tours} if with_single else {}
    for start in range(0, len(keys), batch_size):
        batch = [observe_tile(index[k], k, grid, raster_config) for k in keys[start : start + batch_size]]
        batch = [obs for obs in batch if obs.n_tours > 0]
        for label, method in methods.items():
            exclusive = has_exclusive_classes(method)
            for obs, probs in zip(batch, _fuse_all(method, batch, grid), strict=True):
                out[label].extend(vectorize_tile(probs, grid, obs.key, vectorize_config, exclusive_classes=exclusive))
        if with_single:
            for obs in batch:
                for i, tour_id in enumerate(obs.tour_ids):
                    single[tour_id].extend(vectorize_raster(obs.rasters[i], grid, obs.key, vectorize_config))
        if progress is not None:
            progress(min(start + batch_size, len(keys)), len(keys))
    crs = grid.crs
    return FusedMaps(
        maps={name: VectorMap(crs, elems, name) for name, elems in out.items()},
        single={tid: VectorMap(crs, elems, tid) for tid, elems in single.items()},
        tiles=keys,
    )


def _fuse_all(method: FusionMethod, batch: list[TileObservations], grid: TileGrid) -> Iterable[np.ndarray]:
    fuse_batch = getattr(method, "fuse_batch", None)
    if fuse_batch is not None and batch:
        return fuse_batch(batch)
    return [method.fuse(obs, grid) for obs in batch]


def footprint_union(tours: Iterable[WorldTour]) -> shapely.Geometry:
    """The area sensed by any of the tours (CRS metres)."""
    polys = [shapely.Polygon(p) for t in tours for p in t.footprints_xy_m if len(p) >= 3]
    return shapely.union_all(polys) if polys else shapely.Polygon()
