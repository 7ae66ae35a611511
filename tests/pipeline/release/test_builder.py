"""The in-memory release builder (pipeline/release/builder.py): tile inputs as ingest stores them,
one feature per element across tile borders, the provisional layer, ids and geometry that a
rebuild of the same data keeps, and the parent's changes carried over."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.change.config import FreshnessConfig
from pipeline.core.elements import Category, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.tours import WorldTour
from pipeline.fusion.confidence import MIN_CONFIDENCE
from pipeline.fusion.driver import fuse_tiles
from pipeline.fusion.vote import VoteFusion
from pipeline.raster.payloads import tile_payloads
from pipeline.release.builder import FusedOutput, build_full_release, fuse_payloads, tile_inputs

CRS = "EPSG:32632"
GRID = TileGrid(CRS)
KEY = TileKey(CRS, 8_900, 106_000)  # UTM-like coordinates, to catch precision problems
X0, Y0, X1, Y1 = GRID.bounds_xy_m(KEY)


def long_divider_tour(tour_id: str, dy_m: float = 0.0, started_ns: int = 0) -> WorldTour:
    """A divider 150 m long over three tiles, and a crossing beside it, sensed along its length."""
    y = Y0 + 25.0 + dy_m
    line = np.array([[X0 - 50.0, y], [X1 + 50.0, y]])
    crossing = np.array([[10, 30], [16, 30], [16, 34], [10, 34]], dtype=np.float64) + [X0, Y0]
    footprint = np.array([[X0 - 60.0, y - 12.0], [X1 + 60.0, y - 12.0], [X1 + 60.0, y + 12.0], [X0 - 60.0, y + 12.0]])
    elements = [MapElement(Category.DIVIDER, line), MapElement(Category.PED_CROSSING, crossing)]
    return WorldTour(tour_id, CRS, elements, [footprint], started_ns=started_ns)


def tours(n: int = 4) -> list[WorldTour]:
    return [long_divider_tour(f"t{i}", dy_m=0.05 * i, started_ns=(i + 1) * 10**15) for i in range(n)]


def test_tile_inputs_are_what_ingest_stores_per_tile_by_tour_id() -> None:
    ts = list(reversed(tours(3)))
    inputs = tile_inputs(ts, GRID)
    assert list(inputs) == sorted(inputs) and KEY in inputs
    for per_tour in inputs.values():
        assert [t.tour_id for t in per_tour] == sorted(t.tour_id for t in per_tour)
    stored = tile_payloads(ts[0], GRID)[KEY]["elements"]
    got = next(t for t in inputs[KEY] if t.tour_id == ts[0].tour_id)
    assert [e.xy_m.tolist() for e in got.elements] == [e["xy_m"] for e in stored]  # rounded as stored
    assert got.started_ns == ts[0].started_ns


def test_a_fused_payload_reads_back_as_the_cache_gives_it() -> None:
    inputs = tile_inputs(tours(), GRID)
    (payload,) = fuse_payloads([(KEY, inputs[KEY])], GRID, VoteFusion())
    out = FusedOutput.from_payload(payload, CRS)
    assert {e.category for e in out.elements} == {Category.DIVIDER, Category.PED_CROSSING}
    assert max(e.xy_m[:, 0].max() for e in out.elements) > X1  # over the halo: stitching cuts it
    assert out.changes == []


def test_an_element_across_tile_borders_is_one_feature() -> None:
    inputs = tile_inputs(tours(), GRID)
    release = build_full_release(inputs, GRID, VoteFusion(), thresholds={})
    dividers = [r for r in release.features if r.category == Category.DIVIDER.value]
    assert len(dividers) == 1
    (line,) = [e for e in release.map().elements if e.category is Category.DIVIDER]
    assert line.xy_m[:, 0].max() - line.xy_m[:, 0].min() == pytest.approx(150.0, abs=3.0)  # m, trace ends
    clipped = fuse_tiles(tours(), GRID, {"m": VoteFusion()}).maps["m"]
    assert sum(e.category is Category.DIVIDER for e in clipped.elements) == 3  # one piece per tile
    assert release.release_id == 1 and release.tiles == sorted(inputs)


def test_features_below_their_threshold_go_to_the_provisional_layer() -> None:
    inputs = tile_inputs(tours(), GRID)
    everything = build_full_release(inputs, GRID, VoteFusion(), thresholds={})
    strict = build_full_release(inputs, GRID, VoteFusion(), thresholds={Category.DIVIDER: 2.0})  # above any score
    assert all(not r.provisional for r in everything.features)
    assert [r.category for r in strict.features if r.provisional] == [Category.DIVIDER.value]
    assert [e.category for e in strict.map().elements] == [Category.PED_CROSSING]
    assert [e.category for e in strict.provisional().elements] == [Category.DIVIDER]


def test_features_below_the_confidence_floor_are_dropped_once_every_area_is_stitched() -> None:
    """A feature the publish rule calls less likely real than MIN_CONFIDENCE is in neither layer,
    decided for the stitched feature: a line over three publication areas whose pieces lie on
    both sides of the floor is kept or dropped as one."""
    inputs = tile_inputs(tours(), GRID)
    rule = {Category.BOUNDARY: 0.5}

    def built(middle: float, sides: float) -> list[str]:
        """The release's categories, the divider scored ``middle`` in KEY and ``sides`` elsewhere."""
        cache: dict = {}  # type: ignore[type-arg]
        build_full_release(inputs, GRID, VoteFusion(), thresholds={}, cache=cache)
        for (key, ids), out in cache.items():
            score = middle if key == KEY else sides
            els = [
                e.with_evidence(score, e.n_tours, e.n_sensed) if e.category is Category.DIVIDER else e
                for e in out.elements
            ]
            cache[(key, ids)] = FusedOutput(els, out.changes)
        release = build_full_release(inputs, GRID, VoteFusion(), thresholds=rule, cache=cache, area_tiles=1)
        return sorted(r.category for r in release.features)

    assert built(MIN_CONFIDENCE / 2, MIN_CONFIDENCE / 2) == ["ped_crossing"]
    # one feature: the mean of its pieces over its length is above the floor
    assert built(3 * MIN_CONFIDENCE, MIN_CONFIDENCE / 2) == ["divider", "ped_crossing"]
    assert built(MIN_CONFIDENCE / 2, 3 * MIN_CONFIDENCE) == ["divider", "ped_crossing"]


def test_a_rebuild_of_the_same_data_is_the_same_release() -> None:
    inputs = tile_inputs(tours(), GRID)
    first = build_full_release(inputs, GRID, VoteFusion(), freshness=FreshnessConfig())
    again = build_full_release(inputs, GRID, VoteFusion(), parent=first, freshness=FreshnessConfig())
    assert again.release_id == 2
    assert again.features == first.features  # same ids, same geometry bytes, same counts


def test_one_more_tour_keeps_the_ids_and_the_parent_release_of_changes() -> None:
    first = build_full_release(tile_inputs(tours(4), GRID), GRID, VoteFusion())
    second = build_full_release(tile_inputs(tours(5), GRID), GRID, VoteFusion(), parent=first)
    assert {r.feature_id for r in second.features} == {r.feature_id for r in first.features}
    assert second.new_changes() == [c for c in second.changes if c.first_release_id == 2]
