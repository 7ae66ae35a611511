"""The one fusion driver (pipeline/fusion/driver.py): clip modes, each method's class semantics
handed to the vectorizer, batching, the 'single' baseline and the stage timers."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import shapely

from pipeline.core.elements import Category, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.timing import collect_stage_times
from pipeline.core.tours import WorldTour
from pipeline.fusion.driver import fuse_tile_batch, fuse_tiles
from pipeline.fusion.vote import VoteFusion
from pipeline.raster.draw import class_map
from pipeline.raster.observations import FOOTPRINT_CHANNEL, TileObservations

CRS = "EPSG:32632"
GRID = TileGrid(CRS)
KEY = TileKey(CRS, 10, 20)
X0, Y0, X1, Y1 = GRID.bounds_xy_m(KEY)
#: clipped elements may sit this far outside the tile box (float rounding of the clip), metres
CLIP_TOL_M = 1e-9


@dataclass
class OneClassPerPixel:
    """A stand-in for the softmax model: the class map of the first tour, one-hot; counts calls."""

    exclusive_classes: bool
    name: str = "one-class"
    batches: list[int] = field(default_factory=list)
    confidence: None = None

    def fuse(self, tile: TileObservations, grid: TileGrid) -> npt.NDArray[np.float32]:
        classes = class_map(tile.rasters[0, :FOOTPRINT_CHANNEL])
        return np.eye(4, dtype=np.float32)[classes].transpose(2, 0, 1)

    def fuse_batch(self, tiles: list[TileObservations], grid: TileGrid) -> list[npt.NDArray[np.float32]]:
        self.batches.append(len(tiles))
        return [self.fuse(t, grid) for t in tiles]


def crossing_tour(tour_id: str = "t0") -> WorldTour:
    """One tour sensing the whole tile: a crossing with a divider running through it."""
    crossing = np.array([[10, 10], [16, 10], [16, 14], [10, 14]], dtype=np.float64) + [X0, Y0]
    divider = np.array([[13, 2], [13, 40]], dtype=np.float64) + [X0, Y0]
    footprint = np.array([[X0, Y0], [X1, Y0], [X1, Y1], [X0, Y1]], dtype=np.float64)
    elements = [MapElement(Category.PED_CROSSING, crossing), MapElement(Category.DIVIDER, divider)]
    return WorldTour(tour_id, CRS, elements, [footprint])


def crossing_tour_elsewhere(tour_id: str, key: TileKey) -> WorldTour:
    """:func:`crossing_tour` moved onto another tile."""
    dx, dy = (key.ix - KEY.ix) * GRID.tile_size_m, (key.iy - KEY.iy) * GRID.tile_size_m
    t = crossing_tour(tour_id)
    return WorldTour(
        tour_id,
        CRS,
        [MapElement(e.category, e.xy_m + [dx, dy]) for e in t.elements],
        [f + [dx, dy] for f in t.footprints_xy_m],
    )


def long_divider_tour(tour_id: str) -> WorldTour:
    """A divider across the tile and well into its neighbours, sensed along its whole length."""
    y = Y0 + 25.0
    line = np.array([[X0 - 30.0, y], [X1 + 30.0, y]])
    footprint = np.array([[X0 - 40.0, y - 8.0], [X1 + 40.0, y - 8.0], [X1 + 40.0, y + 8.0], [X0 - 40.0, y + 8.0]])
    return WorldTour(tour_id, CRS, [MapElement(Category.DIVIDER, line)], [footprint])


def crossings(elements: list[MapElement]) -> int:
    return sum(e.category is Category.PED_CROSSING for e in elements)


def test_crossing_slits_are_bridged_only_for_exclusive_methods() -> None:
    methods = {"exclusive": OneClassPerPixel(True), "independent": OneClassPerPixel(False)}
    (tile,) = fuse_tile_batch([(KEY, [crossing_tour()])], GRID, methods, clip_to_tile=False)
    assert crossings(tile.by_method["exclusive"]) == 1
    assert crossings(tile.by_method["independent"]) == 2  # the divider's slit splits it
    fused = fuse_tiles([crossing_tour()], GRID, methods)
    assert KEY in fused.tiles
    assert crossings(fused.maps["exclusive"].elements) == 1
    assert crossings(fused.maps["independent"].elements) == 2


def test_clip_to_tile_keeps_elements_in_the_tile_proper_else_over_the_halo() -> None:
    tours = [long_divider_tour(f"t{i}") for i in range(2)]
    methods = {"vote": VoteFusion()}
    (clipped,) = fuse_tile_batch([(KEY, tours)], GRID, methods, clip_to_tile=True)
    (halo,) = fuse_tile_batch([(KEY, tours)], GRID, methods, clip_to_tile=False)
    tile_box = shapely.box(X0, Y0, X1, Y1).buffer(CLIP_TOL_M)
    halo_box = shapely.box(*GRID.bounds_xy_m(KEY, with_halo=True))
    (line,) = clipped.by_method["vote"]
    assert tile_box.covers(shapely.LineString(line.xy_m))
    (long_line,) = halo.by_method["vote"]
    geom = shapely.LineString(long_line.xy_m)
    assert halo_box.buffer(CLIP_TOL_M).covers(geom) and not tile_box.covers(geom)
    assert geom.length > shapely.LineString(line.xy_m).length + GRID.halo_m  # reaches into both halos


def test_a_batch_equals_its_tiles_one_by_one_in_input_order() -> None:
    keys = [TileKey(CRS, 12, 20), KEY, TileKey(CRS, 11, 20), TileKey(CRS, 99, 99)]  # the last: nobody
    tiles = [(k, [crossing_tour_elsewhere(f"t{k.ix}-{i}", k) for i in range(2)]) for k in keys[:3]]
    tiles.append((keys[3], [crossing_tour("far")]))
    method = OneClassPerPixel(True)
    batched = fuse_tile_batch(tiles, GRID, {"m": method, "vote": VoteFusion()}, clip_to_tile=False, with_single=True)
    assert method.batches == [3]  # one call for the three observed tiles, none for the unobserved one
    assert [t.key for t in batched] == keys
    for tile, fused in zip(tiles, batched, strict=True):
        (alone,) = fuse_tile_batch(
            [tile], GRID, {"m": method, "vote": VoteFusion()}, clip_to_tile=False, with_single=True
        )
        for label in ("m", "vote"):
            assert [e.xy_m.tolist() for e in fused.by_method[label]] == [
                e.xy_m.tolist() for e in alone.by_method[label]
            ]
        assert fused.by_tour.keys() == alone.by_tour.keys()
    assert batched[3].by_method == {"m": [], "vote": []} and batched[3].by_tour == {}
    assert fuse_tile_batch([], GRID, {"m": method}, clip_to_tile=True) == []


def test_fuse_tiles_does_not_depend_on_the_batch_size() -> None:
    tours = [long_divider_tour("a"), long_divider_tour("b"), crossing_tour("c")]
    one = fuse_tiles(tours, GRID, {"vote": VoteFusion()}, with_single=True, batch_size=1)
    many = fuse_tiles(tours, GRID, {"vote": VoteFusion()}, with_single=True, batch_size=16)
    assert one.tiles == many.tiles and len(one.tiles) > 3  # the tile, its neighbours, halo touches
    assert [e.xy_m.tolist() for e in one.maps["vote"].elements] == [e.xy_m.tolist() for e in many.maps["vote"].elements]
    assert set(one.single) == {"a", "b", "c"}
    for tour_id in one.single:
        assert [e.xy_m.tolist() for e in one.single[tour_id].elements] == [
            e.xy_m.tolist() for e in many.single[tour_id].elements
        ]


def test_single_baseline_vectorizes_each_observing_tour_on_its_own() -> None:
    (tile,) = fuse_tile_batch(
        [(KEY, [crossing_tour("a"), crossing_tour("b")])], GRID, {}, clip_to_tile=True, with_single=True
    )
    assert tile.by_method == {} and set(tile.by_tour) == {"a", "b"}
    assert crossings(tile.by_tour["a"]) >= 1
    fused = fuse_tiles([crossing_tour("a")], GRID, {})
    assert fused.single == {} and fused.maps == {}


def test_stage_timers_and_model_counters() -> None:
    with collect_stage_times() as stages:
        fuse_tile_batch(
            [(KEY, [crossing_tour("a"), crossing_tour("b")])], GRID, {"vote": VoteFusion()}, clip_to_tile=False
        )
    assert {"rasterization", "model", "vectorization"} <= set(stages.seconds)
    assert stages.counts == {"model.tiles": 1, "model.tour_rasters": 2}
