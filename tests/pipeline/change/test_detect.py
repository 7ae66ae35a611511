"""The per-tile change test on synthetic tile observations (a tile, a few lines, exact patterns)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import shapely

from pipeline.change.config import FreshnessConfig
from pipeline.change.detect import (
    ChangeKind,
    PieceRecord,
    TileChange,
    detect_tile_changes,
    estimate_rates,
    piece_changes,
    tile_rates,
)
from pipeline.core.elements import Category
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.raster.observations import TileObservations

GRID = TileGrid("EPSG:32632")
KEY = TileKey("EPSG:32632", 3, 5)
SIZE = GRID.raster_size_px
DIVIDER = 1
DAY_NS = 86_400 * 10**9


def _tours(rows_per_tour: list[list[int]], cols: tuple[int, int] = (60, 230), sensed: bool = True) -> TileObservations:
    """One tour per entry, a day apart; tour i draws a 3 px divider at each row of its entry."""
    rasters = np.zeros((len(rows_per_tour), 4, SIZE, SIZE), np.uint8)
    rasters[:, 3] = 1 if sensed else 0
    for i, rows in enumerate(rows_per_tour):
        for r in rows:
            rasters[i, DIVIDER, r - 1 : r + 2, cols[0] : cols[1]] = 1
    times = (np.arange(len(rows_per_tour), dtype=np.int64) + 1) * DAY_NS
    return TileObservations(KEY, rasters, [f"t{i}" for i in range(len(rows_per_tour))], [], times)


def _only(changes: list[TileChange]) -> TileChange:
    assert len(changes) == 1, changes
    return changes[0]


def test_a_removed_line_is_one_removal_since_the_first_tour_without_it() -> None:
    obs = _tours([[140]] * 8 + [[]] * 5)
    test = detect_tile_changes(obs, GRID, FreshnessConfig())
    change = _only(test.changes)
    assert change.kind is ChangeKind.REMOVED and change.category is Category.DIVIDER
    # dated between the last tour that drew it and, within the interval's 1 % slack, the next ones
    assert change.before_ns == 8 * DAY_NS and 9 * DAY_NS <= change.since_ns <= 10 * DAY_NS
    assert (change.n_before, change.n_after) == (8, 5)
    line = shapely.LineString(GRID.xy_m_from_px(KEY, np.array([[60.0, 140.5], [229.0, 140.5]])))
    assert shapely.Polygon(change.outline_xy_m).buffer(1e-6).contains(line)
    # the old tours' evidence around the line is stale, the new tours' is not
    assert test.stale_px is not None and test.stale_px[:8, 140, 100].all() and not test.stale_px[8:].any()
    assert not test.stale_px[:, 20, 20].any()  # far from the change


def test_an_added_line_is_one_addition() -> None:
    change = _only(detect_tile_changes(_tours([[]] * 10 + [[100]] * 3), GRID, FreshnessConfig()).changes)
    assert change.kind is ChangeKind.ADDED and change.since_ns == 11 * DAY_NS and change.n_after == 3


def test_a_line_moved_by_two_metres_is_one_move() -> None:
    change = _only(detect_tile_changes(_tours([[140]] * 6 + [[150]] * 5), GRID, FreshnessConfig()).changes)
    assert change.kind is ChangeKind.MOVED
    outline = shapely.Polygon(change.outline_xy_m)
    for row in (140.5, 150.5):
        assert outline.buffer(1e-6).contains(shapely.Point(GRID.xy_m_from_px(KEY, np.array([[140.0, row]]))[0]))


def test_a_move_is_found_jointly_before_either_half_alone() -> None:
    # drawn by two of every three tours before and after; 4 tours after the move, the addition
    # alone is not yet sure and the removal alone far from it (the old test reported an addition
    # only, and kept the old line); old place and new one together are a move
    before = [[140] if i % 3 else [] for i in range(15)]
    after = [[155] if i % 3 != 1 else [] for i in range(4)]
    test = detect_tile_changes(_tours(before + after), GRID, FreshnessConfig())
    change = _only(test.changes)
    assert change.kind is ChangeKind.MOVED and (change.n_before, change.n_after) == (15, 4)
    assert change.before_ns <= 15 * DAY_NS < change.since_ns  # dated within the interval
    outline = shapely.Polygon(change.outline_xy_m)
    for row in (140.5, 155.5):
        assert outline.buffer(1e-6).contains(shapely.Point(GRID.xy_m_from_px(KEY, np.array([[140.0, row]]))[0]))
    # the old line's evidence before the move is stale: the map draws the new place only
    assert test.stale_px is not None and test.stale_px[:15, 140, 100].all() and not test.stale_px[15:].any()


def test_two_lines_side_by_side_missed_at_random_are_no_move() -> None:
    # both there all along, each drawn by 65 % of the tours independently: their misses fall
    # apart (one drawn, the other not) again and again, which the joint test must not read as
    # the one having moved to the other (each place's state before is checked on its own)
    rng = np.random.default_rng(7)
    for _ in range(10):
        pattern = [[r for r in (140, 155) if rng.random() < 0.65] for _ in range(40)]
        assert detect_tile_changes(_tours(pattern), GRID, FreshnessConfig()).changes == []


def test_a_line_moved_by_one_metre_within_its_piece_is_a_move_by_its_offsets() -> None:
    # 1 m: what two or more tours drew holds the old and the new course as one piece, which every
    # tour draws, before and after; only where in the piece it draws tells the move
    before = [[150] if i % 3 else [] for i in range(15)]
    after = [[155] if i % 3 != 1 else [] for i in range(4)]
    test = detect_tile_changes(_tours(before + after), GRID, FreshnessConfig())
    change = _only(test.changes)
    assert change.kind is ChangeKind.MOVED and change.n_after == 3  # the tours after that drew it
    assert change.before_ns <= 15 * DAY_NS < change.since_ns <= 17 * DAY_NS
    assert test.stale_px is not None and test.stale_px[:15, 150, 100].all() and not test.stale_px[15:].any()
    # without the offsets (a piece too short to be a line), nothing is found
    assert detect_tile_changes(_tours(before + after, cols=(60, 66)), GRID, FreshnessConfig()).changes == []


def test_a_line_drawn_a_pixel_either_side_or_once_a_metre_aside_is_no_move() -> None:
    rng = np.random.default_rng(5)
    for _ in range(10):
        jitter = [[150 + int(rng.integers(-1, 2))] if rng.random() < 0.7 else [] for _ in range(40)]
        assert detect_tile_changes(_tours(jitter), GRID, FreshnessConfig()).changes == []
    once_aside = [[150]] * 20 + [[155]] + [[150]] * 19
    assert detect_tile_changes(_tours(once_aside), GRID, FreshnessConfig()).changes == []
    assert detect_tile_changes(_tours([[150]] * 38 + [[155]] * 2), GRID, FreshnessConfig()).changes == []


def test_moves_farther_than_moved_within_are_an_addition_and_a_removal() -> None:
    changes = detect_tile_changes(_tours([[100]] * 6 + [[200]] * 5), GRID, FreshnessConfig()).changes
    assert sorted(c.kind for c in changes) == [ChangeKind.ADDED, ChangeKind.REMOVED]


def test_an_unchanged_line_missed_now_and_then_is_no_change() -> None:
    # drawn by two of every three tours, never three misses in a row: what an unchanged world looks like
    pattern = [[140] if i % 3 else [] for i in range(30)]
    assert detect_tile_changes(_tours(pattern), GRID, FreshnessConfig()).changes == []


def test_a_removal_is_dated_by_an_interval_that_holds_the_true_time() -> None:
    # seeded Bernoulli tours: the line is drawn by 65 % of the tours before it goes (after tour 20,
    # day 20), by none after. Tours that missed it by chance just before look like post-change
    # ones; the interval (1 % slack) reaches over them: a few tours wide at p = 0.65
    for seed in range(10):
        rng = np.random.default_rng(seed)
        before = [[140] if rng.random() < 0.65 else [] for _ in range(20)]
        change = _only(detect_tile_changes(_tours(before + [[]] * 20), GRID, FreshnessConfig()).changes)
        last_drawn = max(i for i, rows in enumerate(before) if rows)
        assert change.kind is ChangeKind.REMOVED
        assert change.before_ns <= (last_drawn + 1) * DAY_NS  # never after a tour that drew it
        assert change.before_ns <= 20 * DAY_NS < 21 * DAY_NS <= change.since_ns <= change.before_ns + 10 * DAY_NS


def test_a_place_missed_on_most_passes_is_no_removal() -> None:
    # an occlusion: the line is drawn by one tour in four all along; the place's own rate, not the
    # class's, says how much a miss weighs (other lines of the tile are drawn by every tour)
    pattern = [[140, 60] if i % 4 == 0 else [60] for i in range(40)]
    assert detect_tile_changes(_tours(pattern), GRID, FreshnessConfig()).changes == []


def test_a_place_the_source_draws_ghosts_at_needs_more_hits_to_be_an_addition() -> None:
    # row 140: a ghost drawn by one tour in five all along (a shifted copy, say); rows 200-240:
    # ghosts drawn twice, the class's rate of ghosts; the real line at row 60 drawn by every tour
    def pattern(ghosts_at_140: bool, run: int) -> list[list[int]]:
        out = []
        for i in range(60):
            rows = [60]
            if (ghosts_at_140 and i % 5 == 0 and i < 60 - run) or i >= 60 - run:
                rows.append(140)
            if i in (3, 17):
                rows += [200, 220, 240]
            out.append(rows)
        return out

    def found(rows: list[list[int]]) -> list[ChangeKind]:
        return [c.kind for c in detect_tile_changes(_tours(rows), GRID, FreshnessConfig()).changes]

    # five hits in a row: an addition where nothing was drawn before, chance where ghosts were
    assert found(pattern(ghosts_at_140=False, run=5)) == [ChangeKind.ADDED]
    assert found(pattern(ghosts_at_140=True, run=5)) == []
    assert found(pattern(ghosts_at_140=True, run=7)) == [ChangeKind.ADDED]  # 0.2^7: no longer chance


def test_a_smaller_false_change_budget_needs_more_tours() -> None:
    rng = np.random.default_rng(5)
    before = [[140] if rng.random() < 0.65 else [] for _ in range(30)]

    def delay(budget: float) -> int:
        config = FreshnessConfig(false_changes_per_10km2_night=budget)
        return next(n for n in range(3, 60) if detect_tile_changes(_tours(before + [[]] * n), GRID, config).changes)

    assert delay(100.0) < delay(1.0) < delay(1e-4)


def test_the_rates_are_estimated_from_the_records() -> None:
    # 200 pieces present (drawn by 70 %) and 100 absent (ghosts, 10 %), 30 tours, 50 pieces removed
    # half way: the estimates within 0.05 of the truth (about 5 standard errors of 6,000 draws)
    rng = np.random.default_rng(0)
    present = rng.random((30, 200)) < 0.7
    present[15:, :50] = rng.random((15, 50)) < 0.1
    ghosts = rng.random((30, 100)) < 0.1
    seen = np.concatenate([present, ghosts], axis=1).astype(np.int8)
    rates = estimate_rates(seen, FreshnessConfig())
    assert abs(rates.p - 0.7) < 0.05 and abs(rates.q - 0.1) < 0.05


def test_one_tour_is_never_a_change_however_sure() -> None:
    assert detect_tile_changes(_tours([[140]] * 10 + [[]]), GRID, FreshnessConfig()).changes == []
    assert detect_tile_changes(_tours([[]] * 10 + [[140]]), GRID, FreshnessConfig()).changes == []


def test_tours_that_did_not_pass_say_nothing() -> None:
    # the post-change tours' footprints miss the tile: no evidence of a removal
    obs = _tours([[140]] * 8 + [[]] * 5)
    obs.rasters[8:, 3] = 0
    assert detect_tile_changes(obs, GRID, FreshnessConfig()).changes == []


def test_without_times_or_switched_off_there_is_no_test() -> None:
    obs = _tours([[140]] * 8 + [[]] * 5)
    assert detect_tile_changes(obs, GRID, FreshnessConfig(detect=False)).changes == []
    obs.started_ns[:] = 0
    assert detect_tile_changes(obs, GRID, FreshnessConfig()).changes == []


def test_a_change_centred_in_the_halo_is_reported_by_the_neighbour_but_its_evidence_is_dropped_here() -> None:
    # top-left halo corner; a short piece, so the class's hit rate stays the prior (9 misses needed)
    obs = _tours([[5]] * 8 + [[]] * 9, cols=(0, 12))
    test = detect_tile_changes(obs, GRID, FreshnessConfig(min_area_m2=0.5))
    assert test.changes == [] and test.stale_px is not None and test.stale_px[:8, 5, 5].all()


def test_small_areas_are_noise() -> None:
    obs = _tours([[140]] * 8 + [[]] * 5, cols=(100, 103))  # 3 x 3 px (+ dilation): 0.6 m^2
    assert detect_tile_changes(obs, GRID, FreshnessConfig(min_area_m2=2.0)).changes == []


def test_json_round_trip() -> None:
    change = _only(detect_tile_changes(_tours([[140]] * 8 + [[]] * 5), GRID, FreshnessConfig()).changes)
    back = TileChange.from_json(change.to_json(), KEY.crs)
    assert back.kind is change.kind and back.tile == change.tile and back.since_ns == change.since_ns
    np.testing.assert_allclose(back.outline_xy_m, change.outline_xy_m, atol=1e-3)  # rounded to 1 mm


@pytest.mark.parametrize(
    "bad",
    [
        {"hit_prob": 0.01},
        {"window_days": 0},
        {"min_tours_after": 0},
        {"false_changes_per_10km2_night": 0},
        {"detect": "no"},
        {"min_tours_before": True},
        {"dilation_px": 2.5},
        {"min_recent_tours": 1.5},
        {"piece_m": float("nan")},
        {"sensed_margin_m": float("inf")},
    ],
)
def test_config_refuses_nonsense(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        FreshnessConfig(**bad)  # type: ignore[arg-type]


def test_config_json_and_overrides() -> None:
    config = FreshnessConfig().with_overrides(["window_days=30", "detect=false"])
    assert config.window_days == 30 and not config.detect
    assert FreshnessConfig.from_json(config.to_json()) == config and config.digest() != FreshnessConfig().digest()
    with pytest.raises(ValueError, match="unknown"):
        FreshnessConfig.from_json({"windw_days": 3})
    with pytest.raises(ValueError, match="NAME=VALUE"):
        FreshnessConfig().with_overrides(["speed=3"])


def _alike_lines(rng: np.random.Generator, n_tours: int) -> list[list[int]]:
    """Eleven lines that every tour draws with the same probability 0.65 (places alike)."""
    return [[r for r in range(20, 240, 20) if r != 140 and rng.random() < 0.65] for _ in range(n_tours)]


def test_a_chance_run_of_hits_does_not_make_the_next_misses_a_removal() -> None:
    # row 140 drawn by its first 25 tours (a chance run at p = 0.65: 2e-5), then missed by the 7
    # tours since; the other lines show that every place is drawn alike, so its record does not
    # make it a place drawn at 0.95, whose 7 misses would be 20 nats: no removal yet (a rate fitted
    # on the run made it one). The same run followed by 25 misses is one.
    rng = np.random.default_rng(3)
    others = _alike_lines(rng, 50)
    chance = [rows + ([140] if i < 25 else []) for i, rows in enumerate(others[:32])]
    assert detect_tile_changes(_tours(chance), GRID, FreshnessConfig()).changes == []
    removed = [rows + ([140] if i < 25 else []) for i, rows in enumerate(others)]
    assert [c.kind for c in detect_tile_changes(_tours(removed), GRID, FreshnessConfig()).changes] == [
        ChangeKind.REMOVED
    ]


def _records(k_hits: np.ndarray, n_tours: int) -> list[PieceRecord]:
    """One class whose elements (one piece each) were drawn ``k_hits`` of ``n_tours`` times, in
    random order; the other classes empty."""
    rng = np.random.default_rng(0)
    seen = np.stack([rng.permutation(np.arange(n_tours) < k) for k in k_hits], axis=1).astype(np.int8)
    none = np.zeros((n_tours, 0), np.int8)
    empty = PieceRecord(np.zeros((2, 2), np.int32), none, none, np.zeros(0, np.intp))
    one = PieceRecord(np.zeros((2, 2), np.int32), seen, seen.copy(), np.arange(len(k_hits), dtype=np.intp))
    return [empty, one, empty]


def test_a_place_the_source_sees_badly_is_weighed_by_its_own_rate() -> None:
    """Among places alike (drawn at 0.7, so the Beta prior is at its upper bound), a place drawn
    at 0.43 for 42 tours and at 0.17 for 36 more (a record seen under the ghosts family) is no
    removal: it was always seen badly, and a few of its later tours still drew it. (Weighed as a
    place at 0.7, its misses made 16 nats.) A place drawn at 0.7 that empties is still found, in
    about the bound h / I tours and at most 2 more than the law without places of their own rate."""
    rng = np.random.default_rng(3)
    config = FreshnessConfig()
    k = np.concatenate([rng.binomial(78, 0.7, 300), rng.binomial(78, 0.07, 100), [0]])  # places, ghosts
    records = _records(k, 78)
    # the record of the false removal under the ghosts family (the quick city, night 7; sensing tours)
    badly = ".D..D.D..DDD....D...D.D..D..DD.D...DDD..DD......D........DD..D..D............D"
    records[1].seen[:, -1] = [c == "D" for c in badly]
    rates = tile_rates(records, config)[1]
    assert rates.prior_tours >= 50.0 and rates.own_share == pytest.approx(0.01, abs=0.02)
    h = 15.0
    seen = records[1].seen[:, -1:]
    assert piece_changes(seen, rates, h, config, np.array([rates.prior_tours])) == []
    without = piece_changes(seen, replace(rates, own_share=0.0), h, config, np.array([rates.prior_tours]))
    assert [c.kind for c in without] == [ChangeKind.REMOVED]  # the old law: a false removal
    delays: dict[float, list[int]] = {rates.own_share: [], 0.0: []}  # tours after the removal
    for _ in range(20):
        emptied = np.concatenate([rng.random(42) < 0.7, rng.random(36) < rates.q]).astype(np.int8)[:, None]
        for share, found in delays.items():
            mine = replace(rates, own_share=share)
            found.append(next(t for t in range(1, 37) if piece_changes(emptied[: 42 + t], mine, h, config)))
    p, q = rates.p, rates.q
    info = q * np.log(q / p) + (1 - q) * np.log((1 - q) / (1 - p))  # nats per tour after a removal
    assert np.median(delays[rates.own_share]) <= 1.3 * h / info
    assert np.median(delays[rates.own_share]) <= np.median(delays[0.0]) + 2


def test_how_far_places_differ_is_estimated_from_the_elements() -> None:
    # 300 elements over 40 tours: every place at 0.65 (binomial) gives the upper bound; places
    # drawn from Beta(w p, w (1 - p)) with w = 5 give w within a factor of 2 (the moment
    # estimate's spread at 300 elements is about 25 %)
    rng = np.random.default_rng(1)
    config = FreshnessConfig()
    alike = tile_rates(_records(rng.binomial(40, 0.65, 300), 40), config)[1]
    assert alike.prior_tours >= 50.0
    uneven = tile_rates(_records(rng.binomial(40, rng.beta(5 * 0.65, 5 * 0.35, 300)), 40), config)[1]
    assert 2.5 <= uneven.prior_tours <= 10.0
