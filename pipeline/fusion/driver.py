"""The one fusion driver: rasterise a batch of tiles, fuse them with each method, vectorise.

Every path runs tiles through :func:`fuse_tile_batch`: the release builder
(:func:`pipeline.release.builder.fuse_payloads`, halo elements kept unclipped for stitching), which
the service's tile tasks and the benchmarks share, and :func:`fuse_tiles` (elements clipped to
their tiles, no release): the single-tour baseline and the tile elements a confidence model is
fitted on. Stages are timed with :mod:`pipeline.core.timing`.

Frames: everything is in the region's metric CRS (``xy_m``), metres.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from pipeline.change.config import FreshnessConfig
from pipeline.change.detect import TileChange, detect_tile_changes
from pipeline.change.stale import within_window, without_stale
from pipeline.core.elements import MapElement, VectorMap
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.timing import count, timed
from pipeline.core.tours import WorldTour
from pipeline.fusion.base import FusionMethod
from pipeline.fusion.evidence import count_support
from pipeline.raster.observations import IndexedTour, RasterConfig, observe_tile, tours_by_tile
from pipeline.vectorize.config import VectorizeConfig
from pipeline.vectorize.tile import vectorize_raster, vectorize_tile


@dataclass(slots=True)
class FusedTile:
    """One tile's vector output.

    Attributes:
        key: the tile.
        by_method: method label -> its elements (empty when no tour observed the tile).
        by_tour: tour id -> that tour's own vectorised elements (the 'single' baseline), when
            requested; only the tours that observed the tile.
        changes: the changes of the world the tile's tours show (:mod:`pipeline.change.detect`).
    """

    key: TileKey
    by_method: dict[str, list[MapElement]]
    by_tour: dict[str, list[MapElement]] = field(default_factory=dict)
    changes: list[TileChange] = field(default_factory=list)


def fuse_tile_batch(
    tiles: Sequence[tuple[TileKey, Sequence[WorldTour | IndexedTour]]],
    grid: TileGrid,
    methods: Mapping[str, FusionMethod],
    *,
    clip_to_tile: bool,
    with_single: bool = False,
    raster_config: RasterConfig | None = None,
    vectorize_config: VectorizeConfig | None = None,
    freshness: FreshnessConfig | None = None,
) -> list[FusedTile]:
    """Fuse a batch of tiles (each with the tours that may observe it) with every method.

    ``methods`` maps a unique label to its method: two labels may run the same kind of method
    (e.g. two ONNX models, both named ``gnmap``). Each method sees the tiles that some tour
    really observes in one :meth:`~pipeline.fusion.base.FusionMethod.fuse_batch` call; a method
    with :attr:`~pipeline.fusion.base.FusionMethod.exclusive_classes` gets its crossing slits
    bridged by the vectorizer. Every fused element carries its tour support
    (:func:`pipeline.fusion.evidence.count_support`) and, for a method with a confidence model, its
    calibrated confidence as its score. ``clip_to_tile``: clip elements to the tile proper (in-memory
    maps), or keep them over the halo raster (the service stitches them later). ``freshness``: the
    age rule (:mod:`pipeline.change`): the tours outside its window and the evidence a detected
    change made stale are dropped before any method sees the tile (None: every tour counts).
    Results are in input order.
    """
    with timed("rasterization"):
        observations = [observe_tile(tours, key, grid, raster_config) for key, tours in tiles]
    tests = []
    if freshness is not None and not freshness.is_off:
        with timed("change test"):
            observations = [within_window(o, freshness) for o in observations]
            tests = [detect_tile_changes(o, grid, freshness) for o in observations]
            observations = [without_stale(o, t) for o, t in zip(observations, tests, strict=True)]
    live = [o for o in observations if o.n_tours > 0]
    out = [FusedTile(o.key, {label: [] for label in methods}) for o in observations]
    for tile, test in zip(out, tests, strict=False):
        tile.changes = test.changes
    fused = [f for f, o in zip(out, observations, strict=True) if o.n_tours > 0]
    for label, method in methods.items():
        count("model.tiles", len(live))
        count("model.tour_rasters", sum(o.n_tours for o in live))
        with timed("model"):
            probs = method.fuse_batch(live, grid) if live else []
        with timed("vectorization"):
            for tile, obs, p in zip(fused, live, probs, strict=True):
                elements = vectorize_tile(
                    p,
                    grid,
                    obs.key,
                    vectorize_config,
                    clip_to_tile=clip_to_tile,
                    exclusive_classes=method.exclusive_classes,
                )
                elements = count_support(elements, obs, grid)
                tile.by_method[label] = method.confidence.apply(elements) if method.confidence else elements
    if with_single:
        with timed("vectorization"):
            for tile, obs in zip(fused, live, strict=True):
                tile.by_tour = {
                    tour_id: vectorize_raster(
                        obs.rasters[i], grid, obs.key, vectorize_config, clip_to_tile=clip_to_tile
                    )
                    for i, tour_id in enumerate(obs.tour_ids)
                }
    return out


@dataclass(slots=True)
class FusedMaps:
    """Outputs of several methods over the same tiles.

    Attributes:
        maps: method label -> fused map (elements clipped to their tiles), CRS metres.
        single: tour id -> that tour's own vectorised map (the 'single' baseline), if requested.
        tiles: the tiles processed.
        changes: the changes of the world the tiles' tours show (with ``freshness``).
    """

    maps: dict[str, VectorMap]
    single: dict[str, VectorMap] = field(default_factory=dict)
    tiles: list[TileKey] = field(default_factory=list)
    changes: list[TileChange] = field(default_factory=list)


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
    freshness: FreshnessConfig | None = None,
) -> FusedMaps:
    """The in-memory path: every tile the tours touch, in batches of ``batch_size`` through
    :func:`fuse_tile_batch`, elements clipped to their tiles and gathered into one map per label."""
    index = tours_by_tile(tours, grid)
    keys = sorted(index)
    out: dict[str, list[MapElement]] = {label: [] for label in methods}
    single: dict[str, list[MapElement]] = {t.tour_id: [] for t in tours} if with_single else {}
    changes: list[TileChange] = []
    for start in range(0, len(keys), batch_size):
        batch = [(k, index[k]) for k in keys[start : start + batch_size]]
        for tile in fuse_tile_batch(
            batch,
            grid,
            methods,
            clip_to_tile=True,
            with_single=with_single,
            raster_config=raster_config,
            vectorize_config=vectorize_config,
            freshness=freshness,
        ):
            changes.extend(tile.changes)
            for label, elements in tile.by_method.items():
                out[label].extend(elements)
            for tour_id, elements in tile.by_tour.items():
                single[tour_id].extend(elements)
        if progress is not None:
            progress(min(start + batch_size, len(keys)), len(keys))
    crs = grid.crs
    return FusedMaps(
        maps={name: VectorMap(crs, elems, name) for name, elems in out.items()},
        single={tid: VectorMap(crs, elems, tid) for tid, elems in single.items()},
        tiles=keys,
        changes=changes,
    )
