"""The release builder: tours -> tiles -> change test -> fuse -> vectorize -> stitch -> ids -> changes.

One path from tours to a release, in memory. The service runs the same steps as tasks over its
database (:mod:`service`): what a tour gives each tile (:func:`tile_inputs`, the payloads
ingest stores), a batch of tiles fused to what the fusion cache holds (:func:`fuse_payloads`,
read back by :meth:`FusedOutput.from_payload`), then publication area by area in the order a
SQLite database publishes them (:func:`pipeline.release.publish.area_update`). The benchmarks
and the equality test (``tests/flows/test_one_path.py``) call :func:`build_full_release`, so the
figures they report are those of the map the service publishes.

Frames: everything is in the region's metric CRS (``xy_m``), metres.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, MutableMapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from pipeline.change.config import FreshnessConfig
from pipeline.change.detect import TileChange
from pipeline.core.elements import Category, MapElement, VectorMap
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.tours import WorldTour
from pipeline.fusion import driver
from pipeline.fusion.base import FusionMethod
from pipeline.raster.payloads import elements_from_payload, payload_json, tile_payloads, world_tour_from_payload
from pipeline.release.changes import ChangeRow
from pipeline.release.feature_ids import IdMatchConfig
from pipeline.release.publish import FeatureRow, area_update, area_waves, features_near, incremental_read_box
from pipeline.release.stitch import StitchConfig
from pipeline.vectorize.config import VectorizeConfig

#: Tiles per fusion batch (one ONNX Runtime batch; one fusion task of the service).
TILE_BATCH = 16
#: Tiles per side of a publication area (16 x 51.2 m: ~820 m squares).
AREA_TILES = 16


@dataclass(frozen=True, slots=True)
class FusedOutput:
    """A tile's fusion as the cache holds it: its (halo, unclipped) elements and the changes of
    the world its tours show."""

    elements: list[MapElement]
    changes: list[TileChange]

    @classmethod
    def from_payload(cls, payload: dict[str, Any], crs: str) -> FusedOutput:
        """The output a cached payload (:func:`fuse_payloads`) stands for."""
        return cls(
            elements_from_payload(payload),
            [TileChange.from_json(c, crs) for c in payload.get("changes", [])],
        )


def tile_inputs(tours: Iterable[WorldTour], grid: TileGrid) -> dict[TileKey, list[WorldTour]]:
    """Per tile, what each tour gives it, as ingest stores it (:func:`pipeline.raster.payloads.tile_payloads`:
    elements and footprints near the tile, rounded), by tour id: the fusion's input."""
    out: dict[TileKey, list[WorldTour]] = {}
    for tour in tours:
        for key, payload in tile_payloads(tour, grid).items():
            out.setdefault(key, []).append(world_tour_from_payload(tour.tour_id, grid.crs, payload, tour.started_ns))
    return {k: sorted(v, key=lambda t: t.tour_id) for k, v in sorted(out.items())}


def fuse_payloads(
    tiles: Sequence[tuple[TileKey, Sequence[WorldTour]]],
    grid: TileGrid,
    method: FusionMethod,
    freshness: FreshnessConfig | None = None,
    vectorize_config: VectorizeConfig | None = None,
) -> list[dict[str, Any]]:
    """Fuse one batch of tiles (:func:`pipeline.fusion.driver.fuse_tile_batch`: change test,
    fusion, vectorisation, support and confidence) into what the fusion cache stores per tile, in
    input order. Elements stay unclipped over the halo: publication stitches them."""
    fused = driver.fuse_tile_batch(
        tiles, grid, {"m": method}, clip_to_tile=False, freshness=freshness, vectorize_config=vectorize_config
    )
    return [payload_json(f.by_method["m"], [c.to_json() for c in f.changes]) for f in fused]


@dataclass(slots=True)
class Release:
    """A release as the service stores it: its features (map and provisional layer) and its changes
    of the world, each with the release that first listed it.

    Attributes:
        release_id: the id its rows carry (``first_release_id`` of the changes it is first to list).
        crs: the region CRS.
        features: every feature row, by feature id (``provisional`` ones are not in the map).
        changes: its changes of the world, by tile and time.
        tiles: the tiles fused.
    """

    release_id: int
    crs: str
    features: list[FeatureRow]
    changes: list[ChangeRow] = field(default_factory=list)
    tiles: list[TileKey] = field(default_factory=list)

    def map(self, name: str = "release") -> VectorMap:
        """The published map: the features not in the provisional layer."""
        return VectorMap(self.crs, [r.element() for r in self.features if not r.provisional], name)

    def provisional(self, name: str = "provisional") -> VectorMap:
        return VectorMap(self.crs, [r.element() for r in self.features if r.provisional], name)

    def new_changes(self) -> list[ChangeRow]:
        """The changes this release is the first to list."""
        return [c for c in self.changes if c.first_release_id == self.release_id]


def build_full_release(
    tiles: Mapping[TileKey, Sequence[WorldTour]],
    grid: TileGrid,
    method: FusionMethod,
    *,
    parent: Release | None = None,
    freshness: FreshnessConfig | None = None,
    release_id: int | None = None,
    thresholds: Mapping[Category, float] | None = None,
    batch_size: int = TILE_BATCH,
    area_tiles: int = AREA_TILES,
    vectorize_config: VectorizeConfig | None = None,
    stitch_config: StitchConfig | None = None,
    id_config: IdMatchConfig | None = None,
    cache: MutableMapping[tuple[TileKey, tuple[str, ...]], FusedOutput] | None = None,
) -> Release:
    """A full release of ``tiles`` (:func:`tile_inputs`), as the nightly rebuild publishes it.

    Tiles are fused in batches of ``batch_size`` in key order, then published area by area, wave
    after wave (:func:`pipeline.release.publish.area_waves`), each area stitched against the rows
    already written near it; features matching one of ``parent``'s keep its id, and changes the
    parent listed keep their first release. ``release_id``: default the parent's + 1 (1 without
    a parent). ``thresholds``: the publish threshold per category (default: the method's
    confidence model's; none publishes every feature in the map). ``vectorize_config``,
    ``stitch_config``, ``id_config``: the service's defaults unless given (for the benchmarks
    that vary them). ``cache``: fused tiles by (tile, its tours' ids), as the service's fusion
    cache holds them: a tile whose tours did not change since the last build is not fused again
    (one method and configuration per cache).
    """
    keys = sorted(tiles)
    rid = release_id if release_id is not None else (parent.release_id + 1 if parent is not None else 1)
    if thresholds is None:
        thresholds = method.confidence.thresholds() if method.confidence is not None else {}
    fused: dict[TileKey, FusedOutput] = {}
    cache = cache if cache is not None else {}
    todo = [k for k in keys if (k, tuple(t.tour_id for t in tiles[k])) not in cache]
    for start in range(0, len(todo), batch_size):
        batch = [(k, tiles[k]) for k in todo[start : start + batch_size]]
        payloads = fuse_payloads(batch, grid, method, freshness, vectorize_config)
        for (key, tours), payload in zip(batch, payloads, strict=True):
            cache[(key, tuple(t.tour_id for t in tours))] = FusedOutput.from_payload(payload, grid.crs)
    for key in keys:
        fused[key] = cache[(key, tuple(t.tour_id for t in tiles[key]))]
    parent_rows = parent.features if parent is not None else []
    parent_changes = parent.changes if parent is not None else []
    building: dict[str, FeatureRow] = {}
    changes: list[ChangeRow] = []  # each area's tiles are published once: no area replaces another's
    for wave in area_waves(keys, area_tiles):
        for area in wave:
            box = incremental_read_box(grid, area, stitch_config)
            area_tiles_xy = {(k.ix, k.iy) for k in area}
            update = area_update(
                {k: fused[k] for k in area},
                grid,
                rid,
                building_near=features_near(building.values(), box),
                parent_near=features_near(parent_rows, box),
                taken_ids=building.keys(),
                parent_changes=[c for c in parent_changes if c.tile in area_tiles_xy],
                thresholds=thresholds,
                stitch_config=stitch_config,
                id_config=id_config,
            )
            for fid in update.replaced:
                del building[fid]
            building.update((r.feature_id, r) for r in update.rows)
            changes.extend(update.changes)
    changes.sort(key=lambda c: (c.tile_ix, c.tile_iy, c.since_ns))  # as the database lists them
    # below the confidence floor only once every area is stitched, as the service's finish step
    kept = [building[f] for f in sorted(building) if building[f].in_release(thresholds)]
    return Release(rid, grid.crs, kept, changes, keys)
